"""Pallas GPU compositor for the sort binning (backend "pallas"): forward and backward kernels.

Registered as a :class:`obact_jax.splat.composite.SortBackend` when imported (``render(...,
backend="pallas")`` imports it), so the windows loop, the custom VJP and the per-pair segment sum are
``splat/composite_sorted.py``'s and this module holds only the two per-window steps.  Their arguments,
results and data layout are those of ``composite_sorted.forward_window_jax`` / ``backward_window_jax``,
the pure-JAX twins the tests compare them against.

Lowering: **Triton** (``jax.experimental.pallas.triton``), not Mosaic GPU.  One program composites one
tile (tile_size^2 pixels, one per lane) over a loop whose length is that tile's own range, exits when
every pixel of the tile has terminated, reads the tile's sorted slots at a data-dependent offset and
writes per-slot gradients with a mask: scalar control flow per program, dynamic-offset masked loads and
stores, no matrix units.  That is Triton's model (a program owns a block; the compiler lays out
registers and shared memory), it runs on any CUDA GPU JAX supports, and its lowering can be checked on a
CPU-only machine (``jax.export`` for platform "cuda" builds the Triton IR; see the tests).  Mosaic GPU
targets warpgroup-level Hopper pipelines (TMA, WGMMA) and, in JAX 0.10, rejects the small per-program
copies this loop makes (copies must be multiples of the warpgroup size in bytes).

Per step the kernel loads ``BLOCK`` (32) consecutive slots and works on a (pixels x BLOCK) tensor:
front-to-back order inside the block is an inclusive ``cumsum`` of log(1 - alpha) along it, so the
stop test, the transmittance before each Gaussian and, in the backward, the sum over the Gaussians
behind each one (total minus cumsum) are vector operations, with no sequential per-Gaussian loop.
``interpret=True`` runs the same kernels through Pallas' interpreter: always on a CPU (there is no
Triton there), and anywhere with ``OBACT_PALLAS_INTERPRET=1``; this is how CI tests them
(``OBACT_PALLAS_INTERPRET=0`` lowers to Triton even on a CPU, for ``jax.export``).
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from obact_jax.splat.composite import MAX_ALPHA, T_MIN, SortBackend, register_backend
from obact_jax.splat.composite_sorted import FIELDS, STOP_NONE
from obact_jax.splat.project import ALPHA_THRESHOLD

BLOCK = 32  # slots per step: a power of two (Triton's block shapes), small enough for registers
NUM_WARPS = 4  # 128 threads for a 256-pixel tile


def _interpret() -> bool:
    """OBACT_PALLAS_INTERPRET=1: interpret; =0: lower to Triton (also on a CPU, to export for a GPU);
    unset: interpret exactly when JAX's default backend is the CPU."""
    flag = os.environ.get("OBACT_PALLAS_INTERPRET", "")
    return flag == "1" if flag in ("0", "1") else jax.default_backend() == "cpu"


def _check(data, tile_size: int, chunk: int):
    if chunk != BLOCK:
        raise ValueError(f"the pallas backend steps {BLOCK} slots at a time, got chunk={chunk}")
    if tile_size & (tile_size - 1):
        raise ValueError(f"the pallas backend needs a power-of-two tile_size, got {tile_size}")
    if data.dtype != jnp.float32 and not _interpret():
        raise ValueError(f"the pallas backend composites float32, got {data.dtype}")


def _i(v: int):
    # a static row index as a traced scalar: Pallas' interpreter (JAX 0.10) fails to discharge a store
    # indexed by a Python int
    return jnp.int32(v)


