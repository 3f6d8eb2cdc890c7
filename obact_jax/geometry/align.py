"""Point-set alignment: Umeyama (Sim3), Kabsch (SE3) and RANSAC Procrustes.

All functions are jittable with fixed shapes.  Correspondences that should be
ignored (padding, failed depth lifts) are given weight 0 / ``mask=False`` rather
than removed, so shapes stay static.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from obact_jax._validate import check_finite, check_min_count, check_shape, is_concrete
from obact_jax.geometry.se3 import SE3, SO3, Sim3

Array = jax.Array


def _weighted_rotation(src_c: Array, dst_c: Array, w: Array):
    """Rotation R minimising sum w ||dst_c - R src_c||^2 (reflection-safe).

    src_c, dst_c: (N, 3) centred; w: (N,). Returns R (3, 3) and the singular values
    with the sign fix applied (for the Umeyama scale).
    """
    cov = (dst_c * w[:, None]).T @ src_c  # (3, 3) = sum w d s^T
    u, s, vt = jnp.linalg.svd(cov)
    d = jnp.sign(jnp.linalg.det(u) * jnp.linalg.det(vt))
    d = jnp.where(d == 0, 1.0, d)
    fix = jnp.array([1.0, 1.0, 0.0], cov.dtype) + jnp.array([0.0, 0.0, 1.0], cov.dtype) * d
    r = (u * fix[None, :]) @ vt
    return r, s * fix


def _weighted_stats(src: Array, dst: Array, w: Array):
    w_sum = jnp.sum(w)
    safe = jnp.where(w_sum > 0, w_sum, 1.0)
    wn = w / safe
    mu_s = jnp.sum(src * wn[:, None], axis=0)
    mu_d = jnp.sum(dst * wn[:, None], axis=0)
    return wn, mu_s, mu_d, w_sum


def _umeyama_core(src: Array, dst: Array, w: Array, with_scale: bool) -> Sim3:
    wn, mu_s, mu_d, _ = _weighted_stats(src, dst, w)
    src_c, dst_c = src - mu_s, dst - mu_d
    r, sv = _weighted_rotation(src_c, dst_c, wn)
    if with_scale:
        var_s = jnp.sum(wn * jnp.sum(src_c**2, axis=-1))
        scale = jnp.sum(sv) / jnp.where(var_s > 0, var_s, 1.0)
        scale = jnp.where(var_s > 0, scale, 1.0)
    else:
        scale = jnp.ones((), src.dtype)
    t = mu_d - scale * (r @ mu_s)
    return Sim3.from_scale_rotation_translation(scale, SO3.from_matrix(r), t)


def _check_pairs(src, dst, weights, min_points, fn):
    check_shape(f"{fn}: src", src, (None, 3))
    check_shape(f"{fn}: dst", dst, (None, 3))
    if src.shape[0] != dst.shape[0]:
        raise ValueError(f"{fn}: src and dst must have the same number of points, got {src.shape[0]} and {dst.shape[0]}")
    check_min_count(f"{fn}: src", src.shape[0], min_points)
    check_finite(f"{fn}: src", src)
    check_finite(f"{fn}: dst", dst)
    if weights is not None:
        check_shape(f"{fn}: weights", weights, (src.shape[0],))
        check_finite(f"{fn}: weights", weights)


def umeyama(src: Array, dst: Array, with_scale: bool = True, weights: Array | None = None) -> Sim3:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991), reflection-safe.

    src, dst: (N, 3), N >= 3; weights: optional (N,) >= 0. Returns Sim3 (scale 1 when
    ``with_scale`` is False).
    """
    src, dst = jnp.asarray(src), jnp.asarray(dst)
    _check_pairs(src, dst, weights, 3, "umeyama")
    w = jnp.ones(src.shape[:1], src.dtype) if weights is None else jnp.asarray(weights, src.dtype)
    return _umeyama_core(src, dst, w, with_scale)


def _kabsch_core(src: Array, dst: Array, w: Array) -> SE3:
    wn, mu_s, mu_d, _ = _weighted_stats(src, dst, w)
    r, _ = _weighted_rotation(src - mu_s, dst - mu_d, wn)
    t = mu_d - r @ mu_s
    return SE3.from_rotation_translation(SO3.from_matrix(r), t)


def kabsch(src: Array, dst: Array, weights: Array | None = None) -> SE3:
    """Least-squares rigid transform ``dst ~ R src + t``.

    src, dst: (N, 3), N >= 3; weights: optional (N,) >= 0 -> SE3 (T_dst_src).
    """
    src, dst = jnp.asarray(src), jnp.asarray(dst)
    _check_pairs(src, dst, weights, 3, "kabsch")
    w = jnp.ones(src.shape[:1], src.dtype) if weights is None else jnp.asarray(weights, src.dtype)
    return _kabsch_core(src, dst, w)


