r"""What a BC policy sees and commands on the simulated robot, in one place for recording and for the closed loop.

* image: the observer's wrist camera at the policy's size (``policy_image``), as its renderer reports it
  (sensor noise included);
* proprio (10,): the actor's end-effector pose from its *encoder readings* (nominal kinematics) in the
  observer camera frame, then its finger opening (0 closed .. 1 open) (``proprio_vector``);
* action (10,): the commanded end-effector target in that frame, then the commanded opening
  (``action_vector``; back to the actor's base with ``action_target``).

The camera frame is eq. 6's, with the pose of the camera in the actor's base as the robot *believes* it:
``T_A_C = (^O T_A)^-1 ^O T_EO ^EO T_C`` (``camera_in_actor_base``: believed bases, the observer's encoder
readings, the believed hand-eye).  The vector layout is ``imitation.frames``' (translation, the first two
rotation columns, gripper).  Host-side numpy: poses (..., 4, 4) float64, vectors float64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from obact_jax.geometry import Camera, host
from obact_jax.imitation import frames
from obact_jax.imitation.transfer import camera_in_actor_base as _camera_in_actor_base
from obact_jax.sim import aloha, kinematics, noise

STATE_DIM = ACTION_DIM = frames.POSE_ACTION_DIM
# one compiled program per batch shape: the eager FK dispatches ~30 small ops a call
_fk_ee_base = jax.jit(kinematics.fk_ee_base)


def camera_in_actor_base(calib: noise.Calibration, observer: str, actor: str, q_observer_true: np.ndarray) -> np.ndarray:
    """T_A_C (4, 4): the observer's wrist camera in the actor's base as the robot believes it, for the
    observer's true joints q_observer_true (6,) (read through its encoders)."""
    q_read = noise.measured_joints(calib, observer, jnp.asarray(q_observer_true, jnp.float32))
    T_O_EO = _fk_ee_base(q_read)
    b = calib.believed
    T_O_A = b[observer].T_world_base.inverse() @ b[actor].T_world_base
    return host.to_matrix(_camera_in_actor_base(T_O_EO, b[observer].T_ee_cam, T_O_A))


def pose_vector(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 9): translation, then the first two rotation columns (``frames.pose_to_vector``)."""
    T = np.asarray(T, np.float64)
    return np.concatenate([T[..., :3, 3], T[..., :3, 0], T[..., :3, 1]], -1)


def vector_pose(v: np.ndarray) -> np.ndarray:
    """(..., 9+) -> (..., 4, 4): Gram-Schmidt on the two columns (``frames.rotation_from_6d``)."""
    v = np.asarray(v, np.float64)
    a, b = v[..., 3:6], v[..., 6:9]
    x = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    T = np.zeros(v.shape[:-1] + (4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2] = x, y, np.cross(x, y)
    T[..., :3, 3] = v[..., :3]
    T[..., 3, 3] = 1.0
    return T


def ee_in_camera(q_read: np.ndarray, T_A_C: np.ndarray) -> np.ndarray:
    """The actor's end-effector in the camera frame, T_C_EA (..., 4, 4), from encoder readings (..., 6)."""
    T_A_EA = host.to_matrix(_fk_ee_base(jnp.asarray(q_read, jnp.float32)))
    return host.inv(np.asarray(T_A_C, np.float64)) @ T_A_EA


def proprio_vector(q_read: np.ndarray, opening, T_A_C: np.ndarray) -> np.ndarray:
    """(..., 10): the actor's end-effector (encoder readings q_read (..., 6), nominal kinematics) in the
    camera frame T_A_C (..., 4, 4), then its finger opening (...) (normalised)."""
    return np.concatenate([pose_vector(ee_in_camera(q_read, T_A_C)), np.asarray(opening, np.float64)[..., None]], -1)


def action_vector(T_A_EA: np.ndarray, opening, T_A_C: np.ndarray) -> np.ndarray:
    """(..., 10): commanded end-effector targets T_A_EA (..., 4, 4) in the actor's base -> camera frame, then
    the commanded opening (...)."""
    T_C = host.inv(np.asarray(T_A_C, np.float64)) @ np.asarray(T_A_EA, np.float64)
    return np.concatenate([pose_vector(T_C), np.asarray(opening, np.float64)[..., None]], -1)


def action_target(actions: np.ndarray, T_A_C: np.ndarray, frame: str = "camera") -> tuple[np.ndarray, np.ndarray]:
    """Policy actions (..., 10) -> (end-effector targets in the actor's base (..., 4, 4), openings (...)).
    frame: "camera" (eq. 6: through T_A_C (..., 4, 4)) or "robot" (already in the base)."""
    if frame not in ("camera", "robot"):
        raise ValueError(f"frame must be 'camera' or 'robot', got {frame!r}")
    T = vector_pose(actions)
    if frame == "camera":
        T = np.asarray(T_A_C, np.float64) @ T
    return T, np.asarray(actions, np.float64)[..., 9]


def to_robot_frame(vectors: np.ndarray, T_A_C: np.ndarray) -> np.ndarray:
    """Camera-frame pose vectors (..., 10) -> the actor's base frame (Table II's ablation)."""
    T = np.asarray(T_A_C, np.float64) @ vector_pose(vectors)
    return np.concatenate([pose_vector(T), np.asarray(vectors, np.float64)[..., 9:10]], -1)


def finger_opening(scene: aloha.AlohaScene, data: mujoco.MjData, arm: str) -> float:
    """The arm's measured finger opening, normalised (0 closed .. 1 open) as the gripper command is."""
    lo, hi = aloha.FINGER_RANGE
    return float((data.qpos[scene.finger_qpos_adr[arm][0]] - lo) / (hi - lo))


def policy_image(renderer, ts, data: mujoco.MjData, observer: str, camera: Camera) -> np.ndarray:
    """(H, W, 3) uint8: the observer's wrist camera at ``camera``'s size, as ``renderer`` reports it."""
    mujoco.mj_forward(ts.model, data)
    return renderer.render(data, f"{observer}/wrist", intrinsics=camera, depth=False, seg=False).rgb


__all__ = ["ACTION_DIM", "STATE_DIM", "action_target", "action_vector", "camera_in_actor_base", "ee_in_camera",
           "finger_opening", "policy_image", "pose_vector", "proprio_vector", "to_robot_frame", "vector_pose"]