def _pixels(t, n_tx: int, tile_size: int):
    local = jnp.arange(tile_size * tile_size, dtype=jnp.int32)
    px = ((t % n_tx) * tile_size + local % tile_size).astype(jnp.float32) + 0.5
    py = ((t // n_tx) * tile_size + local // tile_size).astype(jnp.float32) + 0.5
    return px, py


def _block_alpha(data_ref, off, n_valid, px, py):
    """The block's fields (B,) each, and per pixel x slot: dx, dy, e = exp(power), raw = o e, alpha
    (0 where skipped), through (the gradient reaches raw alpha), valid slots."""
    mx, my, ca, cb, cc, op = (data_ref[f, pl.ds(off, BLOCK)] for f in range(FIELDS))
    valid = jnp.arange(BLOCK, dtype=jnp.int32) < n_valid
    op = jnp.where(valid, op, 0.0)
    dx = px[:, None] - mx[None, :]
    dy = py[:, None] - my[None, :]
    power = -0.5 * (ca[None, :] * dx * dx + cc[None, :] * dy * dy) - cb[None, :] * dx * dy
    e = jnp.exp(jnp.minimum(power, 0.0))
    raw = op[None, :] * e
    alpha = jnp.minimum(MAX_ALPHA, raw)
    drawn = (power <= 0.0) & (alpha >= ALPHA_THRESHOLD)
    return (ca, cb, cc), dx, dy, e, raw, jnp.where(drawn, alpha, 0.0), drawn & (raw < MAX_ALPHA), valid


def _any(mask):
    return jnp.max(mask.astype(jnp.int32)) > 0


def _forward_kernel(data_ref, start_ref, count_ref, base_ref, acc_ref, lt_ref, st_ref, acc_o, lt_o, st_o, *,
                    n_ch: int, n_tx: int, tile_size: int):
    t = pl.program_id(0)
    s, c, b = start_ref[t], count_ref[t], base_ref[t]
    px, py = _pixels(t, n_tx, tile_size)
    log_tmin = jnp.log(jnp.float32(T_MIN))

    def cond(carry):
        k, _, _, st = carry
        return (k * BLOCK < c) & _any(st == STOP_NONE)

    def body(carry):
        k, acc, lt, st = carry
        off = s + k * BLOCK
        _, _, _, _, _, alpha, _, _ = _block_alpha(data_ref, off, c - k * BLOCK, px, py)
        alive = st == STOP_NONE
        alpha = jnp.where(alive[:, None], alpha, 0.0)
        log1m = jnp.log1p(-alpha)
        incl = lt[:, None] + jnp.cumsum(log1m, axis=1)
        keep = incl > log_tmin  # a prefix of the block: log T only falls
        w = jnp.where(keep, alpha * jnp.exp(incl - log1m), 0.0)
        acc = tuple(a + jnp.sum(w * data_ref[FIELDS + ci, pl.ds(off, BLOCK)][None, :], axis=1)
                    for ci, a in enumerate(acc))
        stopped = alive & (jnp.max((~keep).astype(jnp.int32), axis=1) > 0)
        st = jnp.where(stopped, b + k * BLOCK + jnp.sum(keep.astype(jnp.int32), axis=1), st)
        return k + 1, acc, lt + jnp.sum(jnp.where(keep, log1m, 0.0), axis=1), st

    acc0 = tuple(acc_ref[t, ci, :] for ci in range(n_ch))
    _, acc, lt, st = jax.lax.while_loop(cond, body, (jnp.int32(0), acc0, lt_ref[t, :], st_ref[t, :]))
    for ci in range(n_ch):
        acc_o[t, _i(ci), :] = acc[ci]
    lt_o[t, :] = lt
    st_o[t, :] = st


def _backward_kernel(data_ref, start_ref, count_ref, base_ref, st_ref, ga_ref, gf_ref, lt_ref, bh_ref, buf_ref,
                     buf_o, lt_o, bh_o, *, n_ch: int, n_tx: int, tile_size: int):
    del buf_ref  # aliased to buf_o: zeros in, each program writes only its own slots
    t = pl.program_id(0)
    s, c, b = start_ref[t], count_ref[t], base_ref[t]
    px, py = _pixels(t, n_tx, tile_size)
    st = st_ref[t, :]
    ga = tuple(ga_ref[t, ci, :] for ci in range(n_ch))
    gf = gf_ref[t, :]
    last = jnp.clip(jnp.max(st) - b, 0, c)  # slots at or past every pixel's stop were not used

    def body(carry):
        k, lt, bh = carry
        k = k - 1
        off = s + k * BLOCK
        (ca, cb, cc), dx, dy, e, raw, alpha, through, valid = _block_alpha(data_ref, off, c - k * BLOCK, px, py)
        pos = b + k * BLOCK + jnp.arange(BLOCK, dtype=jnp.int32)
        kept = valid[None, :] & (pos[None, :] < st[:, None])
        alpha = jnp.where(kept, alpha, 0.0)
        log1m = jnp.log1p(-alpha)
        lt0 = lt - jnp.sum(log1m, axis=1)
        t_before = jnp.exp(lt0[:, None] + jnp.cumsum(log1m, axis=1) - log1m)
        w = jnp.where(kept, alpha * t_before, 0.0)
        pays = [data_ref[FIELDS + ci, pl.ds(off, BLOCK)] for ci in range(n_ch)]
        gp = ga[0][:, None] * pays[0][None, :]
        for ci in range(1, n_ch):
            gp = gp + ga[ci][:, None] * pays[ci][None, :]
        wgp = w * gp
        tot_w = jnp.sum(wgp, axis=1)
        behind = bh[:, None] + (tot_w[:, None] - jnp.cumsum(wgp, axis=1))
        g_alpha = jnp.where(kept, t_before * gp - (behind + gf[:, None]) / (1.0 - alpha), 0.0)
        g_raw = jnp.where(through, g_alpha, 0.0)
        g_pow = g_raw * raw
        u = jnp.sum(g_pow * dx, axis=0)
        v = jnp.sum(g_pow * dy, axis=0)
        rows = [ca * u + cb * v, cb * u + cc * v,
                -0.5 * jnp.sum(g_pow * dx * dx, axis=0), -jnp.sum(g_pow * dx * dy, axis=0),
                -0.5 * jnp.sum(g_pow * dy * dy, axis=0), jnp.sum(g_raw * e, axis=0)]
        rows += [jnp.sum(w * ga[ci][:, None], axis=0) for ci in range(n_ch)]
        for f, r in enumerate(rows):
            plt.store(buf_o.at[_i(f), pl.ds(off, BLOCK)], r, mask=valid)
        return k, lt0, bh + tot_w

    _, lt, bh = jax.lax.while_loop(lambda cr: cr[0] > 0, body, ((last + BLOCK - 1) // BLOCK, lt_ref[t, :],
                                                                bh_ref[t, :]))
    lt_o[t, :] = lt
    bh_o[t, :] = bh


def _call(kernel, n_tiles: int, out_shape, aliases=None):
    return pl.pallas_call(kernel, out_shape=out_shape, grid=(n_tiles,), interpret=_interpret(),
                          input_output_aliases=aliases or {},
                          compiler_params=plt.CompilerParams(num_warps=NUM_WARPS, num_stages=1))


def forward_window_pallas(data, start, count, base, acc, log_t, stop, *, n_tx: int, tile_size: int, chunk: int,
                          tile_batch: int = 1):
    """``composite_sorted.forward_window_jax`` as one kernel launch, a program per tile (tile_batch unused)."""
    del tile_batch
    _check(data, tile_size, chunk)
    kernel = functools.partial(_forward_kernel, n_ch=acc.shape[1], n_tx=n_tx, tile_size=tile_size)
    shapes = tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in (acc, log_t, stop))
    return _call(kernel, start.shape[0], shapes)(data, start, count, base, acc, log_t, stop)


def backward_window_pallas(data, start, count, base, stop, g_acc, g_final, log_t, behind, *, n_tx: int,
                           tile_size: int, chunk: int, tile_batch: int = 1):
    """``composite_sorted.backward_window_jax`` as one kernel launch, a program per tile (tile_batch unused)."""
    del tile_batch
    _check(data, tile_size, chunk)
    kernel = functools.partial(_backward_kernel, n_ch=g_acc.shape[1], n_tx=n_tx, tile_size=tile_size)
    buf = jnp.zeros(data.shape, data.dtype)
    shapes = tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in (buf, log_t, behind))
    return _call(kernel, start.shape[0], shapes, aliases={9: 0})(
        data, start, count, base, stop, g_acc, g_final, log_t, behind, buf)


register_backend("pallas", SortBackend(forward_window_pallas, backward_window_pallas, chunk=BLOCK))

__all__ = ["BLOCK", "backward_window_pallas", "forward_window_pallas"]
