"""The robot side of the active-vision loop: reach a camera pose with what the robot believes, drive
arms through the physics, and capture a wrist-camera observation with the pose the robot reports.

Calibration (``sim.noise``): the robot plans with its *believed* hand-eye and base poses and commands
encoder readings; the joints really go to ``command_to_true(reading)``; the reported camera pose is
the believed forward kinematics of the readings.  The simulator (truth) only renders and scores.

Host-side numpy (4, 4) float64 poses, like ``sim.tasks``; the jitted parts are IK and the rasteriser.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.geometry import Camera
from obact_jax.sim import aloha, ik, motion, noise
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim import control
from obact_jax.sim.tasks.base import IK_CAMERA, CAMERA_POS_TOL, CAMERA_ROT_TOL_DEG, Task, TaskScene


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
    r = ik.solve_ik(jax.random.PRNGKey(seed), host.to_se3(T), calib.believed[arm], frame="camera", q_init=q_init,
                    config=config)
    pe, re = np.asarray(r.pos_err, np.float64), np.degrees(np.asarray(r.rot_err, np.float64))
    return np.asarray(r.q, np.float64), (pe <= CAMERA_POS_TOL) & (re <= CAMERA_ROT_TOL_DEG), pe, re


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
    return host.to_matrix(noise.true_camera_pose(calib, arm, jnp.asarray(q_true, jnp.float32)))


def plan_moves(checker: motion.CollisionChecker, data: mujoco.MjData, goals: dict) -> dict:
    """Collision-checked joint paths for several arms moving together: {arm: MotionPlan}.

    goals: {arm: (6,) true joint goal}.  Each arm's path is checked with the others at their *goals* (the
    order of arrival is not controlled) and at their starts; a plan is valid only if the same path passes
    both (one planned with the others at their starts, else one planned with them at their goals).
    """
    qpos0 = data.qpos.copy()
    sc = checker.scene
    plans = {}
    for arm, goal in goals.items():
        q_end = qpos0.copy()
        for other, g in goals.items():
            if other != arm:
                q_end[sc.arm_qpos_adr[other]] = g
        p_start = motion.plan_path(checker, qpos0, arm, goal)
        if len(goals) == 1 or (p_start.valid and motion.path_is_free(checker, q_end, arm, p_start.path)):
            plans[arm] = p_start
            continue
        p_end = motion.plan_path(checker, q_end, arm, goal)
        ok = p_end.valid and motion.path_is_free(checker, qpos0, arm, p_end.path)
        plans[arm] = p_end if ok else dataclasses.replace(p_start, valid=False)
    return plans


def drive(task: Task, ts: TaskScene, data: mujoco.MjData, paths: dict, *, max_joint_speed: float = 1.0,
          settle_steps: int = 15) -> float:
    """Move arms along joint paths {arm: (T, 6) true joints} at once through the physics (position
    targets at 50 Hz, retimed so no joint exceeds ``max_joint_speed`` rad/s), then settle.

    Other joints hold their targets.  Returns the simulated seconds it took.
    """
    sc = ts.scene
    dt = 1.0 / aloha.CONTROL_HZ
    retimed = {}
    for arm, path in paths.items():
        path = np.asarray(path, np.float64)
        dist = np.concatenate([[0.0], np.cumsum(np.max(np.abs(np.diff(path, axis=0)), axis=1))])
        n = max(1, int(math.ceil(dist[-1] / (max_joint_speed * dt))))
        s = np.linspace(0.0, dist[-1], n + 1)[1:]
        retimed[arm] = (np.stack([np.interp(s, dist, path[:, j]) for j in range(6)], 1) if dist[-1] > 0
                        else path[-1:])
    steps = max((len(v) for v in retimed.values()), default=0) + settle_steps
    ctrl = data.ctrl.copy()
    for i in range(steps):
        for arm, tr in retimed.items():
            ctrl[sc.arm_ctrl_adr[arm][:6]] = tr[min(i, len(tr) - 1)]
        control.control_step(sc, data, ctrl)
    return steps * dt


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
        T_world_cam_true=host.to_matrix(renderer.camera_pose(data, f"{arm}/wrist")), q_true=q_true,
        key_visibility=float(frac), key_pixels=int(pixels),
    )
