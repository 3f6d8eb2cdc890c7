"""Batched damped-least-squares inverse kinematics for one ViperX-300s arm, in pure JAX.

Every target is solved from several seeds at once (the caller's configuration first, the rest uniform in
the joint limits): each (target, seed) pair is one row, and all rows descend in one jitted call, vmapped,
with joint limits enforced by clipping each step.  The rows are padded to one of two sizes (``ROW_BUCKETS``;
larger batches run in chunks of the larger) and the ``IKConfig`` numbers are traced, so every caller shares
two compiled programs.
The kept solution per target (chosen on the host) is the feasible seed closest to ``q_init`` (or the
smallest residual when no seed is feasible); ``feasible`` says whether it meets the tolerances.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite, check_shape
from obact_jax.geometry import host
from obact_jax.geometry.se3 import SE3, SO3, skew
from obact_jax.sim import aloha
from obact_jax.sim.kinematics import ArmParams, fk_ee_base, fk_links

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """IK options (frozen; the rows are n_seeds per target, every number below is traced, not compiled in).

    n_seeds: starts per target (the first is ``q_init``).  n_iters: Gauss-Newton steps per seed.
    damping: lambda of (J^T J + lambda I).  max_step: largest joint step (rad, inf-norm) per iteration.
    rot_weight: metres per radian when position and rotation residuals are combined.
    pos_tol (m) and rot_tol_deg: the feasibility tolerances.
    """

    n_seeds: int = 8
    n_iters: int = 60
    damping: float = 1e-4
    max_step: float = 0.4
    rot_weight: float = 0.3
    pos_tol: float = 1e-3
    rot_tol_deg: float = 0.5

    def __post_init__(self):
        if self.n_seeds < 1 or self.n_iters < 1:
            raise ValueError(f"n_seeds and n_iters must be >= 1, got {self.n_seeds}, {self.n_iters}")
        if not (self.damping >= 0 and self.max_step > 0 and self.rot_weight > 0):
            raise ValueError("damping must be >= 0, max_step and rot_weight > 0")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IKResult:
    """q: (N, 6) joints; pos_err: (N,) m; rot_err: (N,) rad; feasible: (N,) bool (within tolerances)."""

    q: Array
    pos_err: Array
    rot_err: Array
    feasible: Array


def _so3_left_jacobian_inv(phi):
    """Inverse left Jacobian of SO(3) at axis-angle phi (3,) -> (3, 3); Taylor-safe near 0."""
    th_sq = jnp.sum(phi**2)
    small = th_sq < 1e-6
    th = jnp.sqrt(jnp.where(small, 1.0, th_sq))
    sin = jnp.sin(th)
    safe_sin = jnp.where(jnp.abs(sin) < 1e-6, 1e-6, sin)  # theta -> pi: the error is huge anyway
    c = jnp.where(small, 1.0 / 12.0, 1.0 / jnp.where(small, 1.0, th_sq) - (1.0 + jnp.cos(th)) / (2.0 * th * safe_sin))
    W = skew(phi)
    return jnp.eye(3, dtype=phi.dtype) - 0.5 * W + c * (W @ W)


def _solve_one(q0, target_pos, target_rot_inv, T_ee_tool: SE3, knobs):
    """One seed's Gauss-Newton descent; ``knobs`` (4,) = (n_iters, damping, max_step, rot_weight), traced so
    that every IKConfig of the same row bucket shares one compiled program."""
    lo = jnp.asarray(aloha.JOINT_LIMITS[:, 0], q0.dtype)
    hi = jnp.asarray(aloha.JOINT_LIMITS[:, 1], q0.dtype)
    axes = jnp.asarray(aloha.JOINT_AXES, q0.dtype)
    n_iters, damping, max_step, w = knobs[0].astype(jnp.int32), knobs[1], knobs[2], knobs[3]
    eye = jnp.eye(6, dtype=q0.dtype)

    def residual_and_jacobian(q):
        links = fk_links(q)  # (7,) base-frame poses
        x = links.wxyz_xyz  # (7, 7)
        tool = SE3(x[6]) @ T_ee_tool  # the frame being placed (ee or camera)
        p_ee = tool.translation()
        dp = p_ee - target_pos
        # Rotation error in the base frame, log(R(q) R_t^T): a joint turns R on the left about its
        # axis a_i, so d log / dq_i = J_l^{-1}(log) a_i (geometric Jacobian, no autodiff).
        dr = (tool.rotation() @ target_rot_inv).log()
        a = SO3(x[:6, :4]).apply(axes)  # joint axes in the base frame (6, 3)
        jv = jnp.cross(a, p_ee - x[:6, 4:])
        J = jnp.concatenate([jv, w * (a @ _so3_left_jacobian_inv(dr).T)], axis=1).T  # (6 residuals, 6 joints)
        return jnp.concatenate([dp, w * dr]), J

    def body(_, q):
        r, J = residual_and_jacobian(q)
        # Damping grows with the residual (Levenberg-Marquardt-like) so far targets take safe steps.
        lam = damping + 0.05 * jnp.sum(r**2)
        dq = -jnp.linalg.solve(J.T @ J + lam * eye, J.T @ r)
        scale = jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(dq)), 1e-12))
        return jnp.clip(q + scale * dq, lo, hi)

    q = jax.lax.fori_loop(0, n_iters, body, q0)
    T = fk_ee_base(q) @ T_ee_tool
    pos_err = jnp.linalg.norm(T.translation() - target_pos)
    rot_err = jnp.linalg.norm((T.rotation() @ target_rot_inv).log())
    return q, pos_err, rot_err


# Rows (targets x seeds) are padded to one of these sizes, and a batch larger than the largest runs as
# chunks of it, so the IK of every caller and IKConfig shares two compiled programs (a cold ``obact demo``
# compiled six at first, ~4.7 s each; then three, 64 / 512 / 4096 rows, 8.0 s in all: measured with
# ``benchmarks/profile_compiles.py``).  Chunks cost no run time: 4096 rows took 780 ms as one call and 645 ms
# as eight calls of 512 (medians of 5, idle, 2026-12-18).
ROW_BUCKETS = (64, 512)
_LO, _HI = aloha.JOINT_LIMITS[:, 0].astype(np.float32), aloha.JOINT_LIMITS[:, 1].astype(np.float32)  # host side


def _row_bucket(rows: int) -> int:
    """The padded row count of a batch of ``rows``: a bucket, or a multiple of the largest (run in chunks)."""
    for b in ROW_BUCKETS:
        if rows <= b:
            return b
    return -(-rows // ROW_BUCKETS[-1]) * ROW_BUCKETS[-1]


@jax.jit
def _solve_rows(seeds: Array, T_base_tool: SE3, T_ee_tool: SE3, knobs: Array):
    """seeds (R, 6), T_base_tool SE3 (R,) targets in the arm's base frame, T_ee_tool SE3 (), knobs (4,) ->
    q (R, 6), pos_err (R,), rot_err (R,): every row descended independently."""
    pos = T_base_tool.translation()
    rinv = T_base_tool.rotation().inverse().wxyz
    solve = jax.vmap(lambda q0, p, r: _solve_one(q0, p, SO3(r), T_ee_tool, knobs))
    return solve(seeds, pos, rinv)


def _random_seeds(key, shape: tuple[int, ...]) -> np.ndarray:
    """Uniform starts in 90 % of the joint limits, (..., 6) float32, drawn by NumPy from the key's bits (a
    jax.random draw compiled a threefry program per shape, ~1.2 s each on a cold run)."""
    bits = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    rng = np.random.default_rng(np.asarray(bits, np.uint32).ravel())
    return rng.uniform(0.9 * _LO, 0.9 * _HI, shape).astype(np.float32)


def _solve_batch(key, T_base_tool: np.ndarray, T_ee_tool: np.ndarray, q_init: np.ndarray,
                 config: IKConfig) -> IKResult:
    """T_base_tool (N, 7) wxyz_xyz targets, T_ee_tool (7,), q_init (N, 6) -> the best seed per target."""
    n, s = T_base_tool.shape[0], config.n_seeds
    rand = _random_seeds(key, (n, s - 1, 6))
    seeds = np.concatenate([np.clip(q_init, _LO, _HI)[:, None, :], rand], axis=1).reshape(n * s, 6)
    rows = _row_bucket(n * s)
    targets = np.repeat(T_base_tool, s, axis=0)
    pad = lambda x: np.concatenate([x, np.broadcast_to(x[:1], (rows - n * s, *x.shape[1:]))])  # noqa: E731
    knobs = np.array([config.n_iters, config.damping, config.max_step, config.rot_weight], np.float32)
    seeds, targets, tool = pad(seeds), pad(targets), SE3(T_ee_tool)
    chunk = min(rows, ROW_BUCKETS[-1])
    parts = [_solve_rows(seeds[i:i + chunk], SE3(targets[i:i + chunk]), tool, knobs) for i in range(0, rows, chunk)]
    q, pe, re = (np.concatenate([np.asarray(p[j]) for p in parts]) for j in range(3))
    q = q[: n * s].reshape(n, s, 6)
    pe, re = pe[: n * s].reshape(n, s), re[: n * s].reshape(n, s)
    ok = (pe <= np.float32(config.pos_tol)) & (re <= np.float32(math.radians(config.rot_tol_deg)))
    dist = np.sum((q - q_init[:, None, :]) ** 2, axis=-1)
    score = np.where(ok, dist, np.float32(1e6) + pe + np.float32(config.rot_weight) * re)
    best = np.argmin(score, axis=1)
    take = lambda a: a[np.arange(n), best]  # noqa: E731
    return IKResult(take(q), take(pe), take(re), take(ok))


def solve_ik(
    key: Array,
    targets: SE3,
    params: ArmParams,
    *,
    frame: str = "ee",
    q_init: Array | None = None,
    config: IKConfig = IKConfig(),
) -> IKResult:
    """Solve IK for N world-frame targets of one arm.

    key: PRNG key for the random seeds.  targets: SE3 (N,) world poses of the ``frame``: 'ee' (the
    end-effector site) or 'camera' (the OpenCV wrist camera, through ``params.T_ee_cam``).
    params: the arm's calibration (true or believed) giving T_world_base and T_ee_cam.
    q_init: (6,) or (N, 6) current joints (first seed, and ties go to the closest); default HOME_JOINTS.
    Returns IKResult with q (N, 6) float32 inside the joint limits; pos_err / rot_err are those of the
    ``frame`` (so a feasible camera target is met to the tolerances at the camera).
    """
    if not isinstance(targets, SE3):
        raise ValueError(f"targets must be an SE3, got {type(targets).__name__}")
    if frame not in ("ee", "camera"):
        raise ValueError(f"frame must be 'ee' or 'camera', got {frame!r}")
    if len(targets.batch_shape) != 1 or targets.batch_shape[0] == 0:
        raise ValueError(f"targets must have batch shape (N,) with N >= 1, got {targets.batch_shape}")
    check_finite("targets", targets.wxyz_xyz)
    n = targets.batch_shape[0]
    if q_init is None:
        q_init = np.broadcast_to(aloha.HOME_JOINTS, (n, 6))
    q_init = np.asarray(q_init, np.float32)
    if q_init.shape == (6,):
        q_init = np.broadcast_to(q_init, (n, 6))
    check_shape("q_init", q_init, (n, 6))
    check_finite("q_init", q_init)
    # Residuals are measured at the target frame itself, so tolerances hold for the camera pose.
    tool = params.T_ee_cam if frame == "camera" else SE3.identity()
    # the targets in the base frame, host-side in float64 (eagerly in JAX it compiled a program per N)
    T_base = host.pose_to_wxyz_xyz(host.inv(host.to_matrix(params.T_world_base)) @ host.to_matrix(targets))
    return _solve_batch(key, T_base.astype(np.float32), np.asarray(tool.wxyz_xyz, np.float32), q_init, config)
