"""Compositing over the sort binning: per-tile loops of each tile's own length, early termination, a
backward that walks each tile back to front and writes one gradient per pair, reduced by a segment sum.

The rule is :mod:`composite`'s (same alpha, skip and stop tests), run the way gsplat runs it:

- forward: each tile walks its slots ``[start, start + count)`` in chunks of ``chunk`` Gaussians and
  stops once every pixel of the tile has terminated; per pixel it keeps the accumulated payload, log T
  and ``stop``, the list position of the Gaussian it stopped at (``STOP_NONE`` if it never did) --
  gsplat's ``last_ids``;
- backward: each tile walks its chunks in reverse, from the last chunk any pixel kept; log T before a
  Gaussian is recovered from the final log T by subtracting the kept log(1 - alpha) (no division), and
  a pair is used exactly when the forward kept it (its list position < ``stop``);
- each pair's gradient (means2d, conics, opacity, payload) goes to its own slot, and one segment sum
  per window adds the slots into the Gaussians' rows: no atomics, no per-tile scatter.

The pairs come window by window (``binning.window_slots``); state carries across windows.  A backend is a
:class:`composite.SortBackend` of two per-window steps: :func:`forward_window_jax` /
:func:`backward_window_jax` here (pure JAX: tiles one after another, chunks by ``lax.while_loop``), the
Pallas kernels in ``obact_jax.kernels.raster_pallas``.  Window data layout, shared by every backend:

    data  (F, S + chunk) float: rows mean x, mean y, conic a, b, c, opacity, payload[0..C); column j is
          sorted slot j (zeros past the last slot, opacity 0 in empty slots); F = 6 + C
    start, count, base (n_tiles,) int32: the tile's slots, and its list position at the window's first slot
    acc (n_tiles, C, P), log_t (n_tiles, P), stop (n_tiles, P) int32; P = tile_size^2 pixels, row-major
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp

from obact_jax.splat.binning import SortedBins, num_windows, window_slots
from obact_jax.splat.composite import (
    SortBackend, T_MIN, _chunk_alpha, _chunk_weights, _tri, alpha_grads, get_sort_backend, register_backend,
)

Array = jax.Array

STOP_NONE = 2**31 - 1  # stop position of a pixel that never terminated
FIELDS = 6  # data rows before the payload: mean x, mean y, conic a, b, c, opacity


def tile_pixels(tile: Array, n_tx: int, tile_size: int, dtype):
    """Pixel centres (P,) x, (P,) y of tile ``tile`` (row-major tiles, row-major pixels)."""
    local = jnp.arange(tile_size * tile_size)
    x = (tile % n_tx) * tile_size + local % tile_size
    y = (tile // n_tx) * tile_size + local // tile_size
    return x.astype(dtype) + 0.5, y.astype(dtype) + 0.5


def _chunk_fields(data, off, chunk, n_valid):
    """One chunk's columns of the window data: means (B, 2), conics (B, 3), opacities (B,) (0 past the
    tile's range), payload (C, B), valid (B,)."""
    f = jax.lax.dynamic_slice_in_dim(data, off, chunk, axis=1)
    valid = jnp.arange(chunk) < n_valid
    return f[0:2].T, f[2:5].T, jnp.where(valid, f[5], 0.0), f[FIELDS:], valid


def forward_window_jax(data, start, count, base, acc, log_t, stop, *, n_tx: int, tile_size: int, chunk: int,
                       tile_batch: int = 1):
    """Composite one window onto the carried state (layout: module docstring).  Returns (acc, log_t, stop).

    Tiles go one after another (``tile_batch`` > 1 vectorises them: their chunk loops then run as long as
    the longest); each tile's chunk loop ends at its range's end or once all its pixels terminated."""
    dtype = data.dtype
    log_tmin = jnp.log(jnp.asarray(T_MIN, dtype))

    def one_tile(args):
        t, s, c, b, acc_t, lt, st = args
        px, py = tile_pixels(t, n_tx, tile_size, dtype)

        def cond(carry):
            k, _, _, st = carry
            return (k * chunk < c) & jnp.any(st == STOP_NONE)

        def body(carry):
            k, acc_t, lt, st = carry
            m, co, op, pl, _ = _chunk_fields(data, s + k * chunk, chunk, c - k * chunk)
            alive = st == STOP_NONE
            alpha = jnp.where(alive[:, None], _chunk_alpha(px, py, m, co, op)[4], 0.0)
            log1m, _, keep, _, w = _chunk_weights(alpha, lt, log_tmin)
            # keep is a prefix of the chunk (log T only falls): its length is where a pixel stopped
            stopped = alive & ~keep[:, -1]
            st = jnp.where(stopped, b + k * chunk + jnp.sum(keep, axis=1, dtype=jnp.int32), st)
            return k + 1, acc_t + pl @ w.T, lt + jnp.sum(jnp.where(keep, log1m, 0.0), axis=1), st

        _, acc_t, lt, st = jax.lax.while_loop(cond, body, (jnp.int32(0), acc_t, lt, st))
        return acc_t, lt, st

    tiles = jnp.arange(start.shape[0], dtype=jnp.int32)
    xs = (tiles, start, count, base, acc, log_t, stop)
    if tile_batch == 1:
        return jax.lax.map(one_tile, xs)
    return jax.lax.map(one_tile, xs, batch_size=tile_batch)


