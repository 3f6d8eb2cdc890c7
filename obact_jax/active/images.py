"""Which pixels of a capture the method works on: fixed-size windows (``Window``) of the full image, and the
static-scene mask (``static_mask``: all but the arms, which move between captures).

A window of a pinhole image is itself a pinhole image (same focal length, principal point shifted,
``Camera.crop``), so each window carries its camera: ``Window.cut`` the arrays, ``Window.camera`` the camera.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from obact_jax.geometry import Camera, project
from obact_jax.sim import aloha


@dataclasses.dataclass(frozen=True)
class Window:
    """The w x h pixels of an image whose top-left corner is (x0, y0): rows y0:y0+h, columns x0:x0+w."""

    x0: int  # left column
    y0: int  # top row
    w: int  # width, pixels
    h: int  # height, pixels

    @property
    def size(self) -> tuple[int, int]:
        return self.w, self.h

    def cut(self, a: np.ndarray) -> np.ndarray:
        """(H, W, ...) -> (h, w, ...): the window of an image-shaped array (a view, not a copy)."""
        return a[self.y0:self.y0 + self.h, self.x0:self.x0 + self.w]

    def camera(self, camera: Camera) -> Camera:
        """The camera of this window of ``camera``'s image (ValueError if it is not inside)."""
        return camera.crop(self.x0, self.y0, self.w, self.h)

    @staticmethod
    def centred(camera: Camera, size: tuple[int, int]) -> "Window":
        """The window of ``size`` = (w, h) in the middle of ``camera``'s image."""
        w, h = size
        if w > camera.width or h > camera.height:
            raise ValueError(f"window {size} is larger than the {camera.width}x{camera.height} image")
        return Window((camera.width - w) // 2, (camera.height - h) // 2, w, h)

    @staticmethod
    def around_mask(mask: np.ndarray, size: tuple[int, int]) -> "Window":
        """The window of ``size`` centred on the centroid of ``mask`` (H, W) bool, clamped inside the image
        (the image centre when the mask is empty)."""
        H, W = mask.shape
        ys, xs = np.nonzero(mask)
        cx, cy = (xs.mean(), ys.mean()) if xs.size else (W / 2.0, H / 2.0)
        return Window.around_pixel((cx, cy), (W, H), size)

    @staticmethod
    def around_point(camera: Camera, T_world_cam: np.ndarray, point: np.ndarray, size: tuple[int, int]) -> "Window":
        """The window of ``size`` of ``camera`` at ``T_world_cam`` (4, 4) centred on where the world point (3,)
        projects (clamped inside the image).  A point behind the camera is projected as if 1 mm in front."""
        p = np.linalg.inv(T_world_cam) @ np.append(point, 1.0)
        p[2] = max(p[2], 1e-3)
        uv, _, _ = project(camera, jnp.asarray(p[:3]))
        return Window.around_pixel(tuple(float(c) for c in np.asarray(uv)), (camera.width, camera.height), size)

    @staticmethod
    def around_pixel(centre: tuple[float, float], image_size: tuple[int, int], size: tuple[int, int]) -> "Window":
        """The window of ``size`` = (w, h) centred on pixel ``centre`` = (u, v), clamped inside an image of
        ``image_size`` = (W, H)."""
        (W, H), (w, h) = image_size, size
        x0 = int(np.clip(round(centre[0] - w / 2.0), 0, W - w))
        y0 = int(np.clip(round(centre[1] - h / 2.0), 0, H - h))
        return Window(x0, y0, w, h)


def static_mask(obs, mask_arms: bool) -> np.ndarray:
    """(H, W) bool: the pixels of ``obs`` (a robot.Observation) that show the static scene: all of them, or
    with ``mask_arms`` all but the arms' (segmentation), which move between captures."""
    if not mask_arms:
        return np.ones(obs.seg.shape, bool)
    return ~np.isin(obs.seg, aloha.ARM_LABEL_IDS)
