"""Capturing a wrist-camera observation with the pose the robot reports."""

from __future__ import annotations

import mujoco
import numpy as np

from obact_jax.geometry import Camera, host
from obact_jax.robot.kinematics import reported_camera_pose
from obact_jax.robot.observation import Observation, object_label_ids
from obact_jax.sim import noise
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.tasks.base import Task, TaskScene


def capture(renderer: SceneRenderer, task: Task, ts: TaskScene, data: mujoco.MjData, calib: noise.Calibration,
            arm: str, camera: Camera) -> Observation:
    """Render ``arm``'s wrist camera at the current physics state, with the pose the robot reports."""
    mujoco.mj_forward(ts.model, data)
    res = renderer.render(data, f"{arm}/wrist", intrinsics=camera)
    q_true = data.qpos[ts.scene.arm_qpos_adr[arm]].copy()
    obj = np.isin(res.seg, object_label_ids(task, ts))
    frac, pixels = task.wrist_key_view(ts, data, arm)
    return Observation(
        arm=arm, rgb=res.rgb, depth=res.depth, seg=res.seg, obj_mask=obj, camera=camera,
        T_world_cam_reported=reported_camera_pose(calib, arm, q_true),
        T_world_cam_true=renderer.camera_matrix(data, f"{arm}/wrist"), q_true=q_true,
        key_visibility=float(frac), key_pixels=int(pixels),
    )