def backward_window_jax(data, start, count, base, stop, g_acc, g_final, log_t, behind, *, n_tx: int,
                        tile_size: int, chunk: int, tile_batch: int = 1):
    """One window's backward pass, tiles one after another, chunks back to front.

    stop, g_acc (n_tiles, C, P) (d loss / d acc), g_final (n_tiles, P) (d loss / d log T_final);
    log_t (n_tiles, P): log T after this window's kept Gaussians; behind (n_tiles, P): sum over the
    later windows' kept Gaussians of w * (g_acc . payload).
    Returns (slot gradients (F, S + chunk), with the data's row layout; log_t and behind before the window).
    ``tile_batch`` is accepted for the signature and unused: the slot buffer is carried tile to tile.
    """
    del tile_batch
    dtype = data.dtype
    n_fields = data.shape[0]
    later = _tri(chunk, dtype, strict=True, upper=False)
    excl = _tri(chunk, dtype, strict=True, upper=True)

    def one_tile(t, carry):
        buf, log_t, behind = carry
        s, c, b, st = start[t], count[t], base[t], stop[t]
        px, py = tile_pixels(t, n_tx, tile_size, dtype)
        ga, gf = g_acc[t], g_final[t]
        # the last chunk any pixel kept: later chunks hold nothing this tile's pixels used
        last = jnp.clip(jnp.max(st) - b, 0, c)
        k_end = (last + chunk - 1) // chunk

        def body(carry):
            k, buf, lt, bh = carry
            k = k - 1
            off = s + k * chunk
            m, co, op, pl, valid = _chunk_fields(data, off, chunk, c - k * chunk)
            dx, dy, e, raw, alpha, through = _chunk_alpha(px, py, m, co, op)
            pos = b + k * chunk + jnp.arange(chunk, dtype=jnp.int32)
            kept = valid[None, :] & (pos[None, :] < st[:, None])
            alpha = jnp.where(kept, alpha, 0.0)
            log1m = jnp.log1p(-alpha)
            lt0 = lt - jnp.sum(log1m, axis=1)  # log T before the chunk
            t_before = jnp.exp(lt0[:, None] + log1m @ excl)
            w = jnp.where(kept, alpha * t_before, 0.0)
            gp = ga.T @ pl  # (P, B): d loss / d w per pixel and Gaussian
            wgp = w * gp
            later_sum = bh[:, None] + wgp @ later
            g_alpha = jnp.where(kept, t_before * gp - (later_sum + gf[:, None]) / (1.0 - alpha), 0.0)
            g_m, g_co, g_op = alpha_grads(g_alpha, through, raw, e, dx, dy, co)
            slot = jnp.concatenate([g_m.T, g_co.T, g_op[None], ga @ w], axis=0)
            old = jax.lax.dynamic_slice_in_dim(buf, off, chunk, axis=1)
            buf = jax.lax.dynamic_update_slice_in_dim(buf, jnp.where(valid[None], slot, old), off, axis=1)
            return k, buf, lt0, bh + jnp.sum(wgp, axis=1)

        _, buf, lt, bh = jax.lax.while_loop(lambda c: c[0] > 0, body, (k_end, buf, log_t[t], behind[t]))
        return buf, log_t.at[t].set(lt), behind.at[t].set(bh)

    buf = jnp.zeros((n_fields, data.shape[1]), dtype)
    return jax.lax.fori_loop(0, start.shape[0], one_tile, (buf, log_t, behind))


register_backend("jax", SortBackend(forward_window_jax, backward_window_jax))


