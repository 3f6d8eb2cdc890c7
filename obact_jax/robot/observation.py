"""What one wrist-camera capture hands the method: images, masks, intrinsics and the poses."""

from __future__ import annotations

import dataclasses

import numpy as np

from obact_jax.geometry import Camera
from obact_jax.sim.tasks.base import Task, TaskScene


@dataclasses.dataclass(frozen=True, eq=False)
class Observation:
    """One wrist-camera capture.  rgb: (H, W, 3) uint8; depth: (H, W) float32 m (0 = none);
    seg: (H, W) int32 scene label ids; obj_mask: (H, W) bool task-object pixels; camera: intrinsics;
    T_world_cam_reported / T_world_cam_true: (4, 4) OpenCV pose the robot reports / really has;
    q_true: (6,) the arm's real joints; arm: which wrist camera; key_visibility: fraction (0..1) of
    the task's key part visible (segmentation, 128 x 96); key_pixels: how many key-part pixels are visible
    (128 x 96; -1 if not measured)."""

    arm: str
    rgb: np.ndarray
    depth: np.ndarray
    seg: np.ndarray
    obj_mask: np.ndarray
    camera: Camera
    T_world_cam_reported: np.ndarray
    T_world_cam_true: np.ndarray
    q_true: np.ndarray
    key_visibility: float
    key_pixels: int = -1


def object_label_ids(task: Task, ts: TaskScene) -> np.ndarray:
    """Scene label ids of the task's own objects (not occluders or distractors), (k,) int."""
    labels = ts.scene.labels
    names = {o.label or o.name for o in task.objects(ts.config)}
    return np.array(sorted(labels.index(n) for n in names if n in labels), np.int64)
