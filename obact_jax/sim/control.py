"""Driving the MuJoCo physics of an ``AlohaScene`` on the host: one 50 Hz position-control step, the
normalised gripper command, and the world poses read back from an ``mujoco.MjData``.

Poses are NumPy (4, 4) float64 (``geometry.host``).  The batched, differentiable path is ``sim.batch``.
"""

from __future__ import annotations

import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.sim import aloha


def control_step(scene: aloha.AlohaScene, data: mujoco.MjData, ctrl: np.ndarray) -> None:
    """One 50 Hz control step: hold the position targets ``ctrl`` (nu,) for ``scene.config.n_substeps``
    physics steps."""
    data.ctrl[:] = ctrl
    mujoco.mj_step(scene.model, data, nstep=scene.config.n_substeps)


def gripper_target(opening) -> np.ndarray:
    """Normalised gripper command (...) (0 closed .. 1 open, clipped) -> finger joint target (...) m in
    ``aloha.FINGER_RANGE``."""
    o = np.clip(np.asarray(opening, np.float64), 0.0, 1.0)
    lo, hi = aloha.FINGER_RANGE
    return lo + o * (hi - lo)


def gripper_opening(target) -> np.ndarray:
    """Inverse of ``gripper_target``: finger joint target (...) m -> normalised opening (...)."""
    lo, hi = aloha.FINGER_RANGE
    return (np.asarray(target, np.float64) - lo) / (hi - lo)


def ee_pose_world(scene: aloha.AlohaScene, data: mujoco.MjData, arm: str) -> np.ndarray:
    """(4, 4) world pose of an arm's ee site (from the last mj_forward / mj_step)."""
    if arm not in aloha.ARMS:
        raise ValueError(f"arm must be one of {aloha.ARMS}, got {arm!r}")
    sid = scene.ee_site_id[arm]
    return host.pose(data.site_xmat[sid].reshape(3, 3), data.site_xpos[sid])


def body_pose(data: mujoco.MjData, body_id: int) -> np.ndarray:
    """(4, 4) world pose of body ``body_id`` (from the last mj_kinematics / mj_forward / mj_step)."""
    return host.pose(data.xmat[body_id].reshape(3, 3), data.xpos[body_id])
