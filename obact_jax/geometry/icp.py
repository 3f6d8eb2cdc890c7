"""Trimmed, optionally colour-aware, point-to-point ICP with fixed shapes.

Used to make sparse RGB-D views geometrically consistent before Gaussians are fitted (the role
MASt3R's globally aligned point maps play in InstantSplat).  Nearest neighbours are brute force
(N x M distances), which is exact and fast for the few thousand subsampled points a view gives.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from obact_jax._validate import check_finite, check_shape
from obact_jax.geometry.align import _kabsch_core
from obact_jax.geometry.se3 import SE3

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ICPResult:
    """T_dst_src: SE3 () mapping source points onto the destination cloud; rmse: () inlier RMS (m);
    inlier_fraction: () of valid source points with a neighbour within the threshold; valid: () bool."""

    T_dst_src: SE3
    rmse: Array
    inlier_fraction: Array
    valid: Array


def icp(
    src: Array,
    dst: Array,
    *,
    init: SE3 | None = None,
    src_mask: Array | None = None,
    dst_mask: Array | None = None,
    src_colors: Array | None = None,
    dst_colors: Array | None = None,
    color_weight: float = 0.0,
    max_distance: float = 0.02,
    iterations: int = 30,
    min_inlier_fraction: float = 0.1,
) -> ICPResult:
    """Align ``src`` to ``dst``: find T with ``T @ src ~ dst`` on the overlapping part.

    src: (N, 3), dst: (M, 3) points; masks (N,), (M,) bool mark usable points; colours (N, 3), (M, 3)
    in [0, 1] join the neighbour search as ``color_weight * rgb`` (metres per unit colour), which
    stops sliding along textured planes.  Each iteration pairs every source point with its nearest
    destination point, keeps pairs closer than ``max_distance`` (trimming the non-overlap), and refits
    with Kabsch.  ``valid`` is False when fewer than ``min_inlier_fraction`` of the usable source points
    have a partner at the end (then T is ``init``).
    """
    check_shape("src", src, (None, 3))
    check_shape("dst", dst, (None, 3))
    check_finite("src", src)
    check_finite("dst", dst)
    n, m = src.shape[0], dst.shape[0]
    src_mask = jnp.ones((n,), bool) if src_mask is None else jnp.asarray(src_mask, bool)
    dst_mask = jnp.ones((m,), bool) if dst_mask is None else jnp.asarray(dst_mask, bool)
    check_shape("src_mask", src_mask, (n,))
    check_shape("dst_mask", dst_mask, (m,))
    if (src_colors is None) != (dst_colors is None):
        raise ValueError("src_colors and dst_colors must be given together")
    if src_colors is None:
        src_colors = jnp.zeros((n, 3), src.dtype)
        dst_colors = jnp.zeros((m, 3), src.dtype)
    check_shape("src_colors", src_colors, (n, 3))
    check_shape("dst_colors", dst_colors, (m, 3))
    if not max_distance > 0:
        raise ValueError(f"max_distance must be positive, got {max_distance}")
    init = SE3.identity((), jnp.asarray(src).dtype) if init is None else init
    return _icp_jit(jnp.asarray(src), jnp.asarray(dst), init, src_mask, dst_mask, jnp.asarray(src_colors),
                    jnp.asarray(dst_colors), float(color_weight), float(max_distance), int(iterations),
                    float(min_inlier_fraction))


def _icp_impl(src, dst, init, src_mask, dst_mask, src_col, dst_col, color_weight, max_distance, iterations,
              min_inlier_fraction):
    dst_feat = jnp.concatenate([dst, color_weight * dst_col], -1)
    big = jnp.asarray(1e6, src.dtype)
    dst_feat = jnp.where(dst_mask[:, None], dst_feat, big)
    dst_sq = jnp.sum(dst_feat**2, -1)
    thr_sq = max_distance**2

    def pairs(T: SE3):
        moved = T @ src
        feat = jnp.concatenate([moved, color_weight * src_col], -1)
        d2 = jnp.sum(feat**2, -1)[:, None] - 2.0 * feat @ dst_feat.T + dst_sq[None, :]
        j = jnp.argmin(d2, axis=1)
        geo = jnp.sum((moved - dst[j]) ** 2, -1)
        keep = src_mask & dst_mask[j] & (geo < thr_sq)
        return j, keep, geo

    def step(T, _):
        j, keep, _ = pairs(T)
        inc = _kabsch_core(T @ src, dst[j], keep.astype(src.dtype))
        ok = jnp.sum(keep) >= 3
        T_new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), inc @ T, T)
        return T_new, None

    T, _ = jax.lax.scan(step, init, None, length=iterations)
    _, keep, geo = pairs(T)
    count = jnp.sum(keep)
    usable = jnp.maximum(jnp.sum(src_mask), 1)
    frac = count / usable
    rmse = jnp.sqrt(jnp.sum(jnp.where(keep, geo, 0.0)) / jnp.maximum(count, 1))
    valid = (frac >= min_inlier_fraction) & jnp.all(jnp.isfinite(T.wxyz_xyz))
    T = jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), T, init)
    return ICPResult(T, rmse, frac, valid)


_icp_jit = jax.jit(_icp_impl, static_argnums=(7, 8, 9, 10))
