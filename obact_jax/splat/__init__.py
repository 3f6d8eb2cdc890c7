"""Differentiable 3D Gaussian Splatting in pure JAX.

    from obact_jax.splat import Gaussians, RenderConfig, render
    g = Gaussians.from_points(points, colors, scales=0.01)
    out = render(g, camera, T_cam_world)            # Render(rgb, depth, alpha, features, num_overflow, ...)
    out = render(g, camera, T_cam_world, config=RenderConfig(tile_capacity=K))   # or tile_capacity=K

Rendering: ``render`` (tile rasteriser) and ``render_dense`` (the tile-free reference) take one
``RenderConfig`` (tile capacity, mode, clipping, background, backend, batching; hashable, so it is a
config field and a jit static argument) plus keyword overrides.  ``RenderConfig.resolved`` is the one
place the CPU-vs-accelerator policy is decided.  A render that dropped Gaussians because a tile was full
reports ``num_overflow`` > 0; callers that collect it warn with ``RenderOverflowWarning``.

Stages (gsplat's split): ``project`` (EWA projection, SH colour) -> ``binning`` (16 px tiles:
``bin_tiles``, a static capacity per tile, or ``RenderConfig(binning="sort")``, pairs sorted by
(tile, depth) with exact per-tile ranges) -> ``composite`` / ``composite_sorted`` (front-to-back
blending behind a backend switch: "jax", "jax_remat", and "pallas", the GPU kernels of ``obact_jax.kernels``).

Fitting (``fit``): ``init_from_rgbd`` (Gaussians lifted from RGB-D views), ``fit_gaussians`` (the
sparse-view fit, ``FitConfig`` -> ``FitResult``), ``render_in_robot_frame``, and the held-out evaluation
``align_heldout_pose`` / ``heldout_psnr``.  Losses and metrics: ``l1``, ``ssim``, ``psnr``.
``save_ply`` / ``load_ply`` use the Inria 3DGS layout.
"""

from obact_jax.splat.composite import available_backends, composite_pixels, composite_tiles_jax, register_backend
from obact_jax.splat.config import RenderConfig, RenderOverflowWarning
from obact_jax.splat.dense import render_dense
from obact_jax.splat.fit import (
    FitConfig, FitResult, HeldoutAlignment, align_heldout_pose, fit_gaussians, heldout_psnr, init_from_rgbd,
    render_in_robot_frame,
)
from obact_jax.splat.gaussians import Gaussians, num_sh_bases, rgb_to_sh0, sh0_to_rgb, validate_gaussians
from obact_jax.splat.losses import l1, psnr, ssim
from obact_jax.splat.ply import load_ply, save_ply
from obact_jax.splat.project import Projected, covariance_3d, project_gaussians, quat_to_rotmat
from obact_jax.splat.rasterize import Render, bin_tiles, render
from obact_jax.splat.sh import eval_sh, sh_basis

__all__ = [
    "Gaussians", "Render", "RenderConfig", "RenderOverflowWarning", "render", "render_dense", "save_ply", "load_ply",
    "fit_gaussians", "FitConfig", "FitResult", "init_from_rgbd", "render_in_robot_frame",
    "align_heldout_pose", "HeldoutAlignment", "heldout_psnr", "l1", "ssim", "psnr",
    "project_gaussians", "Projected", "covariance_3d", "quat_to_rotmat", "eval_sh", "sh_basis",
    "bin_tiles", "composite_pixels", "composite_tiles_jax", "register_backend", "available_backends",
    "num_sh_bases", "rgb_to_sh0", "sh0_to_rgb", "validate_gaussians",
]
