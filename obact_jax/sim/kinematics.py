"""Pure-JAX forward kinematics of the ViperX-300s arms (same numbers as ``aloha.py``).

Frames: ``base`` (the arm's base link), the six link frames, ``ee`` (the site between the finger pads),
and ``cam`` (the wrist camera, OpenCV axes).  ``ArmParams`` carries the two transforms that calibration
can get wrong (base in world, hand-eye), so the same functions give true or believed poses.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax.geometry.se3 import SE3, SO3
from obact_jax.sim import aloha

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ArmParams:
    """Calibration of one arm. T_world_base: SE3 (...,); T_ee_cam: SE3 (...,) (OpenCV camera in ee)."""

    T_world_base: SE3
    T_ee_cam: SE3


def _check_arm(arm: str) -> None:
    if arm not in aloha.ARMS:
        raise ValueError(f"arm must be one of {aloha.ARMS}, got {arm!r}")


def base_pose(arm: str) -> SE3:
    """True world pose of an arm's base, SE3 ()."""
    _check_arm(arm)
    return _base_pose(arm)


@functools.cache  # constants: built once, not by a dozen eager ops a call
def _base_pose(arm: str) -> SE3:
    q = aloha.BASE_QUAT[arm]
    return SE3(jnp.asarray(np.concatenate([q, aloha.BASE_POS[arm]]), jnp.float32))


@functools.cache
def T_ee_cam() -> SE3:
    """True hand-eye transform (pose of the OpenCV wrist camera in the ee frame), SE3 ()."""
    return SE3.from_matrix(jnp.asarray(aloha.T_ee_cam_matrix(), jnp.float32))


def arm_params(arm: str) -> ArmParams:
    """The true calibration of ``arm`` (what the simulator uses)."""
    return ArmParams(base_pose(arm), T_ee_cam())


# jitted: called from host code, the chain ran as ~100 eagerly compiled operations (about 2 s of a cold demo)
@jax.jit
def fk_links(q: Array) -> SE3:
    """Link poses in the base frame. q: (..., 6) radians -> SE3 (..., 7): the six links, then ee."""
    q = jnp.asarray(q)
    dtype = q.dtype if jnp.issubdtype(q.dtype, jnp.floating) else jnp.float32
    offsets = jnp.asarray(aloha.LINK_OFFSETS, dtype)
    axes = jnp.asarray(aloha.JOINT_AXES, dtype)
    T = SE3.identity(q.shape[:-1], dtype)
    out = []
    for i in range(6):
        joint = SE3.from_rotation_translation(SO3.exp(axes[i] * q[..., i : i + 1]), offsets[i])
        T = T @ joint
        out.append(T.wxyz_xyz)
    ee = T @ SE3.from_translation(jnp.asarray([aloha.EE_OFFSET, 0.0, 0.0], dtype))
    out.append(ee.wxyz_xyz)
    return SE3(jnp.stack(out, axis=-2))


@jax.jit
def _fk_between(q: Array, T_pre: SE3, T_post: SE3) -> SE3:
    """T_pre @ (ee in base at q) @ T_post: the one FK program the four entry points below share (each
    compiled the whole chain for itself, about 1.3 s of a cold run apiece); composing with the identity
    is exact in floating point."""
    return T_pre @ SE3(fk_links(q).wxyz_xyz[..., 6, :]) @ T_post


def _identity_like(q) -> SE3:
    """The identity SE3 () in q's float dtype (float32 for integer q)."""
    dtype = jnp.asarray(q).dtype
    return SE3.identity((), dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.float32)


def fk_ee_base(q: Array) -> SE3:
    """End-effector pose in the arm's base frame. q: (..., 6) -> SE3 (...,)."""
    eye = _identity_like(q)
    return _fk_between(q, eye, eye)


def fk_ee(q: Array, params: ArmParams) -> SE3:
    """End-effector pose in the world. q: (..., 6) -> SE3 (...,)."""
    return _fk_between(q, params.T_world_base, _identity_like(q))


def fk_camera(q: Array, params: ArmParams) -> SE3:
    """Wrist camera pose T_world_cam (OpenCV axes). q: (..., 6) -> SE3 (...,)."""
    return _fk_between(q, params.T_world_base, params.T_ee_cam)


def fk_camera_base(q: Array, params: ArmParams) -> SE3:
    """Wrist camera pose in the arm's base frame T_base_cam. q: (..., 6) -> SE3 (...,)."""
    return _fk_between(q, _identity_like(q), params.T_ee_cam)
