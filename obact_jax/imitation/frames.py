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

Recorded episodes store the camera-frame vectors and ``camera_pose`` (``T_A_C``); :func:`episode_in_frame`
turns one into the vectors of a frame mode.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax.geometry.se3 import SE3, SO3
from obact_jax.imitation.dataset import Episode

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


FRAMES = ("camera", "robot")


def episode_in_frame(episode: Episode, frame: str) -> Episode:
    """A recorded episode (camera-frame vectors, as ``obact collect`` writes) in a frame mode.

    episode: proprio (T, 10) and action (T, 10) eq. (6) camera-frame pose-action vectors, camera_pose
    (T, 9) = ``pose_to_vector(T_A_C)`` (required for 'robot').
    'camera': returned unchanged.  'robot': proprio and action become actor-base vectors,
    ``T_A_EA = T_A_C T_C_EA`` frame by frame (the gripper entry is copied), and camera_pose is kept as
    the policy's extra input.  Returns an Episode of the same shapes (float32).
    """
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    if frame == "camera":
        return episode
    if episode.camera_pose is None:
        raise ValueError("frame 'robot' needs the episode's camera_pose (T, 9), and it has none")
    for name in ("proprio", "action"):
        dim = getattr(episode, name).shape[1]
        if dim != POSE_ACTION_DIM:
            raise ValueError(f"frame 'robot' converts pose-action vectors of {POSE_ACTION_DIM} numbers; "
                             f"episode.{name} has {dim}")
    t = len(episode)
    rows = max(64, 1 << (t - 1).bit_length())  # pad to a power of two: a few compiles for all episode lengths
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], rows - t, axis=0)])
    proprio, action = _camera_to_base_jit(jnp.asarray(pad(episode.camera_pose)), jnp.asarray(pad(episode.proprio)),
                                          jnp.asarray(pad(episode.action)))
    return dataclasses.replace(episode, proprio=np.asarray(proprio)[:t], action=np.asarray(action)[:t])


@jax.jit
def _camera_to_base_jit(camera_pose, *vectors):
    """camera_pose (N, 9) = T_A_C; each vector (N, 10) camera-frame -> (N, 10) actor-base, T_A_C T_C_EA."""
    T_A_C = vector_to_pose(camera_pose)
    out = []
    for v in vectors:
        T_C_EA, grip = split_pose_action(v)
        out.append(pose_action(T_A_C @ T_C_EA, grip))
    return tuple(out)
