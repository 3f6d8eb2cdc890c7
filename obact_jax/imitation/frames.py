"""Camera-frame actions for AV behaviour cloning (paper eq. 6) as policy vectors, and the robot-frame ablation.

Eq. (6) expresses the actor end-effector pose in the observer camera frame C:

    ^C T_{E_A} = ^C T_{E_O}  ^{E_O} T_O  ^O T_A  ^A T_{E_A}

The frame chain itself lives in :mod:`obact_jax.imitation.transfer` (``trajectory_to_camera``,
``trajectory_from_camera``, ``camera_in_actor_base``); this module takes its result, the camera pose
in the actor base ``T_A_C = camera_in_actor_base(T_O_EO, T_EO_C, T_O_A)``, and writes eq. (6) as
``T_C_EA = (T_A_C)^-1 T_A_EA``.  Predicted camera-frame actions map back with ``T_A_EA = T_A_C T_C_EA``.

**Pose-action layout** (per arm, ``POSE_ACTION_DIM = 10`` numbers):
``[x, y, z, r11, r21, r31, r12, r22, r32, gripper]`` - translation in metres, the
first two *columns* of the rotation matrix (the continuous 6D rotation of Zhou et al.
2019; decoded by Gram-Schmidt), then the gripper opening (whatever unit the task
uses).  A camera pose input (robot-frame ablation) uses the first 9 numbers.

Frame modes (``ACTConfig.action_frame``):
* ``"camera"`` (ours): proprio and actions are eq. (6) camera-frame pose vectors.
* ``"robot"`` (Table II ablation): proprio and actions are actor-base-frame pose
  vectors and the camera pose ``T_A_C`` (9 numbers) is an extra policy input.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from obact_jax.geometry.se3 import SE3, SO3

Array = jax.Array

POSE_ACTION_DIM = 10
POSE_DIM = 9


# --------------------------------------------------------------------------- vector layout
def rotation_to_6d(r: SO3) -> Array:
    """(...,) rotation -> (..., 6): first column then second column of the matrix."""
    m = r.as_matrix()
    return jnp.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def rotation_from_6d(v: Array) -> SO3:
    """(..., 6) -> rotation by Gram-Schmidt (any non-degenerate input maps to a valid rotation)."""
    a, b = v[..., :3], v[..., 3:6]
    x = a / jnp.maximum(jnp.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b - jnp.sum(x * b, axis=-1, keepdims=True) * x
    y = b / jnp.maximum(jnp.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    z = jnp.cross(x, y)
    return SO3.from_matrix(jnp.stack([x, y, z], axis=-1))


def pose_to_vector(T: SE3) -> Array:
    """SE3 (...,) -> (..., 9) = translation (3) + 6D rotation (6)."""
    return jnp.concatenate([T.translation(), rotation_to_6d(T.rotation())], axis=-1)


def vector_to_pose(v: Array) -> SE3:
    """(..., 9+) -> SE3 from the first 9 numbers."""
    return SE3.from_rotation_translation(rotation_from_6d(v[..., 3:9]), v[..., :3])


def pose_action(T: SE3, gripper: Array) -> Array:
    """(SE3 (...,), gripper (...,)) -> (..., 10) pose-action vector."""
    return jnp.concatenate([pose_to_vector(T), jnp.asarray(gripper)[..., None].astype(T.wxyz_xyz.dtype)], -1)


def split_pose_action(v: Array) -> tuple[SE3, Array]:
    """(..., 10) -> (SE3 (...,), gripper (...,))."""
    return vector_to_pose(v), v[..., 9]


# --------------------------------------------------------------------------- frame modes
def encode_poses(frame: str, T_A_EA: SE3, gripper: Array, T_A_C: SE3) -> tuple[Array, Array | None]:
    """Actor poses (base frame) -> policy vectors for a frame mode.

    T_A_EA: (...,) actor end-effector poses; gripper: (...,); T_A_C: camera pose in the
    actor base, broadcastable (fixed per episode in the paper: the observer holds still).
    Returns (vectors (..., 10), camera_pose (..., 9) or None):
    'camera' -> eq. (6) vectors and None; 'robot' -> base-frame vectors and pose_to_vector(T_A_C).
    """
    if frame == "camera":
        return pose_action(T_A_C.inverse() @ T_A_EA, gripper), None
    if frame == "robot":
        vec = pose_action(T_A_EA, gripper)
        cam = jnp.broadcast_to(pose_to_vector(T_A_C), (*vec.shape[:-1], POSE_DIM))
        return vec, cam
    raise ValueError(f"frame must be 'camera' or 'robot', got {frame!r}")


def decode_actions(frame: str, actions: Array, T_A_C: SE3) -> tuple[SE3, Array]:
    """Policy action vectors (..., 10) -> (actor-base poses T_A_EA (...,), gripper (...,))."""
    T, grip = split_pose_action(actions)
    if frame == "camera":
        return T_A_C @ T, grip
    if frame == "robot":
        return T, grip
    raise ValueError(f"frame must be 'camera' or 'robot', got {frame!r}")
