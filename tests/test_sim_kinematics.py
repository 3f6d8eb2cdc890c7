"""Pure-JAX FK against MuJoCo, and batched IK."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from obact_jax.geometry.se3 import SE3, SO3, rotation_angle
from obact_jax.sim import aloha, ik
from obact_jax.sim import kinematics as K


@pytest.fixture(scope="module")
def scene():
    return aloha.build_scene()


def _rand_joints(rng, n, shrink=1.0):
    lim = aloha.JOINT_LIMITS
    return rng.uniform(shrink * lim[:, 0], shrink * lim[:, 1], (n, 6))


@pytest.mark.parametrize("arm", aloha.ARMS)
def test_fk_matches_mujoco(scene, arm):
    m = scene.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1 if arm == "left" else 2)
    qs = _rand_joints(rng, 25)
    body_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{arm}/{n}") for n in aloha.LINK_NAMES]
    with jax.enable_x64(True):
        params = K.ArmParams(
            SE3(jnp.asarray(np.concatenate([aloha.BASE_QUAT[arm], aloha.BASE_POS[arm]]))),
            SE3.from_matrix(jnp.asarray(aloha.T_ee_cam_matrix())),
        )
        links = jax.jit(lambda q: params.T_world_base @ K.fk_links(q))(jnp.asarray(qs))
        cams = jax.jit(K.fk_camera)(jnp.asarray(qs), params)
        link_m = np.asarray(links.as_matrix())
        cam_m = np.asarray(cams.as_matrix())
    pos_err, rot_err = 0.0, 0.0
    for i, q in enumerate(qs):
        d.qpos[scene.arm_qpos_adr[arm]] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)  # camera poses are not part of mj_kinematics
        for j, b in enumerate(body_ids):
            pos_err = max(pos_err, np.abs(link_m[i, j, :3, 3] - d.xpos[b]).max())
            rot_err = max(rot_err, np.abs(link_m[i, j, :3, :3] - d.xmat[b].reshape(3, 3)).max())
        s = scene.ee_site_id[arm]
        pos_err = max(pos_err, np.abs(link_m[i, 6, :3, 3] - d.site_xpos[s]).max())
        rot_err = max(rot_err, np.abs(link_m[i, 6, :3, :3] - d.site_xmat[s].reshape(3, 3)).max())
        c = scene.camera_id[f"{arm}/wrist"]
        # MuJoCo camera frame is OpenGL (looks down -z): R_cv = R_gl diag(1, -1, -1).
        pos_err = max(pos_err, np.abs(cam_m[i, :3, 3] - d.cam_xpos[c]).max())
        rot_err = max(rot_err, np.abs(cam_m[i, :3, :3] - d.cam_xmat[c].reshape(3, 3) @ np.diag([1, -1, -1])).max())
    assert pos_err < 1e-5, pos_err
    assert rot_err < 1e-5, rot_err


def test_fk_float32_close_to_float64():
    q = _rand_joints(np.random.default_rng(3), 10)
    fk = jax.jit(lambda q: K.fk_ee_base(q).translation())
    p32 = np.asarray(fk(jnp.asarray(q, jnp.float32)))
    with jax.enable_x64(True):
        p64 = np.asarray(fk(jnp.asarray(q)))
    assert p32.dtype == np.float32 and p64.dtype == np.float64
    assert np.abs(p32 - p64).max() < 1e-5


@pytest.fixture(scope="module")
def ik_problem():
    """200 reachable targets (FK of random joints) and 8 unreachable ones, one batch."""
    rng = np.random.default_rng(0)
    q = _rand_joints(rng, 200, shrink=0.9)
    far = np.concatenate([rng.uniform(-1, 1, (8, 3)) * 0.2 + np.array([1.6, 0.5, 0.8]), np.zeros((0, 3))])
    return q, far


@pytest.mark.parametrize("arm,frame", [("left", "ee"), ("right", "camera")])
def test_ik_reaches_random_targets_and_flags_unreachable(ik_problem, arm, frame):
    q_true, far = ik_problem
    params = K.arm_params(arm)
    qj = jnp.asarray(q_true, jnp.float32)
    reach = K.fk_ee(qj, params) if frame == "ee" else K.fk_camera(qj, params)
    # Unreachable: positions far outside the 0.75 m workspace, any orientation.
    unreach = SE3.from_rotation_translation(SO3.identity((len(far),)), jnp.asarray(far, jnp.float32))
    targets = SE3(jnp.concatenate([reach.wxyz_xyz, unreach.wxyz_xyz]))
    res = ik.solve_ik(jax.random.key(0), targets, params, frame=frame)
    n = len(q_true)
    feas = np.asarray(res.feasible)
    assert feas[:n].mean() >= 0.95, feas[:n].mean()
    assert not feas[n:].any()
    # Check the reported residuals independently with FK.
    got = K.fk_ee(res.q, params) if frame == "ee" else K.fk_camera(res.q, params)
    pe = np.asarray(jnp.linalg.norm(got.translation() - targets.translation(), axis=-1))
    re = np.degrees(np.asarray(rotation_angle(got.rotation().inverse() @ targets.rotation())))
    assert np.all(pe[:n][feas[:n]] < 1e-3) and np.all(re[:n][feas[:n]] < 0.5)
    np.testing.assert_allclose(pe, np.asarray(res.pos_err), atol=2e-5)
    lim = aloha.JOINT_LIMITS
    qs = np.asarray(res.q)
    assert np.all(qs >= lim[:, 0] - 1e-6) and np.all(qs <= lim[:, 1] + 1e-6)


def test_ik_prefers_solution_near_q_init():
    params = K.arm_params("left")
    q0 = jnp.asarray(aloha.HOME_JOINTS + np.array([0.2, 0.1, -0.1, 0.3, 0.2, -0.4]), jnp.float32)
    target = K.fk_ee(q0[None], params)
    res = ik.solve_ik(jax.random.key(1), target, params, q_init=q0 + 0.02)
    assert bool(res.feasible[0])
    assert np.abs(np.asarray(res.q[0]) - np.asarray(q0)).max() < 1e-2


def test_ik_bad_input():
    params = K.arm_params("left")
    T = SE3.identity((2,))
    with pytest.raises(ValueError, match="frame"):
        ik.solve_ik(jax.random.key(0), T, params, frame="wrist")
    with pytest.raises(ValueError, match="q_init"):
        ik.solve_ik(jax.random.key(0), T, params, q_init=np.zeros(5))
    with pytest.raises(ValueError, match="targets"):
        ik.solve_ik(jax.random.key(0), SE3(jnp.full((2, 7), jnp.nan)), params)
    with pytest.raises(ValueError, match="arm"):
        K.arm_params("middle")


def test_ik_batches_past_the_largest_bucket_run_in_chunks_with_the_same_result(monkeypatch):
    """80 targets x 8 seeds = 640 rows run as two 512-row calls of the one compiled program; one 1024-row call
    (a bucket that large) gives the same joints and residuals: the rows descend independently."""
    params = K.arm_params("right")
    rng = np.random.default_rng(3)
    q = jnp.asarray(aloha.HOME_JOINTS + rng.uniform(-0.3, 0.3, (80, 6)), jnp.float32)
    targets = K.fk_ee(q, params)
    assert ik.IKConfig().n_seeds == 8
    calls = []
    solve_rows = ik._solve_rows
    monkeypatch.setattr(ik, "_solve_rows", lambda *a: calls.append(a[0].shape[0]) or solve_rows(*a))
    chunked = ik.solve_ik(jax.random.key(2), targets, params)
    assert calls == [512, 512]
    monkeypatch.setattr(ik, "ROW_BUCKETS", (64, 1024))
    whole = ik.solve_ik(jax.random.key(2), targets, params)
    assert calls == [512, 512, 1024]
    # float32 rounding of 60 descent steps compiled for two row counts: agreement to a few 1e-6 rad
    np.testing.assert_allclose(np.asarray(chunked.q), np.asarray(whole.q), atol=1e-5)
    np.testing.assert_allclose(np.asarray(chunked.pos_err), np.asarray(whole.pos_err), atol=1e-7)
    assert np.asarray(chunked.feasible).mean() >= 0.95
    np.testing.assert_array_equal(np.asarray(chunked.feasible), np.asarray(whole.feasible))
