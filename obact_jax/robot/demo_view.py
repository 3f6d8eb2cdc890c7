"""Recording the demonstration view: the observer's wrist camera at v*_demo in a reset scene.

The one recording of the demonstration image, used by ``obact demo`` / the pipeline benchmark and by the
trajectory-transfer demo (``evaluate.tt_demo``).  (``sim.tasks.episode.record_episode`` records whole ACT
episodes, with their own camera, and is not this.)
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from obact_jax.geometry import Camera
from obact_jax.robot.capture import capture
from obact_jax.robot.kinematics import camera_ik, true_joints
from obact_jax.robot.observation import Observation
from obact_jax.sim import noise
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.tasks.base import Task, TaskScene, TaskState


class DemoViewUnreachable(ValueError):
    """The observer cannot reach v*_demo in this scene (believed IK outside the camera tolerances):
    an image from elsewhere would make every error measured against v*_demo meaningless.
    pos_err: m, rot_err: deg of the best IK solution."""

    def __init__(self, message: str, pos_err: float, rot_err: float):
        super().__init__(message)
        self.pos_err = float(pos_err)
        self.rot_err = float(rot_err)


@dataclasses.dataclass(frozen=True, eq=False)
class DemoView:
    """A recorded demonstration view.  obs: the observer's capture at v*_demo; data: the physics state it
    was captured in (the reset scene with the observer placed; the caller may go on from it);
    ik_pos_err: m, ik_rot_err: deg of the believed camera IK to v*_demo."""

    obs: Observation
    data: mujoco.MjData
    ik_pos_err: float
    ik_rot_err: float


def record_demo_view(task: Task, ts: TaskScene, state: TaskState, calib: noise.Calibration,
                     renderer: SceneRenderer, camera: Camera, *, seed: int = 0) -> DemoView:
    """Reset ``state``, place the observer at v*_demo (camera IK with the believed calibration, ``seed``
    its IK seed; the arm is put there directly: a recording, no motion planning) and capture.

    Raises ``DemoViewUnreachable`` (a ValueError) when the observer cannot reach v*_demo in this scene.
    """
    T_world_cam = state.T_world_obj @ task.demo_view(state.demo_mirror)
    q_cmd, ok, pos_err, rot_err = camera_ik(calib, state.observer, T_world_cam[None], seed=seed)
    pe, re = float(np.asarray(pos_err).ravel()[0]), float(np.asarray(rot_err).ravel()[0])
    if not bool(np.asarray(ok).ravel()[0]):
        raise DemoViewUnreachable(
            f"state (seed {state.seed}): the observer ({state.observer}) cannot reach v*_demo in this scene (IK off "
            f"by {100 * pe:.1f} cm, {re:.1f} deg); use another seed", pe, re)
    data = task.reset(ts, state)
    task.place_arm(ts, data, state.observer, true_joints(calib, state.observer, q_cmd[0]))
    return DemoView(capture(renderer, task, ts, data, calib, state.observer, camera), data, pe, re)
