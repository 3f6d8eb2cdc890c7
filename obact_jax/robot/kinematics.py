"""What the robot believes about its own arms: camera IK with the believed calibration, where commanded
readings really put the joints, and the camera and end-effector poses it reports.

Calibration (``sim.noise``): the robot plans with its *believed* hand-eye and base poses and commands
encoder readings; the joints really go to ``command_to_true(reading)``; the reported camera pose is
the believed forward kinematics of the readings.  The simulator (truth) only renders and scores.

Host-side numpy (4, 4) float64 poses, like ``sim.tasks``; the jitted part is the IK.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from obact_jax.geometry import SE3, host
from obact_jax.sim import aloha, ik, noise
from obact_jax.sim.kinematics import fk_ee_base
from obact_jax.sim.tasks.base import IK_CAMERA, camera_ik_batch

IK_LOCAL = ik.IKConfig(n_seeds=1, n_iters=100)  # only from q_init: stays on its IK branch


def camera_ik(calib: noise.Calibration, arm: str, T_world_cam: np.ndarray, seed: int = 0,
              q_init: np.ndarray | None = None, local: bool = False, config: ik.IKConfig = IK_CAMERA):
    """Encoder readings placing ``arm``'s camera at T_world_cam (N, 4, 4) *as the robot believes*.

    local: descend from ``q_init`` only (its IK branch: no far-away solution that sweeps the arm
    through the scene); targets it misses are then solved again with ``config``'s seeds.
    config: the IK settings (default: the tasks' camera-placement IK, 64 seeds).
    Returns q_command (N, 6) readings, reachable (N,) bool (believed error within the task's camera
    tolerances), pos_err (N,) m, rot_err (N,) deg.
    """
    T = np.asarray(T_world_cam, np.float64)
    if local:
        if q_init is None:
            raise ValueError("camera_ik(local=True) needs q_init")
        q, ok, pe, re = _camera_ik(calib, arm, T, seed, q_init, IK_LOCAL)
        if not ok.all():
            q2, ok2, pe2, re2 = _camera_ik(calib, arm, T, seed, q_init, config)
            use = ~ok & ok2
            q[use], ok[use], pe[use], re[use] = q2[use], ok2[use], pe2[use], re2[use]
        return q, ok, pe, re
    return _camera_ik(calib, arm, T, seed, q_init, config)


def _camera_ik(calib, arm, T, seed, q_init, config):
    # the tasks' camera IK (one front end) with the believed kinematics instead of the nominal ones
    return camera_ik_batch(arm, T, seed, params=calib.believed[arm], q_init=q_init, config=config)


def true_joints(calib: noise.Calibration, arm: str, q_command: np.ndarray) -> np.ndarray:
    """Where commanded readings really put the joints, (..., 6) float64, clipped to the joint limits (a
    command at a limit with an encoder offset cannot drive the joint past its stop: exploration view 3's
    wrist angle sits at the limit, and unclipped its path was always refused)."""
    q = np.asarray(noise.command_to_true(calib, arm, jnp.asarray(q_command, jnp.float32)), np.float64)
    return np.clip(q, aloha.JOINT_LIMITS[:, 0], aloha.JOINT_LIMITS[:, 1])


def reported_camera_pose(calib: noise.Calibration, arm: str, q_true: np.ndarray) -> np.ndarray:
    """The camera pose the robot reports for true joints q_true (6,): (4, 4)."""
    return host.to_matrix(noise.believed_camera_pose(calib, arm, jnp.asarray(q_true, jnp.float32)))


def true_camera_pose(calib: noise.Calibration, arm: str, q_true: np.ndarray) -> np.ndarray:
    """The camera pose true joints q_true (6,) really give (simulator truth): (4, 4)."""
    return host.to_matrix(noise.true_camera_pose(calib, arm, jnp.asarray(q_true, jnp.float32)))


def believed_ee_base(calib: noise.Calibration, arm: str, q_true: np.ndarray) -> SE3:
    """Believed end-effector poses in the arm's base (FK of encoder readings). q_true: (..., 6) -> SE3 (...,)."""
    return fk_ee_base(noise.measured_joints(calib, arm, jnp.asarray(q_true, jnp.float32)))


def believed_base_to_base(calib: noise.Calibration, observer: str, actor: str) -> SE3:
    """^O T_A as the robot believes it: T_O_A = T_world_O^-1 T_world_A (believed bases), SE3 ()."""
    b = calib.believed
    return b[observer].T_world_base.inverse() @ b[actor].T_world_base
