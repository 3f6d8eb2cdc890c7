"""ICP with fixed shapes: trimmed colour-aware point-to-point (``icp``) on two clouds, and projective
point-to-plane (``projective_icp``) of a cloud onto depth maps.

``projective_icp`` makes sparse RGB-D views geometrically consistent before Gaussians are fitted (the
role MASt3R's globally aligned point maps play in InstantSplat).  Each source point is paired with the
pixel it projects to in a destination depth map (KinectFusion's association: dense, O(N), no search),
and each step solves the linearised point-to-plane least squares.  Measured on Pick Mug exploration
views (noise-free depth, 4-12 mm / 0.4-1.5 deg relative errors in the reported poses), point-to-point
with nearest neighbours on 2,000 subsampled points *drifted* to 5 cm / 11 deg from the true relative
poses (in-plane sliding on the table, biased pairs at the partial-overlap borders), while
point-to-plane came within a fraction of a millimetre.  ``icp``'s brute-force neighbours (N x M
distances) are exact and fast for a few thousand points.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite, check_shape
from obact_jax.geometry.align import _kabsch_core
from obact_jax.geometry.camera import Camera, batch_cameras, depth_normals, depth_to_points, project
from obact_jax.geometry.se3 import SE3, SO3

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


def _p2pl_increment(moved, q, n, w):
    """The rigid increment (SE3 ()) minimising sum w (n . (R (p - c) + c + t - q))^2, linearised in the
    rotation about the weighted centroid c of the moved points (well conditioned far from the origin).
    Directions the pairs do not constrain (sliding along a plane) get a ~zero step, not a drift."""
    c = jnp.sum(w[:, None] * moved, 0) / jnp.maximum(jnp.sum(w), 1e-9)
    p = moved - c
    r = jnp.sum(n * (moved - q), -1)
    J = jnp.concatenate([jnp.cross(p, n), n], -1)  # (N, 6): d r / d (omega, t)
    A = J.T @ (w[:, None] * J)
    b = J.T @ (w * r)
    damp = 1e-4 * (jnp.trace(A) / 6.0 + 1e-12)
    x = -jnp.linalg.solve(A + damp * jnp.eye(6, dtype=A.dtype), b)
    R = SO3.exp(x[:3])
    return SE3.from_rotation_translation(R, c - R.apply(c) + x[3:])


def _projective_pairs(p_world, dst_pts, dst_nrm, dst_ok, T_world_dst: SE3, camera: Camera, max_distance):
    """Pair world points (N, 3) with the pixels they project to in one destination map (H, W, 3 camera-frame
    points and normals, H x W usable): (N, 3) paired points and normals in the world frame, (N,) kept, (N,)
    point-to-plane distance (inf where not kept).  A pair is kept when its distance along the normal is
    under ``max_distance`` and its full distance under ``max_distance`` plus 1.5 pixel footprints (the pixel
    centre lies up to ~0.7 px beside the projected point, which alone can exceed a fine threshold)."""
    q = T_world_dst.inverse() @ p_world
    uv, _, front = project(camera, q)
    col = jnp.floor(uv[:, 0]).astype(jnp.int32)
    row = jnp.floor(uv[:, 1]).astype(jnp.int32)
    inside = front & (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
    col = jnp.clip(col, 0, camera.width - 1)
    row = jnp.clip(row, 0, camera.height - 1)
    d, n = dst_pts[row, col], dst_nrm[row, col]
    plane = jnp.abs(jnp.sum(n * (q - d), -1))
    footprint = d[:, 2] / camera.fx
    near = jnp.linalg.norm(q - d, axis=-1) < max_distance + 1.5 * footprint
    keep = inside & dst_ok[row, col] & (plane < max_distance) & near
    R = T_world_dst.rotation().as_matrix()
    return T_world_dst @ d, n @ R.T, keep, jnp.where(keep, plane, jnp.inf)


def _projective_icp_impl(src, src_nrm, src_ok, dst_pts, dst_nrm, dst_ok, T_world_dst: SE3, cameras: Camera,
                         init: SE3, distances, iterations, min_normal_cos):
    """src (N, 3) world points with unit normals src_nrm (N, 3); J destination maps: dst_pts / dst_nrm
    (J, H, W, 3) camera frame, dst_ok (J, H, W), T_world_dst SE3 (J,), cameras with (J,) leaves; distances:
    static tuple, ``iterations`` steps each.  A pair whose normals differ by more than arccos(min_normal_cos)
    is dropped (KinectFusion's test: a point hidden from the map's camera lands on the occluding surface);
    each source point keeps the nearest of its J partners."""

    def pairs(T, thr):
        moved = T @ src
        moved_n = src_nrm @ T.rotation().as_matrix().T
        q, n, keep, dist = jax.vmap(lambda P, N, K, Tj, c: _projective_pairs(moved, P, N, K, Tj, c, thr))(
            dst_pts, dst_nrm, dst_ok, T_world_dst, cameras)  # (J, N, ...)
        agree = jnp.sum(n * moved_n[None], -1) > min_normal_cos
        keep = keep & agree
        dist = jnp.where(keep, dist, jnp.inf)
        best = jnp.argmin(dist, axis=0)
        pick = lambda a: jnp.take_along_axis(a, best[None, :, None], 0)[0]  # noqa: E731
        kept = src_ok & jnp.any(keep, 0)
        return moved, pick(q), pick(n), kept, jnp.min(dist, 0)

    def step(T, thr):
        moved, q, n, keep, _ = pairs(T, thr)
        inc = _p2pl_increment(moved, q, n, keep.astype(src.dtype))
        ok = (jnp.sum(keep) >= 6) & jnp.all(jnp.isfinite(inc.wxyz_xyz))
        return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), inc @ T, T), None

    T, _ = jax.lax.scan(step, init, jnp.repeat(jnp.asarray(distances, src.dtype), iterations))
    _, _, _, keep, dist = pairs(T, distances[-1])
    count = jnp.sum(keep)
    frac = count / jnp.maximum(jnp.sum(src_ok), 1)
    rmse = jnp.sqrt(jnp.sum(jnp.where(keep, dist**2, 0.0)) / jnp.maximum(count, 1))
    return T, rmse, frac


def projective_icp(src: Array, src_normals: Array, dst_points: Array, dst_normals: Array, T_world_dst: SE3,
                   cameras: Camera, *, src_mask: Array | None = None, dst_mask: Array | None = None,
                   init: SE3 | None = None, max_distances: tuple[float, ...] = (0.02, 0.01, 0.005, 0.003),
                   iterations: int = 8, max_normal_angle_deg: float = 30.0,
                   min_inlier_fraction: float = 0.1) -> ICPResult:
    """Align world points ``src`` onto J depth maps by projective point-to-plane ICP: T with ``T @ src`` on
    the surfaces the maps see.

    src, src_normals: (N, 3) world points and their unit normals; dst_points, dst_normals: (J, H, W, 3)
    camera-frame points and unit normals of each map (e.g. ``depth_to_points``, ``depth_normals``);
    dst_mask: (J, H, W) usable pixels; T_world_dst: SE3 (J,) the maps' OpenCV camera poses; cameras: one
    Camera shared by the maps or one with (J,) leaves.  Each source point
    pairs with the pixel it projects to in every map, keeping the nearest partner closer than the current
    threshold of ``max_distances`` (coarse to fine, ``iterations`` steps each) and whose normal is within
    ``max_normal_angle_deg`` of the source point's (normals of both must face their own cameras' side, as
    ``depth_to_points``-derived normals oriented to the camera do).  ``valid`` is False when
    fewer than ``min_inlier_fraction`` of the usable source points keep a partner at the end (then T is
    ``init``).
    """
    check_shape("src", src, (None, 3))
    check_finite("src", src)
    check_shape("src_normals", src_normals, (src.shape[0], 3))
    check_finite("src_normals", src_normals)
    check_shape("dst_points", dst_points, (None, cameras.height, cameras.width, 3))
    j = dst_points.shape[0]
    check_shape("dst_normals", dst_normals, (j, cameras.height, cameras.width, 3))
    check_finite("dst_points", dst_points)
    check_finite("dst_normals", dst_normals)
    if not isinstance(T_world_dst, SE3) or T_world_dst.wxyz_xyz.shape != (j, 7):
        raise ValueError(f"T_world_dst must be an SE3 batch of shape ({j},)")
    n = src.shape[0]
    src_mask = jnp.ones((n,), bool) if src_mask is None else jnp.asarray(src_mask, bool)
    check_shape("src_mask", src_mask, (n,))
    dst_mask = jnp.ones(dst_points.shape[:3], bool) if dst_mask is None else jnp.asarray(dst_mask, bool)
    check_shape("dst_mask", dst_mask, dst_points.shape[:3])
    distances = tuple(float(d) for d in max_distances)
    if not distances or not all(d > 0 for d in distances):
        raise ValueError(f"max_distances must be positive thresholds, got {max_distances!r}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    cams = batch_cameras(cameras, j)
    init = SE3.identity((), jnp.asarray(src).dtype) if init is None else init
    T, rmse, frac = _projective_icp_jit(jnp.asarray(src), jnp.asarray(src_normals), src_mask, jnp.asarray(dst_points),
                                        jnp.asarray(dst_normals), dst_mask, T_world_dst, cams, init, distances,
                                        int(iterations), float(np.cos(np.radians(max_normal_angle_deg))))
    valid = (frac >= min_inlier_fraction) & jnp.all(jnp.isfinite(T.wxyz_xyz))
    T = jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), T, init)
    return ICPResult(T, rmse, frac, valid)


_projective_icp_jit = jax.jit(_projective_icp_impl, static_argnums=(9, 10, 11))


_MIN_NORMAL_COS = float(np.cos(np.radians(30.0)))


@partial(jax.jit, static_argnames=("num", "iterations", "distances", "min_depth"))
def _register(key, depths, T_reported: SE3, cams: Camera, num, iterations, distances, min_depth):
    v = depths.shape[0]
    pts, valid = jax.vmap(depth_to_points)(depths, cams)  # (V, H, W, 3), (V, H, W)
    nrm, n_ok = jax.vmap(depth_normals)(pts, valid)
    # the gripper's fingers sit in front of every wrist camera at the same place: keep them out, or they
    # pull the views onto each other
    usable = valid & n_ok & (depths > min_depth)
    flat = usable.reshape(v, -1)
    num = min(num, flat.shape[1])  # small images: every pixel
    keys = jax.random.split(key, v)
    _, idx = jax.vmap(lambda k, f: jax.lax.top_k(jnp.where(f, jax.random.gumbel(k, f.shape), -jnp.inf), num))(
        keys, flat)
    src_cam = jnp.take_along_axis(pts.reshape(v, -1, 3), idx[..., None], 1)  # (V, num, 3)
    src_nrm = jnp.take_along_axis(nrm.reshape(v, -1, 3), idx[..., None], 1)
    src_ok = jnp.take_along_axis(flat, idx, 1)
    R = T_reported.rotation().as_matrix()
    ident = SE3.identity((), jnp.float32)
    T, overlap, rmse = [T_reported[0]], [jnp.ones((), jnp.float32)], [jnp.zeros((), jnp.float32)]
    for i in range(1, v):
        earlier = jax.tree_util.tree_map(lambda x: x[:i], cams)
        C, err, frac = _projective_icp_impl(T_reported[i] @ src_cam[i], src_nrm[i] @ R[i].T, src_ok[i], pts[:i],
                                            nrm[:i], usable[:i], SE3(jnp.stack([t.wxyz_xyz for t in T])), earlier,
                                            ident, distances, iterations, _MIN_NORMAL_COS)
        ok = (frac >= 0.1) & jnp.all(jnp.isfinite(C.wxyz_xyz))
        T.append(jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), C, ident) @ T_reported[i])
        overlap.append(jnp.where(ok, frac, 0.0))
        rmse.append(err)
    return SE3(jnp.stack([t.wxyz_xyz for t in T])), jnp.stack(overlap), jnp.stack(rmse)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ViewRegistration:
    """T_world_cam: SE3 (V,) corrected poses (view 0 as reported); overlap: (V,) fraction of each view's
    points paired at the last threshold (1 for view 0; 0 where the view kept its reported pose for want of
    overlap); rmse: (V,) their residual distance (m)."""

    T_world_cam: SE3
    overlap: Array
    rmse: Array


def register_views(key: Array, depths: Array, T_world_cam: SE3, camera: Camera, *, num_points: int = 2000,
                   iterations: int = 8, max_distances: tuple[float, ...] = (0.02, 0.01, 0.005, 0.003),
                   min_depth: float = 0.08) -> ViewRegistration:
    """Make V RGB-D views geometrically consistent: each view in turn is registered by ``projective_icp``
    onto the depth maps of the views before it (already corrected); view 0 keeps its reported pose, since
    only relative poses are observable.

    depths: (V, H, W) metres (0 = none); T_world_cam: SE3 (V,) reported OpenCV camera poses; camera: one
    Camera or one with (V,) leaves.  ``num_points`` pixels a view with depth beyond ``min_depth`` (the
    wrist camera's own gripper is nearer) are paired.  A view with under 10 % of its points paired keeps
    its reported pose.  On Pick Mug exploration views (full 320 x 240 frames) the reported relative poses
    are 4-12 mm / 0.4-1.5 deg off and the registered ones 0.1-0.3 mm / <= 0.05 deg; on 112 x 84 object
    windows (table and object only) it is less reliable, so register full frames.
    """
    depths = jnp.asarray(depths, jnp.float32)
    check_shape("depths", depths, (None, camera.height, camera.width))
    check_finite("depths", depths)
    v = depths.shape[0]
    if not isinstance(T_world_cam, SE3) or T_world_cam.wxyz_xyz.shape != (v, 7):
        raise ValueError(f"T_world_cam must be an SE3 batch of shape ({v},)")
    check_finite("T_world_cam", T_world_cam.wxyz_xyz)
    distances = tuple(float(d) for d in max_distances)
    if not distances or not all(d > 0 for d in distances):
        raise ValueError(f"max_distances must be positive thresholds, got {max_distances!r}")
    if num_points < 6 or iterations < 1:
        raise ValueError(f"num_points must be >= 6 and iterations >= 1, got {num_points}, {iterations}")
    cams = batch_cameras(camera, v)
    T, overlap, rmse = _register(key, depths, T_world_cam, cams, int(num_points), int(iterations), distances,
                                 float(min_depth))
    return ViewRegistration(T, overlap, rmse)
