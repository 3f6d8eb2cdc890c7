"""Ground-truth yardsticks for chosen camera views (simulator truth; for tests, benchmarks and eval records)."""

from __future__ import annotations

import math

import numpy as np

from obact_jax.sim.tasks import _common as C
from obact_jax.sim.tasks.base import Task, TaskState, exploration_poses


def demo_view_error(task: Task, T_world_obj: np.ndarray, T_world_cam: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) from an OpenCV camera pose (4, 4) to the nearer of the two mirror v*_demo views,
    measured in the object frame (T_world_obj (4, 4), the object's true pose)."""
    T_obj_cam = C.inv(np.asarray(T_world_obj, float)) @ np.asarray(T_world_cam, float)
    best = (math.inf, math.inf)
    for mirror in (False, True):
        D = task.demo_view(mirror)
        dt = float(np.linalg.norm(T_obj_cam[:3, 3] - D[:3, 3]))
        c = np.clip((np.trace(D[:3, :3].T @ T_obj_cam[:3, :3]) - 1) / 2, -1, 1)
        dr = math.degrees(math.acos(c))
        if dt + dr / 200.0 < best[0] + best[1] / 200.0:  # 1 cm ~ 2 deg
            best = (dt, dr)
    return best


def nearer_arm(task: Task, state: TaskState) -> str:
    """The arm whose three exploration cameras are nearer (mean distance of the camera centres) to the
    state's v*_demo camera centre: the arm role assignment should pick as observer."""
    poses, arms = exploration_poses()
    eye = (state.T_world_obj @ task.demo_view(state.demo_mirror))[:3, 3]
    d = {a: float(np.mean([np.linalg.norm(poses[i][:3, 3] - eye) for i in range(6) if arms[i] == a]))
         for a in dict.fromkeys(arms)}
    return min(d, key=d.get)
