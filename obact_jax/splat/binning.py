"""Stage 2, tile binning: which Gaussians each 16 px tile blends, front to back.  Two layouts:

- **capacity** (:func:`bin_tiles`): per tile the front-most ``tile_capacity`` Gaussians, a dense
  (n_tiles, K) table; pairs beyond K are dropped and counted (``num_overflow``).  Fixed shapes, so the
  compositor's per-tile loop has a static length (the fullest tile's work everywhere).
- **sort** (:func:`sort_bins` + :func:`window_slots`): gsplat's layout.  Every (Gaussian, tile) pair
  gets a key, one sort orders the pairs by (tile, depth), and each tile owns the exact range
  ``[start, start + count)`` of the sorted list: nothing is dropped and no tile has a capacity.

The sort layout under ``jit`` (static shapes): the pairs are generated in depth order, Gaussian by
Gaussian, so pair q belongs to the Gaussian whose first pair index is the last one <= q (a binary
search over the exclusive cumsum of per-Gaussian tile counts).  They are sorted in *windows* of
``pair_budget`` (S) consecutive pair indices: window w holds pairs [w S, (w + 1) S), all of them behind
every pair of window w - 1, so compositing window after window onto the carried per-pixel state is
exact for any pair count; the common case is one window.  The key packs (tile, slot) into one
uint32 (XLA's fast GPU sort is for 32-bit keys); the slot order inside a window is the depth order, so
the sort needs no depth bits and no stability.  Under ``vmap`` over views the sort is one batched sort.

Both layouts use the same tile test (``RenderConfig.tile_test``): the square of the opacity-aware
radius, optionally narrowed by :func:`ellipse_reaches`.  Binning has no gradient (it only chooses indices).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from obact_jax.splat.config import TILE_TESTS
from obact_jax.splat.project import Projected

Array = jax.Array


def depth_order(proj: Projected) -> Array:
    """(N,) indices sorting valid Gaussians front to back; culled ones last."""
    key = jnp.where(proj.valid, jax.lax.stop_gradient(proj.depths), jnp.inf)
    return jnp.argsort(key, stable=True)


def ellipse_reaches(mu: Array, conics: Array, opacities: Array, lo: Array, hi: Array) -> Array:
    """Whether a Gaussian's drawn ellipse reaches a box of pixel centres: min over the box of
    q = d^T Q d (d = pixel - mean, Q the conic) is <= 2 log(255 opacity), the level outside which every
    alpha is below the 1/255 skip threshold (so a pair this rejects adds exactly nothing).

    mu: (..., 2), conics: (..., 3) (a, b, c), opacities: (...,); lo, hi: (..., 2) box corners
    (broadcast together). Returns a bool array of the broadcast shape.

    The minimum of a convex quadratic over a box is 0 with the mean inside it, otherwise on an edge:
    on the edges x = const the best y is -b dx / c clamped into the box, and likewise for the other pair.
    """
    a, b, c = conics[..., 0], conics[..., 1], conics[..., 2]
    dlo, dhi = lo - mu, hi - mu  # (..., 2) offsets of the box corners from the mean
    q = lambda dx, dy: a * dx * dx + 2.0 * b * dx * dy + c * dy * dy  # noqa: E731
    safe = lambda v: jnp.where(v > 0, v, 1.0)  # noqa: E731
    best = []
    for dx in (dlo[..., 0], dhi[..., 0]):
        best.append(q(dx, jnp.clip(-b * dx / safe(c), dlo[..., 1], dhi[..., 1])))
    for dy in (dlo[..., 1], dhi[..., 1]):
        best.append(q(jnp.clip(-b * dy / safe(a), dlo[..., 0], dhi[..., 0]), dy))
    inside = (dlo[..., 0] <= 0) & (dhi[..., 0] >= 0) & (dlo[..., 1] <= 0) & (dhi[..., 1] >= 0)
    q_min = jnp.where(inside, 0.0, jnp.minimum(jnp.minimum(best[0], best[1]), jnp.minimum(best[2], best[3])))
    level = 2.0 * jnp.log(jnp.maximum(opacities * 255.0, 1.0))
    # a relative margin of 1e-3 covers the compositor's own rounding of the power at the boundary
    return q_min <= level * (1.0 + 1e-3) + 1e-3


def bin_tiles(proj: Projected, width: int, height: int, tile_size: int, capacity: int, tile_batch: int,
              tile_test: str = "ellipse"):
    """Per tile, the front-most ``capacity`` overlapping Gaussians.

    tile_test: "square", a Gaussian overlaps the tiles its square of half-width ``proj.radii`` touches;
    "ellipse", additionally its drawn ellipse must reach the tile's pixel centres
    (:func:`ellipse_reaches`): fewer pairs, the same image (the pairs it drops have every alpha below
    the skip threshold).
    Returns tile_ids (n_tiles, capacity) int32 (N marks an empty slot; tiles row-major) and
    num_overflow () int32 = sum over tiles of max(0, overlapping - capacity).
    """
    if tile_test not in TILE_TESTS:
        raise ValueError(f"tile_test must be one of {TILE_TESTS}, got {tile_test!r}")
    n = proj.means2d.shape[0]
    order = depth_order(proj)
    sg = jax.lax.stop_gradient
    mu = sg(proj.means2d)[order]
    r = proj.radii[order]
    valid = proj.valid[order]
    conics, opac = sg(proj.conics)[order], sg(proj.opacities)[order]
    x_lo, x_hi = mu[:, 0] - r, mu[:, 0] + r
    y_lo, y_hi = mu[:, 1] - r, mu[:, 1] + r
    order_pad = jnp.concatenate([order.astype(jnp.int32), jnp.array([n], jnp.int32)])
    n_ty, n_tx = -(-height // tile_size), -(-width // tile_size)
    tiles = jnp.arange(n_ty * n_tx)
    dtype = mu.dtype
    x0s = ((tiles % n_tx) * tile_size).astype(dtype)
    y0s = ((tiles // n_tx) * tile_size).astype(dtype)

    def one_tile(origin):
        x0, y0 = origin
        hit = valid & (x_hi > x0) & (x_lo < x0 + tile_size) & (y_hi > y0) & (y_lo < y0 + tile_size)
        if tile_test == "ellipse":
            # the tile's pixel centres, clipped to the image (edge tiles may be partial)
            lo = jnp.stack([x0 + 0.5, y0 + 0.5])
            hi = jnp.stack([jnp.minimum(x0 + tile_size, width) - 0.5, jnp.minimum(y0 + tile_size, height) - 0.5])
            hit = hit & ellipse_reaches(mu, conics, opac, lo, hi)
        (slots,) = jnp.nonzero(hit, size=capacity, fill_value=n)
        return order_pad[slots], jnp.sum(hit, dtype=jnp.int32)

    ids, counts = jax.lax.map(one_tile, (x0s, y0s), batch_size=tile_batch)
    overflow = jnp.sum(jnp.maximum(counts - capacity, 0))
    return ids, overflow


# ----------------------------------------------------------------------------- the sort layout
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SortedBins:
    """One view's Gaussians in depth order with their tile rectangles: everything a window of sorted
    pairs is generated from (:func:`window_slots`).  Rank r is the r-th Gaussian front to back."""

    gauss: Array  # (N,) int32 row (into the projected arrays) of each rank; culled ones last
    tx0: Array  # (N,) int32 first tile column of the rank's rectangle
    ty0: Array  # (N,) int32 first tile row
    nx: Array  # (N,) int32 rectangle width in tiles (0: no tiles)
    first: Array  # (N,) int32 index of the rank's first pair (exclusive cumsum of nx * ny)
    total: Array  # () int32 pairs before the ellipse test
    means2d: Array  # (N, 2) stop-gradient copies in rank order, for the ellipse test
    conics: Array  # (N, 3)
    opacities: Array  # (N,)


def sort_bins(proj: Projected, width: int, height: int, tile_size: int) -> SortedBins:
    """Depth order and per-Gaussian tile rectangles of one view (proj: N projected Gaussians).

    The rectangle is the tiles the square of half-width ``proj.radii`` overlaps (``bin_tiles``'s
    square test: tile column tx overlaps when tx ts < x + r and (tx + 1) ts > x - r), clipped to the image.
    """
    n = proj.means2d.shape[0]
    order = depth_order(proj).astype(jnp.int32)
    sg = jax.lax.stop_gradient
    mu = sg(proj.means2d)[order]
    r = proj.radii[order]
    valid = proj.valid[order]
    n_ty, n_tx = -(-height // tile_size), -(-width // tile_size)
    ts = float(tile_size)

    def span(lo, hi, n_t):
        a = jnp.clip(jnp.floor(lo / ts), 0, n_t - 1).astype(jnp.int32)
        b = jnp.clip(jnp.ceil(hi / ts) - 1, 0, n_t - 1).astype(jnp.int32)
        return a, jnp.maximum(b - a + 1, 0)

    tx0, nx = span(mu[:, 0] - r, mu[:, 0] + r, n_tx)
    ty0, ny = span(mu[:, 1] - r, mu[:, 1] + r, n_ty)
    # a rectangle wholly outside the image clips to an empty or 1-tile span: valid already excludes it
    nx = jnp.where(valid & (ny > 0), nx, 0)
    counts = nx * jnp.where(valid, ny, 0)
    first = jnp.cumsum(counts, dtype=jnp.int32) - counts
    total = first[-1] + counts[-1] if n else jnp.zeros((), jnp.int32)
    return SortedBins(order, tx0, ty0, nx, first, total.astype(jnp.int32), mu, sg(proj.conics)[order],
                      sg(proj.opacities)[order])


def num_windows(bins: SortedBins, pair_budget: int) -> Array:
    """() int32, windows of ``pair_budget`` pairs that hold every pair of the view."""
    return (bins.total + pair_budget - 1) // pair_budget


def window_slots(bins: SortedBins, window, pair_budget: int, width: int, height: int, tile_size: int,
                 tile_test: str = "ellipse"):
    """The sorted pairs of one window (pair indices [window S, (window + 1) S), S = ``pair_budget``).

    Returns (gids (S,) int32: the Gaussian row of each sorted slot, N for an empty slot (after every
    tile's range); start (n_tiles,) int32, count (n_tiles,) int32: tile t's slots are
    [start[t], start[t] + count[t]), front to back).  Tiles are row-major.
    """
    if tile_test not in TILE_TESTS:
        raise ValueError(f"tile_test must be one of {TILE_TESTS}, got {tile_test!r}")
    n = bins.gauss.shape[0]
    s = pair_budget
    n_ty, n_tx = -(-height // tile_size), -(-width // tile_size)
    n_tiles = n_ty * n_tx
    q = jnp.asarray(window, jnp.int32) * s + jnp.arange(s, dtype=jnp.int32)
    # the rank owning pair q: the last rank whose first pair is <= q (ranks of no pairs share a first
    # with the next rank and come before it, so they are never chosen)
    rank = jnp.clip(jnp.searchsorted(bins.first, q, side="right").astype(jnp.int32) - 1, 0, max(n - 1, 0))
    live = q < bins.total
    local = q - bins.first[rank]
    nx = jnp.maximum(bins.nx[rank], 1)
    tx = bins.tx0[rank] + local % nx
    ty = bins.ty0[rank] + local // nx
    if tile_test == "ellipse":
        dtype = bins.means2d.dtype
        x0, y0 = (tx * tile_size).astype(dtype), (ty * tile_size).astype(dtype)
        lo = jnp.stack([x0 + 0.5, y0 + 0.5], -1)
        hi = jnp.stack([jnp.minimum(x0 + tile_size, width) - 0.5, jnp.minimum(y0 + tile_size, height) - 0.5], -1)
        live = live & ellipse_reaches(bins.means2d[rank], bins.conics[rank], bins.opacities[rank], lo, hi)
    tile = jnp.where(live, ty * n_tx + tx, n_tiles)
    if (n_tiles + 1) * s <= 1 << 32:
        # one 32-bit key (tile, slot): unique, so an unstable sort keeps the depth order inside a tile
        key = jax.lax.sort(tile.astype(jnp.uint32) * jnp.uint32(s) + jnp.arange(s, dtype=jnp.uint32))
        slot = (key % jnp.uint32(s)).astype(jnp.int32)
        tile_sorted = (key // jnp.uint32(s)).astype(jnp.int32)
    else:  # too many tiles x slots for 32 bits: a stable sort on the tile alone
        slot = jnp.argsort(tile, stable=True).astype(jnp.int32)
        tile_sorted = tile[slot]
    gids = jnp.where(tile_sorted < n_tiles, bins.gauss[rank[slot]], n)
    tiles = jnp.arange(n_tiles, dtype=jnp.int32)
    start = jnp.searchsorted(tile_sorted, tiles, side="left").astype(jnp.int32)
    end = jnp.searchsorted(tile_sorted, tiles, side="right").astype(jnp.int32)
    return gids, start, end - start


def default_pair_budget(num_gaussians: int) -> int:
    """Pairs sorted per window when ``RenderConfig.pair_budget`` is None: 4 per Gaussian (a power of
    two, 1024 to 2^22).  Any value gives the same image; a view with more pairs takes several windows."""
    want = max(1024, 4 * int(num_gaussians))
    return int(min(1 << 22, 1 << (want - 1).bit_length()))


__all__ = ["SortedBins", "bin_tiles", "default_pair_budget", "depth_order", "ellipse_reaches", "num_windows",
           "sort_bins", "window_slots"]
