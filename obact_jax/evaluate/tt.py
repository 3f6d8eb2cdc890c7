r"""Trajectory-transfer episodes (§III-D "AV Trajectory Transfer") and ``obact eval --method tt``.

A test episode (``tt_episode``) resets a randomised scene, explores (six views, both arms), assigns
observer / actor by match score against the demo image (``tt_demo.record_tt_demo``), and then takes the
test image from

* ``static`` (the paper's "TT 3-views" baseline): the observer's exploration view with the most
  matches to the demo image (the observer is driven back there and captures again);
* ``av``: the active-vision view of ``active.pipeline.plan_view`` (3DGS, candidates, eq. 7).

Matches (SIFT on the object masks) between demo and test images are lifted by depth and aligned by
Procrustes in RANSAC (5 mm inliers) to Delta^C T_obj (demo camera -> test camera, object points);
the camera-frame demo trajectory goes to the test actor's base with the test observer's believed poses
(``transfer_trajectory_ambidextrous``: the roles may be swapped with respect to the demo), and the actor
runs it open-loop through IK, its encoder error included (``Task.execute(encoder_offset=...)``).
The task's success predicate on the physics (truth) scores it.

The episode is five stage functions, each returning its frozen record (``tt_record``) and what the next
stage needs: ``roles_stage`` -> ``view_stage`` -> ``pose_stage`` -> ``transfer_stage`` ->
``execution_job`` (run one by one in ``tt_episode``, as one batch in ``tt_episodes``); ``TTRecord``
composes them.  Every motion is planned in ``PipelineConfig.planner_world`` (default "perceived": the
robot's model at its believed joints, the table and the occupancy map of the exploration depth,
``robot.world``; exploration's own moves against the map of the views so far); "truth" plans on the
simulator's state (diagnostics).  What the episodes of one robot share (calibration, scene handles, demos) is a
``TTContext``.  Diagnostics compare against simulator truth: the true Delta^C from the true camera and
object poses, and the transferred end-effector keyframes against the demo's keyframes carried rigidly with
the true object motion.  Host-side numpy (4, 4) float64 poses, as ``sim.tasks``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time

import jax
import mujoco
import numpy as np

from obact_jax import robot
from obact_jax.active.explore import Exploration, explore
from obact_jax.active.roles import RoleAssignment, exploration_roles
from obact_jax.evaluate.config import PROTOCOL, EvalConfig, grid_pipeline_config
from obact_jax.evaluate.media import Media, video_path, viewer_path, write_video
from obact_jax.evaluate.plan_cache import (
    CachedView, ViewCache, ViewKey, digest, observation_digest, physics_state, restore_physics, robot_digest,
)
from obact_jax.evaluate.tt_context import TTContext, run_calibration
from obact_jax.evaluate.tt_demo import DEFAULT_CAMERA, TTDemo
from obact_jax.evaluate.tt_record import (
    ExecutionStage, PoseStage, RolesStage, TransferStage, TTRecord, ViewStage,
)
from obact_jax.geometry import Camera, host
from obact_jax.geometry.host import pose_error
from obact_jax.imitation.transfer import transfer_trajectory_ambidextrous
from obact_jax.sim import aloha, noise
from obact_jax.sim.sensor import SensorNoiseConfig, sensor_preset
from obact_jax.sim.tasks import Task, TaskConfig, TaskScene, TaskState, Trajectory, get_task
from obact_jax.sim.tasks.base import keyframes_feasible
from obact_jax.sim.tasks.rollout import PHYSICS, ExecutionJob, execute_many, execute_many_traced
from obact_jax.sim.video import film_every
from obact_jax.vision import SiftMatcher, relative_object_pose

INLIER_THRESHOLD = 0.005  # m, the paper's Procrustes-RANSAC setting (issue 7)
CAMERA_MODES = ("static", "av")


def _other(arm: str) -> str:
    return [a for a in aloha.ARMS if a != arm][0]


def _yaw_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))


# ------------------------------------------------------------------------------------------ yardsticks
def true_delta_cam(demo_cam_true: np.ndarray, demo_obj: np.ndarray, test_cam_true: np.ndarray,
                   test_obj: np.ndarray) -> np.ndarray:
    """Delta^C T_obj from simulator truth: T_Ct_obj(test) T_Cd_obj(demo)^-1, (4, 4)."""
    return host.inv(test_cam_true) @ test_obj @ host.inv(host.inv(demo_cam_true) @ demo_obj)


def transferred_in_world(calib: noise.Calibration, demo: TTDemo, delta_C: np.ndarray, observer: str, actor: str,
                         q_observer_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The transfer chain with believed poses: (T_A_EA (K, 4, 4) in the actor's base as the robot believes
    it, and where those poses really are in the world (K, 4, 4), via the actor's true base)."""
    T_A_EA = transfer_trajectory_ambidextrous(
        demo.T_C_EA_se3(), host.to_se3(delta_C), robot.believed_ee_base(calib, observer, q_observer_true),
        calib.believed[observer].T_ee_cam, robot.believed_base_to_base(calib, observer, actor))
    T_A = host.to_matrix(T_A_EA)
    return T_A, host.to_matrix(calib.true[actor].T_world_base)[None] @ T_A


def believed_reach(calib: noise.Calibration, arm: str, T_world_ee: np.ndarray) -> np.ndarray:
    """(K,) bool: ``arm`` reaches each end-effector pose T_world_ee (K, 4, 4) of the robot's world, as the
    robot believes it (its believed base; ``keyframes_feasible``'s IK)."""
    T_base = host.inv(host.to_matrix(calib.believed[arm].T_world_base))[None] @ np.asarray(T_world_ee, np.float64)
    return keyframes_feasible(T_base)[1]


