r"""Behaviour-cloning episodes (§III-D "AV Behaviour Cloning") and ``obact eval --method bc``.

A test episode resets a randomised scene and puts the observer's camera where the policy's camera mode
says, then the actor runs the policy closed-loop (``bc_loop.run_policy``):

* ``av``: exploration, roles and the active-vision view exactly as trajectory transfer's AV cells
  (``tt.scene_view``: the same demo image, the same plan; with a view cache the two grids share one
  pipeline run per scene); the actor is the roles' actor (eq. 6's camera frame lets one policy serve both
  arms), the welded tool's arm where the task welds one;
* ``static``: the static datasets' camera (``imitation.collect.static_camera``: exploration pose 3, held by
  the right arm, fixed in the world and set up before the episode, as the recording set it up), the left
  arm acting, and object yaw within 45 deg of the demonstration's (``collect.task_config``), as the paper
  restricts static BC in training and evaluation.

Scenes come from the episode seed as for TT (paired cells share them); the static cells draw their yaw from
the restricted range, so static and AV BC share the object position and the occluders but not the yaw
(the paper's protocol, ``bc_yaw="paper"``).  ``bc_yaw="static"`` draws the AV cells' yaw from the static
range too: then both cells of an episode see the same object pose, the paired comparison a reviewer asks
for beside the paper's (the AV policy still trained on the full range).  The task's predicate (truth) scores the physics; nothing the robot decides reads
the simulator's poses.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time

import numpy as np

from obact_jax import robot
from obact_jax.evaluate.bc_loop import BCPolicy, PolicyJob, PolicyStage, run_policy
from obact_jax.evaluate.config import PROTOCOL, EvalConfig, grid_pipeline_config
from obact_jax.evaluate.media import Media, video_path, viewer_path, write_video
from obact_jax.evaluate.plan_cache import ViewCache
from obact_jax.evaluate.tt import EpisodeScene, robot_context, scene_view
from obact_jax.evaluate.tt_context import TTContext
from obact_jax.evaluate.tt_record import RolesStage, ViewStage
from obact_jax.geometry.host import pose_error
from obact_jax.sim import aloha
from obact_jax.sim.tasks import get_task

CAMERA_MODES = ("static", "av")
POLICY_FILE = "best.npz"
# an episode may run this much longer than the training demos on average (ACT's evaluations use a fixed
# limit of the demos' length and some margin)
TIME_MARGIN, TIME_EXTRA_S = 1.5, 2.0


def load_policy(ckpt_dir: str | os.PathLike) -> BCPolicy:
    """The policy of an ``obact train`` checkpoint folder (best.npz, train.json): its image size, stride and
    frame from the dataset it was trained on, its time limit TIME_MARGIN x the demos' mean length +
    TIME_EXTRA_S."""
    from obact_jax.imitation.bc_train import read_train_record
    from obact_jax.imitation.checkpoint import load_checkpoint

    ckpt_dir = os.fspath(ckpt_dir)
    path = os.path.join(ckpt_dir, POLICY_FILE)
    if not os.path.exists(path):
        raise ValueError(f"policy: {ckpt_dir!r} has no {POLICY_FILE} (an `obact train --out` folder)")
    params, cfg, stats, _ = load_checkpoint(path)
    if stats is None:
        raise ValueError(f"policy: {path!r} has no normalisation statistics")
    rec = read_train_record(ckpt_dir)
    ds = rec.dataset
    n_eps = max(len(ds.get("episodes", ())), 1)
    mean_s = float(ds.get("frames", 0)) / n_eps * int(ds["stride"]) / aloha.CONTROL_HZ
    return BCPolicy(params, cfg, stats, int(ds["width"]), int(ds["height"]), int(ds["stride"]), rec.frame,
                    max(TIME_MARGIN * mean_s + TIME_EXTRA_S, TIME_EXTRA_S), task=str(ds["task"]),
                    camera_mode=str(ds["camera"]))


def policy_dir(root: str | os.PathLike, task: str, camera: str, suffix: str = "") -> str:
    """Where ``obact eval --method bc --policy ROOT`` looks for the policy of (task, camera):
    ROOT/<task>_<camera>/ (an ``obact train --out`` folder); ROOT/<task>_<camera><suffix>/ for the ablations'
    other policies of one cell (e.g. "_robot": the robot-frame policy of Table II)."""
    if not isinstance(suffix, str) or os.sep in suffix:
        raise ValueError(f"suffix must be a string without {os.sep!r}, got {suffix!r}")
    return os.path.join(os.fspath(root), f"{task}_{camera}{suffix}")


# ------------------------------------------------------------------------------------------ the record
@dataclasses.dataclass(frozen=True)
class BCRecord:
    """One behaviour-cloning episode.  roles / view: stages 1-3 (AV only; None for the static camera);
    policy: the closed loop (None when no view was reached); actor / observer: the arms (method);
    static_ik_ok: the static camera's believed IK reached its pose (static only); bc_yaw: the scenes'
    yaw range (``scene_config``)."""

    camera_mode: str
    protocol: str
    robot_seed: int
    distractors: bool
    planner_world: str
    policy_task: str
    policy_camera: str
    actor: str
    observer: str
    roles: RolesStage | None = None
    view: ViewStage | None = None
    policy: PolicyStage | None = None
    static_ik_ok: bool | None = None
    view_cached: bool = False
    bc_yaw: str = "paper"
    times: dict = dataclasses.field(default_factory=dict)
    total_s: float = 0.0
    video: str = ""  # the episode's video relative to the evaluation's folder ('' if none; ``evaluate.media``)
    viewer: str = ""  # its viewer folder, likewise
    # truth: the policy camera's reported pose (believed FK and calibration) vs its true pose, m / deg (as
    # ``TTRecord``'s; None without a view)
    test_cam_err_m: float | None = None
    test_cam_err_deg: float | None = None

    @property
    def success(self) -> bool:
        return self.policy is not None and self.policy.success

    @property
    def failure(self) -> str:
        """'' (success), 'view' (no test view showing the object), 'unstable' (physics), 'ik' (the policy's
        targets mostly out of reach), else 'timeout' (the task not done in time)."""
        if self.success:
            return ""
        if self.policy is None:
            return "view"
        if not self.policy.stable:
            return "unstable"
        if self.policy.ik_ok < 0.5:
            return "ik"
        return "timeout"

    def to_json(self) -> dict:
        out = {"success": self.success, "camera_mode": self.camera_mode, "protocol": self.protocol,
               "robot_seed": self.robot_seed, "distractors": self.distractors, "planner_world": self.planner_world,
               "policy_task": self.policy_task, "policy_camera": self.policy_camera, "actor": self.actor,
               "observer": self.observer, "bc_yaw": self.bc_yaw}
        for stage in (self.roles, self.view, self.policy):
            if stage is not None:
                out.update(stage.to_json())
        if self.static_ik_ok is not None:
            out["static_ik_ok"] = self.static_ik_ok
        if self.view_cached:
            out["view_cached"] = True
        for k in ("video", "viewer"):
            if getattr(self, k):
                out[k] = getattr(self, k)
        if self.test_cam_err_m is not None:
            out.update(test_cam_err_m=self.test_cam_err_m, test_cam_err_deg=self.test_cam_err_deg)
        out.update(times=dict(self.times), total_s=self.total_s, failure=self.failure)
        return out


# ------------------------------------------------------------------------------------------ episodes
def _other(arm: str) -> str:
    return "left" if arm == "right" else "right"


def scene_config(camera: str, bc_yaw: str = "paper"):
    """The ``TaskConfig`` (before occluders and distractors) of a BC test scene for camera mode ``camera``:
    the dataset's (``collect.task_config``), with the static cells' yaw range for AV when ``bc_yaw`` is
    "static" (see the module docstring)."""
    from obact_jax.evaluate.config import BC_YAW_MODES
    from obact_jax.imitation import collect

    if camera not in CAMERA_MODES:
        raise ValueError(f"camera must be 'static' or 'av', got {camera!r}")
    if bc_yaw not in BC_YAW_MODES:
        raise ValueError(f"bc_yaw must be one of {BC_YAW_MODES}, got {bc_yaw!r}")
    base = collect.task_config(camera)
    if camera == "av" and bc_yaw == "static":
        base = dataclasses.replace(base, max_yaw_deg=collect.task_config("static").max_yaw_deg)
    return base


def _prepare(spec, ctx: TTContext, policy: BCPolicy, *, distractors: bool, pipeline_config, roles_method: str,
             view_cache: ViewCache | None, matcher=None, bc_yaw: str = "paper",
             media: Media | None = None) -> tuple[dict, PolicyJob | None]:
    """The episode up to the closed loop: (the record's fields so far, the job or None when no view was
    reached)."""
    from obact_jax.imitation import collect

    cell = spec.cell
    mode = cell.camera
    if mode not in CAMERA_MODES:
        raise ValueError(f"camera must be 'static' or 'av', got {mode!r}")
    if (policy.task, policy.camera_mode) != (cell.task, mode):
        raise ValueError(f"the policy was trained for {policy.task}/{policy.camera_mode}, the cell is {cell.task}/{mode}")
    pipeline_config = grid_pipeline_config(pipeline_config)
    task = get_task(cell.task)
    base = scene_config(mode, bc_yaw)
    ts = task.build(dataclasses.replace(base, occluders=bool(cell.occlusion), distractors=bool(distractors)))
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    state = task.randomise(spec.seed, ts.config)
    data = task.reset(ts, state)
    tools = ctx.tools(ts)
    times["reset"] = time.perf_counter() - t0
    head = dict(camera_mode=mode, protocol=PROTOCOL, robot_seed=ctx.robot, distractors=bool(distractors), bc_yaw=bc_yaw,
                planner_world=pipeline_config.planner_world, policy_task=policy.task, policy_camera=policy.camera_mode)
    if mode == "static":
        T_cam, observer = collect.static_camera()
        q_cmd, ok, _, _ = robot.camera_ik(ctx.calib, observer, T_cam[None], seed=0)
        # a fixed camera, set up before the episode as the recordings set it up (no motion to plan)
        q_true = robot.true_joints(ctx.calib, observer, q_cmd[0])
        task.place_arm(ts, data, observer, q_true)
        cam_err = pose_error(robot.reported_camera_pose(ctx.calib, observer, q_true),
                             robot.true_camera_pose(ctx.calib, observer, q_true))  # truth, for the sweep
        fields = dict(head, actor=_other(observer), observer=observer, static_ik_ok=bool(ok[0]), times=times,
                      test_cam_err_m=cam_err[0], test_cam_err_deg=cam_err[1])
        return fields, PolicyJob(task, ts, data, tools.renderer, ctx.calib, _other(observer), observer)
    demo = ctx.demo(task)
    scene = EpisodeScene(task, ts, tools, state, data, int(spec.seed))
    saved = {}

    def keep_views(plan):
        from obact_jax.evaluate.tt import save_views
        t0 = time.perf_counter()
        saved["viewer"] = viewer_path(spec)
        save_views(os.path.join(media.out, saved["viewer"]), plan, scene, demo, spec)
        times["viewer"] = time.perf_counter() - t0
    view = scene_view(ctx, scene, demo, "av", roles_method=roles_method, matcher=matcher,
                      pipeline_config=pipeline_config, cache=view_cache,
                      on_plan=keep_views if media is not None and media.views else None)
    times.update(view.times)
    roles = view.roles
    actor, observer = roles.actor, roles.observer
    fields = dict(head, actor=actor, observer=observer, roles=roles, view=view.view, view_cached=view.cached,
                  times=times, **saved)
    if view.test is not None:  # truth, for the calibration sweep
        fields["test_cam_err_m"], fields["test_cam_err_deg"] = pose_error(view.test.T_world_cam_reported,
                                                                          view.test.T_world_cam_true)
    if view.view is None or not view.view.test_view_ok:
        return fields, None
    return fields, PolicyJob(task, ts, data, tools.renderer, ctx.calib, actor, observer)


def bc_episodes(specs, contexts, policy: BCPolicy, *, distractors=False, pipeline_config=None,
                roles_method: str = "location", view_cache: ViewCache | None = None, matcher=None,
                max_steps: int | None = None, bc_yaw: str = "paper", media: Media | None = None) -> list[BCRecord]:
    """Behaviour-cloning episodes of one cell (``specs``: ``grid.EpisodeSpec``s), their closed loops run as one
    batch (``run_policy``).  contexts: one ``TTContext`` for all or one per spec (the robots of a
    population); distractors: a bool or one per spec; view_cache: shared with trajectory transfer's AV cells;
    max_steps: the policy steps of the loop (default the policy's time limit); bc_yaw: the scenes' yaw range
    (``scene_config``); media: what to write beside the records (``evaluate.media``: a video of each closed
    loop from the observer's camera at the policy rate, the AV plans' viewer data)."""
    specs = list(specs)
    ctxs = [contexts] * len(specs) if isinstance(contexts, TTContext) else list(contexts)
    dis = [bool(distractors)] * len(specs) if isinstance(distractors, (bool, np.bool_)) else [bool(d) for d in distractors]
    if len(ctxs) != len(specs) or len(dis) != len(specs):
        raise ValueError(f"contexts and distractors: one per spec ({len(specs)})")
    prepared, prep_s = [], []
    for s, c, d in zip(specs, ctxs, dis):
        t0 = time.perf_counter()
        prepared.append(_prepare(s, c, policy, distractors=d, pipeline_config=pipeline_config,
                                 roles_method=roles_method, view_cache=view_cache, matcher=matcher, bc_yaw=bc_yaw,
                                 media=media))
        prep_s.append(time.perf_counter() - t0)
    todo = [i for i, (_, job) in enumerate(prepared) if job is not None]
    filming = media is not None and media.video
    traces: list[list] = [[] for _ in todo]
    t0 = time.perf_counter()
    stages = run_policy([prepared[i][1] for i in todo], policy, max_steps=max_steps,
                        on_step=(lambda k, d: traces[k].append(np.array(d.qpos, np.float64))) if filming else None)
    share = (time.perf_counter() - t0) / max(len(todo), 1)
    out = []
    for i, (fields, job) in enumerate(prepared):
        fields = dict(fields)
        if job is not None:
            fields["policy"] = stages[todo.index(i)]
            fields["times"] = {**fields["times"], "policy": share}
            if filming:
                fields["video"] = video_path(specs[i])
                fields["times"]["video"] = write_video(media.out, fields["video"], job.ts.renderer,
                                                       traces[todo.index(i)], job.observer,
                                                       fps=aloha.CONTROL_HZ / policy.stride)
        out.append(BCRecord(**fields, total_s=prep_s[i] + (share if job is not None else 0.0)))
    return out


def bc_episode(spec, context: TTContext, policy: BCPolicy, **kwargs) -> BCRecord:
    """One behaviour-cloning episode (``bc_episodes`` of one spec)."""
    return bc_episodes([spec], context, policy, **kwargs)[0]


# ------------------------------------------------------------------------------------------ obact eval
def run_eval(config: EvalConfig, policy_root: str | os.PathLike, context: TTContext | None = None, *,
             policy_suffix: str = "") -> int:
    """``obact eval --method bc --policy ROOT``: the grid of ``config`` through ``bc_episodes``, each cell's
    policy from ``policy_dir(ROOT, task, camera, policy_suffix)``; the robots, sensor noise, distractors and
    view cache as ``tt.run_eval``.  Returns the exit status."""
    from obact_jax.evaluate.grid import eval_main
    from obact_jax.executor import SerialExecutor

    if not isinstance(config, EvalConfig):
        raise ValueError(f"config must be an EvalConfig, got {type(config).__name__}")
    if config.methods != ("bc",):
        raise ValueError(f"methods: run_eval of bc runs only 'bc', got {config.methods}")
    if policy_root is None:
        raise ValueError("policy: --method bc needs --policy ROOT (ROOT/<task>_<camera>/ from obact train)")
    missing = [policy_dir(policy_root, t, c, policy_suffix) for t in config.tasks for c in config.cameras
               if not os.path.exists(os.path.join(policy_dir(policy_root, t, c, policy_suffix), POLICY_FILE))]
    if missing and not config.report:
        raise ValueError(f"policy: no trained policy at {missing} (train each with obact train --out there)")
    if context is not None and not isinstance(config.executor, SerialExecutor):
        raise ValueError("context: only with the serial executor (each worker process builds its own)")
    worker = functools.partial(BCWorker, config.absolute(), os.path.abspath(policy_root), context,
                               policy_suffix=policy_suffix)
    return eval_main(config, worker=worker)


class BCWorker:
    """The batch episode function of ``run_eval`` (``bc_episodes`` of one cell, ``BCRecord.to_json()`` each),
    built once in each process that runs episodes: the robots' contexts (``tt.robot_context``) and the
    cells' policies are made on first use and kept; ``close()`` releases the contexts made here."""

    def __init__(self, config: EvalConfig, policy_root: str | os.PathLike, context: TTContext | None = None, *,
                 policy_suffix: str = ""):
        self.config, self.policy_root, self.given = config, policy_root, context
        self.policy_suffix = policy_suffix
        self.policies: dict = {}
        self.robots: dict[int, TTContext] = {} if context is None else {0: context}
        self.cache = None if config.view_cache_dir is None else ViewCache(config.view_cache_dir)

    def robot_of(self, spec) -> TTContext:
        r = self.config.robot_of(spec.episode)
        if r not in self.robots:
            self.robots[r] = robot_context(self.config, r)
        return self.robots[r]

    def policy_of(self, cell) -> BCPolicy:
        k = (cell.task, cell.camera)
        if k not in self.policies:
            self.policies[k] = load_policy(policy_dir(self.policy_root, *k, self.policy_suffix))
        return self.policies[k]

    def __call__(self, specs) -> list[dict]:
        config = self.config
        recs = bc_episodes(specs, [self.robot_of(s) for s in specs], self.policy_of(specs[0].cell),
                           distractors=[config.distractors_in(s.episode) for s in specs],
                           pipeline_config=config.pipeline_config, roles_method=config.roles, view_cache=self.cache,
                           bc_yaw=config.bc_yaw, media=config.media)
        return [r.to_json() for r in recs]

    def close(self) -> None:
        for c in self.robots.values():
            if c is not self.given:
                c.close()
        self.robots = {} if self.given is None else {0: self.given}


__all__ = ["BCRecord", "BCWorker", "CAMERA_MODES", "bc_episode", "bc_episodes", "load_policy", "policy_dir", "run_eval",
           "scene_config"]
