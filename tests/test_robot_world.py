"""The perceived world: the occupancy map of wrist depth captures and the checker the planners use on it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax import robot
from obact_jax.geometry import host
from obact_jax.geometry.se3 import SE3, SO3
from obact_jax.sim import aloha, ik, motion, noise
from obact_jax.sim import kinematics as K
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.sensor import SensorNoiseConfig
from obact_jax.sim.tasks.base import exploration_joints

BOX_POS = np.array([0.0, 0.5, 0.06])
BOX_HALF = np.array([0.05, 0.04, 0.06])
CAM = aloha.wrist_camera()
VIEWS = (0, 3)  # one exploration view of each arm, taken together


@pytest.fixture(scope="module")
def world():
    box = aloha.ObjectSpec("wall", (aloha.GeomSpec("box", tuple(BOX_HALF), mass=0.2),), pos=tuple(BOX_POS))
    scene = aloha.build_scene(objects=[box])
    calib = noise.sample_calibration(jax.random.PRNGKey(3))
    q_views, ok = exploration_joints()
    assert ok[list(VIEWS)].all()
    data = __import__("mujoco").MjData(scene.model)
    data.qpos[:] = scene.home_qpos()
    for v, arm in zip(VIEWS, ("left", "right")):
        data.qpos[scene.arm_qpos_adr[arm]] = q_views[v]
    return scene, calib, data


def _captures(scene, calib, data, sensor=None):
    import mujoco
    mujoco.mj_forward(scene.model, data)
    renderer = SceneRenderer(scene, sensor=sensor)
    out = []
    try:
        for arm in ("left", "right"):
            r = renderer.render(data, f"{arm}/wrist", intrinsics=CAM)
            q = data.qpos[scene.arm_qpos_adr[arm]].copy()
            out.append(robot.Observation(arm, r.rgb, r.depth, r.seg, np.zeros(r.depth.shape, bool), CAM,
                                         robot.reported_camera_pose(calib, arm, q),
                                         host.to_matrix(renderer.camera_pose(data, f"{arm}/wrist")), q, 0.0))
    finally:
        renderer.close()
    return out


def _box_distance(p):
    q = np.abs(p - BOX_POS) - BOX_HALF
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def _mapped(world, sensor=None):
    scene, calib, data = world
    empty = robot.PerceivedChecker(scene, calib)
    obs = _captures(scene, calib, data, sensor)
    return empty, empty.add_captures(obs, [empty.planning_qpos(data)] * len(obs))


@pytest.mark.parametrize("sensor", [None, SensorNoiseConfig.d405(0)], ids=["exact", "d405"])
def test_the_map_sees_the_box_and_filters_table_and_robot(world, sensor):
    scene, calib, data = world
    _, seen = _mapped(world, sensor)
    occ = seen.occupancy
    assert occ.num_views == 2
    c = occ.centres()
    vox = occ.config.voxel
    # occupied where the box is (its surface and the shell behind it) ...
    assert len(c) > 100
    # ... and nowhere else: every kept depth point is on the box (no table, no arm, no speckle: calibration
    # error and depth noise only), every occupied voxel within the shell behind it (the shell of a point at
    # the box's silhouette runs past the box)
    assert _box_distance(occ.points.astype(np.float64)).max() < 0.01
    d = _box_distance(c)
    assert d.max() < occ.config.shell + vox, np.sort(d)[-5:]
    assert np.mean(d < vox) > 0.6
    # the seen faces are covered: the top face and the face towards each camera
    top = np.stack(np.meshgrid(np.linspace(-0.035, 0.035, 5), np.linspace(-0.025, 0.025, 4)), -1).reshape(-1, 2)
    top_pts = np.column_stack([top + BOX_POS[:2], np.full(len(top), BOX_POS[2] + BOX_HALF[2] - 0.005)])
    assert occ.is_occupied(top_pts).mean() > 0.9
    # free far from the box: above it and beside it
    probe = np.array([BOX_POS + [0, 0, 0.15], BOX_POS + [0.2, 0, 0], BOX_POS + [0, 0.25, 0.05]])
    assert not occ.is_occupied(probe).any()
    # the robot's own body is not in the map (model-based self-filter at the believed joints)
    assert seen.robot_distance(c, seen.planning_qpos(data)).min() > 0.0


def _into_box(scene):
    # ee approach (x) down into the box top, the palm and pads inside the box
    rot = SO3.from_matrix(jnp.asarray([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], jnp.float32))
    T = SE3.from_rotation_translation(rot, jnp.asarray([BOX_POS + [0, 0, 0.04]], jnp.float32))
    r = ik.solve_ik(jax.random.key(0), T, K.arm_params("left"))
    assert bool(r.feasible[0])
    q = scene.home_qpos()
    q[scene.arm_qpos_adr["left"]] = np.asarray(r.q[0], np.float64)
    return q


def test_gripper_in_the_seen_box_collides_and_in_an_unseen_one_does_not(world):
    scene, calib, data = world
    empty, seen = _mapped(world)
    q = _into_box(scene)
    truth = motion.CollisionChecker(scene)
    assert truth.in_collision(q)  # the configuration is really inside the box
    assert seen.in_collision(q)
    assert any(b == "occupancy" and a.startswith("left/") for a, b, _ in seen.contacts(q))
    assert not empty.in_collision(q)  # not seen: robot + table only
    home = scene.home_qpos()
    assert not seen.in_collision(home) and not empty.in_collision(home)
    # the allowed region lets the gripper in where it grasps, the arm still not
    def gripper_in_map(c):
        return any(b == "occupancy" and a.split("/")[1] in ("gripper", "camera") for a, b, _ in c.contacts(q))
    assert gripper_in_map(seen)
    assert not gripper_in_map(seen.allow_near([BOX_POS], 0.2))
    assert gripper_in_map(seen.allow_near([BOX_POS + [0.5, 0, 0]], 0.2))


def test_perceived_verdicts_do_not_read_object_poses(world):
    scene, calib, data = world
    _, seen = _mapped(world)
    truth = motion.CollisionChecker(scene)
    q_in = _into_box(scene)
    rng = np.random.default_rng(0)
    qs = [q_in, scene.home_qpos()]
    for _ in range(30):
        q = q_in.copy()
        q[scene.arm_qpos_adr["left"]] += rng.normal(0, 0.15, 6)
        qs.append(q)
    before = [seen.in_collision(q) for q in qs]
    truth_before = [truth.in_collision(q) for q in qs]
    adr = scene.object_qpos_adr["wall"]
    moved = [q.copy() for q in qs]
    for q in moved:  # the box away, far along the table
        q[adr:adr + 3] = [0.7, 0.2, 0.06]
    assert [seen.in_collision(q) for q in moved] == before
    assert [truth.in_collision(q) for q in moved] != truth_before  # the test can fail: truth would change
    # and the configuration the planner starts from ignores the physics' object entries
    d2 = __import__("mujoco").MjData(scene.model)
    d2.qpos[:] = data.qpos
    d2.qpos[adr:adr + 3] = [0.7, 0.2, 0.06]
    np.testing.assert_array_equal(seen.planning_qpos(d2), seen.planning_qpos(data))


def test_plan_moves_plans_from_the_encoder_readings_and_returns_servo_targets(world):
    scene, calib, data = world
    empty, seen = _mapped(world)
    q0 = data.qpos[scene.arm_qpos_adr["left"]].copy()
    b = seen.planning_qpos(data)
    np.testing.assert_allclose(b[scene.arm_qpos_adr["left"]],
                               np.clip(q0 + np.asarray(calib.encoder_offset["left"]), *aloha.JOINT_LIMITS.T),
                               atol=1e-6)
    plans = robot.plan_moves(seen, data, {"left": aloha.HOME_JOINTS.copy()})
    p = plans["left"]
    assert p.valid
    np.testing.assert_allclose(p.path[0], q0, atol=1e-5)  # starts where the joints really are
    np.testing.assert_allclose(p.path[-1], aloha.HOME_JOINTS, atol=1e-5)
    # a goal inside the seen box is refused in the perceived world, planned through it with the empty one
    q_box = _into_box(scene)[scene.arm_qpos_adr["left"]]
    assert not robot.plan_moves(seen, data, {"left": q_box})["left"].valid
    assert robot.plan_moves(empty, data, {"left": q_box})["left"].valid


def test_map_config_and_checker_inputs_are_checked(world):
    scene, calib, _ = world
    with pytest.raises(ValueError, match="hi > lo"):
        robot.MapConfig(lo=(0, 0, 0), hi=(0, 1, 1))
    with pytest.raises(ValueError, match="min_hits"):
        robot.MapConfig(min_hits=0)
    with pytest.raises(ValueError, match="occupancy"):
        robot.PerceivedChecker(scene, calib, occupancy=np.zeros(3))
    with pytest.raises(ValueError, match="qpos"):
        robot.PerceivedChecker(scene, calib).in_collision(np.zeros(3))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        robot.OccupancyMap.empty().add(np.zeros((4, 2)), np.zeros((4, 2)))


def _hammer_surface_points(ts, data, n_per_geom=200, seed=0):
    """Points on the hammer's geoms where the physics holds it (truth: builds the test's input only)."""
    import mujoco

    m = ts.scene.model
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hammer")
    rng = np.random.default_rng(seed)
    pts = []
    for g in np.nonzero(m.geom_bodyid == b)[0]:
        size = m.geom_size[g]
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            p = rng.uniform(-1, 1, (n_per_geom, 3)) * size
            k = rng.integers(0, 3, n_per_geom)
            p[np.arange(n_per_geom), k] = np.sign(rng.uniform(-1, 1, n_per_geom)) * size[k]  # on a face
        else:  # cylinder: on the side
            a = rng.uniform(0, 2 * np.pi, n_per_geom)
            p = np.stack([size[0] * np.cos(a), size[0] * np.sin(a), rng.uniform(-size[1], size[1], n_per_geom)], 1)
        pts.append(p @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
    return np.concatenate(pts)


def test_a_held_tool_is_part_of_the_robot_for_the_self_filter():
    """Hammer Nail: the hammer in the actor's gripper is filtered from the captures like the arm holding it (as
    the robot knows the tool it was handed), so it never becomes map voxels inside that gripper's pads; without
    ``held`` its surface lies outside the self-filter's margin and would enter the map."""
    import mujoco

    from obact_jax.sim.tasks import get_task
    from obact_jax.sim.tasks.base import TaskConfig

    task = get_task("hammer_nail")
    ts = task.build(TaskConfig())
    state = task.randomise(0, ts.config)
    data = task.reset(ts, state)
    mujoco.mj_forward(ts.scene.model, data)
    calib = noise.sample_calibration(jax.random.PRNGKey(0))
    held = robot.task_held_tool(task, ts, state.actor)
    assert held.arm == state.actor and len(held.types) == 2  # handle box and head cylinder
    plain = robot.PerceivedChecker(ts.scene, calib)
    holding = robot.PerceivedChecker(ts.scene, calib, held=held)
    qpos = plain.planning_qpos(data)
    pts = _hammer_surface_points(ts, data)
    margin = robot.MapConfig().self_margin
    d_plain, d_held = plain.robot_distance(pts, qpos), holding.robot_distance(pts, qpos)
    assert np.mean(d_plain > margin) > 0.5  # most of the hammer is no robot part without it
    # with it every point is within the margin (the believed joints and base are off by the calibration error)
    assert np.all(d_held <= margin), d_held.max()
    assert np.all(d_held <= d_plain + 1e-12)
    # the holding survives the checker's copies
    for c in (holding.with_map(robot.OccupancyMap.empty()), holding.with_config(holding.config),
              holding.allow_near(np.zeros((1, 3)), 0.01)):
        assert c.held is held
    # no tool, no HeldTool
    assert robot.task_held_tool(get_task("pick_mug"), ts, "left") is None
    assert robot.task_held_tool(task, ts, None) is None
    with pytest.raises(ValueError, match="body"):
        robot.held_tool(ts.scene, "no_such_body", "left", np.eye(4))
    with pytest.raises(ValueError, match="arm"):
        robot.held_tool(ts.scene, "hammer", "middle", np.eye(4))
    with pytest.raises(ValueError, match="held must be a HeldTool"):
        robot.PerceivedChecker(ts.scene, calib, held="hammer")