# ------------------------------------------------------------------------------------------ the stages
@dataclasses.dataclass(frozen=True, eq=False)
class EpisodeScene:
    """The test scene of one episode: ``task`` in compiled scene ``ts`` with its handles ``tools``, the
    reset ``state`` and the physics ``data`` (advanced in place by the stages), ``seed`` the episode's."""

    task: Task
    ts: TaskScene
    tools: robot.SceneTools
    state: TaskState
    data: mujoco.MjData
    seed: int


def roles_stage(context: TTContext, scene: EpisodeScene, demo: TTDemo, *, roles_method: str = "location",
                matcher=None, times: dict | None = None, planner_world: str = "perceived", views_per_arm: int = 3
                ) -> tuple[RolesStage, Exploration, RoleAssignment]:
    """Stages 1-2: explore (``data`` advanced; moves planned in ``planner_world``; ``views_per_arm`` views an
    arm) and assign observer / actor against the demo image (the task's welded arm always acts).  Returns
    (record, the exploration, the role assignment).  ``times`` gets the wall s of "explore" and "roles"."""
    task, state = scene.task, scene.state
    times = {} if times is None else times
    matcher = SiftMatcher() if matcher is None else matcher
    t0 = time.perf_counter()
    expl = explore(task, scene.ts, scene.data, context.calib, context.camera, renderer=scene.tools.renderer,
                   checker=scene.tools.checker, seed=scene.seed, planner_world=planner_world,
                   views_per_arm=views_per_arm, held_tool=robot.task_held_tool(task, scene.ts, state.actor))
    times["explore"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    roles = exploration_roles(jax.random.fold_in(jax.random.PRNGKey(scene.seed), 2), demo.obs, expl,
                              method=roles_method, matcher=matcher, T_cam_ee=demo.T_C_EA,
                              reach=lambda arm, T_world_ee: believed_reach(context.calib, arm, T_world_ee))
    if task.welded and roles.actor != state.actor:  # the tool is already in this arm's gripper
        roles = dataclasses.replace(roles, actor=state.actor, observer=_other(state.actor))
    times["roles"] = time.perf_counter() - t0
    scores = np.asarray(roles.view_scores[roles.observer], float)
    dyaw = (_yaw_deg(state.T_world_obj) - _yaw_deg(demo.T_world_obj) + 180.0) % 360.0 - 180.0
    rec = RolesStage(
        observer=roles.observer, actor=roles.actor, task_actor=state.actor, swapped=roles.observer != demo.observer,
        valid=bool(roles.valid), method=roles_method, decided_by=roles.method,
        view_scores={a: tuple(float(x) for x in roles.view_scores[a]) for a in aloha.ARMS},
        exploration_reached=tuple(bool(x) for x in expl.reached),
        exploration_visibility=tuple(float(v.key_visibility) for v in expl.views),
        static_view=int(expl.of_arm(roles.observer)[int(np.argmax(scores))]), yaw_rel_deg=float(dyaw),
        exploration_sim_s=float(expl.sim_seconds))
    return rec, expl, roles


def _move_static(context: TTContext, scene: EpisodeScene, observer: str, actor: str, view: robot.Observation,
                 checker):
    """Drive the observer back to the exploration capture ``view``'s pose and the actor home (planned on
    ``checker``); capture there.  Returns (Observation, observer moved?, actor home?); ``view`` itself when
    the observer's path is blocked."""
    # the view's joints as the physics took them; plan_moves plans from and to their encoder readings
    goals = {observer: view.q_true, actor: aloha.HOME_JOINTS.copy()}
    plans = robot.plan_moves(checker, scene.data, goals)
    go = {a: p.path for a, p in plans.items() if p.valid}
    if go:
        robot.drive(scene.task, scene.ts, scene.data, go)
    if observer in go:
        return (robot.capture(scene.tools.renderer, scene.task, scene.ts, scene.data, context.calib, observer,
                              context.camera), True, actor in go)
    return view, False, actor in go


def view_stage(context: TTContext, scene: EpisodeScene, demo: TTDemo, expl: Exploration, roles: RoleAssignment,
                    static_view: int, *, checker, camera_mode: str = "static", pipeline_config=None,
                    on_plan=None) -> tuple[ViewStage, robot.Observation, np.ndarray, np.ndarray | None]:
    """Stage 3: the test image (``data`` advanced): the AV view (``plan_view``; the static view when its plan
    is invalid) or exploration view ``static_view``.  checker: the episode's planning world after the
    exploration (``active.pipeline.planner``), for the static and home moves.  Returns (record, the test
    Observation, the true object pose (4, 4) at it: truth, for scoring only, the physics state (n,) at the
    test capture, from which it renders again: ``plan_cache.physics_state``; None when the test image is an
    exploration capture, which the cache does not re-render).  on_plan: called with the AV ``ViewPlan`` once
    it is computed (e.g. to save its viewer data)."""
    if camera_mode not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be 'static' or 'av', got {camera_mode!r}")
    from obact_jax.active.pipeline import plan_view
    pipeline_config = grid_pipeline_config(pipeline_config)
    task, ts, data, tools, state = scene.task, scene.ts, scene.data, scene.tools, scene.state
    observer, actor = roles.observer, roles.actor
    test, capture_state = None, None
    av_valid, av_reason, av_fallback, av_timings, av_goal, av_overflow = None, "", False, None, None, None
    if camera_mode == "av":
        plan = plan_view(task, ts, data, context.calib, demo.obs, exploration=expl, roles=roles,
                         force_actor=state.actor if task.welded else None, config=pipeline_config,
                         renderer=tools.renderer, checker=tools.checker, seed=scene.seed)
        if on_plan is not None:
            on_plan(plan)
        av_valid, av_reason = bool(plan.valid), str(plan.reason)
        av_timings, av_goal = {k: float(v) for k, v in plan.timings.items()}, plan.goal_source
        av_overflow = {k: int(v) for k, v in plan.render_overflow.items()}
        if plan.valid and plan.reached is not None:
            test = plan.reached  # captured as the plan's last step: the physics is still as it was then
            capture_state = physics_state(ts.scene.model, data)
            moves = robot.plan_moves(checker, data, {actor: aloha.HOME_JOINTS.copy()})
            go = {a: p.path for a, p in moves.items() if p.valid}
            if go:
                robot.drive(task, ts, data, go)
            where, moved, home = "av", plan.move is not None, actor in go
        else:
            av_fallback = True
    if test is None:
        test, moved, home = _move_static(context, scene, observer, actor, expl.views[static_view], checker)
        where = f"exploration{static_view}"
        if moved:  # captured after the moves
            capture_state = physics_state(ts.scene.model, data)
    T_world_obj_test = task.object_pose(ts, data)
    # how far the test camera is from the demo camera, both in their object frames (truth)
    view_err = pose_error(host.inv(T_world_obj_test) @ test.T_world_cam_true,
                          host.inv(demo.T_world_obj) @ demo.obs.T_world_cam_true)
    rec = ViewStage(
        camera_mode=camera_mode, test_view=where, observer_moved=moved, actor_home=home, av_valid=av_valid,
        av_reason=av_reason, av_fallback=av_fallback, av_timings=av_timings, av_goal_source=av_goal,
        av_render_overflow=av_overflow,
        view_err_m=view_err[0], view_err_deg=view_err[1], key_visibility=float(test.key_visibility),
        object_pixels=int(test.obj_mask.sum()),
        object_moved_m=float(np.linalg.norm(T_world_obj_test[:3, 3] - state.T_world_obj[:3, 3])),
        test_view_ok=bool(test.obj_mask.any()))
    return rec, test, T_world_obj_test, capture_state


def pose_stage(scene: EpisodeScene, demo: TTDemo, test: robot.Observation, T_world_obj_test: np.ndarray, *,
               matcher=None, num_hypotheses: int = 256, times: dict | None = None) -> tuple[PoseStage, np.ndarray]:
    """Stage 4: Delta^C T_obj from demo-test matches (depth-lifted, Procrustes RANSAC).  Returns (record, the
    estimate (4, 4)).  ``times`` gets the wall s of "match" and "pose"."""
    times = {} if times is None else times
    matcher = SiftMatcher() if matcher is None else matcher
    t0 = time.perf_counter()
    matches = matcher(demo.obs.rgb, test.rgb, demo.obs.obj_mask, test.obj_mask)
    times["match"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rel = relative_object_pose(jax.random.PRNGKey(scene.seed), matches, demo.obs.depth, test.depth, demo.obs.camera,
                               test.camera, num_hypotheses=num_hypotheses, inlier_threshold=INLIER_THRESHOLD)
    jax.block_until_ready(rel.valid)
    times["pose"] = time.perf_counter() - t0
    delta_est = host.to_matrix(rel.delta_T_cam_obj)
    delta_true = true_delta_cam(demo.obs.T_world_cam_true, demo.T_world_obj, test.T_world_cam_true, T_world_obj_test)
    de_m, de_deg = pose_error(delta_est, delta_true)
    key_d = host.inv(demo.obs.T_world_cam_true) @ demo.T_world_obj @ np.append(scene.task.key_centre_obj(), 1.0)
    rec = PoseStage(num_matches=int(matches.count), num_lifted=int(rel.num_lifted), num_inliers=int(rel.num_inliers),
                    rmse_m=float(rel.rmse), valid=bool(rel.valid), delta_err_m=de_m, delta_err_deg=de_deg,
                    key_point_err_m=float(np.linalg.norm((delta_est @ key_d - delta_true @ key_d)[:3])))
    return rec, delta_est


def transfer_stage(context: TTContext, scene: EpisodeScene, demo: TTDemo, test: robot.Observation,
                   T_world_obj_test: np.ndarray, roles: RoleAssignment, delta_est: np.ndarray, *,
                   checker, reassign_actor: bool = False) -> tuple[TransferStage, np.ndarray]:
    """Stage 5: the demo trajectory into the executing arm's base with the believed poses, and its error
    against the truth.  With ``reassign_actor``, when the keyframes are out of the actor's reach (believed
    IK) but within the observer's, the observer drives home (planned on ``checker``: the episode's planning
    world, ``active.pipeline.planner``) and executes
    instead (``data`` advanced).  The chain reads the observer's joints through its encoders
    (``robot.believed_ee_base`` of ``test.q_true``: the readings, never the true joints themselves).
    Returns (record, the executor's keyframes T_base_EE (K, 4, 4) as the robot believes them)."""
    calib, task = context.calib, scene.task
    observer, actor = roles.observer, roles.actor
    T_A_EA, T_world_EA = transferred_in_world(calib, demo, delta_est, observer, actor, test.q_true)
    delta_true = true_delta_cam(demo.obs.T_world_cam_true, demo.T_world_obj, test.T_world_cam_true, T_world_obj_test)
    _, T_world_EA_td = transferred_in_world(calib, demo, delta_true, observer, actor, test.q_true)
    ideal = T_world_obj_test @ host.inv(demo.T_world_obj) @ demo.T_world_EA_true
    te = pose_error(T_world_EA, ideal)
    ted = pose_error(T_world_EA_td, ideal)
    _, kf_ok = keyframes_feasible(T_A_EA)  # believed reachability of the transferred keyframes
    executor = actor
    if reassign_actor and not kf_ok.all() and not task.welded:
        # Open-loop TT needs no camera once Delta^C is known: the observer may act instead when the
        # camera-frame trajectory is reachable for it and not for the actor (ambidextrous execution).
        T_O_EO, _ = transferred_in_world(calib, demo, delta_est, observer, observer, test.q_true)
        _, kf_obs = keyframes_feasible(T_O_EO)
        if kf_obs.all():
            moves = robot.plan_moves(checker, scene.data, {observer: aloha.HOME_JOINTS.copy()})
            if moves[observer].valid:
                robot.drive(task, scene.ts, scene.data, {observer: moves[observer].path})
                executor, T_A_EA = observer, T_O_EO
    rec = TransferStage(transfer_err_m=te[0], transfer_err_deg=te[1], transfer_err_truedelta_m=ted[0],
                        transfer_err_truedelta_deg=ted[1], keyframes_ok=float(np.mean(kf_ok)), executor=executor)
    return rec, T_A_EA


def execution_job(context: TTContext, scene: EpisodeScene, demo: TTDemo, transfer: TransferStage,
                  T_base_EE: np.ndarray) -> ExecutionJob:
    """Stage 6, prepared: the open-loop execution of the transferred keyframes on the executing arm
    (its encoder error included), to run alone (``Task.execute``) or batched (``execute_many``)."""
    executor = transfer.executor
    traj = Trajectory(demo.times.copy(), T_base_EE, demo.gripper.copy(), demo.weld.copy())
    st = dataclasses.replace(scene.state, actor=executor, observer=_other(executor))
    return ExecutionJob(scene.task, scene.ts, st, traj, scene.data, np.asarray(context.calib.encoder_offset[executor]))


def execution_stage(result) -> ExecutionStage:
    """Stage 6's record from a ``Task.execute`` result (truth: the task's predicate on the physics)."""
    return ExecutionStage(success=bool(result.success), progress=float(result.progress), stable=bool(result.stable),
                          ik_ok=float(np.mean(result.ik_ok)))


# ------------------------------------------------------------------------------------------ stages 1-3, cached
@dataclasses.dataclass(frozen=True, eq=False)
class SceneView:
    """Stages 1-3 of an episode, computed or from the view cache: roles and view records (view, test and
    T_world_obj None when the roles were not valid), the test capture, the planning world of the later moves
    (``checker``), the object's true pose at the test view (truth, scoring only), the stages' wall s, and
    whether they came from the cache."""

    roles: RolesStage
    view: ViewStage | None
    test: robot.Observation | None
    checker: object
    T_world_obj: np.ndarray | None
    times: dict
    cached: bool


def view_key(context: TTContext, scene: EpisodeScene, demo: TTDemo, camera_mode: str, roles_method: str,
             pipeline_config) -> ViewKey:
    """The view cache's key of an episode's stages 1-3 (``plan_cache.ViewKey``)."""
    return ViewKey(task=scene.task.name, scene=repr(scene.ts.config), seed=int(scene.seed), camera_mode=camera_mode, protocol=PROTOCOL, roles_method=roles_method,
                   robot=robot_digest(context.calib, context.sensor), pipeline=repr(pipeline_config),
                   demo=observation_digest(demo.obs))


def assigned_view_key(key: ViewKey, roles: RoleAssignment, pipeline_config) -> ViewKey:
    """The key of an AV view by the roles' outcome instead of their rule: ``key`` with its ``roles_method``
    replaced by a digest of what stage 3 reads of the roles (observer, actor, the observer's match scores,
    and the located demo view where ``start_from_location`` reads it).  Stages 1-2 are deterministic and the
    same under every rule, so grids with other role rules (``--roles match|reach``) share the plan of every
    scene where they assign the same arms."""
    parts = [roles.observer, roles.actor, np.asarray(roles.view_scores[roles.observer], np.float32)]
    if pipeline_config.start_from_location and roles.location is not None:
        parts += [bool(roles.location.valid), np.asarray(roles.location.T_world_cam, np.float64)]
    return dataclasses.replace(key, roles_method="assigned:" + digest(*parts))


def _from_cache(context: TTContext, scene: EpisodeScene, hit: CachedView, roles_rec: RolesStage,
                times: dict) -> SceneView:
    """A SceneView continuing from a cached entry (its physics restored into ``scene.data``)."""
    restore_physics(scene.ts.scene.model, scene.data, hit.physics)
    if hit.occupancy is not None:
        checker = robot.PerceivedChecker(scene.ts.scene, context.calib, hit.occupancy, scene.tools.checker.config)
    else:
        checker = scene.tools.checker
    return SceneView(roles_rec, ViewStage(**hit.view), hit.test, checker, np.asarray(hit.T_world_obj), times,
                     True)


def _full(context: TTContext, scene: EpisodeScene, hit: CachedView) -> CachedView:
    """``hit`` with its test capture: a slim entry's is rendered again (``robot.capture`` at its
    ``capture_physics``; the renders are deterministic in the physics state, sensor noise included) and must
    be the stored one bit for bit (its digest)."""
    if not hit.slim:
        return hit
    info = hit.test_info
    fx, fy, cx, cy, w, h = info["camera"]
    restore_physics(scene.ts.scene.model, scene.data, hit.capture_physics)
    test = robot.capture(scene.tools.renderer, scene.task, scene.ts, scene.data, context.calib, info["arm"],
                         Camera.create(fx, fy, cx, cy, int(w), int(h)))
    got = observation_digest(test)
    if got != info["digest"]:
        raise ValueError(f"a slim view-cache entry of {scene.task.name} seed {scene.seed} renders its test image "
                         f"differently here (digest {got}, stored {info['digest']}): this renderer is not the one "
                         f"that stored it; use a full cache or --view-cache none")
    return dataclasses.replace(hit, test=test)


def scene_view(context: TTContext, scene: EpisodeScene, demo: TTDemo, camera_mode: str, *,
               roles_method: str = "location", matcher=None, pipeline_config=None,
               cache: ViewCache | None = None, on_plan=None) -> SceneView:
    """Stages 1-3 (``roles_stage``, then ``view_stage`` in ``camera_mode``) on the freshly reset ``scene``
    (``data`` advanced).  With ``cache``: a hit restores the stored physics state into ``scene.data`` and the
    records and test capture with it (the episode then continues exactly as the run that stored it did); a
    miss computes and stores them.  Episodes whose roles were not valid are not stored.  on_plan:
    ``view_stage``'s (called only where the AV plan is computed, not on a cache hit).  An AV view is also
    stored and looked up by ``assigned_view_key`` after stages 1-2, so another role rule that assigns the
    same arms continues from the stored plan (stages 1-2 run again: they are cheap and decide the key)."""
    from obact_jax.active.pipeline import planner
    pipeline_config = grid_pipeline_config(pipeline_config)
    times: dict[str, float] = {}
    key = None
    if cache is not None:
        key = view_key(context, scene, demo, camera_mode, roles_method, pipeline_config)
        hit = cache.get(key)
        if hit is not None:
            hit = _full(context, scene, hit)
            return _from_cache(context, scene, hit, RolesStage(**hit.roles), dict(hit.times))
    roles_rec, expl, roles = roles_stage(context, scene, demo, roles_method=roles_method, matcher=matcher,
                                         times=times, planner_world=pipeline_config.planner_world,
                                         views_per_arm=pipeline_config.exploration_views)
    if not roles_rec.valid:
        return SceneView(roles_rec, None, None, None, None, times, False)
    keys = [key]
    if cache is not None and camera_mode == "av":
        keys.append(assigned_view_key(key, roles, pipeline_config))
        hit = cache.get(keys[1])
        if hit is not None:  # another role rule's plan of these arms: this rule's roles, that plan's view
            hit = _full(context, scene, hit)
            times["view"] = float(hit.times.get("view", 0.0))
            cache.put(key, dataclasses.replace(hit, roles=dataclasses.asdict(roles_rec), times=dict(times)))
            return _from_cache(context, scene, hit, roles_rec, times)
    # every move after the exploration plans in one world (the perceived one: the six views' map)
    checker = planner(scene.ts, context.calib, expl, pipeline_config.planner_world, scene.tools.checker)
    t0 = time.perf_counter()
    view_rec, test, T_world_obj, capture_state = view_stage(
        context, scene, demo, expl, roles, roles_rec.static_view, checker=checker, camera_mode=camera_mode,
        pipeline_config=pipeline_config, on_plan=on_plan)
    times["view"] = time.perf_counter() - t0
    if cache is not None:
        from obact_jax.evaluate.grid import code_version
        occ = expl.occupancy if pipeline_config.planner_world == "perceived" else None
        entry = CachedView(dataclasses.asdict(roles_rec), dataclasses.asdict(view_rec), test, occ,
                           physics_state(scene.ts.scene.model, scene.data), dict(times), code_version(),
                           np.asarray(T_world_obj, np.float64), capture_state)
        for k in keys:
            cache.put(k, entry)
    return SceneView(roles_rec, view_rec, test, checker, T_world_obj, times, False)


# ------------------------------------------------------------------------------------------ one episode
def _context(context: TTContext | None, calib, camera, sensor) -> tuple[TTContext, bool]:
    """(the context to use, whether it is a one-off made here)."""
    if context is None:
        if calib is None:
            raise ValueError("tt_episode needs a context (TTContext) or a calib (sim.noise.Calibration)")
        return TTContext(calib, DEFAULT_CAMERA if camera is None else camera, sensor), True
    if not isinstance(context, TTContext):
        raise ValueError(f"context must be a TTContext, got {type(context).__name__}")
    if calib is not None or camera is not None or sensor is not None:
        raise ValueError("calib, camera and sensor come from the context: pass them to TTContext, not beside it")
    return context, False


def tt_episode(spec, context: TTContext | None = None, *, calib: noise.Calibration | None = None,
               camera: Camera | None = None, sensor: SensorNoiseConfig | None = None,
               camera_mode: str | None = None, occlusion: bool | None = None, demo: TTDemo | None = None,
               pipeline_config=None, num_hypotheses: int = 256, matcher=None, reassign_actor: bool = False,
               roles_method: str = "location", distractors: bool = False,
               view_cache: ViewCache | None = None, media: Media | None = None, physics: str = "mujoco") -> TTRecord:
    """One trajectory-transfer rollout for ``spec`` (a ``grid.EpisodeSpec``); ``.to_json()`` is its
    episodes.jsonl record.

    context: the robot (calibration, wrist camera, sensor noise, scene handles, demos; see ``TTContext``);
    for a one-off call give ``calib`` (and optionally ``camera``, default ``sim.aloha.wrist_camera()``, and
    ``sensor``, default exact renders) instead.  camera_mode: 'static' or 'av' (default
    ``spec.cell.camera``); occlusion: default ``spec.cell.occlusion``; demo: default ``context.demo(task)``;
    pipeline_config: ``active.pipeline.PipelineConfig`` for 'av' (default ``evaluate.config.
    grid_pipeline_config()``: the defaults without the held-out evaluation); reassign_actor:
    see ``transfer_stage`` (not in the paper, which always executes on the actor; off by default);
    roles_method: ``active.roles.exploration_roles``'s method ("location", the default, or the paper's
    "match"); matcher: the demo-test matcher of the roles and the relative object pose (default
    ``SiftMatcher()``).  The AV plan's candidate scoring and registration use ``pipeline_config.matcher``
    (window-sized renders, a different job): to plug one model in everywhere, set both.  distractors: the
    test scene has the two distractors (``TaskConfig.distractors``).  view_cache: a
    ``plan_cache.ViewCache`` holding stages 1-3 of scenes already run (by TT or BC): a hit continues from
    the stored physics, a miss computes and stores them (``scene_view``).  media: what to write beside the
    records (``evaluate.media``: the execution's video, the AV plan's viewer data; None: nothing).  physics:
    the open-loop execution on "mujoco" (``Task.execute``) or "mjx" (``sim.tasks.rollout.execute_many``'s
    MJX path; its video's states come out of the MJX scan).
    """
    if physics not in PHYSICS:
        raise ValueError(f"physics must be one of {PHYSICS}, got {physics!r}")
    ctx, own = _context(context, calib, camera, sensor)
    try:
        rec, job = _prepare(spec, ctx, camera_mode=camera_mode, occlusion=occlusion, demo=demo,
                            pipeline_config=pipeline_config, num_hypotheses=num_hypotheses, matcher=matcher,
                            reassign_actor=reassign_actor, roles_method=roles_method, distractors=distractors,
                            view_cache=view_cache, media=media)
        if job is None:
            return rec
        filming = media is not None and media.video
        trace: list = []
        every = film_every()

        def keep(i, t, data, action):  # the states a video films, as execute_many_traced keeps them
            if i % every == 0:
                trace.append(np.array(data.qpos, np.float64))
        t0 = time.perf_counter()
        if physics == "mjx":
            if filming:
                ((res, d),), (filmed,) = execute_many_traced([job], every=every, physics="mjx")
            else:
                (res, d), = execute_many([job], physics="mjx")
        else:
            res, d = job.task.execute(job.ts, job.state, job.traj, data=job.data, encoder_offset=job.encoder_offset,
                                      before_step=keep if filming else None)
            filmed = trace + [np.array(d.qpos, np.float64)]
        rec = _finish(rec, res, time.perf_counter() - t0)
        if filming:
            rec = _with_video(rec, media, spec, job, filmed)
        return rec
    finally:
        if own:
            ctx.close()


def tt_episodes(specs, context=None, *, nthread: int | None = None, calib=None, camera=None, sensor=None,
                distractors=False, physics: str = "mujoco", **kwargs) -> list[TTRecord]:
    """``tt_episode`` for each of ``specs`` (same keyword arguments), the open-loop executions of all of them
    run as one batch (``sim.tasks.rollout.execute_many``, ``nthread`` threads; default the cores this process
    may use), with the same records as one by one.  times["execute"] is each episode's share of the batch's
    execution time.  context: one ``TTContext`` for all, or a sequence of one per spec (a batch may mix the
    robots of a population: each job carries its robot's encoder error); distractors: a bool for all, or
    one per spec; media (keyword): as ``tt_episode``'s, the batch's states traced by the rollout; physics:
    the batch's execution on "mujoco" or "mjx" (``execute_many``)."""
    if physics not in PHYSICS:
        raise ValueError(f"physics must be one of {PHYSICS}, got {physics!r}")
    specs = list(specs)
    many = context is not None and not isinstance(context, TTContext)
    if many:
        ctxs = list(context)
        if len(ctxs) != len(specs) or calib is not None or camera is not None or sensor is not None:
            raise ValueError("context: a sequence needs one TTContext per spec (and no calib, camera or sensor)")
        ctxs = [_context(c, None, None, None)[0] for c in ctxs]
        ctx, own = None, False
    else:
        ctx, own = _context(context, calib, camera, sensor)
        ctxs = [ctx] * len(specs)
    dis = [bool(distractors)] * len(specs) if isinstance(distractors, (bool, np.bool_)) else [bool(d) for d in distractors]
    if len(dis) != len(specs):
        raise ValueError(f"distractors: one per spec ({len(specs)}), got {len(dis)}")
    try:
        prepared = [_prepare(spec, c, distractors=d, **kwargs) for spec, c, d in zip(specs, ctxs, dis)]
        todo = [i for i, (_, job) in enumerate(prepared) if job is not None]
        media = kwargs.get("media")
        filming = media is not None and media.video
        t0 = time.perf_counter()
        jobs = [prepared[i][1] for i in todo]
        if filming:
            results, traces = execute_many_traced(jobs, nthread=nthread, every=film_every(), physics=physics)
        else:
            results, traces = execute_many(jobs, nthread=nthread, physics=physics), [None] * len(jobs)
        share = (time.perf_counter() - t0) / max(1, len(todo))
        out = [rec for rec, _ in prepared]
        for i, (res, _), trace in zip(todo, results, traces):
            out[i] = _finish(out[i], res, share)
            if filming:
                out[i] = _with_video(out[i], media, specs[i], prepared[i][1], trace)
        return out
    finally:
        if own:
            ctx.close()


def _prepare(spec, ctx: TTContext, *, camera_mode: str | None = None, occlusion: bool | None = None,
             demo: TTDemo | None = None, pipeline_config=None, num_hypotheses: int = 256, matcher=None,
             reassign_actor: bool = False, roles_method: str = "location",
             distractors: bool = False, view_cache: ViewCache | None = None,
             media: Media | None = None) -> tuple[TTRecord, ExecutionJob | None]:
    """``tt_episode`` up to the execution: (the record so far, the execution job), or (the finished record,
    None) when the episode ended before it (no roles, no pose).  ``view_cache``: stages 1-3 from it where
    it holds this scene's (``scene_view``), else computed and stored."""
    t_all = time.perf_counter()
    times: dict[str, float] = {}

    def clock(name, t0):
        times[name] = time.perf_counter() - t0

    cell = spec.cell
    mode = cell.camera if camera_mode is None else camera_mode
    occ = cell.occlusion if occlusion is None else bool(occlusion)
    if mode not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be 'static' or 'av', got {mode!r}")
    task = get_task(cell.task)
    t0 = time.perf_counter()
    demo = ctx.demo(task) if demo is None else demo
    clock("demo", t0)
    if demo.task != task.name:
        raise ValueError(f"demo is of task {demo.task!r}, the episode's task is {task.name!r}")
    matcher = SiftMatcher() if matcher is None else matcher
    pipeline_config = grid_pipeline_config(pipeline_config)
    ts = task.build(TaskConfig(occluders=occ, distractors=bool(distractors)))
    t0 = time.perf_counter()
    state = task.randomise(spec.seed, ts.config)
    scene = EpisodeScene(task, ts, ctx.tools(ts), state, task.reset(ts, state), int(spec.seed))
    # truth diagnostic: how much of the key part v*_demo (relative to the test object) would see at the reset
    demo_vis = task.key_visibility(ts, scene.data, state.T_world_obj @ task.demo_view(state.demo_mirror))
    clock("reset", t0)
    head = dict(camera_mode=mode, demo_seed=demo.seed, demo_observer=demo.observer, demo_actor=demo.actor,
                protocol=PROTOCOL, robot_seed=ctx.robot, distractors=bool(distractors),
                demo_view_occluded=bool(state.demo_view_occluded), demo_view_visibility=float(demo_vis),
                planner_world=pipeline_config.planner_world)

    # 1-3. exploration, roles and the test view (from the view cache where it holds them)
    def keep_views(plan):
        t0 = time.perf_counter()
        rel = viewer_path(spec)
        save_views(os.path.join(media.out, rel), plan, scene, demo, spec)
        head["viewer"] = rel
        times["viewer"] = time.perf_counter() - t0
    saving = media is not None and media.views and mode == "av"
    view = scene_view(ctx, scene, demo, mode, roles_method=roles_method, matcher=matcher,
                      pipeline_config=pipeline_config, cache=view_cache, on_plan=keep_views if saving else None)
    times.update(view.times)

    def ended(**stages) -> TTRecord:
        return TTRecord(**head, **stages, times=times, total_s=time.perf_counter() - t_all, view_cached=view.cached)

    roles_rec, view_rec, test, checker, T_world_obj_test = view.roles, view.view, view.test, view.checker, view.T_world_obj
    if test is not None:  # truth, for the calibration sweep: the test camera's reported pose against its real one
        head["test_cam_err_m"], head["test_cam_err_deg"] = pose_error(test.T_world_cam_reported, test.T_world_cam_true)
    if view_rec is None:
        return ended(roles=roles_rec), None
    # 4. relative object pose
    pose_rec, delta_est = pose_stage(scene, demo, test, T_world_obj_test, matcher=matcher,
                                     num_hypotheses=num_hypotheses, times=times)
    if not pose_rec.valid:
        return ended(roles=roles_rec, view=view_rec, pose=pose_rec), None
    # 5. transfer (believed poses) and its error against the truth
    t0 = time.perf_counter()
    transfer_rec, T_base_EE = transfer_stage(ctx, scene, demo, test, T_world_obj_test, roles_rec, delta_est,
                                             checker=checker, reassign_actor=reassign_actor)
    clock("transfer", t0)
    # 6. open-loop execution on the executing arm, scored by the truth: the caller runs the job
    # (tt_episode one by one, tt_episodes as a batch)
    job = execution_job(ctx, scene, demo, transfer_rec, T_base_EE)
    return ended(roles=roles_rec, view=view_rec, pose=pose_rec, transfer=transfer_rec), job


def save_views(folder: str, plan, scene: EpisodeScene, demo: TTDemo, spec) -> str:
    """Write the viewer data of an episode's AV ``plan`` into ``folder`` (``viewer.plan.save_plan_views``:
    the robot as the plan left it, v*_demo relative to the test object as truth); returns its views.json."""
    from obact_jax.viewer.plan import robot_pose, save_plan_views
    c, st = spec.cell, scene.state
    return save_plan_views(
        folder, plan, demo.obs, robot=robot_pose(scene.ts.scene, scene.data.qpos),
        demo_truth=st.T_world_obj @ scene.task.demo_view(st.demo_mirror),
        title=f"{c.method} {c.camera} {c.task} {'occluded' if c.occlusion else 'unoccluded'}, episode {spec.episode} "
              f"(seed {spec.seed})", info={"episode": int(spec.episode), "seed": int(spec.seed)})


def _with_video(rec: TTRecord, media: Media, spec, job: ExecutionJob, states) -> TTRecord:
    """``rec`` with its execution filmed from the observer's (the non-executing arm's) wrist camera."""
    rel = video_path(spec)
    s = write_video(media.out, rel, job.ts.renderer, states, job.state.observer)
    return dataclasses.replace(rec, video=rel, times={**rec.times, "video": s})


def _finish(rec: TTRecord, res, execute_s: float) -> TTRecord:
    return dataclasses.replace(rec, execution=execution_stage(res), times={**rec.times, "execute": execute_s},
                               total_s=rec.total_s + execute_s)


# ------------------------------------------------------------------------------------------ obact eval
def run_eval(config: EvalConfig, context: TTContext | None = None) -> int:
    """``obact eval --method tt ...``: the grid of ``config`` through ``tt_episode``; returns the exit status.

    A population of ``config.robots`` robots: episode i runs on robot r = i mod K (``config.robot_of``),
    whose ``TTContext`` (built here on first use, ``robot_context``) holds its calibration
    (``run_calibration(config.seed, config.perfect_calibration, r)``), its sensor noise
    (``config.sensor_noise`` seeded by config.seed + r) and its demonstrations, recorded by that robot.
    ``context`` (a caller reusing its demos) stands for robot 0 and must hold that robot (serial executor
    only: a context does not travel to other processes).  Distractors in
    the scenes ``config.distractors_in`` says.  ``config.batch_size`` > 1 runs batches of one cell through
    ``tt_episodes`` (the same records; the physics of a batch, robots mixed, in one rollout), 1 one
    episode at a time.  ``config.view_cache_dir``: the folder of the view cache shared with other grids
    (``plan_cache``; None: none).  ``config.executor`` runs the batches: each of its processes builds one
    ``TTWorker`` (its contexts and compiled functions live as long as the process).
    """
    from obact_jax.evaluate.grid import eval_main
    from obact_jax.executor import SerialExecutor

    if not isinstance(config, EvalConfig):
        raise ValueError(f"config must be an EvalConfig, got {type(config).__name__}")
    if "bc" in config.methods:
        raise ValueError("methods: trajectory transfer's run_eval runs 'tt' only (BC: evaluate.bc.run_eval)")
    if context is not None:
        if not isinstance(config.executor, SerialExecutor):
            raise ValueError("context: only with the serial executor (each worker process builds its own)")
        want = robot_context(config, 0)
        if not (_same_calibration(context.calib, want.calib) and context.sensor == want.sensor and context.robot == 0):
            raise ValueError("context holds another robot than config's robot 0 (calibration or sensor noise)")
    return eval_main(config, worker=functools.partial(TTWorker, config.absolute(), context))


class TTWorker:
    """The batch episode function of ``run_eval`` for ``config``, built once in each process that runs
    episodes: ``worker(specs: list[EpisodeSpec]) -> list[dict]`` (``TTRecord.to_json()`` each), one
    ``TTContext`` per robot made on first use and kept (its demos, scene handles), ``close()`` releases the
    ones made here.  ``config.batch_size`` 1: ``tt_episode`` one by one; else ``tt_episodes``."""

    def __init__(self, config: EvalConfig, context: TTContext | None = None):
        self.config = config
        self.given = context
        self.robots: dict[int, TTContext] = {} if context is None else {0: context}
        self.kw = dict(pipeline_config=config.pipeline_config, reassign_actor=config.reassign_actor,
                       roles_method=config.roles,
                       view_cache=None if config.view_cache_dir is None else ViewCache(config.view_cache_dir),
                       media=config.media, physics=config.physics)

    def robot_of(self, spec) -> TTContext:
        r = self.config.robot_of(spec.episode)
        if r not in self.robots:
            self.robots[r] = robot_context(self.config, r)
        return self.robots[r]

    def __call__(self, specs) -> list[dict]:
        config = self.config
        if config.batch_size == 1:  # one at a time
            return [tt_episode(s, self.robot_of(s), distractors=config.distractors_in(s.episode), **self.kw).to_json()
                    for s in specs]
        # each batch's open-loop executions run as one rollout
        return [r.to_json() for r in tt_episodes(specs, [self.robot_of(s) for s in specs],
                                                 distractors=[config.distractors_in(s.episode) for s in specs],
                                                 **self.kw)]

    def close(self) -> None:
        for c in self.robots.values():
            if c is not self.given:
                c.close()
        self.robots = {} if self.given is None else {0: self.given}


def robot_context(config: EvalConfig, robot: int) -> TTContext:
    """Robot ``robot`` of ``config``'s population: its calibration (``run_calibration(config.seed,
    config.perfect_calibration, robot)``) and sensor noise (``config.sensor_noise``, seeded by config.seed +
    robot), the default wrist camera."""
    if isinstance(robot, bool) or not isinstance(robot, int) or not 0 <= robot < config.robots:
        raise ValueError(f"robot must be an int in [0, {config.robots}), got {robot!r}")
    return TTContext(run_calibration(config.seed, config.perfect_calibration, robot, config.calibration_error),
                     DEFAULT_CAMERA,
                     sensor_preset(config.sensor_noise, seed=config.seed + robot), robot=robot)


def _same_calibration(a: noise.Calibration, b: noise.Calibration) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


__all__ = ["CAMERA_MODES", "INLIER_THRESHOLD", "EpisodeScene", "SceneView", "execution_job", "execution_stage",
           "pose_stage", "robot_context", "roles_stage", "run_eval", "TTWorker", "view_stage", "transfer_stage", "transferred_in_world", "true_delta_cam",
           "tt_episode", "tt_episodes", "scene_view", "view_key", "assigned_view_key"]
