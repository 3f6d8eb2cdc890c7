"""Headless MuJoCo rendering of the ALOHA scene: RGB, metric depth, labelled segmentation.

This module is the one place where MuJoCo's OpenGL camera frame (x right, y up, looking down -z) meets
the library's OpenCV convention (x right, y down, z forward).  Any camera, wrist or virtual, is rendered
by writing its OpenCV pose and pinhole intrinsics straight into MuJoCo's GL camera (position, forward,
up and the near-plane frustum), so off-centre principal points and any pose work the same way.

Depth is z-depth (distance along the optical axis) in metres, float32; pixels that see nothing get 0
(the library's "no reading").  Shadows and multisampling are off (DESIGN.md section 6).  A renderer made
with ``sensor=`` (``sim.sensor``) reports what that sensor would: noisy depth with holes, noisy colour.
Without explicit intrinsics a view is taken with the wrist camera's (``aloha.wrist_camera``).

``SceneRenderer`` is the simulator's one renderer: captures, recorded episodes and key-part visibility
(``SceneRenderer.geom_visibility``, two passes: the full scene and one geom group alone) all go through it.
"""

from __future__ import annotations

import dataclasses
import os
import weakref

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from obact_jax.geometry import host  # noqa: E402
from obact_jax.geometry.camera import Camera, cv_pose_to_gl_np, gl_pose_to_cv_np  # noqa: E402
from obact_jax.geometry.se3 import SE3  # noqa: E402
from obact_jax.sim import aloha  # noqa: E402
from obact_jax.sim.aloha import AlohaScene  # noqa: E402
from obact_jax.sim.sensor import SensorNoiseConfig, active, apply_sensor_noise  # noqa: E402


@dataclasses.dataclass(frozen=True)
class RenderResult:
    """One rendered view.

    rgb: (H, W, 3) uint8.  depth: (H, W) float32 z-depth in metres, 0 = nothing seen.
    seg: (H, W) int32 label ids into ``labels`` (0 = background).  camera: the intrinsics used.
    T_world_cam: SE3 () OpenCV camera pose in the world.  T_base_cam: {'left': SE3, 'right': SE3}, the
    same pose in each arm's base frame (true poses: calibration noise lives in ``sim.noise``).
    geom: (H, W) int32 MuJoCo geom id per pixel (-1 = no geom), with ``seg``; None without it.
    """

    rgb: np.ndarray | None
    depth: np.ndarray | None
    seg: np.ndarray | None
    camera: Camera
    T_world_cam: SE3
    T_base_cam: dict
    labels: tuple[str, ...]
    geom: np.ndarray | None = None

    def mask(self, label: str) -> np.ndarray:
        """(H, W) bool: pixels of the named label."""
        if self.seg is None:
            raise ValueError("mask needs a render with seg=True")
        if label not in self.labels:
            raise ValueError(f"label must be one of {self.labels}, got {label!r}")
        return self.seg == self.labels.index(label)


def _validate_size(width, height) -> None:
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
            raise ValueError(f"{name} must be an int, got {v!r}")
        if v <= 0:
            raise ValueError(f"{name} must be positive, got {v}")


