"""Shared task machinery: registry, configuration, seeded resets, poses, interpolation, exploration views."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from obact_jax.geometry import host
from obact_jax.geometry import look_at
from obact_jax.sim import aloha
from obact_jax.sim.tasks import TASKS, TaskConfig, Trajectory, exploration_poses, get_task
from obact_jax.sim.tasks.base import exploration_joints, interpolate


def test_registry_has_the_five_tasks():
    assert set(TASKS) == {"pick_mug", "hammer_nail", "open_drawer", "retrieve_pack", "insert_coin"}
    for name in TASKS:
        assert get_task(name).name == name
    with pytest.raises(ValueError, match="name"):
        get_task("juggle")


def test_config_validation():
    with pytest.raises(ValueError, match="max_yaw_deg"):
        TaskConfig(max_yaw_deg=200.0)
    with pytest.raises(ValueError, match="actor"):
        TaskConfig(actor="middle")
    with pytest.raises(ValueError, match="x_range"):
        TaskConfig(x_range=(0.1, -0.1))
    with pytest.raises(ValueError, match="seed"):
        get_task("pick_mug").randomise(-1)
    with pytest.raises(ValueError, match="seed"):
        get_task("pick_mug").randomise("abc")


@pytest.mark.parametrize("name", sorted(TASKS))
def test_randomise_is_deterministic_and_in_range(name):
    task = get_task(name)
    cfg = TaskConfig(occluders=True, distractors=True, max_yaw_deg=45.0)
    a, b = task.randomise(7, cfg), task.randomise(7, cfg)
    np.testing.assert_array_equal(a.T_world_obj, b.T_world_obj)
    np.testing.assert_array_equal(a.occluder_poses, b.occluder_poses)
    np.testing.assert_array_equal(a.distractor_poses, b.distractor_poses)
    assert a.actor == b.actor and a.observer != a.actor
    states = [task.randomise(s, cfg) for s in (8, 0, 1, 2)]  # each randomise runs the roles' IK: few calls
    assert not np.allclose(a.T_world_obj, states[0].T_world_obj)
    dev = [abs((st.yaw - task.nominal_yaw + math.pi) % (2 * math.pi) - math.pi) for st in states]
    assert max(dev) <= math.radians(45.0) + 1e-9
    xs = [st.T_world_obj[0, 3] for st in states]
    ys = [st.T_world_obj[1, 3] for st in states]
    assert min(xs) >= cfg.x_range[0] and max(xs) <= cfg.x_range[1]
    assert min(ys) >= cfg.y_range[0] and max(ys) <= cfg.y_range[1]
    # Same seed through a jax key and through a numpy Generator are deterministic too.
    k = jax.random.PRNGKey(3)
    np.testing.assert_array_equal(task.randomise(k, cfg).T_world_obj, task.randomise(k, cfg).T_world_obj)


def test_full_circle_yaw_covers_all_quadrants():
    task = get_task("pick_mug")
    # placement() is randomise's own draw without the roles' IK (about 0.5 s a call): 40 seeds stay cheap
    yaws = np.array([task.placement(s)[1] for s in range(40)])
    quad = np.floor((yaws + math.pi) / (math.pi / 2)).astype(int)
    assert set(quad) == {0, 1, 2, 3}
    for s in (0, 5):
        st = task.randomise(s)
        T, yaw = task.placement(s)
        assert st.yaw == yaw and np.array_equal(st.T_world_obj, T)


def test_reset_is_deterministic():
    task = get_task("hammer_nail")
    cfg = TaskConfig(occluders=True)
    ts = task.build(cfg)
    st = task.randomise(2, cfg)
    d1, d2 = task.reset(ts, st), task.reset(ts, st)
    np.testing.assert_array_equal(d1.qpos, d2.qpos)
    np.testing.assert_array_equal(d1.ctrl, d2.ctrl)
    np.testing.assert_allclose(task.object_pose(ts, d1), st.T_world_obj, atol=1e-9)


def test_look_at_numpy_matches_geometry_look_at():
    rng = np.random.default_rng(0)
    for _ in range(5):
        eye, tgt = rng.normal(size=3), rng.normal(size=3)
        a = host.look_at_np(eye, tgt)
        b = np.asarray(look_at(jnp.asarray(eye, jnp.float32), jnp.asarray(tgt, jnp.float32)).as_matrix())
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_pose_helpers_round_trip():
    rng = np.random.default_rng(1)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    T = host.pose(host.quat_to_mat(q), rng.normal(size=3))
    np.testing.assert_allclose(host.inv(T) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(host.wxyz_xyz_to_pose(host.pose_to_wxyz_xyz(T)), T, atol=1e-12)


def test_interpolate_hits_keyframes_and_is_continuous():
    T0 = host.pose(None, (0.3, 0.0, 0.2))
    T1 = host.pose(host.rot_z(1.0), (0.4, 0.1, 0.1))
    T2 = host.pose(host.rot_z(-0.5), (0.35, -0.1, 0.15))
    traj = Trajectory(np.array([1.0, 2.0]), np.stack([T1, T2]), np.array([0.0, 1.0]), np.array([True, False]))
    t, T, g, weld, _ = interpolate(traj, T0, 1.0)
    assert len(t) == 100 and np.allclose(np.diff(t), 0.02)
    np.testing.assert_allclose(T[49], T1, atol=1e-9)  # t = 1.0
    np.testing.assert_allclose(T[-1], T2, atol=1e-9)
    assert g[24] == pytest.approx(0.5) and g[49] == pytest.approx(0.0) and g[-1] == pytest.approx(1.0)
    assert weld[:50].all() and not weld[50:].any()
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.01  # no jumps at 50 Hz
    with pytest.raises(ValueError, match="times"):
        Trajectory(np.array([2.0, 1.0]), np.stack([T1, T2]), np.zeros(2), np.zeros(2, bool))


def test_exploration_poses_geometry_and_reachability():
    poses, arms = exploration_poses()
    assert poses.shape == (6, 4, 4) and arms.count("left") == 3 and arms.count("right") == 3
    centre = np.array([0.0, 0.5])
    az = [math.degrees(math.atan2(*(p[:2, 3] - centre)[::-1])) % 360 for p in poses]
    gaps = np.diff(np.sort(az + [min(az) + 360]))
    np.testing.assert_allclose(gaps, 60.0, atol=1e-6)
    for p, a in zip(poses, arms):
        # Each pose looks at the workspace centre and is nearer its own arm's base than the other's.
        d = np.array([0.0, 0.5, 0.06]) - p[:3, 3]
        np.testing.assert_allclose(p[:3, 2], d / np.linalg.norm(d), atol=1e-9)
        assert np.linalg.norm(p[:2, 3] - aloha.BASE_POS[a][:2]) < min(
            np.linalg.norm(p[:2, 3] - aloha.BASE_POS[b][:2]) for b in aloha.ARMS if b != a) + 1e-9
    q, ok = exploration_joints()
    assert ok.all(), "every exploration pose must be reachable by its arm"
    # The reached wrist camera pose matches the exploration pose (MuJoCo forward kinematics).
    sc = aloha.build_scene()
    d = mujoco.MjData(sc.model)
    d.qpos[:] = sc.home_qpos()
    for i, a in enumerate(arms):
        d.qpos[sc.arm_qpos_adr[a]] = q[i]
        mujoco.mj_forward(sc.model, d)
        cid = sc.camera_id[f"{a}/wrist"]
        R_cv = d.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        np.testing.assert_allclose(d.cam_xpos[cid], poses[i][:3, 3], atol=6e-3)
        np.testing.assert_allclose(R_cv, poses[i][:3, :3], atol=0.05)


def test_demo_views_vary_around_the_demo_view():
    task = get_task("pick_mug")
    v = task.demo_views(8, seed=1)
    assert v.shape == (8, 4, 4)
    np.testing.assert_allclose(v[0], task.demo_view())
    assert not np.allclose(v[1], v[2])
    tgt = np.asarray(task.demo_target)
    for T in v:  # all look roughly at the key part, from above
        d = tgt - T[:3, 3]
        assert np.dot(T[:3, 2], d / np.linalg.norm(d)) > 0.99
        assert T[2, 3] > tgt[2]
    m = task.demo_view(mirror=True)
    np.testing.assert_allclose(m[:3, 3] * [1, -1, 1], task.demo_view()[:3, 3], atol=1e-12)


def test_occluder_placement_never_reads_the_demo_view():
    # The fair protocol (issue 21): the placement's inputs are the object, the actor's corridor and the ring.
    import inspect

    from obact_jax.sim.tasks import occluders as occ

    params = set(inspect.signature(occ.place_occluders).parameters)
    assert not any("demo" in p or "eye" in p for p in params), params
    task = get_task("pick_mug")

    class Blind(type(task)):
        def demo_view(self, mirror=False):
            raise AssertionError("the occluder placement read the demo view")

        def demo_view_at(self, *a, **k):
            raise AssertionError("the occluder placement read the demo view")

        def demo_views(self, *a, **k):
            raise AssertionError("the occluder placement read the demo view")

    T, _ = task.placement(3)
    a = Blind().place_occluders(np.random.default_rng(5), T, "left", 2)
    b = task.place_occluders(np.random.default_rng(5), T, "left", 2)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert (a[1] >= 0).any()

    # randomise with the actor forced: moving the demo view moves no occluder
    class Elsewhere(type(task)):
        demo_azimuth_deg = -60.0
        demo_elevation_deg = 30.0

    cfg = TaskConfig(occluders=True, actor="right")
    s0, s1 = task.randomise(4, cfg), Elsewhere().randomise(4, cfg)
    assert s0.actor == s1.actor == "right"
    np.testing.assert_array_equal(s0.occluder_poses, s1.occluder_poses)
    np.testing.assert_array_equal(s0.occluded_views, s1.occluded_views)


def test_occluded_views_vary_with_the_seed_and_face_the_object():
    from obact_jax.sim.tasks import occluders as occ

    task = get_task("pick_mug")
    views = exploration_poses()[0]
    seen = set()
    for s in range(6):
        T, _ = task.placement(s)
        key_c = T[:3, :3] @ task.key_centre_obj() + T[:3, 3]
        _, v = task.place_occluders(np.random.default_rng(s), T, "left", 2)
        facing = set(occ.facing_views(views, key_c).tolist())
        assert set(v[v >= 0].tolist()) <= facing
        seen.add(tuple(sorted(v.tolist())))
    assert len(seen) >= 3, seen


def test_demo_view_occluded_is_the_sight_line_truth():
    from obact_jax.sim.tasks import occluders as occ

    task = get_task("hammer_nail")
    cfg = TaskConfig(occluders=True)
    flags = []
    for s in range(6):
        st = task.randomise(s, cfg)
        key_c = st.T_world_obj[:3, :3] @ task.key_centre_obj() + st.T_world_obj[:3, 3]
        eye = (st.T_world_obj @ task.demo_view(st.demo_mirror))[:3, 3]
        assert st.demo_view_occluded == occ.sight_line_blocked(eye, key_c, st.occluder_poses)
        flags.append(st.demo_view_occluded)
    assert not task.randomise(0, TaskConfig()).demo_view_occluded  # no occluders, nothing occluded
    assert any(flags) and not all(flags), flags  # the placement no longer keeps v*_demo clear, nor targets it
    # a box straight on the sight line is seen; the same box parked far away is not
    st = task.randomise(0, cfg)
    key_c = np.array([0.0, 0.5, 0.05])
    eye = key_c + np.array([0.0, -0.3, 0.2])
    mid = host.pose(None, (0.0, 0.35, occ.OCC_HALF[2]))
    assert occ.sight_line_blocked(eye, key_c, mid[None])
    assert not occ.sight_line_blocked(eye, key_c, host.pose(None, (0.6, 0.1, occ.OCC_HALF[2]))[None])


def test_tool_arm_is_drawn_at_random_among_the_feasible_arms():
    from obact_jax.sim.tasks.base import camera_ik_batch

    task = get_task("hammer_nail")
    cfg, old = TaskConfig(), TaskConfig(actor_rule="travel")
    with pytest.raises(ValueError, match="actor_rule"):
        TaskConfig(actor_rule="nearest")
    actors = []
    for s in range(8):
        st = task.randomise(s, cfg)
        assert st.actor_rule == "random"
        T = st.T_world_obj
        views = np.stack([T @ task.demo_view(m) for m in (False, True)])
        qualify = [a for a in aloha.ARMS if task.plan_cost(a, T) < 100.0
                   and camera_ik_batch([b for b in aloha.ARMS if b != a][0], views)[1].any()]
        if qualify:
            assert st.actor in qualify, (s, st.actor, qualify)
            travel = task.randomise(s, old)
            assert travel.actor == min(qualify, key=lambda a: task.plan_cost(a, T))  # the old rule, kept
        actors.append(st.actor)
    assert set(actors) == set(aloha.ARMS), actors
