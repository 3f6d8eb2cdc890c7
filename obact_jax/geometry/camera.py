"""Pinhole cameras in the OpenCV convention (x right, y down, z forward).

``Camera`` holds the intrinsics as a pytree: the focal lengths and principal point are
array leaves (so they can be differentiated and vmapped), the image size is static
metadata (it fixes array shapes under jit).  Pixel centres sit at integer + 0.5, as in
OpenCV's and gsplat's convention: pixel (u, v) = (col + 0.5, row + 0.5).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import is_concrete
from obact_jax.geometry.se3 import SE3, SO3

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics. fx, fy, cx, cy: () float (or batched (...,)); width, height: static ints."""

    fx: Array
    fy: Array
    cx: Array
    cy: Array
    width: int = dataclasses.field(metadata=dict(static=True))
    height: int = dataclasses.field(metadata=dict(static=True))

    @staticmethod
    def create(fx, fy, cx, cy, width: int, height: int) -> "Camera":
        """Validated constructor (use outside jit)."""
        if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))):
            raise ValueError(f"width and height must be ints, got width={width!r}, height={height!r}")
        if width <= 0 or height <= 0:
            raise ValueError(f"width and height must be positive, got width={width}, height={height}")
        vals = {}
        for name, v in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
            a = np.asarray(v, dtype=np.float64)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be finite, got {v!r}")
            vals[name] = a
        if np.any(vals["fx"] <= 0) or np.any(vals["fy"] <= 0):
            raise ValueError(f"fx and fy must be positive, got fx={fx!r}, fy={fy!r}")
        return Camera(
            *(jnp.asarray(vals[n], jnp.float32) for n in ("fx", "fy", "cx", "cy")), int(width), int(height)
        )

    @staticmethod
    def from_fovy(fovy_deg: float, width: int, height: int) -> "Camera":
        """Square pixels, principal point at the image centre, vertical field of view in degrees."""
        if not (0.0 < fovy_deg < 180.0):
            raise ValueError(f"fovy_deg must be in (0, 180), got {fovy_deg}")
        f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
        return Camera.create(f, f, width / 2.0, height / 2.0, width, height)

    @staticmethod
    def d405(width: int = 320, height: int = 240) -> "Camera":
        """RealSense D405-like intrinsics: 87 deg horizontal field of view (datasheet: about 87 x 58 deg;
        square pixels at 16:9 give 56.2 deg vertically), scaled to width x height.

        The aspect ratio of the requested size may differ from 16:9; the horizontal field
        of view is kept and the vertical one follows from square pixels.
        """
        native_w, native_fovx = 1280, 87.0
        fx_native = 0.5 * native_w / math.tan(math.radians(native_fovx) / 2.0)
        f = fx_native * width / native_w
        return Camera.create(f, f, width / 2.0, height / 2.0, width, height)

    def scaled(self, factor: float) -> "Camera":
        """Resize the image by ``factor`` (e.g. 0.5 halves both sides); intrinsics follow."""
        if factor <= 0:
            raise ValueError(f"factor must be positive, got {factor}")
        w = max(1, int(round(self.width * factor)))
        h = max(1, int(round(self.height * factor)))
        sx, sy = w / self.width, h / self.height
        return Camera(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, w, h)

    def crop(self, x0: int, y0: int, width: int, height: int) -> "Camera":
        """The camera of the window [y0:y0+height, x0:x0+width] of this image (same focal length,
        principal point shifted): a crop of a pinhole image is itself a pinhole image."""
        if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))) or width < 1 or height < 1:
            raise ValueError(f"crop width and height must be positive ints, got {width}, {height}")
        if not (0 <= x0 and 0 <= y0 and x0 + width <= self.width and y0 + height <= self.height):
            raise ValueError(f"crop window x0={x0}, y0={y0}, {width}x{height} is not inside the "
                             f"{self.width}x{self.height} image")
        return Camera(self.fx, self.fy, self.cx - x0, self.cy - y0, int(width), int(height))

    def K(self) -> Array:
        """3x3 intrinsic matrix (..., 3, 3)."""
        fx, fy, cx, cy = jnp.broadcast_arrays(self.fx, self.fy, self.cx, self.cy)
        zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
        return jnp.stack(
            [jnp.stack([fx, zero, cx], -1), jnp.stack([zero, fy, cy], -1), jnp.stack([zero, zero, one], -1)], -2
        )

    @property
    def fovy_deg(self) -> Array:
        return jnp.degrees(2.0 * jnp.arctan(0.5 * self.height / self.fy))

    @property
    def fovx_deg(self) -> Array:
        return jnp.degrees(2.0 * jnp.arctan(0.5 * self.width / self.fx))


