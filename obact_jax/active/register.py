"""Registration of candidate renders to the demonstration: a metric jump towards v*_demo (beyond the paper).

The candidate grid is coarse (30 deg of azimuth, 12 deg of elevation, 10 cm of radius), so the best-
scoring candidate was 4-8 cm / 6-21 deg from v*_demo on unoccluded Pick Mug.  A 3DGS render carries depth as well
as colour, and the demonstration is an RGB-D capture, so the matches that scored a candidate also fix
the rigid motion between the two views: lift them with each view's depth, Procrustes in RANSAC
(``vision.relative_object_pose``) gives ``Delta`` with ``p_cand = Delta @ p_demo`` for object points,
and the camera that sees the object as the demonstration did is

    T_recon_view = T_recon_cand @ Delta.

It is the same estimate trajectory transfer makes between the demo and the test image (§III-D),
applied to a virtual view.  ``plan_view`` keeps a registered view only where it is feasible and
match-scores at least as well as the best candidate, so the step cannot lower the initial score.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from obact_jax.geometry import SE3, Camera, pose_error
from obact_jax import splat
from obact_jax.splat import Gaussians, RenderConfig
from obact_jax.vision import Matcher, relative_object_pose


@dataclasses.dataclass(frozen=True)
class Registration:
    """Host arrays for K registered candidates.

    T_recon_cam: (K, 4, 4) registered views in the reconstruction frame (the candidate's own pose where
    not valid); valid: (K,) bool (enough inliers and a jump within the limits); num_matches,
    num_inliers: (K,) int; rmse_m: (K,) inlier residual; jump_m / jump_deg: (K,) distance from the
    candidate; num_overflow: int, the largest tile overflow of the K renders (0 = exact).
    """

    T_recon_cam: np.ndarray
    valid: np.ndarray
    num_matches: np.ndarray
    num_inliers: np.ndarray
    rmse_m: np.ndarray
    jump_m: np.ndarray
    jump_deg: np.ndarray
    num_overflow: int


def register_to_demo(key, gaussians: Gaussians, camera: Camera, T_recon_cand: np.ndarray, demo_rgb, demo_depth,
                     demo_mask, demo_camera: Camera, matcher: Matcher, *, obj_channel: int = 0,
                     inlier_threshold: float = 0.008, min_inliers: int = 8, max_jump_m: float = 0.25,
                     max_jump_deg: float = 90.0, render: RenderConfig = RenderConfig()) -> Registration:
    """Register K candidate views to the demonstration through their 3DGS renders.

    gaussians: the reconstruction (object label in ``features[:, obj_channel]``); camera: the render
    camera (H x W); T_recon_cand: (K, 4, 4) candidate camera poses (reconstruction frame, OpenCV);
    demo_rgb: (H', W', 3) float in [0, 1]; demo_depth: (H', W') metres (0 = none); demo_mask: (H', W')
    bool; demo_camera: its camera.  A render's depth counts only where its opacity exceeds 0.5.
    Jumps larger than ``max_jump_m`` / ``max_jump_deg`` are treated as failed registrations (the
    matches then came from a symmetric or repeated part).  render: the render settings.  Returns Registration.
    """
    if not isinstance(render, RenderConfig):
        raise ValueError(f"render must be a RenderConfig, got {type(render).__name__}")
    T_recon_cand = np.asarray(T_recon_cand, np.float64)
    if T_recon_cand.ndim != 3 or T_recon_cand.shape[1:] != (4, 4):
        raise ValueError(f"T_recon_cand must have shape (K, 4, 4), got {T_recon_cand.shape}")
    demo_depth = np.asarray(demo_depth, np.float32)
    if demo_depth.shape != (demo_camera.height, demo_camera.width):
        raise ValueError(f"demo_depth must have shape {(demo_camera.height, demo_camera.width)}, got {demo_depth.shape}")
    k = len(T_recon_cand)
    out = dict(T=T_recon_cand.copy(), valid=np.zeros(k, bool), nm=np.zeros(k, np.int64), ni=np.zeros(k, np.int64),
               rmse=np.full(k, np.nan), jm=np.zeros(k), jd=np.zeros(k), overflow=0)
    demo_rgb = np.asarray(demo_rgb, np.float32)
    demo_mask = np.asarray(demo_mask, bool)
    for i in range(k):
        T_cam_recon = SE3.from_matrix(np.linalg.inv(T_recon_cand[i]).astype(np.float32))
        r = splat.render(gaussians, camera, T_cam_recon, config=render)
        out["overflow"] = max(out["overflow"], int(r.num_overflow))
        rgb = np.clip(np.asarray(r.rgb), 0.0, 1.0)
        alpha = np.asarray(r.alpha)
        mask = np.asarray(r.features[..., obj_channel]) > 0.5
        depth = np.where(alpha > 0.5, np.asarray(r.depth), 0.0).astype(np.float32)
        if mask.sum() < 4:
            continue
        m = matcher(demo_rgb, rgb, demo_mask, mask)
        out["nm"][i] = int(np.sum(np.asarray(m.valid)))
        rel = relative_object_pose(jax.random.fold_in(key, i), m, demo_depth, depth, demo_camera, camera,
                                   inlier_threshold=inlier_threshold, min_inliers=min_inliers)
        out["ni"][i] = int(rel.num_inliers)
        if not bool(rel.valid):
            continue
        T_new = T_recon_cand[i] @ np.asarray(rel.delta_T_cam_obj.as_matrix(), np.float64)
        jm, jd = pose_error(T_recon_cand[i], T_new)
        out["jm"][i], out["jd"][i], out["rmse"][i] = jm, jd, float(rel.rmse)
        if jm <= max_jump_m and jd <= max_jump_deg and np.isfinite(T_new).all():
            out["T"][i], out["valid"][i] = T_new, True
    return Registration(out["T"], out["valid"], out["nm"], out["ni"], out["rmse"], out["jm"], out["jd"],
                        out["overflow"])


__all__ = ["Registration", "register_to_demo"]
