"""Per-task physics: reset without interpenetration, a finite 20 s rollout with zero actions, the scripted
oracle succeeding, a shifted trajectory failing, and key-part visibility from the demo/exploration views.

The default run uses 3 seeds a task; the issue's 19-of-20 check per task (with and without occluders)
is marked slow (``pytest -m slow``).
"""

import dataclasses

import mujoco
import numpy as np
import pytest

from obact_jax.sim import aloha, control
from obact_jax.sim.tasks import TASKS, TaskConfig, get_task

NAMES = sorted(TASKS)


def _penetrations(ts, d):
    """Contacts deeper than 1 mm between different bodies (welded objects' gripper contacts are excluded)."""
    m = ts.model
    bad = []
    for c in d.contact[: d.ncon]:
        if c.dist < -1e-3:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            bad.append((mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom1),
                        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom2), float(c.dist), b1 != b2))
    return bad


@pytest.mark.parametrize("name", NAMES)
def test_reset_has_no_interpenetration(name):
    task = get_task(name)
    cfg = TaskConfig(occluders=True, distractors=True)
    ts = task.build(cfg)
    for seed in range(3):
        d = task.reset(ts, task.randomise(seed, cfg))
        assert _penetrations(ts, d) == [], f"{name} seed {seed}"


@pytest.mark.parametrize("name", NAMES)
def test_zero_action_rollout_stays_finite_and_still(name):
    task = get_task(name)
    cfg = TaskConfig(occluders=True)
    ts = task.build(cfg)
    st = task.randomise(1, cfg)
    d = task.reset(ts, st)
    ctrl = d.ctrl.copy()
    T0 = task.object_pose(ts, d)
    for _ in range(int(20 * aloha.CONTROL_HZ)):
        control.control_step(ts.scene, d, ctrl)
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
    T1 = task.object_pose(ts, d)
    assert np.linalg.norm(T1[:3, 3] - T0[:3, 3]) < 0.01, "the object should rest where it was reset"
    assert not task.success(ts, d), "doing nothing must not succeed"


def _oracle_successes(name, seeds, occluders):
    task = get_task(name)
    cfg = TaskConfig(occluders=occluders)
    ts = task.build(cfg)
    out = []
    for s in seeds:
        st = task.randomise(s, cfg)
        res, _ = task.execute(ts, st, task.oracle(ts, st))
        out.append(res.success)
    return out


@pytest.mark.parametrize("name", NAMES)
def test_oracle_succeeds_fast(name):
    ok = _oracle_successes(name, range(3), occluders=False) + _oracle_successes(name, [3], occluders=True)
    assert all(ok), f"{name}: {ok}"


@pytest.mark.slow
@pytest.mark.parametrize("occluders", [False, True])
@pytest.mark.parametrize("name", NAMES)
def test_oracle_succeeds_19_of_20(name, occluders):
    ok = _oracle_successes(name, range(100, 120), occluders)
    assert sum(ok) >= 19, f"{name} occluders={occluders}: {sum(ok)}/20"


# Object-frame shifts that must break each task (the drawer's handle is 8 cm wide along y_obj, so a
# shift along the bar can still grab it: use the vertical, which puts the pinch between two handles).
WRONG_SHIFTS = {name: ((0.05, 0.0, 0.0), (0.0, 0.05, 0.0)) for name in NAMES}
WRONG_SHIFTS["open_drawer"] = ((0.05, 0.0, 0.0), (0.0, 0.0, 0.05))


@pytest.mark.parametrize("name", NAMES)
def test_shifted_trajectory_fails(name):
    """The predicate can fail: the same oracle displaced by 5 cm (two directions) does not solve the task."""
    task = get_task(name)
    cfg = TaskConfig()
    ts = task.build(cfg)
    st = task.randomise(0, cfg)
    traj = task.oracle(ts, st)
    R = st.T_world_obj[:3, :3]
    for dx in WRONG_SHIFTS[name]:
        res, d = task.execute(ts, st, traj.shifted(R @ np.asarray(dx), st.actor))
        assert not res.success, f"{name} shifted by {dx}"
        assert np.isfinite(d.qpos).all()


@pytest.mark.parametrize("name", NAMES)
def test_demo_view_sees_the_key_part(name):
    """From v*_demo (observer placed there by IK), >= 80 % of the key part is visible at the first frame."""
    task = get_task(name)
    cfg = TaskConfig(max_yaw_deg=45.0)
    ts = task.build(cfg)
    for seed in range(2):
        st = task.randomise(seed, cfg)
        q, ok, err, _ = task.observer_joints(st)
        assert ok, f"{name} seed {seed}: demo view unreachable by {st.observer} ({err})"
        d = task.reset(ts, st)
        task.place_arm(ts, d, st.observer, q)
        assert task.wrist_visibility(ts, d, st.observer) >= 0.8


