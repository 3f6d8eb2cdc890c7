"""Ground-truth yardsticks for chosen camera views (simulator truth; for tests, benchmarks and eval records)."""

from __future__ import annotations

import numpy as np

from obact_jax.sim.tasks import _common as C
from obact_jax.sim.tasks.base import Task, TaskState, exploration_poses


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) between two (..., 4, 4) poses; the max over a batch."""
    T_a, T_b = np.asarray(T_a, float).reshape(-1, 4, 4), np.asarray(T_b, float).reshape(-1, 4, 4)
    dt = np.linalg.norm(T_a[:, :3, 3] - T_b[:, :3, 3], axis=-1)
    R = np.einsum("nji,njk->nik", T_a[:, :3, :3], T_b[:, :3, :3])
    # atan2(sin, cos) keeps precision near identity (arccos of the trace does not)
    cos = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    sin = 0.5 * np.linalg.norm(w, axis=-1)
    return float(dt.max()), float(np.degrees(np.arctan2(sin, cos)).max())


def demo_view_error(task: Task, T_world_obj: np.ndarray, T_world_cam: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) from an OpenCV camera pose (4, 4) to the nearer of the two mirror v*_demo views,
    measured in the object frame (T_world_obj (4, 4), the object's true pose)."""
    T_obj_cam = C.inv(np.asarray(T_world_obj, float)) @ np.asarray(T_world_cam, float)
    errs = [pose_error(T_obj_cam, task.demo_view(mirror)) for mirror in (False, True)]
    return min(errs, key=lambda e: e[0] + e[1] / 200.0)  # 1 cm ~ 2 deg


def nearer_arm(task: Task, state: TaskState) -> str:
    """The arm whose three exploration cameras are nearer (mean distance of the camera centres) to the
    state's v*_demo camera centre: the arm role assignment should pick as observer."""
    poses, arms = exploration_poses()
    eye = (state.T_world_obj @ task.demo_view(state.demo_mirror))[:3, 3]
    d = {a: float(np.mean([np.linalg.norm(poses[i][:3, 3] - eye) for i in range(6) if arms[i] == a]))
         for a in dict.fromkeys(arms)}
    return min(d, key=d.get)
