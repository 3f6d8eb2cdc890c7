"""Batched damped-least-squares inverse kinematics for one ViperX-300s arm, in pure JAX.

Every target is solved from several seeds at once (the caller's configuration first, the rest uniform in
the joint limits), all vmapped in one jitted call; joint limits are enforced by clipping each step.  The
kept solution per target is the feasible seed closest to ``q_init`` (or the smallest residual when no
seed is feasible); ``feasible`` says whether it meets the tolerances.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite, check_shape
from obact_jax.geometry.se3 import SE3, SO3, skew
from obact_jax.sim import aloha
from obact_jax.sim.kinematics import ArmParams, fk_ee_base, fk_links

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """Static IK options.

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


def _solve_one(q0, target_pos, target_rot_inv, T_ee_tool: SE3, config: IKConfig):
    lo = jnp.asarray(aloha.JOINT_LIMITS[:, 0], q0.dtype)
    hi = jnp.asarray(aloha.JOINT_LIMITS[:, 1], q0.dtype)
    axes = jnp.asarray(aloha.JOINT_AXES, q0.dtype)
    w = config.rot_weight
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
        lam = config.damping + 0.05 * jnp.sum(r**2)
        dq = -jnp.linalg.solve(J.T @ J + lam * eye, J.T @ r)
        scale = jnp.minimum(1.0, config.max_step / jnp.maximum(jnp.max(jnp.abs(dq)), 1e-12))
        return jnp.clip(q + scale * dq, lo, hi)

    q = jax.lax.fori_loop(0, config.n_iters, body, q0)
    T = fk_ee_base(q) @ T_ee_tool
    pos_err = jnp.linalg.norm(T.translation() - target_pos)
    rot_err = jnp.linalg.norm((T.rotation() @ target_rot_inv).log())
    return q, pos_err, rot_err


@functools.partial(jax.jit, static_argnames=("config",))
def _solve_batch(key, T_base_tool: SE3, T_ee_tool: SE3, q_init: Array, config: IKConfig) -> IKResult:
    n = T_base_tool.batch_shape[0]
    lo = jnp.asarray(aloha.JOINT_LIMITS[:, 0], jnp.float32)
    hi = jnp.asarray(aloha.JOINT_LIMITS[:, 1], jnp.float32)
    rand = jax.random.uniform(key, (n, config.n_seeds - 1, 6), jnp.float32, 0.9 * lo, 0.9 * hi)
    seeds = jnp.concatenate([jnp.clip(q_init, lo, hi)[:, None, :], rand], axis=1)  # (N, S, 6)
    pos = T_base_tool.translation()
    rinv = T_base_tool.rotation().inverse().wxyz
    solve = jax.vmap(jax.vmap(lambda q0, p, r: _solve_one(q0, p, SO3(r), T_ee_tool, config), (0, None, None)),
                     (0, 0, 0))
    q, pe, re = solve(seeds, pos, rinv)  # (N, S, ...)
    ok = (pe <= config.pos_tol) & (re <= math.radians(config.rot_tol_deg))
    dist = jnp.sum((q - q_init[:, None, :]) ** 2, axis=-1)
    score = jnp.where(ok, dist, 1e6 + pe + config.rot_weight * re)
    best = jnp.argmin(score, axis=1)
    take = lambda a: jnp.take_along_axis(a, best[:, None], axis=1)[:, 0]
    qb = jnp.take_along_axis(q, best[:, None, None], axis=1)[:, 0]
    return IKResult(qb, take(pe), take(re), take(ok))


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
    q_init = jnp.asarray(q_init, jnp.float32)
    if q_init.shape == (6,):
        q_init = jnp.broadcast_to(q_init, (n, 6))
    check_shape("q_init", q_init, (n, 6))
    check_finite("q_init", q_init)
    T_base = params.T_world_base.inverse() @ targets
    # Residuals are measured at the target frame itself, so tolerances hold for the camera pose.
    tool = params.T_ee_cam if frame == "camera" else SE3.identity()
    # Pad N to a power of two (>= 8) so callers with varying batch sizes share a few compilations.
    n_pad = max(8, 1 << (n - 1).bit_length())
    pad = lambda x: jnp.concatenate([x, jnp.broadcast_to(x[:1], (n_pad - n, *x.shape[1:]))]) if n_pad > n else x
    x = pad(jnp.asarray(T_base.wxyz_xyz, jnp.float32))
    res = _solve_batch(key, SE3(x), SE3(jnp.asarray(tool.wxyz_xyz, jnp.float32)), pad(q_init), config)
    return jax.tree_util.tree_map(lambda a: a[:n], res)
