"""Rendering: projection geometry, metric depth, segmentation labels, camera poses, gripper mask."""

import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry import Camera, look_at, project
from obact_jax.geometry.se3 import SE3
from obact_jax.sim import aloha
from obact_jax.sim import kinematics as K
from obact_jax.sim.render import SceneRenderer, gripper_mask

BALL_POS = np.array([0.05, 0.45, 0.10])
BALL_R = 0.01


@pytest.fixture(scope="module")
def rig():
    ball = aloha.ObjectSpec(
        "ball", (aloha.GeomSpec("sphere", (BALL_R,), rgba=(1, 0, 0, 1)),), pos=tuple(BALL_POS), free=False
    )
    scene = aloha.build_scene(objects=[ball])
    with SceneRenderer(scene) as r:
        yield scene, r


def _ray_sphere_depth(cam: Camera, T_world_cam: SE3, uv, centre, radius):
    """z-depth of the first hit of the ray through pixel uv with a sphere (obviously-correct reference)."""
    d = np.array([(uv[0] - float(cam.cx)) / float(cam.fx), (uv[1] - float(cam.cy)) / float(cam.fy), 1.0])
    c = np.asarray(T_world_cam.inverse() @ jnp.asarray(centre, jnp.float32), np.float64)
    # |t d - c|^2 = r^2 -> t^2 |d|^2 - 2 t d.c + |c|^2 - r^2 = 0; z = t (d_z = 1).
    a, b, cc = d @ d, -2 * d @ c, c @ c - radius**2
    return (-b - np.sqrt(b * b - 4 * a * cc)) / (2 * a)


def _check_projection(res, scene):
    m = res.seg == scene.label_id("ball")
    assert m.sum() > 10
    vv, uu = np.nonzero(m)
    centroid = np.array([uu.mean() + 0.5, vv.mean() + 0.5])
    p_cam = res.T_world_cam.inverse() @ jnp.asarray(BALL_POS, jnp.float32)
    uv, _, in_front = project(res.camera, p_cam)
    assert bool(in_front)
    # The centroid of a projected sphere sits slightly off the projected centre away from the principal
    # point; at these sizes the offset is far below a pixel.
    assert np.linalg.norm(centroid - np.asarray(uv)) < 1.0, (centroid, uv)
    # Depth: compare every ball pixel with the exact ray-sphere hit.
    errs = []
    for v, u in zip(vv, uu):
        z = _ray_sphere_depth(res.camera, res.T_world_cam, (u + 0.5, v + 0.5), BALL_POS, BALL_R)
        if np.isfinite(z):
            errs.append(abs(res.depth[v, u] - z))
    assert len(errs) > 0.8 * m.sum() and np.median(errs) < 2e-3 and np.percentile(errs, 90) < 2e-3


def test_wrist_camera_projection_and_depth(rig):
    scene, r = rig
    res = r.render(scene.home_qpos(), "left/wrist", width=320, height=240)
    assert res.rgb.shape == (240, 320, 3) and res.rgb.dtype == np.uint8
    assert res.depth.shape == (240, 320) and res.depth.dtype == np.float32
    assert res.seg.dtype == np.int32
    _check_projection(res, scene)


def test_virtual_camera_off_centre_principal_point(rig):
    scene, r = rig
    cam = Camera.create(150.0, 150.0, 70.0, 50.0, 128, 96)  # principal point well off centre
    T = look_at(jnp.array([0.25, 0.15, 0.45]), jnp.asarray(BALL_POS, jnp.float32))
    res = r.render(scene.home_qpos(), T, intrinsics=cam)
    assert res.rgb.shape == (96, 128, 3)
    _check_projection(res, scene)
    np.testing.assert_allclose(np.asarray(res.T_world_cam.wxyz_xyz), np.asarray(T.wxyz_xyz), atol=1e-6)


def test_depth_of_table_plane_is_height(rig):
    scene, r = rig
    h = 0.6
    T = look_at(jnp.array([0.0, 0.8, h]), jnp.array([0.0, 0.8, 0.0]), up=(0.0, 1.0, 0.0))
    res = r.render(scene.home_qpos(), T, width=64, height=48)
    table = res.seg == scene.label_id("table")
    assert table.mean() > 0.5
    assert np.abs(res.depth[table] - h).max() < 2e-3  # z-depth, not ray length
    assert np.all(res.depth[res.seg == 0] == 0)


