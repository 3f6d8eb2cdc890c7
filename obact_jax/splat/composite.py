"""Stage 3: front-to-back alpha compositing, and the backend switch for the tile compositor.

The per-pixel rule is gsplat's (and 3DGS's), written with masks so shapes stay fixed:

    alpha_i = min(0.99, o_i exp(-1/2 d_i^T Q_i d_i))      (Q = conic, d = pixel - mean)
    alpha_i = 0 if alpha_i < 1/255 (skipped)
    T_i     = prod_{j<i} (1 - alpha_j)
    keep_i  = T_i (1 - alpha_i) > 1e-4                    (compositing stops before the Gaussian that
                                                            would push T below 1e-4)
    out     = sum_i keep_i alpha_i T_i payload_i,   T_final = prod_i (1 - keep_i alpha_i)

``T`` is accumulated as ``exp(cumsum(log1p(-alpha)))`` (alpha <= 0.99 keeps the log finite).

A tile backend has the signature of :func:`composite_tiles_jax`; register others (e.g. a Pallas
kernel from ``kernels/``) with :func:`register_backend` and select them with ``RenderConfig(backend=...)``.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from obact_jax.splat.project import ALPHA_THRESHOLD

Array = jax.Array

MAX_ALPHA = 0.99
T_MIN = 1e-4


def composite_pixels(px: Array, py: Array, means2d: Array, conics: Array, opacities: Array, payload: Array):
    """Composite M depth-sorted (front first) Gaussians at P pixels.

    px, py: (P,) pixel-centre coordinates; means2d: (M, 2); conics: (M, 3); opacities: (M,);
    payload: (M, C) values to blend (colour, depth, features).
    Returns (out (P, C), transmittance (P,)); ``1 - transmittance`` is the accumulated alpha.
    """
    dx = px[:, None] - means2d[None, :, 0]  # (P, M)
    dy = py[:, None] - means2d[None, :, 1]
    power = -0.5 * (conics[None, :, 0] * dx * dx + conics[None, :, 2] * dy * dy) - conics[None, :, 1] * dx * dy
    # power > 0 only for a non-positive-definite conic: skipped, like gsplat.
    alpha = jnp.minimum(MAX_ALPHA, opacities[None, :] * jnp.exp(jnp.minimum(power, 0.0)))
    alpha = jnp.where((power <= 0.0) & (alpha >= ALPHA_THRESHOLD), alpha, 0.0)
    log1m = jnp.log1p(-alpha)
    cum = jnp.cumsum(log1m, axis=1)  # log of T after each Gaussian
    keep = cum > jnp.log(T_MIN)
    trans_before = jnp.exp(cum - log1m)
    weights = jnp.where(keep, alpha * trans_before, 0.0)
    out = weights @ payload
    trans = jnp.exp(jnp.sum(jnp.where(keep, log1m, 0.0), axis=1))
    return out, trans


def composite_chunks(px, py, nonempty, means2d, conics, opacities, payload):
    """Composite one tile's Gaussians chunk by chunk, skipping chunks once nothing can change.

    px, py: (P,) pixel centres; per chunk c of S Gaussians (front to back, chunks in order):
    nonempty (n_chunks,) bool, means2d (n_chunks, S, 2), conics (n_chunks, S, 3),
    opacities (n_chunks, S) (0 in empty slots), payload (n_chunks, S, C).
    Same result as :func:`composite_pixels` on the concatenated chunks; a chunk is skipped
    (``lax.cond``) when it is empty or every pixel has terminated, which is gsplat's early exit.
    Under ``vmap`` the cond becomes a select (no skipping, same values).
    The per-chunk data are scan inputs (not closed-over arrays), so the backward pass writes
    per-chunk cotangents instead of accumulating a full-size one at every step.
    Returns (out (P, C), transmittance (P,)).
    """
    n_pix = px.shape[0]
    dtype = means2d.dtype
    log_tmin = jnp.log(jnp.asarray(T_MIN, dtype))

    def work(carry, xs):
        acc, cum_all, log_kept = carry
        _, m, co, op, pl = xs
        dx = px[:, None] - m[None, :, 0]
        dy = py[:, None] - m[None, :, 1]
        power = -0.5 * (co[None, :, 0] * dx * dx + co[None, :, 2] * dy * dy) - co[None, :, 1] * dx * dy
        alpha = jnp.minimum(MAX_ALPHA, op[None, :] * jnp.exp(jnp.minimum(power, 0.0)))
        alpha = jnp.where((power <= 0.0) & (alpha >= ALPHA_THRESHOLD), alpha, 0.0)
        log1m = jnp.log1p(-alpha)
        cum = cum_all[:, None] + jnp.cumsum(log1m, axis=1)
        keep = cum > log_tmin
        weights = jnp.where(keep, alpha * jnp.exp(cum - log1m), 0.0)
        return (acc + weights @ pl, cum[:, -1], log_kept + jnp.sum(jnp.where(keep, log1m, 0.0), axis=1))

    # Rematerialise each chunk in the backward pass: the residuals of a skipped chunk would otherwise
    # be materialised (as zeros) for every chunk, P x S arrays each.
    work_remat = jax.checkpoint(work)

    def body(carry, xs):
        active = xs[0] & jnp.any(carry[1] > log_tmin)
        return jax.lax.cond(active, work_remat, lambda c, _: c, carry, xs), None

    init = (jnp.zeros((n_pix, payload.shape[-1]), dtype), jnp.zeros((n_pix,), dtype), jnp.zeros((n_pix,), dtype))
    (acc, _, log_kept), _ = jax.lax.scan(body, init, (nonempty, means2d, conics, opacities, payload))
    return acc, jnp.exp(log_kept)


def composite_tiles_jax(
    tile_ids: Array,
    means2d: Array,
    conics: Array,
    opacities: Array,
    payload: Array,
    *,
    width: int,
    height: int,
    tile_size: int,
    tile_batch: int,
    chunk: int | None = None,
):
    """Pure-JAX tile compositor (the reference backend).

    tile_ids: (n_tiles, K) int32, per tile the Gaussians to blend in front-to-back order, indices into
      the arrays below; the value M marks an empty slot (only after the filled ones). Tiles are
      row-major over (ceil(H / tile_size), ceil(W / tile_size)).
    means2d: (M, 2); conics: (M, 3); opacities: (M,); payload: (M, C).
    tile_batch: tiles vectorised together; chunk: Gaussians per early-exit step (None: all K in one step).
    ``render`` passes both from ``RenderConfig.resolved()``.
    Returns (image (H, W, C), transmittance (H, W)).

    Each tile is rematerialised in the backward pass (``jax.checkpoint``), so memory holds one
    batch of ``tile_batch`` tiles x K x tile_size^2 at a time, never N x H x W.
    """
    n_ty = -(-height // tile_size)
    n_tx = -(-width // tile_size)
    n_tiles, k = tile_ids.shape
    c = payload.shape[1]
    m_rows = means2d.shape[0]
    dtype = means2d.dtype
    # One empty row at index M: zero opacity, so empty slots contribute nothing.
    means2d = jnp.concatenate([means2d, jnp.zeros((1, 2), dtype)])
    conics = jnp.concatenate([conics, jnp.zeros((1, 3), dtype)])
    opacities = jnp.concatenate([opacities, jnp.zeros((1,), dtype)])
    payload = jnp.concatenate([payload, jnp.zeros((1, c), dtype)])
    chunk = max(1, min(k if chunk is None else chunk, k))
    n_chunks = -(-k // chunk)
    tile_ids = jnp.pad(tile_ids, ((0, 0), (0, n_chunks * chunk - k)), constant_values=m_rows)
    tile_ids = tile_ids.reshape(n_tiles, n_chunks, chunk)

    # Gather every tile's Gaussians once (n_tiles x K rows); the tile loop then reads only its own
    # rows, and the backward pass scatters into the full arrays once, not once per tile or chunk.
    per_tile = (
        tile_ids[:, :, 0] < m_rows,
        means2d[tile_ids], conics[tile_ids], opacities[tile_ids], payload[tile_ids],
    )
    local = jnp.arange(tile_size * tile_size)
    lx = (local % tile_size).astype(dtype) + 0.5
    ly = (local // tile_size).astype(dtype) + 0.5
    tiles = jnp.arange(n_tiles)
    origins = jnp.stack([(tiles % n_tx) * tile_size, (tiles // n_tx) * tile_size], -1).astype(dtype)

    @jax.checkpoint
    def one_tile(args):
        origin, data = args
        return composite_chunks(origin[0] + lx, origin[1] + ly, *data)

    if tile_batch == 1:  # plain map: no vmap, so lax.cond inside really skips
        out, trans = jax.lax.map(one_tile, (origins, per_tile))
    else:
        out, trans = jax.lax.map(one_tile, (origins, per_tile), batch_size=tile_batch)
    out = out.reshape(n_ty, n_tx, tile_size, tile_size, c).transpose(0, 2, 1, 3, 4)
    out = out.reshape(n_ty * tile_size, n_tx * tile_size, c)[:height, :width]
    trans = trans.reshape(n_ty, n_tx, tile_size, tile_size).transpose(0, 2, 1, 3)
    trans = trans.reshape(n_ty * tile_size, n_tx * tile_size)[:height, :width]
    return out, trans


_BACKENDS: dict[str, Callable] = {"jax": composite_tiles_jax}


def register_backend(name: str, fn: Callable) -> None:
    """Make ``render(..., backend=name)`` use ``fn`` (same signature as :func:`composite_tiles_jax`)."""
    if not callable(fn):
        raise ValueError(f"backend {name!r} must be callable")
    _BACKENDS[name] = fn


def get_backend(name: str) -> Callable:
    if name not in _BACKENDS:
        raise ValueError(f"backend must be one of {sorted(_BACKENDS)}, got {name!r}")
    return _BACKENDS[name]


def available_backends() -> list[str]:
    return sorted(_BACKENDS)
