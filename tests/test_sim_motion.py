"""Collision-checked joint paths and their execution."""

import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.sim import aloha, motion
from obact_jax.sim import kinematics as K
from obact_jax.sim.batch import AlohaEnv, ResetConfig

THROUGH_TABLE = np.array([0.0, 1.0, 1.2, 0.0, 0.5, 0.0])
FREE_GOAL = np.array([0.4, -0.6, 0.8, 0.3, -0.2, 0.5])


@pytest.fixture(scope="module")
def scene():
    return aloha.build_scene()


def test_goal_below_table_is_rejected(scene):
    # Sanity of the fixture: FK puts the gripper under the table top (z = 0).
    z = np.asarray(K.fk_ee(jnp.asarray(THROUGH_TABLE, jnp.float32), K.arm_params("left")).translation())[2]
    assert z < -0.05
    checker = motion.CollisionChecker(scene)
    start = scene.home_qpos()
    assert not checker.in_collision(start)
    plan = motion.plan_path(checker, start, "left", THROUGH_TABLE)
    assert not plan.valid
    assert 0 < plan.collision_index < len(plan.path)
    assert any("table" in pair for pair in plan.collisions)
    assert all(np.max(np.abs(np.diff(plan.path, axis=0)), axis=1) <= motion.MotionConfig().max_joint_step + 1e-12)


def _table_dip(scene):
    """Left-arm joints a, b (6,) that both clear the table while the straight line between them dips into
    it, and the scene's qpos (nq,) with the left arm at a."""
    a = np.array([-0.73, 0.45, 0.43, 0.0, -0.67, 0.0])
    b = np.array([0.43, 0.45, 0.06, 0.0, 1.29, 0.0])
    q = scene.home_qpos()
    q[scene.arm_qpos_adr["left"]] = a
    return a, b, q


def _free_detour_around_the_dip(scene, cfg):
    """Plan the table dip with ``cfg`` and check what every detour must satisfy: valid although the straight
    line was blocked, the right ends, every joint step <= max_joint_step, no collision anywhere on it.
    Returns (a, b, q, checker, plan)."""
    a, b, q = _table_dip(scene)
    checker = motion.CollisionChecker(scene, config=cfg)
    plan = motion.plan_path(checker, q, "left", b)
    assert plan.valid and plan.collision_index > 0  # the straight line was blocked
    np.testing.assert_allclose(plan.path[[0, -1]], [a, b])
    assert all(np.max(np.abs(np.diff(plan.path, axis=0)), axis=1) <= cfg.max_joint_step + 1e-12)
    for qa in plan.path:  # collision-free all the way (checked configuration by configuration)
        qq = q.copy()
        qq[scene.arm_qpos_adr["left"]] = qa
        assert not checker.in_collision(qq)
    return a, b, q, checker, plan


def test_line_through_table_between_free_ends_is_rejected_and_rerouted(scene):
    """Both ends clear the table; the straight joint line between them dips into it."""
    a, b, q = _table_dip(scene)
    direct_only = motion.CollisionChecker(scene, config=motion.MotionConfig(via_home=False, via_lift=0.0,
                                                                            rrt_iters=0))
    qb = q.copy()
    qb[scene.arm_qpos_adr["left"]] = b
    assert not direct_only.in_collision(q) and not direct_only.in_collision(qb)
    plan = motion.plan_path(direct_only, q, "left", b)
    assert not plan.valid and any("table" in pair for pair in plan.collisions)
    rerouted = motion.plan_path(motion.CollisionChecker(scene), q, "left", b)
    assert rerouted.valid
    assert np.min(np.abs(rerouted.path - aloha.HOME_JOINTS).max(axis=1)) < 1e-9  # passes through home


def test_lift_route_rises_crosses_and_comes_down(scene):
    """Without the home via point, the same dip into the table is avoided by rising first."""
    a, b, _, _, plan = _free_detour_around_the_dip(scene, motion.MotionConfig(via_home=False, via_lift=0.35))
    for w in (a - [0, 0.35, 0, 0, 0, 0], b - [0, 0.35, 0, 0, 0, 0]):  # the two raised waypoints
        assert np.min(np.abs(plan.path - w).max(axis=1)) < 1e-9


def test_rrt_connect_finds_a_free_path_when_the_fixed_routes_are_off(scene):
    """The same dip into the table with no fixed detour: the seeded RRT-Connect search goes around it."""
    cfg = motion.MotionConfig(via_home=False, via_lift=0.0)
    a, b, q, checker, plan = _free_detour_around_the_dip(scene, cfg)
    assert motion.path_is_free(checker, q, "left", plan.path)  # agrees with the check in the helper
    assert not motion.path_is_free(checker, q, "left", motion.interpolate(a, b, cfg.max_joint_step))
    lim = aloha.JOINT_LIMITS
    box_lo = np.maximum(np.minimum(a, b) - cfg.rrt_margin, lim[:, 0]) - 1e-9
    box_hi = np.minimum(np.maximum(a, b) + cfg.rrt_margin, lim[:, 1]) + 1e-9
    assert np.all(plan.path >= box_lo) and np.all(plan.path <= box_hi)  # a detour near the direct line
    again = motion.plan_path(checker, q, "left", b)
    np.testing.assert_array_equal(again.path, plan.path)  # seeded by the problem: the same path
    with pytest.raises(ValueError, match="rrt_iters"):
        motion.MotionConfig(rrt_iters=-1)


