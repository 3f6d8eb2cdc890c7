"""Ground-truth yardsticks for chosen camera views (simulator truth; for tests, benchmarks and eval records)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from obact_jax.geometry import host
from obact_jax.geometry.camera import Camera, pixel_grid, project, unproject
from obact_jax.geometry.host import pose_error
from obact_jax.sim.tasks.base import Task, TaskState, exploration_poses


def demo_view_error(task: Task, T_world_obj: np.ndarray, T_world_cam: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) from an OpenCV camera pose (4, 4) to the nearer of the two mirror v*_demo views,
    measured in the object frame (T_world_obj (4, 4), the object's true pose)."""
    T_obj_cam = host.inv(np.asarray(T_world_obj, float)) @ np.asarray(T_world_cam, float)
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


def relative_pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """(V - 1, 2) metres and degrees between estimated and true poses of views 1.. relative to view 0
    (T_est, T_true: (V, 4, 4)).  Gauge-free: a common offset of all views (e.g. an arm's base error, which
    no registration among the views can observe) does not count."""
    T_est, T_true = np.asarray(T_est, float), np.asarray(T_true, float)
    return np.array([pose_error(host.inv(T_est[0]) @ T_est[i], host.inv(T_true[0]) @ T_true[i])
                     for i in range(1, len(T_est))]).reshape(-1, 2)


def fit_pose_errors(plan) -> tuple[np.ndarray, np.ndarray]:
    """(reported, fitted): ``relative_pose_errors`` (U - 1, 2) of an ``active.ViewPlan``'s U distinct
    reconstruction views (``plan.reconstruction.views``; a repeated view counts once), from the poses the
    robot reported and from the poses the reconstruction used (``plan.fit.T_world_cam``)."""
    fit_views = plan.reconstruction.views
    first = [fit_views.index(i) for i in dict.fromkeys(fit_views)]
    views = [plan.exploration.views[fit_views[k]] for k in first]
    T_true = np.stack([v.T_world_cam_true for v in views])
    fitted = np.asarray(plan.fit.T_world_cam.as_matrix(), float)[first]
    return (relative_pose_errors(np.stack([v.T_world_cam_reported for v in views]), T_true),
            relative_pose_errors(fitted, T_true))


def observed_surface_mask(depth: np.ndarray, camera: Camera, T_world_cam: np.ndarray, seen_by: list,
                          tol: float = 0.01) -> np.ndarray:
    """(H, W) bool: pixels of a capture whose surface point some other capture saw.

    depth: (H, W) metres (0 = none) of the capture, camera its intrinsics, T_world_cam (4, 4) its true pose;
    seen_by: (depth (h, w), Camera, T_world_cam (4, 4)) of each seeing capture (a window and its cropped
    camera are fine).  A pixel's point (lifted with its depth) counts as seen when it projects inside a
    seeing capture whose depth there agrees within ``tol`` metres (nothing in front of it).  With true poses
    this separates what a sparse-view reconstruction could have learnt from surface none of its views saw."""
    depth = np.asarray(depth, np.float64)
    H, W = depth.shape
    if (camera.height, camera.width) != (H, W):
        raise ValueError(f"depth is {H}x{W} but camera is {camera.height}x{camera.width}")
    p_cam = np.asarray(unproject(camera, pixel_grid(camera), jnp.asarray(depth, jnp.float32)), np.float64)
    p_world = p_cam @ np.asarray(T_world_cam, np.float64)[:3, :3].T + np.asarray(T_world_cam, np.float64)[:3, 3]
    seen = np.zeros((H, W), bool)
    for d_o, cam_o, T_o in seen_by:
        d_o = np.asarray(d_o, np.float64)
        T_o_world = host.inv(np.asarray(T_o, np.float64))
        uv, z, front = (np.asarray(a) for a in project(cam_o, jnp.asarray(
            p_world @ T_o_world[:3, :3].T + T_o_world[:3, 3], jnp.float32), near=1e-3))
        col, row = np.floor(uv[..., 0]).astype(np.int64), np.floor(uv[..., 1]).astype(np.int64)
        inside = front & (col >= 0) & (col < d_o.shape[1]) & (row >= 0) & (row < d_o.shape[0])
        d_there = np.zeros(z.shape)
        d_there[inside] = d_o[row[inside], col[inside]]
        seen |= inside & (d_there > 0) & (np.abs(d_there - z) < tol)
    return seen & (depth > 0)
