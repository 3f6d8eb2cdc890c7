"""One wrist camera: the MJCF camera, the captures (``SceneRenderer`` with ``aloha.wrist_camera``) and the
key-part visibility all see through the same frustum."""

import math

import mujoco
import numpy as np
import pytest

from obact_jax.geometry import Camera, host
from obact_jax.sim import aloha
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.tasks import TaskConfig, TaskState, get_task
from obact_jax.sim.tasks import _common as C

# Rasterisation is the same OpenGL pipeline on both paths, but SceneRenderer writes the camera through a
# float32 pose (SE3) and float32 intrinsics while MuJoCo's named camera uses float64 cam_xmat and the MJCF
# fovy (printed to 10 digits): a pixel whose centre lies within ~1e-5 px of an edge may flip.
MAX_BOUNDARY_PIXELS = 4  # measured: 0 at 128 x 96, 320 x 240 and 640 x 480


def _plain_mujoco_seg(scene, qpos, camera: str, width: int, height: int) -> np.ndarray:
    """Label segmentation through MuJoCo's own named camera (its MJCF fovy), plain ``mujoco.Renderer``."""
    d = mujoco.MjData(scene.model)
    d.qpos[:] = qpos
    mujoco.mj_forward(scene.model, d)
    r = mujoco.Renderer(scene.model, height=height, width=width)
    try:
        r.update_scene(d, camera=camera)
        r.enable_segmentation_rendering()
        s = r.render()
    finally:
        r.close()
    is_geom = s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
    return np.where(is_geom, scene.geom_label[np.maximum(s[..., 0], 0)], 0)


def _point(T_world_cam: np.ndarray, cam: Camera, u: float, v: float, z: float) -> np.ndarray:
    """The world point at pixel (u, v) and z-depth z of an OpenCV camera."""
    p = np.array([(u - float(cam.cx)) / float(cam.fx) * z, (v - float(cam.cy)) / float(cam.fy) * z, z])
    return T_world_cam[:3, :3] @ p + T_world_cam[:3, 3]


@pytest.fixture(scope="module")
def edge_scene():
    """Balls centred on the left wrist camera's left, right and top image edges and its top-left corner
    (home pose; the gripper fills the bottom edge), so each mask's size depends directly on where the
    frustum's edges are."""
    config = aloha.SceneConfig(table=False)  # nothing behind the balls but the background
    bare = aloha.build_scene(config)
    with SceneRenderer(bare) as r:
        T = host.to_matrix(r.camera_pose(bare.home_qpos(), "left/wrist"))
    cam = aloha.wrist_camera()
    w, h = cam.width, cam.height
    edges = {"ball_l": (0.0, h / 2), "ball_r": (w, h / 2), "ball_t": (w / 2, 0.0), "ball_tl": (0.0, 0.0)}
    objs = [aloha.ObjectSpec(n, (aloha.GeomSpec("sphere", (0.03,), rgba=(0.9, 0.2, 0.2, 1.0)),),
                             pos=tuple(_point(T, cam, u, v, 0.35)), free=False) for n, (u, v) in edges.items()]
    return aloha.build_scene(config, objs), tuple(edges)


def test_wrist_camera_is_the_d405_model():
    cam = aloha.wrist_camera()
    assert (cam.width, cam.height) == aloha.CAPTURE_SIZE == (320, 240)
    assert float(cam.fovx_deg) == pytest.approx(87.0, abs=1e-4)
    assert float(cam.fx) == pytest.approx(float(cam.fy)) and float(cam.cx) == 160 and float(cam.cy) == 120
    small = aloha.wrist_camera(128, 96)
    assert float(small.fovx_deg) == pytest.approx(87.0, abs=1e-4)
    assert float(small.fovy_deg) == pytest.approx(float(cam.fovy_deg), abs=1e-4)  # 4:3: one frustum
    scene = aloha.build_scene()
    np.testing.assert_allclose(scene.model.cam_fovy, aloha.wrist_fovy_deg(), rtol=1e-8)
    assert aloha.wrist_fovy_deg() == pytest.approx(70.88, abs=0.01)
    with pytest.raises(ValueError, match="width"):
        aloha.wrist_camera(0, 240)


