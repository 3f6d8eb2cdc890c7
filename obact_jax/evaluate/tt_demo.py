r"""The one trajectory-transfer demonstration of a task (§III-D): the scripted oracle on the demo actor,
observed by the other arm's wrist camera at v*_demo.

The demo trajectory is stored in the observer camera frame (eq. 6 form,
``imitation.transfer.trajectory_to_camera``) with what the robot *believes*: encoder readings through
forward kinematics, the believed hand-eye and the believed base poses.  Host-side numpy (4, 4) float64
poses, as ``sim.tasks``.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from obact_jax import robot
from obact_jax.geometry import SE3, Camera, host
from obact_jax.imitation.transfer import trajectory_to_camera
from obact_jax.sim import aloha, noise
from obact_jax.sim.kinematics import fk_ee
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.sensor import SensorNoiseConfig, active
from obact_jax.sim.tasks import Task, TaskConfig, get_task
from obact_jax.sim.tasks.base import solve_keyframes

DEMO_SEED = 1000  # the first seed tried for each task's one demonstration
DEMO_MAX_TRIES = 10  # further seeds tried when the demo view is unreachable or the oracle fails
DEFAULT_CAMERA = aloha.wrist_camera()
MIN_OBJECT_PIXELS = 50  # a demo whose object covers fewer pixels is not used


@dataclasses.dataclass(frozen=True, eq=False)
class TTDemo:
    """The one trajectory-transfer demonstration of a task.

    obs: the observer's capture at v*_demo (rgb, depth, object mask, camera, reported/true poses);
    T_C_EA: (K, 4, 4) demo actor end-effector keyframes in the demo observer camera frame, as the robot
    believes them; times (K,) s, gripper (K,), weld (K,) bool: as the oracle's ``Trajectory``;
    T_world_obj: (4, 4) true object pose at the capture; T_world_EA_true: (K, 4, 4) true keyframes in the
    world (diagnostics only); q_actor_keyframes: (K, 6) the demo actor's true joints realising the
    keyframes; camera_err: (pos m, rot deg) of the believed IK to v*_demo; success: the demo oracle's
    execution succeeded (or was not checked: False); tries: seeds tried before this one was kept.
    """

    task: str
    seed: int
    observer: str
    actor: str
    mirror: bool
    obs: robot.Observation
    T_C_EA: np.ndarray
    times: np.ndarray
    gripper: np.ndarray
    weld: np.ndarray
    T_world_obj: np.ndarray
    T_world_EA_true: np.ndarray
    q_actor_keyframes: np.ndarray
    camera_err: tuple
    success: bool
    tries: int = 0

    def T_C_EA_se3(self) -> SE3:
        return host.to_se3(self.T_C_EA)


def record_tt_demo(task: Task | str, calib: noise.Calibration, *, seed: int = DEMO_SEED,
                   camera: Camera = DEFAULT_CAMERA, max_tries: int = DEMO_MAX_TRIES, verify: bool = True,
                   sensor: SensorNoiseConfig | None = None, renderer: SceneRenderer | None = None) -> TTDemo:
    """Record the demonstration of ``task`` for this calibration (nothing cached: ``TTContext.demo`` keeps
    one per task).

    Seeds ``seed, seed + 1, ...`` (no occluders) are tried until the observer reaches v*_demo (IK with the
    believed calibration), sees the object and, with ``verify``, the oracle's execution succeeds;
    raises ValueError after ``max_tries``.  The demo observer is placed directly (a recording, no motion
    planning: ``robot.record_demo_view``); the actor starts at home and runs the oracle without encoder
    error (a teleoperator moves the true arm); the robot records the encoder readings at the keyframes (the
    joints that realise them, by IK), whose believed forward kinematics give the stored trajectory.
    sensor: the wrist cameras' noise (None: exact); renderer: a renderer of the unoccluded scene with that
    noise (default: one opened and closed here).
    """
    task = get_task(task) if isinstance(task, str) else task
    if isinstance(max_tries, bool) or int(max_tries) != max_tries or max_tries < 1:
        raise ValueError(f"max_tries must be >= 1, got {max_tries}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    sensor = active(sensor)
    cfg = TaskConfig()
    ts = task.build(cfg)
    if renderer is None:
        with robot.SceneTools.open(ts, sensor) as tools:
            return _record(task, ts, calib, int(seed), camera, int(max_tries), verify, tools.renderer)
    if renderer.scene is not ts.scene:
        raise ValueError(f"renderer must render the unoccluded {task.name} scene (task.build(TaskConfig()))")
    if renderer.sensor != sensor:
        raise ValueError(f"renderer has sensor {renderer.sensor!r}, the demo asks for {sensor!r}")
    return _record(task, ts, calib, int(seed), camera, int(max_tries), verify, renderer)


def _record(task, ts, calib, seed, camera, max_tries, verify, renderer) -> TTDemo:
    why = []
    for i in range(max_tries):
        s = seed + i
        state = task.randomise(s, ts.config)
        obs_arm, act_arm = state.observer, state.actor
        try:
            view = robot.record_demo_view(task, ts, state, calib, renderer, camera, seed=s)
        except robot.DemoViewUnreachable as e:
            why.append(f"seed {s}: v*_demo unreachable ({e.pos_err * 1e3:.1f} mm, {e.rot_err:.1f} deg)")
            continue
        obs, d = view.obs, view.data
        if int(obs.obj_mask.sum()) < MIN_OBJECT_PIXELS:
            why.append(f"seed {s}: object covers {int(obs.obj_mask.sum())} pixels at v*_demo")
            continue
        T_world_obj = task.object_pose(ts, d)
        traj = task.oracle(ts, state)
        q_home = d.qpos[ts.scene.arm_qpos_adr[act_arm]].copy()
        qk, okk = solve_keyframes(act_arm, traj.T_base_ee, q_home)
        if not okk.all():
            why.append(f"seed {s}: {int((~okk).sum())} oracle keyframes without IK")
            continue
        ok_demo = False
        if verify:
            res, _ = task.execute(ts, state, traj, data=d)
            if not res.success:
                why.append(f"seed {s}: the oracle failed")
                continue
            ok_demo = True
        # what the robot records: believed FK of the encoder readings, believed hand-eye and bases
        T_A_EA = robot.believed_ee_base(calib, act_arm, qk)
        T_O_EO = robot.believed_ee_base(calib, obs_arm, obs.q_true)
        T_C_EA = trajectory_to_camera(T_A_EA, T_O_EO, calib.believed[obs_arm].T_ee_cam,
                                      robot.believed_base_to_base(calib, obs_arm, act_arm))
        T_world_EA_true = host.to_matrix(fk_ee(jnp.asarray(qk, jnp.float32), calib.true[act_arm]))
        return TTDemo(task.name, s, obs_arm, act_arm, bool(state.demo_mirror), obs, host.to_matrix(T_C_EA),
                      np.asarray(traj.times, float), np.asarray(traj.gripper, float), np.asarray(traj.weld, bool),
                      T_world_obj, T_world_EA_true, np.asarray(qk, float), (view.ik_pos_err, view.ik_rot_err),
                      ok_demo, i)
    raise ValueError(f"no usable {task.name} demonstration in seeds {seed}..{seed + max_tries - 1}: " + "; ".join(why))


__all__ = ["DEFAULT_CAMERA", "DEMO_MAX_TRIES", "DEMO_SEED", "MIN_OBJECT_PIXELS", "TTDemo", "record_tt_demo"]
