"""Differentiable 3D Gaussian Splatting in pure JAX.

    from obact_jax.splat import Gaussians, render
    g = Gaussians.from_points(points, colors, scales=0.01)
    out = render(g, camera, T_cam_world)            # Render(rgb, depth, alpha, features, num_overflow, ...)

Stages (gsplat's split): ``project`` (EWA projection, SH colour) -> ``rasterize.bin_tiles``
(16 px tiles, static capacity) -> ``composite`` (front-to-back blending behind a backend switch).
``render_dense`` is the tile-free reference.  ``save_ply`` / ``load_ply`` use the Inria 3DGS layout.
"""

from obact_jax.splat.composite import available_backends, composite_pixels, composite_tiles_jax, register_backend
from obact_jax.splat.dense import render_dense
from obact_jax.splat.gaussians import Gaussians, num_sh_bases, rgb_to_sh0, sh0_to_rgb, validate_gaussians
from obact_jax.splat.ply import load_ply, save_ply
from obact_jax.splat.project import Projected, covariance_3d, project_gaussians, quat_to_rotmat
from obact_jax.splat.rasterize import Render, bin_tiles, render
from obact_jax.splat.sh import eval_sh, sh_basis

__all__ = [
    "Gaussians", "Render", "render", "render_dense", "save_ply", "load_ply",
    "project_gaussians", "Projected", "covariance_3d", "quat_to_rotmat", "eval_sh", "sh_basis",
    "bin_tiles", "composite_pixels", "composite_tiles_jax", "register_backend", "available_backends",
    "num_sh_bases", "rgb_to_sh0", "sh0_to_rgb", "validate_gaussians",
]
