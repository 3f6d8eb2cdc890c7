"""The BC closed loop's frames (imitation/policy_io.py) and its batched rollout (evaluate/bc_loop.py).

The frames are checked against the simulator's own poses (with a perfect calibration the believed chain is
the true one) and against ``imitation.frames`` (the one vector layout); the rollout against itself run one
episode at a time."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.evaluate import tt
from obact_jax.evaluate.bc_loop import BCPolicy, PolicyJob, run_policy
from obact_jax.geometry import host
from obact_jax.geometry.camera import gl_pose_to_cv_np
from obact_jax.imitation import frames, policy_io
from obact_jax.imitation.act import act_init, tiny_config
from obact_jax.imitation.dataset import NormStats
from obact_jax.sim import aloha, control, noise
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.tasks import TaskConfig, get_task

TASK = "pick_mug"


def _rot(rng):
    q = rng.standard_normal(4)
    return host.quat_to_mat(q / np.linalg.norm(q))


def _pose(rng):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rot(rng), rng.standard_normal(3) * 0.3
    return T


def test_vectors_follow_the_frames_layout_and_round_trip():
    rng = np.random.default_rng(0)
    T = np.stack([_pose(rng) for _ in range(5)])
    np.testing.assert_allclose(policy_io.pose_vector(T), np.asarray(frames.pose_to_vector(host.to_se3(T))), atol=1e-6)
    np.testing.assert_allclose(policy_io.vector_pose(policy_io.pose_vector(T)), T, atol=1e-12)
    T_A_C = np.stack([_pose(rng) for _ in range(5)])
    g = rng.random(5)
    a = policy_io.action_vector(T, g, T_A_C)
    back, g2 = policy_io.action_target(a, T_A_C, "camera")
    np.testing.assert_allclose(back, T, atol=1e-12)
    np.testing.assert_allclose(g2, g)
    # the robot-frame ablation's vectors are frames.encode_poses' "robot" vectors
    want, _ = frames.encode_poses("robot", host.to_se3(T), jnp.asarray(g), host.to_se3(T_A_C))
    np.testing.assert_allclose(policy_io.to_robot_frame(a, T_A_C), np.asarray(want), atol=1e-5)
    robot_T, _ = policy_io.action_target(policy_io.to_robot_frame(a, T_A_C), None, "robot")
    np.testing.assert_allclose(robot_T, T, atol=1e-12)
    with pytest.raises(ValueError, match="frame"):
        policy_io.action_target(a, T_A_C, "world")


@pytest.fixture(scope="module")
def scene():
    task = get_task(TASK)
    ts = task.build(TaskConfig())
    renderer = SceneRenderer(ts.scene)
    yield task, ts, renderer
    renderer.close()


@pytest.mark.parametrize("perfect", [True, False])
def test_camera_frame_proprio_is_the_believed_relative_pose(scene, perfect):
    """With a perfect calibration the camera-frame end effector is the true one (MuJoCo's camera and site);
    with a sampled one it is off by the calibration error, a few millimetres."""
    task, ts, _ = scene
    state = task.randomise(2, ts.config)
    d = task.reset(ts, state)
    calib = noise.perfect_calibration() if perfect else tt.run_calibration(0, robot=1)
    sc = ts.scene
    obs, act = state.observer, state.actor
    T_A_C = policy_io.camera_in_actor_base(calib, obs, act, d.qpos[sc.arm_qpos_adr[obs]])
    q_read = d.qpos[sc.arm_qpos_adr[act]] + np.asarray(calib.encoder_offset[act])
    p = policy_io.proprio_vector(q_read, policy_io.finger_opening(sc, d, act), T_A_C)
    cam = sc.camera_id[f"{obs}/wrist"]
    T_world_cam = gl_pose_to_cv_np(host.pose(d.cam_xmat[cam].reshape(3, 3), d.cam_xpos[cam]))
    true = host.inv(T_world_cam) @ control.ee_pose_world(sc, d, act)
    err_m, err_deg = host.pose_error(policy_io.vector_pose(p), true)
    if perfect:
        assert err_m < 1e-4 and err_deg < 0.05, (err_m, err_deg)
    else:
        assert 1e-4 < err_m < 0.03, err_m
    assert 0.0 <= p[9] <= 1.0


def _policy(width=32, height=24, stride=5, seed=0) -> BCPolicy:
    cfg = tiny_config(state_dim=10, action_dim=10, image_width=width, image_height=height, chunk_size=4)
    stats = NormStats(jnp.zeros(10), jnp.ones(10) * 0.1, jnp.zeros(10), jnp.ones(10) * 0.05)
    return BCPolicy(act_init(jax.random.PRNGKey(seed), cfg), cfg, stats, width, height, stride, "camera", 2.0)


def test_policy_checks_its_settings():
    p = _policy()
    assert p.max_steps == int(np.ceil(2.0 * aloha.CONTROL_HZ / 5))
    with pytest.raises(ValueError, match="images are"):
        dataclasses.replace(p, width=64)
    with pytest.raises(ValueError, match="action_frame"):
        dataclasses.replace(p, frame="robot")
    with pytest.raises(ValueError, match="stride"):
        dataclasses.replace(p, stride=0)


def test_batched_rollout_equals_one_at_a_time(scene):
    """Two episodes stepped together give the records (and physics) each gives alone: the policy call, the
    ensembling and the IK are per row."""
    task, ts, renderer = scene
    policy = _policy()
    calib = tt.run_calibration(0, robot=2)

    def jobs():
        out = []
        for seed in (3, 4):
            state = task.randomise(seed, ts.config)
            out.append(PolicyJob(task, ts, task.reset(ts, state), renderer, calib, state.actor, state.observer))
        return out

    together = jobs()
    rec_b = run_policy(together, policy, max_steps=4)
    alone = jobs()
    rec_1 = [run_policy([j], policy, max_steps=4)[0] for j in alone]
    strip = lambda r: {k: v for k, v in r.to_json().items() if k != "policy_wall_s"}  # noqa: E731
    assert [strip(r) for r in rec_b] == [strip(r) for r in rec_1]
    for a, b in zip(together, alone):
        np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    r = rec_b[0]
    assert r.steps == 4 and r.seconds == pytest.approx(4 * 5 / aloha.CONTROL_HZ) and not r.success and r.timeout
    assert r.stable and 0.0 <= r.ik_ok <= 1.0
    # the arm moved: the policy's command reached the physics
    q0 = task.reset(ts, task.randomise(3, ts.config)).qpos
    assert not np.array_equal(q0, together[0].data.qpos)


def test_on_step_sees_each_policy_step_and_changes_nothing(scene):
    """run_policy's on_step (what --video films) is called before the loop and after every policy step of a
    live job, with the job's data, and leaves the records and the physics as without it."""
    task, ts, renderer = scene
    policy = _policy()
    calib = tt.run_calibration(0, robot=2)

    def job():
        state = task.randomise(3, ts.config)
        return PolicyJob(task, ts, task.reset(ts, state), renderer, calib, state.actor, state.observer)

    seen = []
    a, b = job(), job()
    rec_a = run_policy([a], policy, max_steps=3, on_step=lambda i, d: seen.append((i, d.qpos.copy())))
    rec_b = run_policy([b], policy, max_steps=3)
    assert [i for i, _ in seen] == [0] * 4
    np.testing.assert_array_equal(seen[-1][1], a.data.qpos)
    assert not np.array_equal(seen[0][1], seen[-1][1])
    strip = lambda r: {k: v for k, v in r.to_json().items() if k != "policy_wall_s"}  # noqa: E731
    assert strip(rec_a[0]) == strip(rec_b[0])
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