class SceneRenderer:
    """Renders an ``AlohaScene`` headless.  Holds GL contexts (one per image size) and a scratch MjData;
    not thread-safe.  Use as a context manager or call ``close()``.

    sensor: the cameras' noise (``SensorNoiseConfig``); None or ``off()`` renders exact images.  The noise
    of a render is seeded by the camera, the image size and the physics state, so rendering the same state
    twice gives the same image.
    """

    def __init__(self, scene: AlohaScene, sensor: SensorNoiseConfig | None = None):
        if sensor is not None and not isinstance(sensor, SensorNoiseConfig):
            raise ValueError(f"sensor must be a SensorNoiseConfig or None, got {type(sensor).__name__}")
        self.scene = scene
        self.sensor = active(sensor)
        self._data = mujoco.MjData(scene.model)
        self._renderers: dict[str, mujoco.Renderer] = {}  # "gl": the one context, made on the first render
        self._option = mujoco.MjvOption()
        mujoco.mjv_defaultOption(self._option)
        self._group_options: dict[int, mujoco.MjvOption] = {}
        # Free the GL contexts before interpreter teardown (MuJoCo's own __del__ fails that late).
        self._finalizer = weakref.finalize(self, SceneRenderer._close_all, self._renderers)

    # -- resources ---------------------------------------------------------------------------------
    def _renderer(self, width: int, height: int) -> mujoco.Renderer:
        ow, oh = self.scene.config.offscreen
        if width > ow or height > oh:
            raise ValueError(f"width x height must be at most {ow} x {oh} (SceneConfig.offscreen), got {width} x {height}")
        r = self._renderers.get("gl")
        if r is None:
            r = mujoco.Renderer(self.scene.model, height=int(height), width=int(width))
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            self._renderers["gl"] = r
        # One GL context serves every image size.  A mujoco.Renderer draws into the viewport (0, 0, W, H) of its
        # context's offscreen buffer, which is SceneConfig.offscreen whatever W x H, and reads that viewport back;
        # so another size is another viewport, the same pixels as a renderer made at that size (tested).  One
        # context a size cost about 55 MB each with Mesa: a grid's 20 scene configs at three sizes held 3.3 GB.
        if (r._width, r._height) != (int(width), int(height)):
            r._width, r._height = int(width), int(height)
            r._rect = mujoco.MjrRect(0, 0, int(width), int(height))
        return r

    @staticmethod
    def _close_all(renderers: dict) -> None:
        for r in renderers.values():
            r.close()
        renderers.clear()

    def with_sensor(self, sensor: SensorNoiseConfig | None) -> "SceneRenderer":
        """A renderer of the same scene with ``sensor``'s noise (None or ``off()``: exact) that renders through
        this one's GL context and scratch data.  A population of robots, each with its own camera noise, so
        holds one context per scene instead of one per robot (about 55 MB a context with Mesa; a 5-robot grid
        grew by gigabytes).  Its ``close()`` frees nothing; this one's frees the shared context (a later
        render opens it again).  Not thread-safe, with this one included."""
        if sensor is not None and not isinstance(sensor, SensorNoiseConfig):
            raise ValueError(f"sensor must be a SensorNoiseConfig or None, got {type(sensor).__name__}")
        other = object.__new__(SceneRenderer)
        other.__dict__.update({k: v for k, v in self.__dict__.items() if k != "_finalizer"})
        other.sensor = active(sensor)
        other._finalizer = None  # the contexts are this renderer's to free
        return other

    def close(self) -> None:
        if self._finalizer is not None:
            self._close_all(self._renderers)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- state -------------------------------------------------------------------------------------
    def _set_state(self, state) -> mujoco.MjData:
        if isinstance(state, mujoco.MjData):
            return state
        qpos = np.asarray(state, np.float64)
        if qpos.shape != (self.scene.model.nq,):
            raise ValueError(f"qpos must have shape ({self.scene.model.nq},), got {qpos.shape}")
        if not np.all(np.isfinite(qpos)):
            raise ValueError("qpos has non-finite values")
        d = self._data
        d.qpos[:] = qpos
        mujoco.mj_kinematics(self.scene.model, d)
        mujoco.mj_camlight(self.scene.model, d)
        return d

    def camera_matrix(self, state, camera: str) -> np.ndarray:
        """True OpenCV pose T_world_cam (4, 4) float64 of a wrist camera ('left/wrist' or 'right/wrist') for a
        state (qpos (nq,) or MjData after kinematics)."""
        if camera not in self.scene.camera_id:
            raise ValueError(f"camera must be one of {tuple(self.scene.camera_id)} or an SE3 pose, got {camera!r}")
        d = self._set_state(state)
        cid = self.scene.camera_id[camera]
        # host NumPy: the JAX version of these few products cost two thirds of a small render
        return gl_pose_to_cv_np(host.pose(d.cam_xmat[cid].reshape(3, 3), d.cam_xpos[cid]))

    def camera_pose(self, state, camera: str) -> SE3:
        """``camera_matrix`` as an SE3 () (float32)."""
        return host.to_se3(self.camera_matrix(state, camera))

    def _scene_option(self, only_group: int | None) -> mujoco.MjvOption:
        if only_group is None:
            return self._option
        if not isinstance(only_group, (int, np.integer)) or isinstance(only_group, bool) or not (
                0 <= only_group < mujoco.mjNGROUP):
            raise ValueError(f"only_group must be None or an int in [0, {mujoco.mjNGROUP}), got {only_group!r}")
        g = int(only_group)
        if g not in self._group_options:
            opt = mujoco.MjvOption()
            mujoco.mjv_defaultOption(opt)
            opt.geomgroup[:] = 0
            opt.geomgroup[g] = 1
            self._group_options[g] = opt
        return self._group_options[g]

    # -- rendering ---------------------------------------------------------------------------------
    def render(
        self,
        state,
        camera: str | SE3,
        *,
        width: int = 320,
        height: int = 240,
        intrinsics: Camera | None = None,
        rgb: bool = True,
        depth: bool = True,
        seg: bool = True,
        only_group: int | None = None,
    ) -> RenderResult:
        """Render one view.

        state: qpos (nq,) float64 or an MjData whose kinematics are current.
        camera: a wrist camera name ('left/wrist', 'right/wrist') or an SE3 () T_world_cam (OpenCV axes)
        for a free virtual camera.  intrinsics: a ``Camera`` (its width/height set the image size);
        default ``aloha.wrist_camera(width, height)``.  only_group: draw only the geoms of that MuJoCo
        geom group (e.g. a key part alone); None draws the default groups (0-2).
        """
        option = self._scene_option(only_group)
        if intrinsics is None:
            _validate_size(width, height)
            intrinsics = aloha.wrist_camera(int(width), int(height))
        elif not isinstance(intrinsics, Camera):
            raise ValueError(f"intrinsics must be a Camera, got {type(intrinsics).__name__}")
        w, h = intrinsics.width, intrinsics.height
        _validate_size(w, h)
        if isinstance(camera, str):
            if camera not in self.scene.camera_id:
                raise ValueError(f"camera must be one of {tuple(self.scene.camera_id)} or an SE3 pose, got {camera!r}")
            d = self._set_state(state)
            T_wc = self.camera_matrix(d, camera)
        elif isinstance(camera, SE3):
            if camera.batch_shape != ():
                raise ValueError(f"camera pose must be a single SE3, got batch shape {camera.batch_shape}")
            if not np.all(np.isfinite(np.asarray(camera.wxyz_xyz))):
                raise ValueError("camera pose has non-finite values")
            d = self._set_state(state)
            T_given = SE3(jnp.asarray(camera.wxyz_xyz, jnp.float32)).normalize()
            T_wc = host.to_matrix(T_given)
        else:
            raise ValueError(f"camera must be a wrist camera name or an SE3 pose, got {type(camera).__name__}")

        r = self._renderer(w, h)
        r.update_scene(d, camera=-1, scene_option=option)
        self._write_gl_camera(r.scene, T_wc, intrinsics)

        out_rgb = out_depth = out_seg = out_geom = None
        if rgb:
            out_rgb = r.render().copy()
        seg_raw = None
        if seg or depth:
            r.enable_segmentation_rendering()
            seg_raw = r.render().copy()
            r.disable_segmentation_rendering()
            hit = seg_raw[..., 0] >= 0
        if depth:
            r.enable_depth_rendering()
            out_depth = r.render().astype(np.float32)
            r.disable_depth_rendering()
            out_depth = np.where(hit, out_depth, 0.0).astype(np.float32)
        if seg:
            is_geom = hit & (seg_raw[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
            ids = np.where(is_geom, seg_raw[..., 0], 0)
            out_seg = np.where(is_geom, self.scene.geom_label[ids], 0).astype(np.int32)
            out_geom = np.where(is_geom, seg_raw[..., 0], -1).astype(np.int32)
        if self.sensor is not None and (rgb or depth):
            key = (camera.encode() if isinstance(camera, str) else np.asarray(T_given.wxyz_xyz).tobytes())
            key += np.asarray([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, w, h], np.float32).tobytes()
            key += np.asarray(d.qpos, np.float64).tobytes()
            out_rgb, out_depth = apply_sensor_noise(self.sensor, out_rgb, out_depth, key)

        T_base_cam = {}
        for a in aloha.ARMS:
            b = self.scene.base_body_id[a]
            T_base_cam[a] = host.to_se3(host.inv(host.pose(d.xmat[b].reshape(3, 3), d.xpos[b])) @ T_wc)
        return RenderResult(out_rgb, out_depth, out_seg, intrinsics, host.to_se3(T_wc), T_base_cam, self.scene.labels,
                            out_geom)

    def geom_visibility(self, state, camera: str | SE3, geom_ids, group: int, *, width: int = 128,
                        height: int = 96, intrinsics: Camera | None = None) -> tuple[float, int]:
        """How much of a set of geoms (a key part) a view shows: (fraction visible, pixels alone).

        The geoms ``geom_ids`` (k,) int, all in MuJoCo geom group ``group``, are rendered alone (that group
        only) and in the full scene; the fraction is the pixels where the full render shows them over
        the pixels they cover alone, so 1 = nothing hides them, and (0.0, 0) when they are outside the
        image.  state, camera, width, height, intrinsics: as ``render`` (default the wrist camera's
        intrinsics, i.e. the capture frustum at that size).
        """
        ids = np.asarray(geom_ids)
        if ids.ndim != 1 or ids.size == 0 or not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"geom_ids must be a non-empty 1-D int array, got {geom_ids!r}")
        if np.any((ids < 0) | (ids >= self.scene.model.ngeom)):
            raise ValueError(f"geom_ids must be geom ids in [0, {self.scene.model.ngeom}), got {ids}")
        if np.any(self.scene.model.geom_group[ids] != group):
            raise ValueError(f"geom_ids must all be in geom group {group}, got groups "
                             f"{self.scene.model.geom_group[ids]}")
        kw = dict(width=width, height=height, intrinsics=intrinsics, rgb=False, depth=False, seg=True)
        alone = np.isin(self.render(state, camera, only_group=group, **kw).geom, ids)
        n_alone = int(alone.sum())
        if n_alone == 0:
            return 0.0, 0
        full = np.isin(self.render(state, camera, **kw).geom, ids)
        return int((full & alone).sum()) / n_alone, n_alone

    @staticmethod
    def _write_gl_camera(mjv_scene, T_world_cam: np.ndarray, cam: Camera) -> None:
        """Put an OpenCV pose (4, 4) and pinhole intrinsics into both eyes of MuJoCo's GL camera."""
        m = cv_pose_to_gl_np(T_world_cam)
        R, t = m[:3, :3], m[:3, 3]
        forward, up = -R[:, 2], R[:, 1]  # GL camera looks down -z, y up
        fx, fy, cx, cy = (float(np.asarray(v)) for v in (cam.fx, cam.fy, cam.cx, cam.cy))
        for i in range(2):
            c = mjv_scene.camera[i]
            n = c.frustum_near
            c.pos[:] = t
            c.forward[:] = forward
            c.up[:] = up
            c.orthographic = 0
            # Image edges at the near plane: u in [0, W] maps to x in [-cx/fx, (W-cx)/fx] * n, and v in
            # [0, H] to GL y in [cy/fy, -(H-cy)/fy] * n (GL y is up, image v is down).
            left, right = -cx / fx * n, (cam.width - cx) / fx * n
            c.frustum_center = 0.5 * (left + right)
            c.frustum_width = 0.5 * (right - left)
            c.frustum_top = cy / fy * n
            c.frustum_bottom = -(cam.height - cy) / fy * n


def gripper_mask(renderer: SceneRenderer, arm: str, *, width: int = 320, height: int = 240,
                 intrinsics: Camera | None = None, supersample: int = 2) -> np.ndarray:
    """The paper's fixed gripper mask M_grip: (H, W) float32 in [0, 1], the soft coverage of ``arm``'s own
    gripper (palm and fingers) in its wrist camera with the gripper open.

    Rendered once at ``supersample`` times the resolution and box-averaged, so edge pixels are fractional.
    The mask depends only on the mount (the gripper is rigid in the camera frame), not on the arm pose.
    """
    if arm not in aloha.ARMS:
        raise ValueError(f"arm must be one of {aloha.ARMS}, got {arm!r}")
    if intrinsics is None:
        _validate_size(width, height)
        intrinsics = aloha.wrist_camera(int(width), int(height))
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    big = intrinsics.scaled(float(supersample))
    scene = renderer.scene
    qpos = scene.home_qpos()
    qpos[scene.finger_qpos_adr[arm]] = aloha.FINGER_RANGE[1]
    res = renderer.render(qpos, f"{arm}/wrist", intrinsics=big, rgb=False, depth=False, seg=True)
    m = (res.seg == scene.label_id(f"{arm}/gripper")).astype(np.float32)
    s = supersample
    return m.reshape(intrinsics.height, s, intrinsics.width, s).mean(axis=(1, 3))
