r"""Trajectory-transfer episodes (§III-D "AV Trajectory Transfer") and ``obact eval --method tt``.

One demonstration per task (``record_tt_demo``): the scripted oracle on the demo actor, observed by the
other arm's wrist camera at v*_demo.  The demo trajectory is stored in the observer camera frame
(eq. 6 form, ``imitation.transfer.trajectory_to_camera``) with what the robot *believes*: encoder
readings through forward kinematics, the believed hand-eye and the believed base poses.

A test episode (``tt_episode``) resets a randomised scene, explores (six views, both arms), assigns
observer / actor by match score against the demo image, and then takes the test image from

* ``static`` (the paper's "TT 3-views" baseline): the observer's exploration view with the most
  matches to the demo image (the observer is driven back there and captures again);
* ``av``: the active-vision view of ``active.pipeline.plan_view`` (3DGS, candidates, eq. 7).

Matches (SIFT on the object masks) between demo and test images are lifted by depth and aligned by
Procrustes in RANSAC (5 mm inliers) to Delta^C T_obj (demo camera -> test camera, object points);
the camera-frame demo trajectory goes to the test actor's base with the test observer's believed poses
(``transfer_trajectory_ambidextrous``: the roles may be swapped with respect to the demo), and the actor
runs it open-loop through IK, its encoder error included (``Task.execute(encoder_offset=...)``).
The task's success predicate on the physics (truth) scores it.

Diagnostics compare against simulator truth: the true Delta^C from the true camera and object poses,
and the transferred end-effector keyframes against the demo's keyframes carried rigidly with the true
object motion (``transfer_err_*``; ``transfer_err_truedelta_*`` is the same with the true Delta^C, i.e.
calibration error alone).  Host-side numpy (4, 4) float64 poses, as ``sim.tasks``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax.geometry import host
from obact_jax.active import robot
from obact_jax.active.explore import explore
from obact_jax.active.roles import exploration_roles
from obact_jax.geometry import SE3, Camera
from obact_jax.imitation.transfer import trajectory_to_camera, transfer_trajectory_ambidextrous
from obact_jax.sim import aloha, motion, noise
from obact_jax.sim.kinematics import fk_ee, fk_ee_base
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.sensor import SensorNoiseConfig, active, sensor_preset
from obact_jax.sim.tasks import Task, TaskConfig, TaskScene, Trajectory, get_task
from obact_jax.sim.tasks.base import keyframes_feasible, solve_keyframes
from obact_jax.sim.tasks.rollout import ExecutionJob, execute_many
from obact_jax.evaluate.views import pose_error
from obact_jax.vision import SiftMatcher, relative_object_pose

DEMO_SEED = 1000  # the first seed tried for each task's one demonstration
DEMO_MAX_TRIES = 10  # further seeds tried when the demo view is unreachable or the oracle fails
DEFAULT_CAMERA = Camera.d405(320, 240)
INLIER_THRESHOLD = 0.005  # m, the paper's Procrustes-RANSAC setting (issue 7)
MIN_OBJECT_PIXELS = 50  # a demo whose object covers fewer pixels is not used
# Failure labels, in the order they are tested (see ``_failure``).
TRANSFER_TOL_M, TRANSFER_TOL_DEG = 0.01, 5.0
IK_OK_MIN = 0.98


def _other(arm: str) -> str:
    return [a for a in aloha.ARMS if a != arm][0]


# ------------------------------------------------------------------------------------------ demonstration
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


def believed_base_to_base(calib: noise.Calibration, observer: str, actor: str) -> SE3:
    """^O T_A as the robot believes it: T_O_A = T_world_O^-1 T_world_A (believed bases), SE3 ()."""
    b = calib.believed
    return b[observer].T_world_base.inverse() @ b[actor].T_world_base


def believed_ee_base(calib: noise.Calibration, arm: str, q_true: np.ndarray) -> SE3:
    """Believed end-effector poses in the arm's base (FK of encoder readings). q_true: (..., 6) -> SE3 (...,)."""
    return fk_ee_base(noise.measured_joints(calib, arm, jnp.asarray(q_true, jnp.float32)))


