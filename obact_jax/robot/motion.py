"""Moving the arms: collision-checked joint paths for several arms at once, and driving them through the
physics at 50 Hz."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from obact_jax.robot import world
from obact_jax.sim import aloha, motion
# control_step (hold position targets for one 50 Hz step) is not public in sim yet
from obact_jax.sim import control
from obact_jax.sim.tasks.base import Task, TaskScene


def planning_qpos(checker, data: mujoco.MjData) -> np.ndarray:
    """The configuration (nq,) ``checker`` plans from in the physics state ``data``: the believed one
    (encoder readings; ``world.PerceivedChecker.planning_qpos``) or, for the truth checker, ``data.qpos``."""
    return checker.planning_qpos(data) if world.is_perceived(checker) else data.qpos.copy()


def planning_joints(checker, arm: str, q_true: np.ndarray) -> np.ndarray:
    """Physics joints (..., 6) in ``checker``'s joint space (the perceived world's: encoder readings)."""
    return checker.to_planning(arm, q_true) if world.is_perceived(checker) else np.asarray(q_true, np.float64)


def servo_targets(checker, arm: str, path: np.ndarray) -> np.ndarray:
    """A path (T, 6) in ``checker``'s joint space as the physics' joint targets (``drive``'s input)."""
    return checker.to_targets(arm, path) if world.is_perceived(checker) else np.asarray(path, np.float64)


def plan_moves(checker, data: mujoco.MjData, goals: dict) -> dict:
    """Collision-checked joint paths for several arms moving together: {arm: MotionPlan}.

    checker: ``world.PerceivedChecker`` (the robot's model, table and occupancy map, at the believed joints:
    the start is the encoder readings of the joints in ``data``, nothing else of ``data`` is read) or
    ``sim.motion.CollisionChecker`` (simulator truth: ``data.qpos``, for diagnostics).
    goals: {arm: (6,) true joint goal}.  The returned paths are the physics' joint targets (``drive``'s input).
    Each arm's path is checked with the others at their *goals* (the order of arrival is not controlled) and
    at their starts; a plan is valid only if the same path passes both (one planned with the others at their
    starts, else one planned with them at their goals).
    """
    qpos0 = planning_qpos(checker, data)
    goals = {arm: planning_joints(checker, arm, g) for arm, g in goals.items()}
    sc = checker.scene
    plans = {}
    for arm, goal in goals.items():
        q_end = qpos0.copy()
        for other, g in goals.items():
            if other != arm:
                q_end[sc.arm_qpos_adr[other]] = g
        p_start = motion.plan_path(checker, qpos0, arm, goal)
        if len(goals) == 1 or (p_start.valid and motion.path_is_free(checker, q_end, arm, p_start.path)):
            plans[arm] = p_start
            continue
        p_end = motion.plan_path(checker, q_end, arm, goal)
        ok = p_end.valid and motion.path_is_free(checker, qpos0, arm, p_end.path)
        plans[arm] = p_end if ok else dataclasses.replace(p_start, valid=False)
    return {arm: dataclasses.replace(p, path=servo_targets(checker, arm, p.path)) for arm, p in plans.items()}


def drive(task: Task, ts: TaskScene, data: mujoco.MjData, paths: dict, *, max_joint_speed: float = 1.0,
          settle_steps: int = 15, on_step=None) -> float:
    """Move arms along joint paths {arm: (T, 6) true joints} at once through the physics (position
    targets at 50 Hz, retimed so no joint exceeds ``max_joint_speed`` rad/s), then settle.

    Other joints hold their targets.  on_step: called with ``data`` after every control step (e.g. to film
    the motion; it must not change the physics).  Returns the simulated seconds it took.
    """
    sc = ts.scene
    dt = 1.0 / aloha.CONTROL_HZ
    retimed = {}
    for arm, path in paths.items():
        path = np.asarray(path, np.float64)
        dist = np.concatenate([[0.0], np.cumsum(np.max(np.abs(np.diff(path, axis=0)), axis=1))])
        n = max(1, int(math.ceil(dist[-1] / (max_joint_speed * dt))))
        s = np.linspace(0.0, dist[-1], n + 1)[1:]
        retimed[arm] = (np.stack([np.interp(s, dist, path[:, j]) for j in range(6)], 1) if dist[-1] > 0
                        else path[-1:])
    steps = max((len(v) for v in retimed.values()), default=0) + settle_steps
    ctrl = data.ctrl.copy()
    for i in range(steps):
        for arm, tr in retimed.items():
            ctrl[sc.arm_ctrl_adr[arm][:6]] = tr[min(i, len(tr) - 1)]
        control.control_step(sc, data, ctrl)
        if on_step is not None:
            on_step(data)
    return steps * dt