def procrustes_ransac(
    key: Array,
    src: Array,
    dst: Array,
    *,
    num_hypotheses: int = 256,
    sample_size: int = 4,
    inlier_threshold: float = 0.005,
    mask: Array | None = None,
    refine_iterations: int = 2,
):
    """Robust rigid transform ``dst ~ T @ src`` by RANSAC over Kabsch fits.

    All ``num_hypotheses`` minimal samples are drawn and scored in one vmapped batch by the MSAC cost
    (sum of squared residuals truncated at the threshold); the best hypothesis's inliers are refit
    ``refine_iterations`` times, each refit kept where it lowers that cost.

    key: PRNG key; src, dst: (N, 3); mask: optional (N,) bool, False entries are never
    sampled and never counted (use it for padded correspondence arrays).
    Returns (T: SE3, inlier_mask (N,) bool, num_inliers () int32, valid () bool);
    ``valid`` is False when fewer than 3 inliers (or fewer than ``sample_size`` usable
    correspondences) exist; T is then the identity (the inlier mask and count are still
    those of the best hypothesis, for diagnostics).
    """
    src, dst = jnp.asarray(src), jnp.asarray(dst)
    _check_pairs(src, dst, None, 1, "procrustes_ransac")
    if sample_size < 3:
        raise ValueError(f"procrustes_ransac: sample_size must be >= 3, got {sample_size}")
    if num_hypotheses < 1:
        raise ValueError(f"procrustes_ransac: num_hypotheses must be >= 1, got {num_hypotheses}")
    # traced inside a caller's jit (relative_object_pose, which checked it): one program serves every threshold
    if is_concrete(inlier_threshold) and not inlier_threshold > 0:
        raise ValueError(f"procrustes_ransac: inlier_threshold must be positive, got {inlier_threshold}")
    n = src.shape[0]
    if mask is None:
        mask = jnp.ones((n,), bool)
    else:
        check_shape("procrustes_ransac: mask", mask, (n,))
        mask = jnp.asarray(mask, bool)
    return _ransac_jit(key, src, dst, mask, num_hypotheses, sample_size, inlier_threshold, refine_iterations)


def _ransac_impl(key, src, dst, mask, num_hypotheses, sample_size, inlier_threshold, refine_iterations):
    n = src.shape[0]
    mask_f = mask.astype(src.dtype)
    num_usable = jnp.sum(mask.astype(jnp.int32))
    keys = jax.random.split(key, num_hypotheses)
    k = min(sample_size, n)
    # Gumbel top-k: a uniform sample without replacement among the usable entries.
    gumbel = jax.vmap(lambda kk: jax.random.gumbel(kk, (n,), src.dtype))(keys)
    gumbel = jnp.where(mask[None, :], gumbel, -jnp.inf)
    _, idx = jax.lax.top_k(gumbel, k)  # (H, k)

    def fit(ids):
        w = mask_f[ids]
        return _kabsch_core(src[ids], dst[ids], w)

    hyps = jax.vmap(fit)(idx)  # SE3 batch (H,)
    thr_sq = inlier_threshold**2

    def residuals(t: SE3):
        return jnp.sum((t.apply(src) - dst) ** 2, axis=-1)

    def inliers_of(t: SE3):
        return (residuals(t) < thr_sq) & mask

    def cost(t: SE3):
        # MSAC (Torr & Zisserman): truncated squared residuals.  A bare inlier count cannot tell a hypothesis
        # whose inliers sit at 4 mm from one at 1 mm; with many matches near the threshold it picked fits
        # 2-3 deg off that the refit kept (a rendered box, 96 matches: 2.6 deg off, now 0.16 deg).
        return jnp.sum(jnp.where(mask, jnp.minimum(residuals(t), thr_sq), 0.0))

    costs = jax.vmap(cost)(hyps)
    best = jnp.argmin(costs)
    t_best = hyps[best]
    c_best = costs[best]
    inl = inliers_of(t_best)
    for _ in range(refine_iterations):
        t_ref = _kabsch_core(src, dst, inl.astype(src.dtype))
        c_ref = cost(t_ref)
        # Keep the refit only if it lowers the cost.
        better = c_ref <= c_best
        t_best = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), t_ref, t_best)
        c_best = jnp.where(better, c_ref, c_best)
        inl = inliers_of(t_best)
    num_inliers = jnp.sum(inl.astype(jnp.int32))
    valid = (num_inliers >= 3) & (num_usable >= sample_size)
    ident = SE3.identity((), src.dtype)
    t_out = jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), t_best, ident)
    return t_out, inl, num_inliers, valid


_ransac_jit = jax.jit(_ransac_impl, static_argnums=(4, 5, 7))  # the threshold is traced: no recompile per value