@pytest.mark.parametrize("name", NAMES)
def test_placed_occluders_hide_the_key_part_from_their_views(name):
    # Every placed occluder hides the key part from its exploration view, and it is the occluder that does
    # (without it that view sees more).  An occluder no admissible spot has is parked (view -1): most of
    # Open Drawer's, whose demo sight lines to the handle leave little room, about a third elsewhere.
    task = get_task(name)
    cfg = TaskConfig(occluders=True)
    ts, ts0 = task.build(cfg), task.build(TaskConfig())
    placed = 0
    for seed in range(4):
        st = task.randomise(seed, cfg)
        vis = task.exploration_visibility(ts, task.reset(ts, st))
        vis0 = task.exploration_visibility(ts0, task.reset(ts0, task.randomise(seed, TaskConfig())))
        for v in st.occluded_views[st.occluded_views >= 0]:
            assert vis[v] < 0.3, f"{name} seed {seed} view {v}: {np.round(vis, 2)}"
            assert vis0[v] >= vis[v]
            placed += 1
    assert placed >= (1 if name == "open_drawer" else 4), f"{name}: {placed} of 8 occluders placed"


@pytest.mark.parametrize("name", NAMES)
def test_occluders_keep_clear_of_the_exploration_cameras(name):
    from obact_jax.sim.tasks.base import exploration_poses
    from obact_jax.sim.tasks.occluders import EYE_CLEARANCE

    eyes = exploration_poses()[0][:, :2, 3]
    task = get_task(name)
    cfg = TaskConfig(occluders=True)
    for seed in range(6):
        st = task.randomise(seed, cfg)
        for T, v in zip(st.occluder_poses, st.occluded_views):
            if v >= 0:
                assert np.linalg.norm(eyes - T[:2, 3], axis=1).min() >= EYE_CLEARANCE - 1e-9


@pytest.mark.parametrize("name", ["pick_mug", "retrieve_pack"])
def test_occluded_scenes_keep_every_exploration_view_reachable(name):
    # Occluders must hide views, not remove them: before EYE_CLEARANCE a quarter to a third of these tasks'
    # exploration views were unreachable (the box stood where the gripper goes).
    from obact_jax.active.explore import explore
    from obact_jax.sim import noise

    task = get_task(name)
    cfg = TaskConfig(occluders=True)
    ts = task.build(cfg)
    reached = []
    for seed in range(3):
        st = task.randomise(seed, cfg)
        d = task.reset(ts, st)
        ex = explore(task, ts, d, noise.perfect_calibration(), aloha.wrist_camera(64, 48), seed=seed)
        reached += list(ex.reached)
    assert np.mean(reached) >= 17 / 18, reached


@pytest.mark.parametrize("name", ["hammer_nail", "pick_mug"])
def test_demo_view_occluded_agrees_with_the_renderer(name):
    # The placement no longer keeps v*_demo clear (issue 21): the scene's truth flag says whether a box
    # stands on its sight lines, and the renders agree (the key part's visibility from v*_demo drops
    # when the boxes are in place, and does not where the flag is off).
    from obact_jax.sim.tasks.occluders import PARK_X, PARK_Y, OCC_HALF
    from obact_jax.geometry import host

    task = get_task(name)
    cfg = TaskConfig(occluders=True)
    ts = task.build(cfg)
    flagged = 0
    for seed in range(8):
        st = task.randomise(seed, cfg)
        T_cam = st.T_world_obj @ task.demo_view(st.demo_mirror)
        vis = task.key_visibility(ts, task.reset(ts, st), T_cam)
        parked = np.stack([host.pose(None, (PARK_X[i % 2], PARK_Y + 0.2 * i, OCC_HALF[2]))
                           for i in range(len(st.occluder_poses))])
        st0 = dataclasses.replace(st, occluder_poses=parked)
        vis0 = task.key_visibility(ts, task.reset(ts, st0), T_cam)
        if st.demo_view_occluded:
            assert vis < vis0 - 0.05, f"{name} seed {seed}: {vis:.2f} vs {vis0:.2f} unoccluded"
            flagged += 1
        else:
            assert vis >= vis0 - 0.05, f"{name} seed {seed}: {vis:.2f} vs {vis0:.2f} unoccluded"
    assert flagged >= 1
