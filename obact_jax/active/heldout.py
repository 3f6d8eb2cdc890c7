"""The reconstruction's held-out PSNR inside ``plan_view`` (issue 6's reconstruction criterion).

It stays in ``active/`` (not ``evaluate/``, beside the other metrics) because ``plan_view`` computes it:
``evaluate`` imports ``active``, and the reverse would make a cycle.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from obact_jax.active.explore import Exploration
from obact_jax.active.images import Window, static_mask
from obact_jax.geometry import Camera, host
from obact_jax.splat.fit import FitResult, align_heldout_pose, heldout_psnr, render_in_robot_frame

if TYPE_CHECKING:
    from obact_jax.active.pipeline import PipelineConfig


@dataclasses.dataclass(frozen=True, eq=False)
class HeldoutMetrics:
    """The fit's PSNR on one held-out capture (host values)."""

    view: int  # index into Exploration.views of the held-out capture (the actor's view nearest the observer's)
    psnr: float  # dB after test-time pose alignment (= psnr_reported with 0 alignment steps); nan: no pixel covered
    psnr_reported: float  # dB at the capture's reported pose; nan: no pixel covered
    T_world_cam_aligned: np.ndarray  # (4, 4) the aligned pose (the reported one when alignment diverged or is off)
    num_overflow: int  # the largest tile overflow of its renders (alignment and both PSNRs; 0 = exact)


@dataclasses.dataclass(frozen=True, eq=False)
class HeldoutWindow:
    """The object window of a held-out capture, as the metrics use it."""

    camera: Camera  # the window's camera (h, w)
    rgb: np.ndarray  # (h, w, 3) uint8
    depth: np.ndarray  # (h, w) metres
    static: np.ndarray  # (h, w) bool: the static-scene pixels (``images.static_mask``)


def heldout_window(obs, config: "PipelineConfig") -> HeldoutWindow:
    """The object window of a held-out capture ``obs`` (robot.Observation) for (w, h) = ``config.window``."""
    win = Window.around_mask(obs.obj_mask, config.window)
    return HeldoutWindow(win.camera(obs.camera), win.cut(obs.rgb), win.cut(obs.depth),
                         win.cut(static_mask(obs, config.mask_arms)))


def heldout_metrics(fit: FitResult, exploration: Exploration, observer_views: list, actor: str,
                    config: "PipelineConfig") -> HeldoutMetrics | None:
    """The reconstruction's held-out PSNR on the actor's exploration view nearest the observer's: a novel
    view whose object side the observer saw at least partly (60 deg from its nearest one).  Pixels: the
    static scene the fit could draw (covered, alpha > 0.5, less the arms' pixels with ``config.mask_arms``),
    inside the object window; the PSNR after ``config.heldout_align_steps`` of test-time pose alignment (the
    Gaussians frozen) and at the reported pose.  observer_views: the observer's exploration indices that saw
    the object.  None when the actor saw the object in none of its views."""
    held = [i for i in exploration.of_arm(actor) if exploration.reached[i] and exploration.views[i].obj_mask.any()]
    if not held:
        return None
    obs_c = np.stack([exploration.views[i].T_world_cam_reported[:3, 3] for i in observer_views])
    near = min(held, key=lambda i: np.min(np.linalg.norm(obs_c - exploration.views[i].T_world_cam_reported[:3, 3],
                                                         axis=1)))
    v = exploration.views[near]
    win = heldout_window(v, config)
    T_rep = host.to_se3(v.T_world_cam_reported)
    T_al = T_rep
    overflow = 0
    if config.heldout_align_steps > 0:
        al = align_heldout_pose(fit, win.camera, win.rgb, win.depth, T_rep, steps=config.heldout_align_steps,
                                render=config.render, mask=win.static)
        T_al, overflow = al.pose, al.num_overflow
        if not np.all(np.isfinite(np.asarray(T_al.wxyz_xyz))):
            T_al = T_rep  # a diverged alignment (nothing drawn to align on): the reported pose, never NaN
    psnr = {}
    for name, T in (("reported", T_rep), ("aligned", T_al)):
        # the PSNR's render is this one (same pose and settings), so its overflow is counted here
        seen = render_in_robot_frame(fit, win.camera, T, render=config.render)
        overflow = max(overflow, int(seen.num_overflow))
        covered = win.static & (np.asarray(seen.alpha) > 0.5)
        psnr[name] = (float(heldout_psnr(fit, win.camera, win.rgb, T, mask=jnp.asarray(covered), render=config.render))
                      if covered.any() else float("nan"))
    return HeldoutMetrics(int(near), psnr["aligned"], psnr["reported"], host.to_matrix(T_al), int(overflow))
