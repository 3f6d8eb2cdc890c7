"""Stage 3: front-to-back alpha compositing, and the backend switch for the tile compositor.

The per-pixel rule is gsplat's (and 3DGS's), written with masks so shapes stay fixed:

    alpha_i = min(0.99, o_i exp(-1/2 d_i^T Q_i d_i))      (Q = conic, d = pixel - mean)
    alpha_i = 0 if alpha_i < 1/255 (skipped)
    T_i     = prod_{j<i} (1 - alpha_j)
    keep_i  = T_i (1 - alpha_i) > 1e-4                    (compositing stops before the Gaussian that
                                                            would push T below 1e-4)
    out     = sum_i keep_i alpha_i T_i payload_i,   T_final = prod_i (1 - keep_i alpha_i)

``T`` is accumulated as ``exp(cumsum(log1p(-alpha)))`` (alpha <= 0.99 keeps the log finite).

Backends here: "jax" (default; :func:`composite_tile` per tile, a hand-written backward) and
"jax_remat" (autodiff through :func:`composite_chunks`, rematerialised; the reference it is tested against).
A tile backend has the signature of :func:`composite_tiles_jax`; register others (e.g. a Pallas
kernel from ``kernels/``) with :func:`register_backend` and select them with ``RenderConfig(backend=...)``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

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


def _tri(s: int, dtype, strict: bool, upper: bool) -> Array:
    """(s, s) 0/1 matrix whose product with a (P, s) array is a cumulative sum along its rows:
    upper: forward (inclusive, or exclusive when strict); lower: the sum of the later entries."""
    i = jnp.arange(s)
    m = (i[:, None] < i[None, :]) if strict else (i[:, None] <= i[None, :])
    return (m if upper else m.T).astype(dtype)


def _chunk_alpha(px, py, m, co, op):
    """Per pixel x Gaussian of one chunk: offsets, exp(power), unclipped and final alpha, and where the
    gradient reaches the raw alpha (not skipped, not clipped at MAX_ALPHA)."""
    dx = px[:, None] - m[None, :, 0]
    dy = py[:, None] - m[None, :, 1]
    power = -0.5 * (co[None, :, 0] * dx * dx + co[None, :, 2] * dy * dy) - co[None, :, 1] * dx * dy
    e = jnp.exp(jnp.minimum(power, 0.0))
    raw = op[None, :] * e
    alpha = jnp.minimum(MAX_ALPHA, raw)
    drawn = (power <= 0.0) & (alpha >= ALPHA_THRESHOLD)
    return dx, dy, e, raw, jnp.where(drawn, alpha, 0.0), drawn & (raw < MAX_ALPHA)


def _chunk_weights(alpha, start, log_tmin):
    """Blend weights of one chunk given log T before it (start, (P,)): (log1m, inclusive log T, keep, T before, w)."""
    s = alpha.shape[1]
    log1m = jnp.log1p(-alpha)
    # the cumulative sum as a triangular matmul: one GEMM instead of XLA's log-depth scan of slices on CPU
    excl = start[:, None] + log1m @ _tri(s, alpha.dtype, strict=True, upper=True)
    incl = excl + log1m
    keep = incl > log_tmin
    t_before = jnp.exp(excl)
    return log1m, incl, keep, t_before, jnp.where(keep, alpha * t_before, 0.0)


def alpha_grads(g_alpha, through, raw, e, dx, dy, co):
    """From d loss / d alpha (P, S) of one chunk to the per-Gaussian gradients summed over its P pixels:
    (means2d (S, 2), conics (S, 3), opacities (S,)).  through, raw, e, dx, dy: :func:`_chunk_alpha`'s;
    co: (S, 3) conics."""
    g_raw = jnp.where(through, g_alpha, 0.0)
    g_pow = g_raw * raw
    g_op = jnp.sum(g_raw * e, axis=0)
    g_co = jnp.stack([-0.5 * jnp.sum(g_pow * dx * dx, 0), -jnp.sum(g_pow * dx * dy, 0),
                      -0.5 * jnp.sum(g_pow * dy * dy, 0)], -1)
    u = jnp.sum(g_pow * dx, 0)
    v = jnp.sum(g_pow * dy, 0)
    # d power / d mean = (a dx + b dy, b dx + c dy)
    g_m = jnp.stack([co[:, 0] * u + co[:, 1] * v, co[:, 1] * u + co[:, 2] * v], -1)
    return g_m, g_co, g_op


def _tile_forward(px, py, nonempty, means2d, conics, opacities, payload):
    """composite_chunks' result plus log T at the start of every chunk ((n_chunks, P), the backward's residual)."""
    n_pix, dtype = px.shape[0], means2d.dtype
    log_tmin = jnp.log(jnp.asarray(T_MIN, dtype))

    def work(carry, xs):
        acc, start, log_kept = carry
        _, m, co, op, pl = xs
        alpha = _chunk_alpha(px, py, m, co, op)[4]
        log1m, incl, keep, _, w = _chunk_weights(alpha, start, log_tmin)
        return acc + w @ pl, incl[:, -1], log_kept + jnp.sum(jnp.where(keep, log1m, 0.0), axis=1)

    def body(carry, xs):
        active = xs[0] & jnp.any(carry[1] > log_tmin)
        return jax.lax.cond(active, work, lambda c, _: c, carry, xs), carry[1]

    init = (jnp.zeros((n_pix, payload.shape[-1]), dtype), jnp.zeros((n_pix,), dtype), jnp.zeros((n_pix,), dtype))
    (acc, _, log_kept), starts = jax.lax.scan(body, init, (nonempty, means2d, conics, opacities, payload))
    return acc, jnp.exp(log_kept), starts


@jax.custom_vjp
def composite_tile(px, py, nonempty, means2d, conics, opacities, payload):
    """:func:`composite_chunks` with a hand-written backward pass (same arguments and result).

    The forward keeps only log T at the start of each chunk; the backward walks the chunks back to
    front (3DGS / gsplat's order), recomputes each active chunk's alphas once, and carries the sum of
    the later Gaussians' contributions, so no chunk is rematerialised twice and skipped chunks cost nothing
    in either direction.  Matches ``jax.grad`` of :func:`composite_chunks` to float rounding.
    """
    acc, trans, _ = _tile_forward(px, py, nonempty, means2d, conics, opacities, payload)
    return acc, trans


def _composite_tile_fwd(px, py, nonempty, means2d, conics, opacities, payload):
    acc, trans, starts = _tile_forward(px, py, nonempty, means2d, conics, opacities, payload)
    return (acc, trans), (px, py, nonempty, means2d, conics, opacities, payload, starts, trans)


def _composite_tile_bwd(res, cts):
    px, py, nonempty, means2d, conics, opacities, payload, starts, trans = res
    g_acc, g_trans = cts
    dtype = means2d.dtype
    log_tmin = jnp.log(jnp.asarray(T_MIN, dtype))
    g_final = g_trans * trans  # d loss / d log T_final; every kept Gaussian's log(1 - alpha) adds to it
    s = means2d.shape[1]
    later = _tri(s, dtype, strict=True, upper=False)

    def work(suffix, xs):
        _, start, m, co, op, pl = xs
        dx, dy, e, raw, alpha, through = _chunk_alpha(px, py, m, co, op)
        _, _, keep, t_before, w = _chunk_weights(alpha, start, log_tmin)
        gp = g_acc @ pl.T  # (P, S): d loss / d (w_i) per pixel
        wgp = w * gp
        # sum over Gaussians behind i (later in this chunk, then the later chunks' carried sum)
        behind = suffix[:, None] + wgp @ later
        g_alpha = jnp.where(keep, t_before * gp - (behind + g_final[:, None]) / (1.0 - alpha), 0.0)
        g_m, g_co, g_op = alpha_grads(g_alpha, through, raw, e, dx, dy, co)
        return suffix + jnp.sum(wgp, axis=1), (g_m, g_co, g_op, w.T @ g_acc)

    def skip(suffix, xs):
        _, _, m, co, op, pl = xs
        return suffix, (jnp.zeros_like(m), jnp.zeros_like(co), jnp.zeros_like(op), jnp.zeros_like(pl))

    def body(suffix, xs):
        active = xs[0] & jnp.any(xs[1] > log_tmin)
        return jax.lax.cond(active, work, skip, suffix, xs)

    _, (g_m, g_co, g_op, g_pl) = jax.lax.scan(
        body, jnp.zeros_like(px), (nonempty, starts, means2d, conics, opacities, payload), reverse=True)
    return None, None, None, g_m, g_co, g_op, g_pl


composite_tile.defvjp(_composite_tile_fwd, _composite_tile_bwd)


def _composite_tiles(
    per_tile_fn: Callable,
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
    """The tile loop shared by the pure-JAX backends; ``per_tile_fn(px, py, nonempty, means2d, conics,
    opacities, payload)`` composites one tile (:func:`composite_tile` or a rematerialised
    :func:`composite_chunks`).

    Arguments and result: :func:`composite_tiles_jax`.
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

    def one_tile(args):
        origin, data = args
        return per_tile_fn(origin[0] + lx, origin[1] + ly, *data)

    if tile_batch == 1:  # plain map: no vmap, so lax.cond inside really skips
        out, trans = jax.lax.map(one_tile, (origins, per_tile))
    else:
        out, trans = jax.lax.map(one_tile, (origins, per_tile), batch_size=tile_batch)
    out = out.reshape(n_ty, n_tx, tile_size, tile_size, c).transpose(0, 2, 1, 3, 4)
    out = out.reshape(n_ty * tile_size, n_tx * tile_size, c)[:height, :width]
    trans = trans.reshape(n_ty, n_tx, tile_size, tile_size).transpose(0, 2, 1, 3)
    trans = trans.reshape(n_ty * tile_size, n_tx * tile_size)[:height, :width]
    return out, trans


def composite_tiles_jax(tile_ids: Array, means2d: Array, conics: Array, opacities: Array, payload: Array, *,
                        width: int, height: int, tile_size: int, tile_batch: int, chunk: int | None = None):
    """Pure-JAX tile compositor (the default backend, "jax").

    tile_ids: (n_tiles, K) int32, per tile the Gaussians to blend in front-to-back order, indices into
      the arrays below; the value M marks an empty slot (only after the filled ones). Tiles are
      row-major over (ceil(H / tile_size), ceil(W / tile_size)).
    means2d: (M, 2); conics: (M, 3); opacities: (M,); payload: (M, C).
    tile_batch: tiles vectorised together; chunk: Gaussians per early-exit step (None: all K in one step).
    ``render`` passes both from ``RenderConfig.resolved()``.
    Returns (image (H, W, C), transmittance (H, W)).

    Each tile goes through :func:`composite_tile` (hand-written backward): the backward pass keeps
    log T per chunk and pixel (n_tiles x n_chunks x tile_size^2), never N x H x W.
    """
    return _composite_tiles(composite_tile, tile_ids, means2d, conics, opacities, payload, width=width,
                            height=height, tile_size=tile_size, tile_batch=tile_batch, chunk=chunk)


def composite_tiles_remat(tile_ids: Array, means2d: Array, conics: Array, opacities: Array, payload: Array, *,
                          width: int, height: int, tile_size: int, tile_batch: int, chunk: int | None = None):
    """The earlier pure-JAX backend ("jax_remat"): same arguments and result as :func:`composite_tiles_jax`,
    differentiated by autodiff through :func:`composite_chunks`, each tile and chunk rematerialised
    (``jax.checkpoint``).  Kept as the reference the hand-written backward is tested and timed against."""
    return _composite_tiles(jax.checkpoint(composite_chunks), tile_ids, means2d, conics, opacities, payload,
                            width=width, height=height, tile_size=tile_size, tile_batch=tile_batch, chunk=chunk)


_BACKENDS: dict[str, Callable] = {"jax": composite_tiles_jax, "jax_remat": composite_tiles_remat}


class SortBackend(NamedTuple):
    """A compositor for the sort binning (``RenderConfig(binning="sort")``): two per-window steps with
    the signatures of ``composite_sorted.forward_window_jax`` / ``backward_window_jax``; the windows
    loop, the custom VJP and the segment sum of per-pair gradients are shared
    (``splat/composite_sorted.py``).  chunk: Gaussians per step the backend needs (None: the config's)."""

    forward: Callable
    backward: Callable
    chunk: int | None = None


_SORT_BACKENDS: dict[str, SortBackend] = {}
# backends that live in obact_jax.kernels and register themselves when their module is imported
_KERNEL_MODULES = {"pallas": "obact_jax.kernels.raster_pallas"}


def register_backend(name: str, fn: Callable | SortBackend) -> None:
    """Make ``render(..., backend=name)`` use ``fn``: a callable with the signature of
    :func:`composite_tiles_jax` (capacity binning), or a :class:`SortBackend` (sort binning)."""
    if isinstance(fn, SortBackend):
        if not (callable(fn.forward) and callable(fn.backward)):
            raise ValueError(f"sort backend {name!r} needs callable forward and backward steps")
        _SORT_BACKENDS[name] = fn
        return
    if not callable(fn):
        raise ValueError(f"backend {name!r} must be callable or a SortBackend")
    _BACKENDS[name] = fn


def _import_kernels(name: str) -> None:
    """Import the kernel module that registers ``name``.  In a source checkout on ``PYTHONPATH`` (not
    installed, as on the GPU machine) ``obact_jax.kernels`` has no package-dir mapping: load it from the
    top-level kernels/ folder beside the package instead."""
    import importlib
    import importlib.util
    import os
    import sys

    module = _KERNEL_MODULES[name]
    try:
        importlib.import_module(module)
        return
    except ModuleNotFoundError as e:
        if e.name not in ("obact_jax.kernels", module):
            raise
    src = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "kernels")
    if not os.path.isfile(os.path.join(src, "__init__.py")):
        raise ValueError(f"backend {name!r} needs obact_jax.kernels (install the project, or run from its checkout)")
    spec = importlib.util.spec_from_file_location("obact_jax.kernels", os.path.join(src, "__init__.py"),
                                                  submodule_search_locations=[src])
    pkg = importlib.util.module_from_spec(spec)
    sys.modules["obact_jax.kernels"] = pkg
    spec.loader.exec_module(pkg)
    importlib.import_module(module)