def test_wrist_pose_matches_fk_and_base_frames(rig):
    scene, r = rig
    q = scene.home_qpos()
    q[scene.arm_qpos_adr["right"]] = [0.3, -0.5, 0.6, 0.2, 0.4, -0.3]
    for arm in aloha.ARMS:
        res = r.render(q, f"{arm}/wrist", width=32, height=24, rgb=False, depth=False)
        T_fk = K.fk_camera(jnp.asarray(q[scene.arm_qpos_adr[arm]], jnp.float32), K.arm_params(arm))
        np.testing.assert_allclose(np.asarray(res.T_world_cam.as_matrix()), np.asarray(T_fk.as_matrix()), atol=1e-5)
        for b in aloha.ARMS:
            T_b = K.base_pose(b) @ res.T_base_cam[b]
            np.testing.assert_allclose(np.asarray(T_b.as_matrix()), np.asarray(res.T_world_cam.as_matrix()), atol=1e-5)


def test_gripper_mask(rig):
    scene, r = rig
    for arm in aloha.ARMS:
        m = gripper_mask(r, arm, width=80, height=60)
        assert m.shape == (60, 80) and m.dtype == np.float32
        assert 0.02 < m.mean() < 0.5
        assert m.min() >= 0 and m.max() <= 1 and np.any((m > 0) & (m < 1))  # soft edges
        assert m[:30].sum() < m[30:].sum()  # the fingers are in the lower half
    # The mask is a property of the mount: the same for any arm pose.
    res = r.render(scene.home_qpos(), "left/wrist", width=80, height=60, rgb=False, depth=False)
    hard = res.seg == scene.label_id("left/gripper")
    assert np.mean(hard != (gripper_mask(r, "left", width=80, height=60) > 0.5)) < 0.02


def test_render_bad_input(rig):
    scene, r = rig
    q = scene.home_qpos()
    with pytest.raises(ValueError, match="camera"):
        r.render(q, "top/wrist")
    with pytest.raises(ValueError, match="width"):
        r.render(q, "left/wrist", width=0)
    with pytest.raises(ValueError, match="height"):
        r.render(q, "left/wrist", height=-5)
    with pytest.raises(ValueError, match="qpos"):
        r.render(q[:-1], "left/wrist")
    with pytest.raises(ValueError, match="label"):
        r.render(q, "left/wrist", width=16, height=12).mask("cup")


def test_one_gl_context_renders_every_size_as_a_renderer_of_that_size(rig):
    """SceneRenderer keeps one GL context a scene and changes only the viewport between image sizes: each size's
    RGB, depth and segmentation equal, bit for bit, those of a fresh renderer that only ever rendered that size,
    in an order that goes up, down and back (the viewport of the size before must not leak)."""
    scene, r = rig
    import mujoco

    data = mujoco.MjData(scene.model)
    data.qpos[:] = scene.home_qpos()
    mujoco.mj_forward(scene.model, data)
    sizes = [(128, 96), (320, 240), (112, 84), (320, 240), (128, 96)]
    shared = [r.render(data, "left/wrist", intrinsics=aloha.wrist_camera(w, h)) for w, h in sizes]
    assert len(r._renderers) == 1
    for (w, h), got in zip(sizes, shared):
        with SceneRenderer(scene) as fresh:
            want = fresh.render(data, "left/wrist", intrinsics=aloha.wrist_camera(w, h))
        assert got.rgb.shape == (h, w, 3) and got.depth.shape == (h, w)
        np.testing.assert_array_equal(got.rgb, want.rgb, err_msg=f"{w}x{h}")
        np.testing.assert_array_equal(got.depth, want.depth, err_msg=f"{w}x{h}")
        np.testing.assert_array_equal(got.seg, want.seg, err_msg=f"{w}x{h}")
    assert (got.seg == scene.label_id("ball")).sum() > 0 or (got.seg > 0).sum() > 0  # it drew something