# ----------------------------------------------------------------------------- the shared driver
@dataclasses.dataclass(frozen=True)
class SortStatic:
    """What the sorted compositor specialises on (hashable)."""

    backend: str
    width: int
    height: int
    tile_size: int
    pair_budget: int
    chunk: int
    tile_test: str
    tile_batch: int = 1

    @property
    def n_tx(self) -> int:
        return -(-self.width // self.tile_size)

    @property
    def n_tiles(self) -> int:
        return self.n_tx * -(-self.height // self.tile_size)

    def step_chunk(self) -> int:
        return get_sort_backend(self.backend).chunk or self.chunk


def _rows(means2d, conics, opacities, payload):
    """(F, N + 1): the Gaussians as data rows, plus an empty column N (opacity 0) for empty slots."""
    rows = jnp.concatenate([means2d.T, conics.T, opacities[None], payload.T], axis=0)
    return jnp.pad(rows, ((0, 0), (0, 1)))


def _window_data(rows, bins, w, st: SortStatic, chunk):
    gids, start, count = window_slots(bins, w, st.pair_budget, st.width, st.height, st.tile_size, st.tile_test)
    return gids, jnp.pad(rows[:, gids], ((0, 0), (0, chunk))), start, count


def _forward(st: SortStatic, bins, means2d, conics, opacities, payload):
    backend = get_sort_backend(st.backend)
    chunk = st.step_chunk()
    dtype = means2d.dtype
    rows = _rows(means2d, conics, opacities, payload)
    n_tiles, n_pix, c = st.n_tiles, st.tile_size**2, payload.shape[1]
    n_win = num_windows(bins, st.pair_budget)
    kw = dict(n_tx=st.n_tx, tile_size=st.tile_size, chunk=chunk, tile_batch=st.tile_batch)

    def body(carry):
        w, acc, log_t, stop, base = carry
        _, data, start, count = _window_data(rows, bins, w, st, chunk)
        acc, log_t, stop = backend.forward(data, start, count, base, acc, log_t, stop, **kw)
        return w + 1, acc, log_t, stop, base + count

    def cond(carry):
        return (carry[0] < n_win) & jnp.any(carry[3] == STOP_NONE)

    init = (jnp.int32(0), jnp.zeros((n_tiles, c, n_pix), dtype), jnp.zeros((n_tiles, n_pix), dtype),
            jnp.full((n_tiles, n_pix), STOP_NONE, jnp.int32), jnp.zeros((n_tiles,), jnp.int32))
    return jax.lax.while_loop(cond, body, init)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def composite_sorted(st: SortStatic, bins: SortedBins, means2d, conics, opacities, payload):
    """Composite one view over its sort binning.

    bins: :func:`binning.sort_bins` of the view; means2d (N, 2), conics (N, 3), opacities (N,),
    payload (N, C), rows as in ``bins.gauss``.
    Returns (acc (n_tiles, C, P), transmittance (n_tiles, P)); P = tile_size^2, tiles row-major.
    Differentiable in means2d, conics, opacities and payload (bins carry no gradient).
    """
    _, acc, log_t, _, _ = _forward(st, bins, means2d, conics, opacities, payload)
    return acc, jnp.exp(log_t)


def _composite_sorted_fwd(st, bins, means2d, conics, opacities, payload):
    n_done, acc, log_t, stop, base = _forward(st, bins, means2d, conics, opacities, payload)
    trans = jnp.exp(log_t)
    return (acc, trans), (bins, means2d, conics, opacities, payload, log_t, trans, stop, base, n_done)


def _composite_sorted_bwd(st, res, cts):
    bins, means2d, conics, opacities, payload, log_t, trans, stop, base, n_done = res
    g_acc, g_trans = cts
    backend = get_sort_backend(st.backend)
    chunk = st.step_chunk()
    n = means2d.shape[0]
    rows = _rows(means2d, conics, opacities, payload)
    g_final = g_trans * trans  # d loss / d log T_final
    kw = dict(n_tx=st.n_tx, tile_size=st.tile_size, chunk=chunk, tile_batch=st.tile_batch)

    def body(carry):
        w, log_t, behind, base, grads = carry
        w = w - 1
        gids, data, start, count = _window_data(rows, bins, w, st, chunk)
        base = base - count
        slot_g, log_t, behind = backend.backward(data, start, count, base, stop, g_acc, g_final, log_t, behind,
                                                 **kw)
        grads = grads + jax.ops.segment_sum(slot_g[:, :st.pair_budget].T, gids, num_segments=n + 1)
        return w, log_t, behind, base, grads

    init = (n_done, log_t, jnp.zeros_like(log_t), base, jnp.zeros((n + 1, rows.shape[0]), means2d.dtype))
    *_, grads = jax.lax.while_loop(lambda c: c[0] > 0, body, init)
    grads = grads[:n]
    return (None, grads[:, 0:2], grads[:, 2:5], grads[:, 5], grads[:, FIELDS:])


composite_sorted.defvjp(_composite_sorted_fwd, _composite_sorted_bwd)


def tiles_to_image(acc: Array, trans: Array, width: int, height: int, tile_size: int):
    """(n_tiles, C, P) and (n_tiles, P) tile-major results -> image (H, W, C) and transmittance (H, W)."""
    n_ty, n_tx = -(-height // tile_size), -(-width // tile_size)
    c = acc.shape[1]
    out = acc.reshape(n_ty, n_tx, c, tile_size, tile_size).transpose(0, 3, 1, 4, 2)
    out = out.reshape(n_ty * tile_size, n_tx * tile_size, c)[:height, :width]
    tr = trans.reshape(n_ty, n_tx, tile_size, tile_size).transpose(0, 2, 1, 3)
    return out, tr.reshape(n_ty * tile_size, n_tx * tile_size)[:height, :width]


__all__ = ["STOP_NONE", "SortStatic", "backward_window_jax", "composite_sorted", "forward_window_jax",
           "tile_pixels", "tiles_to_image"]