def _known(name: str) -> bool:
    if name in _KERNEL_MODULES and name not in _BACKENDS and name not in _SORT_BACKENDS:
        _import_kernels(name)
    return name in _BACKENDS or name in _SORT_BACKENDS


def get_backend(name: str) -> Callable:
    """The capacity-binning compositor called ``name``."""
    if name not in _BACKENDS:
        if _known(name):
            raise ValueError(f"backend {name!r} composites the sort binning only: use binning='sort'")
        raise ValueError(f"backend must be one of {available_backends()}, got {name!r}")
    return _BACKENDS[name]


def get_sort_backend(name: str) -> SortBackend:
    """The sort-binning compositor called ``name``."""
    if not _known(name) or name not in _SORT_BACKENDS:
        if name in _BACKENDS:
            raise ValueError(f"backend {name!r} composites the capacity binning only: use binning='capacity'")
        raise ValueError(f"backend must be one of {available_backends()}, got {name!r}")
    return _SORT_BACKENDS[name]


def backend_binnings(name: str) -> tuple[str, ...]:
    """The binnings backend ``name`` composites: ("capacity",), ("sort",) or both (raises if unknown)."""
    if not _known(name):
        raise ValueError(f"backend must be one of {available_backends()}, got {name!r}")
    return tuple(b for b, reg in (("capacity", _BACKENDS), ("sort", _SORT_BACKENDS)) if name in reg)


def available_backends() -> list[str]:
    return sorted(set(_BACKENDS) | set(_SORT_BACKENDS) | set(_KERNEL_MODULES))