def project(camera: Camera, points_cam: Array, near: float = 1e-4):
    """Project camera-frame points.

    points_cam: (..., 3) -> uv (..., 2) pixels, depth (...,) = z, in_front (...,) bool (z > near).
    Points behind the camera get a finite uv (computed with a safe z) and in_front False.
    """
    z = points_cam[..., 2]
    in_front = z > near
    safe_z = jnp.where(in_front, z, 1.0)
    u = camera.fx * points_cam[..., 0] / safe_z + camera.cx
    v = camera.fy * points_cam[..., 1] / safe_z + camera.cy
    return jnp.stack([u, v], -1), z, in_front


def unproject(camera: Camera, uv: Array, depth: Array) -> Array:
    """Pixels and z-depth to camera-frame points. uv: (..., 2), depth: (...,) -> (..., 3)."""
    x = (uv[..., 0] - camera.cx) / camera.fx * depth
    y = (uv[..., 1] - camera.cy) / camera.fy * depth
    return jnp.stack([x, y, depth], -1)


def pixel_grid(camera: Camera) -> Array:
    """Pixel centres (H, W, 2) as (u, v) = (col + 0.5, row + 0.5)."""
    u = jnp.arange(camera.width, dtype=jnp.float32) + 0.5
    v = jnp.arange(camera.height, dtype=jnp.float32) + 0.5
    uu, vv = jnp.meshgrid(u, v, indexing="xy")
    return jnp.stack([uu, vv], -1)


def depth_to_points(depth: Array, camera: Camera, mask: Array | None = None):
    """Lift a z-depth image to camera-frame points.

    depth: (H, W) metres (0 or non-finite = no reading); mask: optional (H, W) bool.
    Returns points (H, W, 3) float32 and valid (H, W) bool (finite, > 0, and inside mask).
    Invalid pixels get the point (0, 0, 0), never NaN.
    """
    depth = jnp.asarray(depth)
    if depth.shape != (camera.height, camera.width):
        raise ValueError(f"depth must have shape {(camera.height, camera.width)}, got {depth.shape}")
    valid = jnp.isfinite(depth) & (depth > 0)
    if mask is not None:
        mask = jnp.asarray(mask)
        if mask.shape != depth.shape:
            raise ValueError(f"mask must have shape {depth.shape}, got {mask.shape}")
        valid = valid & mask.astype(bool)
    safe = jnp.where(valid, depth, 0.0)
    pts = unproject(camera, pixel_grid(camera), safe)
    return pts, valid


def batch_cameras(camera: Camera, n: int) -> Camera:
    """One Camera with (n,) float32 leaves: a single camera is shared by all n views; a batched one (e.g. a
    crop window per view, ``Camera.crop``) must already have one entry per view."""
    shape = np.shape(camera.fx)
    if shape not in ((), (n,)):
        raise ValueError(f"camera must be one Camera or a batch of {n} (one per view), got leaves of shape "
                         f"{shape}")

    def leaf(x):
        if not is_concrete(x):
            return jnp.broadcast_to(jnp.asarray(x, jnp.float32), (n,))
        # concrete leaves in NumPy: an eager broadcast compiled a program per count on a cold run
        return jnp.asarray(np.broadcast_to(np.asarray(x, np.float32), (n,)))

    return jax.tree_util.tree_map(leaf, camera)