def test_free_path_is_valid_and_executes(scene):
    checker = motion.CollisionChecker(scene)
    env = AlohaEnv(scene, backend="mujoco")
    state = env.reset(None, ResetConfig(batch_size=1))
    plan = motion.plan_path(checker, np.asarray(state.qpos[0]), "left", FREE_GOAL)
    assert plan.valid and plan.collision_index == -1
    np.testing.assert_allclose(plan.path[0], aloha.HOME_JOINTS)
    np.testing.assert_allclose(plan.path[-1], FREE_GOAL)
    state, traj = motion.execute_path(env, state, plan, settle_steps=25)
    q = np.asarray(env.arm_joints(state, "left"))[0]
    assert np.abs(q - FREE_GOAL).max() < 0.02
    # The right arm held still.
    assert np.abs(np.asarray(env.arm_joints(state, "right"))[0] - aloha.HOME_JOINTS).max() < 1e-2
    with pytest.raises(ValueError, match="plan"):
        motion.execute_path(env, state, motion.plan_path(checker, np.asarray(state.qpos[0]), "left", THROUGH_TABLE))
    env.close()


def test_arm_arm_collision_detected(scene):
    checker = motion.CollisionChecker(scene)
    q = scene.home_qpos()
    # Both arms stretched straight at each other at the same height meet in the middle.
    straight = np.zeros(6)
    q[scene.arm_qpos_adr["left"]] = straight
    q[scene.arm_qpos_adr["right"]] = straight
    labels = {l for pair in checker.contacts(q) for l in pair[:2]}
    assert any(l.startswith("left/") for l in labels) and any(l.startswith("right/") for l in labels)


def test_allowed_pairs_and_bad_input(scene):
    with pytest.raises(ValueError, match="allowed_pairs"):
        motion.CollisionChecker(scene, allowed_pairs=[("left/gripper", "mug")])
    checker = motion.CollisionChecker(scene, allowed_pairs=[("left/gripper", "table"), ("left/arm", "table"),
                                                             ("left/camera", "table")])
    q = scene.home_qpos()
    q[scene.arm_qpos_adr["left"]] = THROUGH_TABLE
    assert not checker.in_collision(q)
    with pytest.raises(ValueError, match="q_goal"):
        motion.plan_path(checker, scene.home_qpos(), "left", np.zeros(5))
    with pytest.raises(ValueError, match="arm"):
        motion.plan_path(checker, scene.home_qpos(), "middle", np.zeros(6))


def test_scripted_top_down_grasp_lifts_a_box():
    """IK -> checked path -> execution, close the gripper, lift: the box comes along (friction works)."""
    import jax

    from obact_jax.geometry.se3 import SE3, SO3
    from obact_jax.sim import ik

    box = aloha.ObjectSpec("box", (aloha.GeomSpec("box", (0.02, 0.02, 0.025), mass=0.05),), pos=(-0.05, 0.5, 0.025))
    scene = aloha.build_scene(objects=[box])
    env = AlohaEnv(scene)
    checker = motion.CollisionChecker(scene, allowed_pairs=[("left/gripper", "box")])
    # ee x (approach) down, ee y (finger opening) along world y.
    rot = SO3.from_matrix(jnp.asarray([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], jnp.float32))
    params = K.arm_params("left")
    state = env.reset(None, ResetConfig(batch_size=1))

    def goto(state, z, grip):
        T = SE3.from_rotation_translation(rot, jnp.array([[-0.05, 0.5, z]], jnp.float32))
        r = ik.solve_ik(jax.random.key(0), T, params, q_init=env.arm_joints(state, "left")[0])
        assert bool(r.feasible[0])
        plan = motion.plan_path(checker, np.asarray(state.qpos[0]), "left", np.asarray(r.q[0], np.float64))
        assert plan.valid
        return motion.execute_path(env, state, plan, gripper=grip, settle_steps=15)[0]

    adr = scene.object_qpos_adr["box"]
    state = goto(state, 0.15, 1.0)
    state = goto(state, 0.03, 1.0)
    a = env.ctrl_to_action(state.ctrl)
    a[0, 6] = 0.0
    for _ in range(25):
        state = env.step(state, a)
    gap = 2 * (state.qpos[0, scene.finger_qpos_adr["left"]] - aloha.FINGER_PAD_INSET)
    np.testing.assert_allclose(gap, 0.04, atol=3e-3)  # the pads stop on the 4 cm box
    state = goto(state, 0.2, 0.0)
    assert state.qpos[0, adr + 2] > 0.15
    env.close()
