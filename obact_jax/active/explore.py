"""Exploration (§III-B): both arms visit the six shared exploration poses, three each, two at a time.

Views 0-2 belong to the left arm, 3-5 to the right (``sim.tasks.base.exploration_poses``); the arms move
together to the pairs (0, 3), (1, 4), (2, 5) along collision-checked joint paths through the physics
and capture RGB-D + segmentation at each.  Every pose comes from IK with the *believed* calibration,
and every reported camera pose from the believed forward kinematics, so the reconstruction and the
frame alignment see the same calibration errors a real robot would.

The moves are planned in the perceived world (``robot.world``): the first pair against the robot and the
table only, each later pair against the occupancy map of the views captured so far; the map of all six
views is ``Exploration.occupancy``, which every later plan uses.  ``planner_world="truth"`` plans on the
simulator's state instead (diagnostics); the map is built either way.
"""

from __future__ import annotations

import dataclasses
import time

import mujoco
import numpy as np

from obact_jax import robot
from obact_jax.geometry import Camera
from obact_jax.sim import motion, noise
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.tasks.base import VIEWS_PER_ARM, Task, TaskScene, exploration_joints, exploration_poses

PAIRS = ((0, 3), (1, 4), (2, 5))  # two at a time: one view of each arm per move


def view_pairs(views_per_arm: int) -> tuple[tuple[int, int], ...]:
    """The moves of an exploration of ``views_per_arm`` views per arm: (k, n + k), one view of each arm a
    move (``PAIRS`` for the paper's three)."""
    return tuple((k, views_per_arm + k) for k in range(views_per_arm))


@dataclasses.dataclass(frozen=True, eq=False)
class Exploration:
    """The six exploration captures.  views: 6 Observations (index = exploration pose; a view whose
    pose was unreachable or whose path collided holds an empty image and ``reached[v] = False``);
    arms: (6,) arm of each view; reached: (6,) bool; T_world_cam_target: (6, 4, 4) requested poses;
    sim_seconds: simulated motion time; wall_seconds: wall time (IK, physics, rendering);
    occupancy: the occupancy map of the reached views (``robot.world``; None only for hand-made records);
    planner_world: which world planned the moves ('perceived' or 'truth')."""

    views: tuple
    arms: tuple
    reached: np.ndarray
    T_world_cam_target: np.ndarray
    sim_seconds: float
    wall_seconds: float
    occupancy: robot.OccupancyMap | None = None
    planner_world: str = "perceived"

    def of_arm(self, arm: str) -> list[int]:
        """Indices of the arm's views (three in the paper's exploration)."""
        return [i for i, a in enumerate(self.arms) if a == arm]

    def images(self, arm: str) -> list[np.ndarray]:
        return [self.views[i].rgb for i in self.of_arm(arm)]

    def masks(self, arm: str) -> list[np.ndarray]:
        return [self.views[i].obj_mask for i in self.of_arm(arm)]


def _empty(arm: str, camera: Camera, T_target: np.ndarray) -> robot.Observation:
    h, w = camera.height, camera.width
    return robot.Observation(arm, np.zeros((h, w, 3), np.uint8), np.zeros((h, w), np.float32),
                             np.zeros((h, w), np.int32), np.zeros((h, w), bool), camera, T_target.copy(),
                             T_target.copy(), np.zeros(6), 0.0, 0)


def explore(task: Task, ts: TaskScene, data: mujoco.MjData, calib: noise.Calibration, camera: Camera, *,
            renderer: SceneRenderer | None = None, checker: motion.CollisionChecker | None = None,
            seed: int = 0, planner_world: str = "perceived",
            map_config: robot.MapConfig = robot.MapConfig(), on_step=None,
            views_per_arm: int = VIEWS_PER_ARM, held_tool: robot.HeldTool | None = None) -> Exploration:
    """Visit the six exploration poses (``data`` is advanced in place; the arms end at views 2 and 5), or
    ``views_per_arm`` poses per arm (``sim.tasks.base.exploration_poses``; the Fig. 5 ablation), two at a
    time (``view_pairs``).

    camera: wrist intrinsics of the captures (``sim.aloha.wrist_camera()``); seed: IK seeds;
    planner_world: 'perceived' (default: the robot's model, the table and the map of the views so far) or
    'truth' (``checker``, the simulator's state); checker: the truth checker, and the motion settings of both
    (default: this scene's own); map_config: the occupancy map's settings; on_step: ``robot.drive``'s
    (called with ``data`` after every control step of the moves); held_tool: the tool a gripper holds from
    the start (``robot.task_held_tool``), self-filtered from the map like the arms.
    """
    t0 = time.perf_counter()
    if planner_world not in robot.PLANNER_WORLDS:
        raise ValueError(f"planner_world must be one of {robot.PLANNER_WORLDS}, got {planner_world!r}")
    if renderer is None or checker is None:  # a one-off call: this scene's own handles
        tools = robot.SceneTools.open(ts)
        renderer = tools.renderer if renderer is None else renderer
        checker = tools.checker if checker is None else checker
    perceived = robot.PerceivedChecker(ts.scene, calib, robot.OccupancyMap.empty(map_config), checker.config,
                                       held=held_tool)
    poses, arms = exploration_poses(views_per_arm)
    nv = len(arms)
    # start IK at the nominal solutions: the believed calibration is close to it, and a far IK branch
    # (forearm rolled by pi) would sweep the arm through the scene
    q_nominal, _ = exploration_joints(views_per_arm)
    q_true = np.zeros((nv, 6))
    ok = np.zeros(nv, bool)
    for arm in sorted(set(arms)):
        idx = [i for i, a in enumerate(arms) if a == arm]
        q_cmd, reach, _, _ = robot.camera_ik(calib, arm, poses[idx], seed=seed, q_init=q_nominal[idx],
                                             local=True)
        q_true[idx] = robot.true_joints(calib, arm, q_cmd)
        ok[idx] = reach
    views: list = [None] * nv
    reached = np.zeros(nv, bool)
    sim_s = 0.0
    for pair in view_pairs(views_per_arm):
        goals = {arms[v]: q_true[v] for v in pair if ok[v]}
        planner = perceived if planner_world == "perceived" else checker
        plans = robot.plan_moves(planner, data, goals) if goals else {}
        go = {a: p.path for a, p in plans.items() if p.valid}
        if go:
            sim_s += robot.drive(task, ts, data, go, on_step=on_step)
        for v in pair:
            if arms[v] in go:
                views[v] = robot.capture(renderer, task, ts, data, calib, arms[v], camera)
                reached[v] = True
            else:
                views[v] = _empty(arms[v], camera, poses[v])
        # the map grows with the pair's captures, each self-filtered at the believed joints it was taken at
        got = [views[v] for v in pair if reached[v]]
        perceived = perceived.add_captures(got, [perceived.planning_qpos(data)] * len(got))
    return Exploration(tuple(views), tuple(arms), reached, poses, sim_s, time.perf_counter() - t0,
                       perceived.occupancy, planner_world)