def test_cylinder_signed_distance():
    from obact_jax.robot.world import _geom_sdf

    size = np.array([[0.02, 0.05, 0.0]])
    pts = np.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.0, 0.0, 0.08], [0.03, 0.04, 0.09], [0.01, 0.0, 0.049]])
    want = [-0.02, 0.01, 0.03, np.hypot(0.05 - 0.02, 0.04), -0.001]
    got = _geom_sdf(np.array([int(__import__("mujoco").mjtGeom.mjGEOM_CYLINDER)]), size, pts[None])[0]
    np.testing.assert_allclose(got, want, atol=1e-12)


@pytest.mark.slow
def test_hammer_nail_exploration_map_leaves_the_holding_gripper_free():
    """The fair-v1 fault end to end (slow, about a minute): after Hammer Nail's exploration the actor's gripper,
    holding the hammer, touched the map at the start state, so every observer configuration was in collision and
    no candidate view was feasible.  With the held tool self-filtered it touches nothing, and the nail block is
    still mapped (the filter takes the tool, not the scene)."""
    from obact_jax.active.explore import explore
    from obact_jax.sim.tasks import get_task
    from obact_jax.sim.tasks.base import TaskConfig

    task = get_task("hammer_nail")
    ts = task.build(TaskConfig())
    state = task.randomise(0, ts.config)
    calib = noise.sample_calibration(jax.random.PRNGKey(0))
    tools = robot.SceneTools.open(ts)
    worlds = {}
    for name, held in (("held", robot.task_held_tool(task, ts, state.actor)), ("plain", None)):
        data = task.reset(ts, state)
        ex = explore(task, ts, data, calib, CAM, renderer=tools.renderer, checker=tools.checker, held_tool=held)
        world = robot.PerceivedChecker(ts.scene, calib, ex.occupancy, held=held)
        worlds[name] = (world, world.contacts(world.planning_qpos(data)))
    world, contacts = worlds["held"]
    assert contacts == [], contacts
    assert any(c[0] == f"{state.actor}/gripper" and c[1] == "occupancy" for c in worlds["plain"][1])
    block = state.T_world_obj[:3, 3] + np.array([0.0, 0.0, 0.03])
    assert world.occupancy.is_occupied(block[None] + np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.015]])).any()