@pytest.mark.parametrize("size", [(320, 240), (128, 96)])
def test_mjcf_camera_and_capture_see_the_same_masks(edge_scene, size):
    scene, balls = edge_scene
    w, h = size
    q = scene.home_qpos()
    ref = _plain_mujoco_seg(scene, q, "left/wrist", w, h)
    with SceneRenderer(scene) as r:
        got = r.render(q, r.camera_pose(q, "left/wrist"), intrinsics=aloha.wrist_camera(w, h), rgb=False,
                       depth=False).seg
        old = r.render(q, "left/wrist", intrinsics=Camera.from_fovy(58.0, w, h), rgb=False, depth=False).seg
    for name in balls:
        lab = scene.label_id(name)
        m_ref, m_got = ref == lab, got == lab
        # each ball is in view and cut by its image edge
        assert m_ref.sum() > 0.001 * w * h and (m_ref[[0, -1]].any() or m_ref[:, [0, -1]].any()), name
        assert np.sum(m_ref != m_got) <= MAX_BOUNDARY_PIXELS, (name, np.sum(m_ref != m_got))
        # The check can fail: the old 58 deg vertical frustum sees these balls differently.
        assert np.sum(m_ref != (old == lab)) > 10 * MAX_BOUNDARY_PIXELS, name
    assert np.sum(ref != got) <= MAX_BOUNDARY_PIXELS * 2  # the whole segmentation, arms and table too


def test_key_visibility_uses_the_capture_frustum():
    """A key part near the right image edge: inside the capture (87 deg across) but outside the old 58 deg
    vertical (73 deg across) frustum.  The visibility measures exactly what the capture shows."""
    task = get_task("pick_mug")
    ts = task.build(TaskConfig())
    # A hand-made reset state (no IK): the observer's camera at home, the mug moved into its view.
    st = TaskState(0, np.eye(4), 0.0, "right", "left", np.zeros((0, 4, 4)), np.zeros(0, np.int64),
                   np.zeros((0, 4, 4)))
    d = task.reset(ts, st)
    T_cam = host.to_matrix(ts.renderer.camera_pose(d, "left/wrist"))
    key_ids = ts.key_geom_ids
    key_c = d.geom_xpos[key_ids].mean(0)
    obj = task.object_pose(ts, d)
    # Move the mug so its key part's centre sits at 0.95 W across, mid-height, 0.30 m deep.
    cam = aloha.wrist_camera(128, 96)
    target = _point(T_cam, cam, 0.95 * cam.width, 0.5 * cam.height, 0.30)
    adr = ts.scene.object_qpos_adr[task.object_name]
    d.qpos[adr:adr + 3] = obj[:3, 3] + (target - key_c)
    mujoco.mj_forward(ts.model, d)

    frac, pixels = task.wrist_key_view(ts, d, "left")
    assert pixels > 20 and 0.0 < frac <= 1.0  # the mug's body hides part of its handle from here
    # The same pixels as the capture at that size (the default intrinsics of a render are the wrist camera's),
    # and as the 320 x 240 capture camera scaled to 128 x 96.
    capture = ts.renderer.render(d, "left/wrist", width=128, height=96, rgb=False, depth=False)
    assert abs(int(np.isin(capture.geom, key_ids).sum()) - pixels) <= 1
    big = aloha.wrist_camera().scaled(0.4)
    for a, b in ((big.fx, cam.fx), (big.fy, cam.fy), (big.cx, cam.cx), (big.cy, cam.cy)):
        assert float(a) == pytest.approx(float(b), rel=1e-6)
    # The free-pose visibility at the camera's own pose agrees.
    assert task.key_visibility(ts, d, T_cam) == pytest.approx(frac, abs=1e-6)
    # Through the old frustum the key part was out of view: this case moved.
    _, alone_old = ts.renderer.geom_visibility(d, "left/wrist", key_ids, C.KEY_GROUP,
                                               intrinsics=Camera.from_fovy(58.0, 128, 96))
    assert alone_old == 0
    assert math.isclose(float(cam.fovx_deg), 87.0, abs_tol=1e-4)


def test_geom_visibility_bad_input():
    task = get_task("pick_mug")
    ts = task.build(TaskConfig())
    q = ts.scene.home_qpos()
    with pytest.raises(ValueError, match="geom_ids"):
        ts.renderer.geom_visibility(q, "left/wrist", np.array([], np.int32), C.KEY_GROUP)
    with pytest.raises(ValueError, match="group"):
        ts.renderer.geom_visibility(q, "left/wrist", ts.key_geom_ids, 0)
    with pytest.raises(ValueError, match="only_group"):
        ts.renderer.render(q, "left/wrist", width=16, height=12, only_group=7)