def depth_normals(pts: Array, valid: Array, max_ratio: float = 3.0, max_jump: float = 0.3):
    """Unit surface normals (H, W, 3) of a lifted depth map (H, W, 3 camera-frame points, ``depth_to_points``)
    by central differences, and where they are usable (H, W) bool: the four neighbours valid, each no
    farther than ``max_jump`` x depth, and the two steps along each image axis within a factor ``max_ratio``
    of each other (a smooth surface, even at a grazing angle; a depth edge makes one step much longer).
    Oriented towards the camera; (0, 0, -1) where not usable."""
    pad = lambda a: jnp.pad(a, ((1, 1), (1, 1)) + ((0, 0),) * (a.ndim - 2))  # noqa: E731
    p, v = pad(pts), pad(valid)
    right, left, down, up = p[1:-1, 2:], p[1:-1, :-2], p[2:, 1:-1], p[:-2, 1:-1]
    ok = valid & v[1:-1, 2:] & v[1:-1, :-2] & v[2:, 1:-1] & v[:-2, 1:-1]
    lim = max_jump * jnp.maximum(pts[..., 2], 1e-6)
    for a, b in ((right, left), (down, up)):
        da, db = jnp.linalg.norm(a - pts, axis=-1), jnp.linalg.norm(b - pts, axis=-1)
        ok = ok & (da < lim) & (db < lim) & (da < max_ratio * db) & (db < max_ratio * da)
    c = jnp.cross(right - left, down - up)
    norm = jnp.linalg.norm(c, axis=-1)
    ok = ok & (norm > 1e-12)
    c = c / jnp.where(ok, norm, 1.0)[..., None]
    c = jnp.where((jnp.sum(c * pts, -1) > 0)[..., None], -c, c)  # face the camera
    return jnp.where(ok[..., None], c, jnp.array([0.0, 0.0, -1.0])), ok


# OpenCV camera (x right, y down, z forward) vs OpenGL / MuJoCo camera (x right, y up,
# z backward): a rotation of pi about x.  T_cv_gl maps OpenGL-frame points to OpenCV-frame.
T_CV_GL_MATRIX = np.diag([1.0, -1.0, -1.0, 1.0])


def T_cv_gl() -> SE3:
    """Pose of the OpenGL camera frame in the OpenCV camera frame (a pi rotation about x)."""
    return SE3.from_rotation(SO3(jnp.array([0.0, 1.0, 0.0, 0.0], jnp.float32)))


def gl_pose_to_cv(T_world_gl: SE3) -> SE3:
    """World pose of an OpenGL/MuJoCo camera -> world pose of the same camera in OpenCV axes."""
    return T_world_gl @ T_cv_gl().inverse()


def cv_pose_to_gl(T_world_cv: SE3) -> SE3:
    """World pose of an OpenCV camera -> world pose of the same camera in OpenGL/MuJoCo axes."""
    return T_world_cv @ T_cv_gl()


def _check_pose_matrix(name: str, T) -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {T.shape}")
    return T


def gl_pose_to_cv_np(T_world_gl) -> np.ndarray:
    """``gl_pose_to_cv`` on host NumPy matrices: (..., 4, 4) float64 -> (..., 4, 4) float64."""
    return _check_pose_matrix("T_world_gl", T_world_gl) @ T_CV_GL_MATRIX  # the flip is its own inverse


def cv_pose_to_gl_np(T_world_cv) -> np.ndarray:
    """``cv_pose_to_gl`` on host NumPy matrices: (..., 4, 4) float64 -> (..., 4, 4) float64."""
    return _check_pose_matrix("T_world_cv", T_world_cv) @ T_CV_GL_MATRIX
