"""Dense reference renderer: every Gaussian against every pixel, same maths, no tiles.

Slow and obviously correct: it shares projection (``project.py``) and the per-pixel compositing rule
(``composite.composite_pixels``) with the tile renderer, but skips binning entirely, so a tile
renderer that drops or misorders a Gaussian disagrees with it.  Pixels are processed in chunks
(each rematerialised in the backward pass) so memory is chunk x N, not H x W x N.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from obact_jax.geometry.camera import Camera
from obact_jax.geometry.se3 import SE3
from obact_jax.splat.composite import composite_pixels
from obact_jax.splat.gaussians import Gaussians
from obact_jax.splat.project import project_gaussians
from obact_jax.splat.config import RenderConfig
from obact_jax.splat.rasterize import (
    Render, _Static, background_array, depth_order, finish_render, map_poses, payload_of, settings, sh_degree_of,
    validate_inputs,
)

Array = jax.Array


@partial(jax.jit, static_argnames=("static", "pixel_chunk"))
def _render_dense(gaussians, camera, T_cam_world, background, static: _Static, pixel_chunk: int):
    w, h = camera.width, camera.height
    cfg = static.config
    proj = project_gaussians(
        gaussians, camera, T_cam_world, sh_degree=static.sh_degree, near=cfg.near, far=cfg.far,
        eps2d=cfg.eps2d, antialiased=cfg.antialiased,
    )
    order = depth_order(proj)
    means2d, conics, opac = proj.means2d[order], proj.conics[order], proj.opacities[order]
    payload = payload_of(gaussians, proj)[order]
    dtype = means2d.dtype
    n_pix = w * h
    n_chunks = -(-n_pix // pixel_chunk)
    idx = jnp.arange(n_chunks * pixel_chunk)
    px = (idx % w).astype(dtype) + 0.5
    py = (idx // w).astype(dtype) + 0.5

    @jax.checkpoint
    def chunk(args):
        cx, cy = args
        return composite_pixels(cx, cy, means2d, conics, opac, payload)

    out, trans = jax.lax.map(chunk, (px.reshape(n_chunks, -1), py.reshape(n_chunks, -1)))
    out = out.reshape(-1, out.shape[-1])[:n_pix].reshape(h, w, -1)
    trans = trans.reshape(-1)[:n_pix].reshape(h, w)
    return finish_render(out, trans, background, 0, jnp.sum(proj.valid))


def render_dense(
    gaussians: Gaussians,
    camera: Camera,
    T_cam_world: SE3,
    *,
    config: RenderConfig | None = None,
    sh_degree: int | None = None,
    pixel_chunk: int = 1024,
    **overrides,
) -> Render:
    """Same arguments and result as :func:`obact_jax.splat.render`, without tiles: of the RenderConfig
    only mode, near, far, eps2d, background and pose_batching act; ``num_overflow`` is always 0.

    pixel_chunk: pixels composited together (memory ~ pixel_chunk x N).
    """
    cfg, background = settings(config, overrides, "render_dense")
    validate_inputs(gaussians, camera, T_cam_world)
    background = background_array(background, gaussians.means.dtype)
    if isinstance(pixel_chunk, bool) or not isinstance(pixel_chunk, int) or pixel_chunk < 1:
        raise ValueError(f"pixel_chunk must be a positive int, got {pixel_chunk!r}")
    # only the projection settings are static here: tile settings must not recompile the reference
    static = _Static.of(RenderConfig(mode=cfg.mode, near=cfg.near, far=cfg.far, eps2d=cfg.eps2d),
                        sh_degree_of(gaussians, sh_degree))
    chunk = min(pixel_chunk, camera.width * camera.height)
    return map_poses(lambda T: _render_dense(gaussians, camera, T, background, static, chunk), T_cam_world,
                     cfg.pose_batching)
