r"""Trajectory transfer (§III-D "AV Trajectory Transfer"): relative object pose and the frame chain.

Two parts, both pure functions that compose with jit/vmap:

1. ``relative_object_pose``: matches between the demonstration image and the test image
   (``uv_a`` = demo, ``uv_b`` = test) are lifted to 3-D with each image's depth and
   intrinsics and aligned with ``procrustes_ransac``.  The result is
   :math:`\Delta{}^C T_{obj}`: the rigid motion that maps object points expressed in the
   *demo* camera frame to the same object points expressed in the *test* camera frame,
   ``p_Ctest = delta_C_T_obj @ p_Cdemo``, i.e.
   ``delta_C_T_obj = T_Ctest_obj(test) @ inverse(T_Cdemo_obj(demo))``.

2. The frame chain of eqs. (2)-(5) that carries the demonstration's actor end-effector
   trajectory to the test scene.  Derivation (poses ``T_a_b`` map b -> a):

   * the object in the observer base at demo and test:
     ``T_O_obj(d) = T_O_C(d) T_C_obj(d)`` and ``T_O_obj(t) = T_O_C(t) T_C_obj(t)``, with
     ``T_O_C = T_O_EO @ T_EO_C`` (forward kinematics of the observer, then hand-eye);
   * the object displacement in O:
     ``Delta^O = T_O_obj(t) T_O_obj(d)^-1 = T_O_C(t) Delta^C T_C_O(d)``            (eqs. 2-3)
   * the same displacement in the actor base: ``Delta^A = T_A_O Delta^O T_O_A``      (eq. 4)
   * a grasp rigid with respect to the object gives
     ``T_A_EA(t) = T_A_obj(t) T_obj_EA = Delta^A T_A_EA(d)``                         (eq. 5)

   How this maps to the printed equations: eq. (2) forms a "virtual" observer pose
   ``T_O_EO(d) T_EO_C Delta^C T_C_EO`` and eq. (3) right-multiplies by ``T_EO_O(demo)``;
   together ``T_O_C(d) Delta^C T_C_O(d)``.  That is our ``Delta^O`` only when the camera
   does not move between demonstration and test (``T_O_C(t) = T_O_C(d)``), or if Delta^C
   is read as the displacement expressed in the *demo* camera frame,
   ``T_Cd_Ct Delta^C``.  With active vision the camera does move and the pose estimate
   from the two images is ``Delta^C`` as defined above, so we put the camera pose at the
   test view on the left.  Eq. (4)
   is printed as ``^O T_A Delta^O ^A T_O``; a displacement expressed in O is carried into
   A by conjugation with ``T_A_O`` on the left, so we read it as
   ``T_A_O Delta^O T_O_A`` (the printed order equals ours with ``^O T_A`` read as the
   pose of O in A).  Eq. (5) is used as printed.

3. Ambidextrous inference (the idea of eq. 6): express the demonstration trajectory in
   the observer camera frame at demo time, ``T_C_EA(d) = T_C_O(d) T_O_A T_A_EA(d)``.
   The object-relative motion then transfers as ``T_C_EA(t) = Delta^C T_C_EA(d)`` in the
   test camera frame, and ``T_A'_EA(t) = T_A'_O' T_O'_C(t) T_C_EA(t)`` re-expresses it for
   whichever arm acts at test (O', A' may be the other way round from the demo).  With
   the same roles this equals the eqs. (2)-(5) chain exactly.

Use the poses the robot *believes* (encoders, hand-eye calibration, base-to-base
calibration), never simulator truth.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from obact_jax._validate import check_finite, check_shape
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


_relative_pose_jit = jax.jit(_relative_pose_impl, static_argnums=(9, 10, 11, 13, 14, 15))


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
    is then the identity.  Nothing raises for degenerate data; bad shapes and arguments
    raise ValueError.  Returns RelativePose.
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
    return _relative_pose_jit(
        key, jnp.asarray(matches.uv_a, jnp.float32), jnp.asarray(matches.uv_b, jnp.float32),
        jnp.asarray(matches.confidence, jnp.float32), jnp.asarray(matches.valid, bool), depth_demo, depth_test,
        camera_demo, camera_test, int(num_hypotheses), int(sample_size), float(inlier_threshold),
        jnp.int32(min_inliers),
        interpolation, float(max_depth_step), int(refine_iterations))


# --------------------------------------------------------------------------- frame chain
def _as_se3(name: str, x) -> SE3:
    if not isinstance(x, SE3):
        raise ValueError(f"{name} must be an SE3, got {type(x).__name__}")
    return x


def camera_in_base(T_O_EO: SE3, T_EO_C: SE3) -> SE3:
    """Camera pose in the observer base, ``T_O_C = T_O_EO @ T_EO_C``. Batch shapes broadcast."""
    return _as_se3("T_O_EO", T_O_EO) @ _as_se3("T_EO_C", T_EO_C)


def object_displacement_in_base(T_O_EO_demo: SE3, T_O_EO_test: SE3, T_EO_C: SE3, delta_C_T_obj: SE3) -> SE3:
    """Eqs. (2)-(3), corrected for a moving camera: ``Delta^O = T_O_C(t) Delta^C T_C_O(d)``.

    All arguments SE3 (...,); returns Delta ^O T_obj (...,), which maps object points at
    demo time (in O) to the same points at test time (in O).
    """
    T_O_C_demo = camera_in_base(T_O_EO_demo, T_EO_C)
    T_O_C_test = camera_in_base(T_O_EO_test, T_EO_C)
    return T_O_C_test @ _as_se3("delta_C_T_obj", delta_C_T_obj) @ T_O_C_demo.inverse()


def displacement_to_actor_base(delta_O_T_obj: SE3, T_O_A: SE3) -> SE3:
    """Eq. (4): ``Delta^A = T_A_O Delta^O T_O_A`` (the displacement expressed in the actor base)."""
    T_O_A = _as_se3("T_O_A", T_O_A)
    return T_O_A.inverse() @ _as_se3("delta_O_T_obj", delta_O_T_obj) @ T_O_A


def apply_displacement(delta_T: SE3, T_demo: SE3) -> SE3:
    """Eq. (5): ``T(test) = Delta T(demo)`` for a trajectory T_demo (T,) (any frame, as long as
    the displacement is expressed in the same frame). Returns (T,)."""
    return _as_se3("delta_T", delta_T) @ _as_se3("T_demo", T_demo)


def transfer_trajectory(T_O_EO_demo: SE3, T_O_EO_test: SE3, T_EO_C: SE3, delta_C_T_obj: SE3, T_O_A: SE3,
                        T_A_EA_demo: SE3) -> SE3:
    """The full chain of eqs. (2)-(5), observer/actor roles as in the demonstration.

    T_O_EO_demo, T_O_EO_test: observer end-effector in its base at the demo / test view (());
    T_EO_C: hand-eye (()); delta_C_T_obj: Delta ^C T_obj (()); T_O_A: actor base in the
    observer base (()); T_A_EA_demo: demo actor trajectory in the actor base (T,).
    Returns T_A_EA_test (T,).
    """
    delta_O = object_displacement_in_base(T_O_EO_demo, T_O_EO_test, T_EO_C, delta_C_T_obj)
    return apply_displacement(displacement_to_actor_base(delta_O, T_O_A), T_A_EA_demo)


# --------------------------------------------------------------------------- camera-frame form (eq. 6 idea)
def trajectory_to_camera(T_A_EA: SE3, T_O_EO: SE3, T_EO_C: SE3, T_O_A: SE3) -> SE3:
    """Eq. (6): ``T_C_EA = T_C_EO T_EO_O T_O_A T_A_EA``: actor end-effector poses (T,) in the
    observer camera frame (the observer at T_O_EO, ()). Returns (T,)."""
    T_O_C = camera_in_base(T_O_EO, T_EO_C)
    return T_O_C.inverse() @ _as_se3("T_O_A", T_O_A) @ _as_se3("T_A_EA", T_A_EA)


def trajectory_from_camera(T_C_EA: SE3, T_O_EO: SE3, T_EO_C: SE3, T_O_A: SE3) -> SE3:
    """Inverse of eq. (6): ``T_A_EA = T_A_O T_O_EO T_EO_C T_C_EA`` (T,) for the arm whose base
    is A, with the camera on the other arm (base O, end-effector at T_O_EO)."""
    T_O_C = camera_in_base(T_O_EO, T_EO_C)
    return _as_se3("T_O_A", T_O_A).inverse() @ T_O_C @ _as_se3("T_C_EA", T_C_EA)


def transfer_in_camera(T_C_EA_demo: SE3, delta_C_T_obj: SE3) -> SE3:
    """Object-relative transfer in the camera frame: ``T_C_EA(t) = Delta^C T_C_EA(d)`` (T,).

    ``T_C_EA_demo`` is in the demo camera frame; the result is in the test camera frame."""
    return _as_se3("delta_C_T_obj", delta_C_T_obj) @ _as_se3("T_C_EA_demo", T_C_EA_demo)


def transfer_trajectory_ambidextrous(T_C_EA_demo: SE3, delta_C_T_obj: SE3, T_O_EO_test: SE3, T_EO_C_test: SE3,
                                     T_O_A_test: SE3) -> SE3:
    """Ambidextrous inference: a camera-frame demo trajectory to the *test* actor's base.

    T_C_EA_demo: (T,) from :func:`trajectory_to_camera` at demo time (whichever arm acted);
    delta_C_T_obj: Delta ^C T_obj between the demo and test images; T_O_EO_test,
    T_EO_C_test, T_O_A_test: the test-time observer's end-effector pose, hand-eye and the
    test actor's base in the test observer's base (roles may be swapped w.r.t. the demo).
    Returns T_A_EA_test (T,) in the test actor's base.
    """
    return trajectory_from_camera(transfer_in_camera(T_C_EA_demo, delta_C_T_obj), T_O_EO_test, T_EO_C_test,
                                  T_O_A_test)