def _calib_fingerprint(calib: noise.Calibration) -> str:
    leaves = jax.tree_util.tree_leaves(calib)
    h = hashlib.sha256()
    for x in leaves:
        h.update(np.asarray(x, np.float32).tobytes())
    return h.hexdigest()[:16]


def _camera_key(camera: Camera) -> tuple:
    return tuple(float(v) for v in (camera.fx, camera.fy, camera.cx, camera.cy)) + (camera.width, camera.height)


_TOOLS: dict = {}  # (TaskScene (hashed by identity; cached per task and config), sensor) -> renderer, checker
_DEMOS: dict = {}  # (task, seed, camera, calibration fingerprint, verify, sensor) -> TTDemo


def scene_tools(ts: TaskScene, sensor: SensorNoiseConfig | None = None
                ) -> tuple[SceneRenderer, motion.CollisionChecker]:
    """One renderer (with ``sensor``'s camera noise; None = exact) and collision checker per compiled scene
    (reused across episodes)."""
    key = (ts, active(sensor))
    if key not in _TOOLS:
        _TOOLS[key] = (SceneRenderer(ts.scene, sensor=key[1]), motion.CollisionChecker(ts.scene))
    return _TOOLS[key]


def record_tt_demo(task: Task | str, calib: noise.Calibration, *, seed: int = DEMO_SEED,
                   camera: Camera = DEFAULT_CAMERA, max_tries: int = DEMO_MAX_TRIES, verify: bool = True,
                   sensor: SensorNoiseConfig | None = None) -> TTDemo:
    """Record (or return the cached) demonstration of ``task`` for this calibration.

    Seeds ``seed, seed + 1, ...`` (no occluders) are tried until the observer reaches v*_demo (IK with the
    believed calibration), sees the object and, with ``verify``, the oracle's execution succeeds;
    raises ValueError after ``max_tries``.  The demo observer is placed directly (a recording, no motion
    planning); the actor starts at home and runs the oracle without encoder error (a teleoperator
    moves the true arm); the robot records the encoder readings at the keyframes (the joints that realise
    them, by IK), whose believed forward kinematics give the stored trajectory.
    """
    task = get_task(task) if isinstance(task, str) else task
    if max_tries < 1:
        raise ValueError(f"max_tries must be >= 1, got {max_tries}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    sensor = active(sensor)
    key = (task.name, int(seed), _camera_key(camera), _calib_fingerprint(calib), bool(verify), sensor)
    if key in _DEMOS:
        return _DEMOS[key]
    cfg = TaskConfig()
    ts = task.build(cfg)
    renderer, _ = scene_tools(ts, sensor)
    why = []
    for i in range(max_tries):
        s = int(seed) + i
        state = task.randomise(s, cfg)
        obs_arm, act_arm = state.observer, state.actor
        T_target = state.T_world_obj @ task.demo_view(state.demo_mirror)
        q_cmd, ok, pe, re = robot.camera_ik(calib, obs_arm, T_target[None], seed=s)
        if not ok[0]:
            why.append(f"seed {s}: v*_demo unreachable ({pe[0] * 1e3:.1f} mm, {re[0]:.1f} deg)")
            continue
        d = task.reset(ts, state)
        q_obs = robot.true_joints(calib, obs_arm, q_cmd[0])
        task.place_arm(ts, d, obs_arm, q_obs)
        obs = robot.capture(renderer, task, ts, d, calib, obs_arm, camera)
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
        T_A_EA = believed_ee_base(calib, act_arm, qk)
        T_O_EO = believed_ee_base(calib, obs_arm, obs.q_true)
        T_C_EA = trajectory_to_camera(T_A_EA, T_O_EO, calib.believed[obs_arm].T_ee_cam,
                                      believed_base_to_base(calib, obs_arm, act_arm))
        T_world_EA_true = host.to_matrix(fk_ee(jnp.asarray(qk, jnp.float32), calib.true[act_arm]))
        demo = TTDemo(task.name, s, obs_arm, act_arm, bool(state.demo_mirror), obs, host.to_matrix(T_C_EA),
                      np.asarray(traj.times, float), np.asarray(traj.gripper, float), np.asarray(traj.weld, bool),
                      T_world_obj, T_world_EA_true, np.asarray(qk, float), (float(pe[0]), float(re[0])), ok_demo,
                      i)
        _DEMOS[key] = demo
        return demo
    raise ValueError(f"no usable {task.name} demonstration in seeds {seed}..{seed + max_tries - 1}: " + "; ".join(why))


# ------------------------------------------------------------------------------------------ errors
def true_delta_cam(demo_cam_true: np.ndarray, demo_obj: np.ndarray, test_cam_true: np.ndarray,
                   test_obj: np.ndarray) -> np.ndarray:
    """Delta^C T_obj from simulator truth: T_Ct_obj(test) T_Cd_obj(demo)^-1, (4, 4)."""
    return host.inv(test_cam_true) @ test_obj @ host.inv(host.inv(demo_cam_true) @ demo_obj)


def transferred_in_world(calib: noise.Calibration, demo: TTDemo, delta_C: np.ndarray, observer: str, actor: str,
                         q_observer_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The transfer chain with believed poses: (T_A_EA (K, 4, 4) in the actor's base as the robot believes
    it, and where those poses really are in the world (K, 4, 4), via the actor's true base)."""
    T_A_EA = transfer_trajectory_ambidextrous(
        demo.T_C_EA_se3(), host.to_se3(delta_C), believed_ee_base(calib, observer, q_observer_true),
        calib.believed[observer].T_ee_cam, believed_base_to_base(calib, observer, actor))
    T_A = host.to_matrix(T_A_EA)
    return T_A, host.to_matrix(calib.true[actor].T_world_base)[None] @ T_A


def _failure(rec: dict) -> str:
    """A coarse label of what limited a failed episode (first match wins):
    'roles' no exploration view matches; 'view' the test image shows no object; 'pose' Delta^C not
    estimated (too few inliers); 'transfer' keyframes off by more than TRANSFER_TOL
    (pose estimate or calibration); 'ik' under IK_OK_MIN of the dense IK feasible; 'physics' otherwise
    (grasp slipped, collision, contact)."""
    if rec["success"]:
        return ""
    if not rec.get("roles_valid", True):
        return "roles"
    if not rec.get("pose_valid", False):
        return "pose" if rec.get("test_view_ok", True) else "view"
    if rec["transfer_err_m"] > TRANSFER_TOL_M or rec["transfer_err_deg"] > TRANSFER_TOL_DEG:
        return "transfer"
    if rec["ik_ok"] < IK_OK_MIN:
        return "ik"
    return "physics"


# ------------------------------------------------------------------------------------------ one episode
def _move_static(task, ts, data, calib, expl, observer, actor, view: int, renderer, checker, camera):
    """Drive the observer back to exploration view ``view`` and the actor home; capture there.
    Returns (Observation, observer moved?, actor home?); the exploration capture when the observer's path
    is blocked."""
    goals = {observer: expl.views[view].q_true, actor: aloha.HOME_JOINTS.copy()}
    plans = robot.plan_moves(checker, data, goals)
    go = {a: p.path for a, p in plans.items() if p.valid}
    if go:
        robot.drive(task, ts, data, go)
    if observer in go:
        return robot.capture(renderer, task, ts, data, calib, observer, camera), True, actor in go
    return expl.views[view], False, actor in go


def tt_episode(spec, *, calib: noise.Calibration, camera_mode: str | None = None, occlusion: bool | None = None,
               camera: Camera = DEFAULT_CAMERA, demo: TTDemo | None = None, pipeline_config=None,
               num_hypotheses: int = 256, matcher=None, reassign_actor: bool = False,
               roles_method: str = "location", sensor: SensorNoiseConfig | None = None) -> dict:
    """One trajectory-transfer rollout for ``spec`` (a ``grid.EpisodeSpec``); returns JSON-able diagnostics.

    camera_mode: 'static' or 'av' (default ``spec.cell.camera``); occlusion: default ``spec.cell.occlusion``;
    calib: the robot's calibration (shared with the demo: the same robot); demo: default ``record_tt_demo(task,
    calib, camera=camera)``; pipeline_config: ``active.pipeline.PipelineConfig`` for 'av' (default its
    defaults); reassign_actor: when the transferred keyframes are out of the actor's reach (believed IK) but
    within the observer's, the observer drives home and executes instead (not in the paper, which always
    executes on the actor; off by default); roles_method: ``active.roles.exploration_roles``'s method for
    both camera modes ("location", the default, or the paper's "match"); sensor: the wrist cameras' noise
    (``sim.sensor``; None = exact renders), for the demo and the test alike. Keys of the result: success,
    progress, stable, failure, observer, roles_method, roles_by (the method that decided: "match" where no
    exploration view registered to the demo), actor, demo_observer, demo_actor, swapped, roles_valid,
    view_scores, static_view, test_view (which view was used), observer_moved, actor_home, av_valid,
    av_reason, av_fallback, av_timings, key_visibility (at the test view), view_err_m / _deg (test camera
    vs demo camera in the object frame, truth), object_pixels, num_matches, num_lifted, num_inliers, rmse_m,
    pose_valid, delta_err_m / _deg (Delta^C vs truth), key_point_err_m (the key part's centre moved by
    both), transfer_err_m / _deg, transfer_err_truedelta_m / _deg, keyframes_ok (fraction of transferred
    keyframes the actor reaches, believed IK), executor (the arm that executed), task_actor (the task's own
    choice of actor), yaw_rel_deg (object yaw minus the demo's), object_moved_m (before execution, from the
    reset pose), ik_ok (fraction of dense IK steps feasible), times (stage -> wall s), total_s.
    """
    rec, job = _tt_prepare(spec, calib=calib, camera_mode=camera_mode, occlusion=occlusion, camera=camera,
                           demo=demo, pipeline_config=pipeline_config, num_hypotheses=num_hypotheses,
                           matcher=matcher, reassign_actor=reassign_actor, roles_method=roles_method,
                           sensor=sensor)
    if job is None:
        return rec
    t0 = time.perf_counter()
    res, _ = job.task.execute(job.ts, job.state, job.traj, data=job.data, encoder_offset=job.encoder_offset)
    return _finish(rec, res, time.perf_counter() - t0)


def tt_episodes(specs, *, nthread: int | None = None, **kwargs) -> list[dict]:
    """``tt_episode`` for each of ``specs`` (same keyword arguments), the open-loop executions of all of them
    run as one batch (``sim.tasks.rollout.execute_many``, ``nthread`` threads; default the cores this process
    may use), with the same records as one by one.  times["execute"] is each episode's share of the batch's
    execution time."""
    prepared = [_tt_prepare(spec, **kwargs) for spec in specs]
    todo = [i for i, (_, job) in enumerate(prepared) if job is not None]
    t0 = time.perf_counter()
    results = execute_many([prepared[i][1] for i in todo], nthread=nthread)
    share = (time.perf_counter() - t0) / max(1, len(todo))
    out = [rec for rec, _ in prepared]
    for i, (res, _) in zip(todo, results):
        out[i] = _finish(out[i], res, share)
    return out


def _tt_prepare(spec, *, calib: noise.Calibration, camera_mode: str | None = None, occlusion: bool | None = None,
               camera: Camera = DEFAULT_CAMERA, demo: TTDemo | None = None, pipeline_config=None,
               num_hypotheses: int = 256, matcher=None, reassign_actor: bool = False,
               roles_method: str = "location", sensor: SensorNoiseConfig | None = None
               ) -> tuple[dict, ExecutionJob | None]:
    """``tt_episode`` up to the execution: (the record so far, the execution job), or (the finished record,
    None) when the episode ended before it (no roles, no pose)."""
    t_all = time.perf_counter()
    times: dict[str, float] = {}

    def clock(name, t0):
        times[name] = time.perf_counter() - t0

    cell = spec.cell
    mode = cell.camera if camera_mode is None else camera_mode
    occ = cell.occlusion if occlusion is None else bool(occlusion)
    if mode not in ("static", "av"):
        raise ValueError(f"camera_mode must be 'static' or 'av', got {mode!r}")
    task = get_task(cell.task)
    t0 = time.perf_counter()
    demo = record_tt_demo(task, calib, camera=camera, sensor=sensor) if demo is None else demo
    clock("demo", t0)
    if demo.task != task.name:
        raise ValueError(f"demo is of task {demo.task!r}, the episode's task is {task.name!r}")
    matcher = SiftMatcher() if matcher is None else matcher
    cfg = TaskConfig(occluders=occ)
    ts = task.build(cfg)
    renderer, checker = scene_tools(ts, sensor)
    t0 = time.perf_counter()
    state = task.randomise(spec.seed, cfg)
    data = task.reset(ts, state)
    clock("reset", t0)
    rec: dict = {"success": False, "progress": 0.0, "stable": True, "demo_seed": demo.seed,
                 "demo_observer": demo.observer, "demo_actor": demo.actor, "camera_mode": mode}

    # 1-2. exploration and roles
    t0 = time.perf_counter()
    expl = explore(task, ts, data, calib, camera, renderer=renderer, checker=checker, seed=spec.seed)
    clock("explore", t0)
    t0 = time.perf_counter()
    roles = exploration_roles(jax.random.fold_in(jax.random.PRNGKey(spec.seed), 2), demo.obs, expl,
                              method=roles_method, matcher=matcher)
    if task.welded and roles.actor != state.actor:  # the tool is already in this arm's gripper
        roles = dataclasses.replace(roles, actor=state.actor, observer=_other(state.actor))
    clock("roles", t0)
    observer, actor = roles.observer, roles.actor
    scores = np.asarray(roles.view_scores[observer], float)
    static_view = expl.of_arm(observer)[int(np.argmax(scores))]
    yaw = lambda T: np.degrees(np.arctan2(T[1, 0], T[0, 0]))  # noqa: E731
    dyaw = (yaw(state.T_world_obj) - yaw(demo.T_world_obj) + 180.0) % 360.0 - 180.0
    rec.update(task_actor=state.actor, yaw_rel_deg=float(dyaw))
    rec.update(observer=observer, actor=actor, swapped=observer != demo.observer, roles_valid=bool(roles.valid),
               roles_method=roles_method, roles_by=roles.method,
               view_scores={a: [float(x) for x in roles.view_scores[a]] for a in aloha.ARMS},
               exploration_reached=[bool(x) for x in expl.reached],
               exploration_visibility=[float(v.key_visibility) for v in expl.views], static_view=int(static_view))
    if not roles.valid:
        rec.update(failure="roles", times=times, total_s=time.perf_counter() - t_all)
        return rec, None

    # 3. the test view
    t0 = time.perf_counter()
    test = None
    av_valid, av_reason, av_fallback = None, "", False
    if mode == "av":
        from obact_jax.active.pipeline import PipelineConfig, plan_view
        plan = plan_view(task, ts, data, calib, demo.obs, exploration=expl, roles=roles,
                         force_actor=state.actor if task.welded else None,
                         config=PipelineConfig() if pipeline_config is None else pipeline_config,
                         renderer=renderer, checker=checker, seed=spec.seed)
        av_valid, av_reason = bool(plan.valid), str(plan.reason)
        rec["av_timings"] = {k: float(v) for k, v in plan.timings.items()}
        rec["av_goal_source"] = plan.goal_source
        if plan.valid and plan.reached is not None:
            test = plan.reached
            moves = robot.plan_moves(checker, data, {actor: aloha.HOME_JOINTS.copy()})
            go = {a: p.path for a, p in moves.items() if p.valid}
            if go:
                robot.drive(task, ts, data, go)
            rec.update(test_view="av", observer_moved=bool(plan.moved), actor_home=actor in go)
        else:
            av_fallback = True
    if test is None:
        test, moved, home = _move_static(task, ts, data, calib, expl, observer, actor, static_view, renderer,
                                         checker, camera)
        rec.update(test_view=f"exploration{static_view}", observer_moved=moved, actor_home=home)
    clock("view", t0)
    T_world_obj_test = task.object_pose(ts, data)
    # how far the test camera is from the demo camera, both in their object frames (truth)
    view_err = pose_error(host.inv(T_world_obj_test) @ test.T_world_cam_true,
                          host.inv(demo.T_world_obj) @ demo.obs.T_world_cam_true)
    rec.update(view_err_m=view_err[0], view_err_deg=view_err[1])
    rec.update(av_valid=av_valid, av_reason=av_reason, av_fallback=av_fallback,
               key_visibility=float(test.key_visibility), object_pixels=int(test.obj_mask.sum()),
               object_moved_m=float(np.linalg.norm(T_world_obj_test[:3, 3] - state.T_world_obj[:3, 3])),
               test_view_ok=bool(test.obj_mask.any()))

    # 4. relative object pose
    t0 = time.perf_counter()
    matches = matcher(demo.obs.rgb, test.rgb, demo.obs.obj_mask, test.obj_mask)
    clock("match", t0)
    t0 = time.perf_counter()
    rel = relative_object_pose(jax.random.PRNGKey(spec.seed), matches, demo.obs.depth, test.depth, demo.obs.camera,
                               test.camera, num_hypotheses=num_hypotheses, inlier_threshold=INLIER_THRESHOLD)
    jax.block_until_ready(rel.valid)
    clock("pose", t0)
    delta_est = host.to_matrix(rel.delta_T_cam_obj)
    delta_true = true_delta_cam(demo.obs.T_world_cam_true, demo.T_world_obj, test.T_world_cam_true, T_world_obj_test)
    de_m, de_deg = pose_error(delta_est, delta_true)
    key_d = host.inv(demo.obs.T_world_cam_true) @ demo.T_world_obj @ np.append(task.key_centre_obj(), 1.0)
    rec.update(num_matches=int(matches.count), num_lifted=int(rel.num_lifted), num_inliers=int(rel.num_inliers),
               rmse_m=float(rel.rmse), pose_valid=bool(rel.valid), delta_err_m=de_m, delta_err_deg=de_deg,
               key_point_err_m=float(np.linalg.norm((delta_est @ key_d - delta_true @ key_d)[:3])))
    if not rel.valid:
        rec.update(failure=_failure(rec), times=times, total_s=time.perf_counter() - t_all)
        return rec, None

    # 5. transfer (believed poses) and its error against the truth
    t0 = time.perf_counter()
    T_A_EA, T_world_EA = transferred_in_world(calib, demo, delta_est, observer, actor, test.q_true)
    _, T_world_EA_td = transferred_in_world(calib, demo, delta_true, observer, actor, test.q_true)
    ideal = T_world_obj_test @ host.inv(demo.T_world_obj) @ demo.T_world_EA_true
    te = pose_error(T_world_EA, ideal)
    ted = pose_error(T_world_EA_td, ideal)
    _, kf_ok = keyframes_feasible(T_A_EA)  # believed reachability of the transferred keyframes
    rec.update(transfer_err_m=te[0], transfer_err_deg=te[1], transfer_err_truedelta_m=ted[0],
               transfer_err_truedelta_deg=ted[1], keyframes_ok=float(np.mean(kf_ok)))
    executor = actor
    if reassign_actor and not kf_ok.all() and not task.welded:
        # Open-loop TT needs no camera once Delta^C is known: the observer may act instead when the
        # camera-frame trajectory is reachable for it and not for the actor (ambidextrous execution).
        T_O_EO, _ = transferred_in_world(calib, demo, delta_est, observer, observer, test.q_true)
        _, kf_obs = keyframes_feasible(T_O_EO)
        if kf_obs.all():
            moves = robot.plan_moves(checker, data, {observer: aloha.HOME_JOINTS.copy()})
            if moves[observer].valid:
                robot.drive(task, ts, data, {observer: moves[observer].path})
                executor, T_A_EA = observer, T_O_EO
    rec["executor"] = executor
    clock("transfer", t0)

    # 6. open-loop execution on the executing arm (encoder error included), scored by the truth: the caller
    # runs the job (tt_episode one by one, tt_episodes as a batch)
    traj = Trajectory(demo.times.copy(), T_A_EA, demo.gripper.copy(), demo.weld.copy())
    st = dataclasses.replace(state, actor=executor, observer=_other(executor))
    job = ExecutionJob(task, ts, st, traj, data, np.asarray(calib.encoder_offset[executor]))
    rec.update(times=times, total_s=time.perf_counter() - t_all)
    return rec, job


def _finish(rec: dict, res, execute_s: float) -> dict:
    rec["times"]["execute"] = execute_s
    rec.update(success=bool(res.success), progress=float(res.progress), stable=bool(res.stable),
               ik_ok=float(np.mean(res.ik_ok)))
    rec.update(failure=_failure(rec), total_s=rec["total_s"] + execute_s)
    return rec


# ------------------------------------------------------------------------------------------ obact eval
def run_calibration(seed: int, perfect: bool = False) -> noise.Calibration:
    """The robot of one ``obact eval`` run: a calibration error sampled from ``seed`` (or none)."""
    if perfect:
        return noise.perfect_calibration()
    return noise.sample_calibration(jax.random.fold_in(jax.random.PRNGKey(int(seed)), 7))


def run_eval(args: argparse.Namespace) -> int:
    """``obact eval --method tt ...`` (options of ``grid.add_eval_arguments``); returns the exit status.

    One calibration per run, seeded from ``--seed``, shared by every demo and test episode (one robot).
    Optional attributes read from ``args`` when present: ``perfect_calibration`` (bool),
    ``pipeline_config`` (an ``active.pipeline.PipelineConfig`` for the AV cells), ``reassign_actor``
    (bool, see ``tt_episode``), ``roles`` ("location" or "match", see ``tt_episode``'s roles_method),
    ``sensor_noise`` ("off" or "d405", ``sim.sensor.sensor_preset``, seeded by ``--seed``).
    ``--batch-size`` > 1 runs batches of one cell through ``tt_episodes`` (the same records; the physics of
    a batch in one rollout), 1 one episode at a time.
    """
    from obact_jax.evaluate.grid import eval_main

    methods = list(args.method)
    if "bc" in methods:
        raise ValueError("--method bc: not implemented: issue 8/9's BC evaluation (use --method tt)")
    calib = run_calibration(args.seed, bool(getattr(args, "perfect_calibration", False)))
    pipeline_config = getattr(args, "pipeline_config", None)
    reassign = bool(getattr(args, "reassign_actor", False))
    roles_method = str(getattr(args, "roles", "location"))
    sensor = sensor_preset(str(getattr(args, "sensor_noise", "off")), seed=int(args.seed))

    kw = dict(calib=calib, pipeline_config=pipeline_config, reassign_actor=reassign, roles_method=roles_method,
              sensor=sensor)

    def episode_fn(spec):
        return tt_episode(spec, **kw)

    def batch_fn(specs):
        return tt_episodes(specs, **kw)

    # --batch-size 1: one episode at a time; else each batch's open-loop executions run as one rollout
    return eval_main(args, episode_fn, batch_episode_fn=batch_fn if int(args.batch_size) > 1 else None)


__all__ = ["DEMO_SEED", "TTDemo", "record_tt_demo", "tt_episode", "tt_episodes", "run_eval", "run_calibration",
           "pose_error", "true_delta_cam", "transferred_in_world", "believed_base_to_base", "believed_ee_base",
           "scene_tools"]
