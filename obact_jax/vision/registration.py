"""Relative rigid pose between two RGB-D views of the same object from image matches.

Matches (``uv_a`` in image A, ``uv_b`` in image B) are lifted to camera-frame 3-D points with each
image's depth and intrinsics and aligned with ``procrustes_ransac``: the result ``T`` maps points in
camera A to the same points in camera B (``p_B = T @ p_A``).  Trajectory transfer uses it between the
demonstration and the test view (Delta ^C T_obj, §III-D); view planning uses it between a 3DGS
render (with its rendered depth) and the demonstration.  Pure functions; the core is jitted.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite, check_shape, is_concrete
from obact_jax.geometry.align import procrustes_ransac
from obact_jax.geometry.camera import Camera, unproject
from obact_jax.geometry.se3 import SE3
from obact_jax.vision.matching import Matches

Array = jax.Array


# --------------------------------------------------------------------------- depth lifting
def sample_depth(depth: Array, uv: Array, *, interpolation: str = "nearest", max_depth_step: float = 0.01):
    """Depth at pixel positions, with a validity flag.

    depth: (H, W) metres (0 or non-finite = no reading); uv: (M, 2) pixels (centres at +0.5).
    ``nearest`` reads the pixel containing uv.  ``bilinear`` interpolates the four nearest
    pixel centres and is valid only if all four are valid and within ``max_depth_step``
    of each other (so object/background edges are rejected rather than blended).
    Returns z (M,) (0 where invalid) and valid (M,) bool.  Jittable.
    """
    depth = jnp.asarray(depth)
    h, w = depth.shape
    good = jnp.isfinite(depth) & (depth > 0)
    d = jnp.where(good, depth, 0.0)
    if interpolation == "nearest":
        col = jnp.floor(uv[:, 0]).astype(jnp.int32)
        row = jnp.floor(uv[:, 1]).astype(jnp.int32)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        rc, cc = jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1)
        valid = inside & good[rc, cc]
        return jnp.where(valid, d[rc, cc], 0.0), valid
    if interpolation != "bilinear":
        raise ValueError(f"interpolation must be 'nearest' or 'bilinear', got {interpolation!r}")
    x = uv[:, 0] - 0.5
    y = uv[:, 1] - 0.5
    x0f, y0f = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0f, y - y0f
    x0, y0 = x0f.astype(jnp.int32), y0f.astype(jnp.int32)
    inside = (x0 >= 0) & (x0 + 1 < w) & (y0 >= 0) & (y0 + 1 < h)
    vals, oks = [], []
    for dy in (0, 1):
        for dx in (0, 1):
            r, c = jnp.clip(y0 + dy, 0, h - 1), jnp.clip(x0 + dx, 0, w - 1)
            vals.append(d[r, c])
            oks.append(good[r, c])
    vals = jnp.stack(vals, -1)  # (M, 4): (0,0), (0,1), (1,0), (1,1)
    ok = inside & jnp.all(jnp.stack(oks, -1), -1)
    ok = ok & ((jnp.max(vals, -1) - jnp.min(vals, -1)) <= max_depth_step)
    wts = jnp.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], -1)
    z = jnp.sum(wts * vals, -1)
    return jnp.where(ok, z, 0.0), ok


def lift_matches(matches: Matches, depth_demo: Array, depth_test: Array, camera_demo: Camera, camera_test: Camera,
                 *, interpolation: str = "nearest", max_depth_step: float = 0.01):
    """Lift matched pixels to camera-frame 3-D points with each image's depth.

    matches: Matches with uv_a in the demo image and uv_b in the test image (M rows);
    depth_demo, depth_test: (H, W) metres of each camera's size.
    Returns pts_demo (M, 3), pts_test (M, 3) (zeros where invalid) and mask (M,) bool
    (match valid and both depths valid).  Jittable.
    """
    uv_d = jnp.asarray(matches.uv_a, jnp.float32)
    uv_t = jnp.asarray(matches.uv_b, jnp.float32)
    z_d, ok_d = sample_depth(depth_demo, uv_d, interpolation=interpolation, max_depth_step=max_depth_step)
    z_t, ok_t = sample_depth(depth_test, uv_t, interpolation=interpolation, max_depth_step=max_depth_step)
    mask = jnp.asarray(matches.valid, bool) & ok_d & ok_t
    p_d = jnp.where(mask[:, None], unproject(camera_demo, uv_d, z_d), 0.0)
    p_t = jnp.where(mask[:, None], unproject(camera_test, uv_t, z_t), 0.0)
    return p_d, p_t, mask


# --------------------------------------------------------------------------- relative pose
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RelativePose:
    """Result of :func:`relative_object_pose`.

    delta_T_cam_obj: SE3 (), Delta ^C T_obj (demo-camera object points -> test-camera);
    identity when not valid.  num_inliers: () int32; num_lifted: () int32 correspondences
    with valid depth in both images; inlier_mask: (M,) bool; rmse: () float32 inlier
    residual (m); valid: () bool.
    """

    delta_T_cam_obj: SE3
    num_inliers: Array
    num_lifted: Array
    inlier_mask: Array
    rmse: Array
    valid: Array


def _relative_pose_impl(key, uv_a, uv_b, conf, mvalid, depth_demo, depth_test, camera_demo, camera_test,
                        num_hypotheses, sample_size, inlier_threshold, min_inliers, interpolation, max_depth_step,
                        refine_iterations):
    m = Matches(uv_a, uv_b, conf, mvalid)
    p_d, p_t, mask = lift_matches(m, depth_demo, depth_test, camera_demo, camera_test,
                                  interpolation=interpolation, max_depth_step=max_depth_step)
    t, inl, n_inl, ok = procrustes_ransac(key, p_d, p_t, num_hypotheses=num_hypotheses, sample_size=sample_size,
                                          inlier_threshold=inlier_threshold, mask=mask,
                                          refine_iterations=refine_iterations)
    res = jnp.sum((t.apply(p_d) - p_t) ** 2, -1)
    n_f = jnp.maximum(n_inl, 1).astype(res.dtype)
    rmse = jnp.sqrt(jnp.sum(jnp.where(inl, res, 0.0)) / n_f)
    valid = ok & (n_inl >= min_inliers)  # min_inliers is traced: changing it does not recompile
    ident = SE3.identity((), t.wxyz_xyz.dtype)
    t = jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), t, ident)
    return RelativePose(t, n_inl, jnp.sum(mask.astype(jnp.int32)), inl, rmse, valid)


# the inlier threshold and count are traced: roles (5 mm) and the registration (8 mm) share one program
_relative_pose_jit = jax.jit(_relative_pose_impl, static_argnums=(9, 10, 13, 14, 15))

# Depth images are zero-padded at the bottom and right up to multiples of this (the wrist camera's capture
# size, H x W), so the captures (roles, trajectory transfer) and the pipeline's smaller work renders
# (registration) share one compiled RANSAC program instead of one per image size (~3 s of XLA compile each
# on this CPU).  Zero depth reads as "no reading" and the intrinsics do not change, so no lifted point moves.
DEPTH_BUCKET = (240, 320)


def _pad_depth(depth: Array, camera: Camera, shape: tuple[int, int]) -> tuple[Array, Camera]:
    """(H, W) depth and its camera -> the depth zero-padded to ``shape`` and the camera of that size."""
    h, w = depth.shape
    if (h, w) == tuple(shape):
        return depth, camera
    widths = ((0, shape[0] - h), (0, shape[1] - w))
    # a concrete depth is padded in NumPy: jnp.pad compiled a program per image size on a cold run
    depth = jnp.asarray(np.pad(np.asarray(depth), widths)) if is_concrete(depth) else jnp.pad(depth, widths)
    return depth, dataclasses.replace(camera, width=shape[1], height=shape[0])


def relative_object_pose(key: Array, matches: Matches, depth_demo: Array, depth_test: Array, camera_demo: Camera,
                         camera_test: Camera, *, num_hypotheses: int = 256, inlier_threshold: float = 0.005,
                         max_matches: int | None = 512, sample_size: int = 4, min_inliers: int = 6,
                         interpolation: str = "nearest", max_depth_step: float = 0.01,
                         refine_iterations: int = 2) -> RelativePose:
    """Delta ^C T_obj from object matches lifted by depth, Procrustes in RANSAC (§III-D).

    key: PRNG key; matches: Matches, ``uv_a`` in the demo image, ``uv_b`` in the test image
    (restrict them to the object with the matcher's masks); depth_demo: (H_d, W_d) and
    depth_test: (H_t, W_t) metres, matching camera_demo / camera_test sizes.

    ``max_matches`` pads (or truncates to the most confident) the matches to a static
    size so repeated calls reuse one compiled program; None keeps the given size (then
    the matches must already be fixed-size for jit reuse).  ``valid`` is False with
    fewer than ``min_inliers`` inliers (no matches, no depth, or no consensus); the pose
    is then the identity.  Both depths are zero-padded to a common multiple of ``DEPTH_BUCKET`` (no result
    changes) so that calls at every image size share one program.  Nothing raises for degenerate data; bad
    shapes and arguments raise ValueError.  Returns RelativePose.
    """
    depth_demo, depth_test = jnp.asarray(depth_demo), jnp.asarray(depth_test)
    for name, dep, cam in (("depth_demo", depth_demo, camera_demo), ("depth_test", depth_test, camera_test)):
        if not isinstance(cam, Camera):
            raise ValueError(f"camera for {name} must be a Camera, got {type(cam).__name__}")
        check_shape(name, dep, (cam.height, cam.width))
        if not jnp.issubdtype(dep.dtype, jnp.floating):
            raise ValueError(f"{name} must be float metres, got dtype {dep.dtype}")
    if not isinstance(matches, Matches):
        raise ValueError(f"matches must be a Matches record, got {type(matches).__name__}")
    check_shape("matches.uv_a", matches.uv_a, (None, 2))
    check_shape("matches.uv_b", matches.uv_b, (matches.uv_a.shape[0], 2))
    check_finite("matches.uv_a", matches.uv_a)
    check_finite("matches.uv_b", matches.uv_b)
    if not inlier_threshold > 0:
        raise ValueError(f"inlier_threshold must be positive, got {inlier_threshold}")
    if num_hypotheses < 1:
        raise ValueError(f"num_hypotheses must be >= 1, got {num_hypotheses}")
    if sample_size < 3:
        raise ValueError(f"sample_size must be >= 3, got {sample_size}")
    if min_inliers < 3:
        raise ValueError(f"min_inliers must be >= 3, got {min_inliers}")
    if interpolation not in ("nearest", "bilinear"):
        raise ValueError(f"interpolation must be 'nearest' or 'bilinear', got {interpolation!r}")
    if max_matches is not None:
        if max_matches < sample_size:
            raise ValueError(f"max_matches must be >= sample_size ({sample_size}), got {max_matches}")
        matches = matches.pad(max_matches)
    elif matches.uv_a.shape[0] < sample_size:
        # Too few rows to even draw a sample: pad so RANSAC runs and reports valid=False.
        matches = matches.pad(sample_size)
    bh, bw = DEPTH_BUCKET
    shape = (-(-max(depth_demo.shape[0], depth_test.shape[0]) // bh) * bh,
             -(-max(depth_demo.shape[1], depth_test.shape[1]) // bw) * bw)
    depth_demo, camera_demo = _pad_depth(depth_demo, camera_demo, shape)
    depth_test, camera_test = _pad_depth(depth_test, camera_test, shape)
    return _relative_pose_jit(
        key, jnp.asarray(matches.uv_a, jnp.float32), jnp.asarray(matches.uv_b, jnp.float32),
        jnp.asarray(matches.confidence, jnp.float32), jnp.asarray(matches.valid, bool), depth_demo, depth_test,
        camera_demo, camera_test, int(num_hypotheses), int(sample_size), jnp.float32(inlier_threshold),
        jnp.int32(min_inliers),
        interpolation, float(max_depth_step), int(refine_iterations))


__all__ = ["sample_depth", "lift_matches", "RelativePose", "relative_object_pose"]
