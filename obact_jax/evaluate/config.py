"""``EvalConfig``: everything one ``obact eval`` run is asked to do, built once (by ``cli.py`` from the
command line, or directly in Python) and passed down to ``tt.run_eval`` and ``grid.eval_main``."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from obact_jax.evaluate import paper as _paper
from obact_jax.executor import SerialExecutor

OCCLUSION_NAMES: dict[str, bool] = {"off": False, "on": True}
ROLE_METHODS = ("location", "match", "reach")  # as active.roles.TRAJECTORY_ROLE_METHODS (not imported: JAX)
PHYSICS = ("mujoco", "mjx")  # TT's open-loop execution, as sim.tasks.rollout.PHYSICS (not imported: MuJoCo)
SENSOR_NOISE = ("off", "d405")  # sim.sensor.sensor_preset names
DISTRACTOR_MODES = ("off", "half", "all")  # which episodes' scenes get the two distractors
# BC scenes' object yaw: "paper" (static cells within 45 deg of the demo, AV cells the full range, as the paper
# evaluates) or "static" (every cell within the static cells' range: AV and static BC on the same scenes)
BC_YAW_MODES = ("paper", "static")
# The evaluation protocol the episodes run under, named on every record and in run.json.  "fair-v1" (issue 21):
# occluders placed without the demonstration, the tool arm drawn at random among the feasible ones, a
# population of robots (calibration per episode), d405 sensor noise and distractors in half of the scenes.
# "fair-v2": the same, with the tool a gripper holds from the start (Hammer Nail, Insert Coin) self-filtered
# from the exploration's occupancy map (``robot.world.HeldTool``); under v1 the captured tool sat in its own
# gripper's pads as map voxels, so every candidate view of those tasks was "in collision".
PROTOCOL = "fair-v2"


def _names(name: str, value, choices) -> tuple:
    value = (value,) if isinstance(value, str) else tuple(value)
    bad = [v for v in value if v not in choices]
    if not value or bad or len(set(value)) != len(value):
        raise ValueError(f"{name} must be a non-empty tuple of distinct values of {tuple(choices)}, got {value!r}")
    return value


def _int(name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ValueError(f"{name} must be an int >= {lo}, got {value!r}")
    return value


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """One ``obact eval`` run.

    Which episodes: methods ("tt"; "bc" is refused by ``run_eval`` until it exists), cameras ("static",
    "av"), occlusions (bools), tasks (``paper.TASKS`` names): the grid's cells; episodes per cell; seed (the
    grid seed, per-episode seeds derive from it); paired (static and AV, TT and BC of one (task, occlusion,
    episode) share the scene); first_episode / shard (i, n): the part of the grid this process runs.
    How they run (``run_settings()``, stored in run.json): seed, paired, perfect_calibration (no calibration
    error; default one sampled error per run), reassign_actor (the observer may execute, not in the paper),
    roles ("location", the paper's "match", or "reach": location, then the actor must reach the transferred
    keyframes), sensor_noise ("d405", the default, or "off"), robots (K: the
    population; episode i is robot i mod K, each with its own calibration error and demo; 1: one robot),
    distractors ("half", the default: the odd episodes of every cell; "off"; "all"), pipeline_config (an
    ``active.pipeline.PipelineConfig`` for the AV cells; None: its defaults), bc_yaw (BC scenes' object yaw:
    "paper", the default, static cells within 45 deg of the demonstration and AV cells over the full range as
    the paper evaluates, so the two share position and occluders but not the yaw; "static": AV cells too
    within the static range, so both cells of an episode place the object alike: a paired comparison beside
    the paper's).
    Where: out (folder of episodes.jsonl, table.md, success.png, summary.json, run.json); batch_size
    (episodes of one cell whose physics runs as one rollout; 1: one at a time); progress (a tqdm bar);
    paper (the paper's numbers in the table); report (run nothing: write the outputs from ``out``'s store);
    view_cache (a folder: stages 1-3 of every scene, shared by the TT and BC grids and the ablations,
    ``evaluate.plan_cache``; "auto", the default: ``views`` beside ``out``, so grids written side by side
    share it; None: none; not a run setting, since a hit continues exactly as a miss would); policy (BC:
    the folder holding one ``obact train`` output per cell, ``<task>_<camera>/``; a run setting); physics
    (TT's open-loop execution: "mujoco", the default and faster on a CPU, or "mjx", the scene's MJX variant,
    ``sim.tasks.rollout_mjx``; a run setting); executor (where the batches run:
    ``obact_jax.executor.SerialExecutor()``, the default, this process, or a ``RayExecutor``; not a run
    setting: the records are the same).
    Media (``evaluate.media``, not run settings): video (an MP4 of each episode's execution from the
    observer's wrist camera, OUT/videos/<cell>/<episode>.mp4, linked from table.md), save_views (the viewer
    data of each AV plan this run computes, OUT/viewer/<cell>/<episode>/, for ``obact view OUT``; a view
    cache hit has no plan to save).
    """

    out: str = "results/eval"
    methods: tuple = ("tt",)
    cameras: tuple = _paper.CAMERAS
    occlusions: tuple = (False, True)
    tasks: tuple = _paper.TASKS
    episodes: int = 100
    seed: int = 0
    paired: bool = True
    batch_size: int = 8
    first_episode: int = 0
    shard: tuple = (0, 1)
    progress: bool = True
    paper: bool = True
    report: bool = False
    perfect_calibration: bool = False
    reassign_actor: bool = False
    roles: str = "location"
    sensor_noise: str = "d405"
    robots: int = 5
    distractors: str = "half"
    pipeline_config: Any = None  # active.pipeline.PipelineConfig | None
    view_cache: str | None = "auto"  # the view cache's folder (evaluate.plan_cache); "auto": views/ beside out
    policy: str | None = None  # BC: the folder of trained policies, <task>_<camera>/ each (evaluate.bc)
    bc_yaw: str = "paper"  # BC scenes' yaw range (BC_YAW_MODES)
    # the calibration sweep (``obact ablate calibration``): every robot's errors of exactly this size
    # (``sim.noise.CalibrationErrorSize``), directions still per robot; None: the sampled population
    calibration_error: Any = None
    physics: str = "mujoco"  # TT's open-loop execution: "mujoco" (C, mujoco.rollout) or "mjx" (sim.tasks.rollout_mjx)
    executor: Any = SerialExecutor()  # obact_jax.executor: SerialExecutor | RayExecutor
    # media beside the records (``evaluate.media``; not run settings: they change nothing an episode does):
    # an MP4 per episode of the execution from the observer's camera; the AV plans' viewer data
    video: bool = False
    save_views: bool = False

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen: normalise once here)
        if not isinstance(self.out, str) or not self.out:
            raise ValueError(f"out must be a non-empty path string, got {self.out!r}")
        set_("methods", _names("methods", self.methods, _paper.METHODS))
        set_("cameras", _names("cameras", self.cameras, _paper.CAMERAS))
        set_("tasks", _names("tasks", self.tasks, _paper.TASKS))
        occ = tuple(self.occlusions)
        if not occ or any(not isinstance(o, bool) for o in occ) or len(set(occ)) != len(occ):
            raise ValueError(f"occlusions must be a non-empty tuple of distinct bools, got {self.occlusions!r}")
        set_("occlusions", occ)
        _int("episodes", self.episodes, 1)
        _int("seed", self.seed, 0)
        _int("batch_size", self.batch_size, 1)
        _int("first_episode", self.first_episode, 0)
        if self.first_episode >= self.episodes:
            raise ValueError(f"first_episode must be < episodes={self.episodes}, got {self.first_episode}")
        shard = tuple(self.shard)
        if (len(shard) != 2 or any(isinstance(x, bool) or not isinstance(x, int) for x in shard)
                or not 0 <= shard[0] < shard[1]):
            raise ValueError(f"shard must be (i, n) with 0 <= i < n, got {self.shard!r}")
        set_("shard", shard)
        for k in ("paired", "progress", "paper", "report", "perfect_calibration", "reassign_actor", "video",
                  "save_views"):
            if not isinstance(getattr(self, k), bool):
                raise ValueError(f"{k} must be a bool, got {getattr(self, k)!r}")
        if self.roles not in ROLE_METHODS:
            raise ValueError(f"roles must be one of {ROLE_METHODS}, got {self.roles!r}")
        if self.sensor_noise not in SENSOR_NOISE:
            raise ValueError(f"sensor_noise must be one of {SENSOR_NOISE}, got {self.sensor_noise!r}")
        _int("robots", self.robots, 1)
        if self.view_cache is not None and (not isinstance(self.view_cache, str) or not self.view_cache):
            raise ValueError(f"view_cache must be None or a non-empty path string, got {self.view_cache!r}")
        if self.policy is not None and (not isinstance(self.policy, str) or not self.policy):
            raise ValueError(f"policy must be None or a non-empty path string, got {self.policy!r}")
        if self.distractors not in DISTRACTOR_MODES:
            raise ValueError(f"distractors must be one of {DISTRACTOR_MODES}, got {self.distractors!r}")
        if self.physics not in PHYSICS:
            raise ValueError(f"physics must be one of {PHYSICS}, got {self.physics!r}")
        if self.physics != "mujoco" and "bc" in self.methods:
            raise ValueError("physics: BC's closed loop runs on C MuJoCo only; 'mjx' is for TT's open-loop execution")
        if self.bc_yaw not in BC_YAW_MODES:
            raise ValueError(f"bc_yaw must be one of {BC_YAW_MODES}, got {self.bc_yaw!r}")
        if self.calibration_error is not None:
            from obact_jax.sim.noise import CalibrationErrorSize
            if not isinstance(self.calibration_error, CalibrationErrorSize):
                raise ValueError(f"calibration_error must be None or a sim.noise.CalibrationErrorSize, got "
                                 f"{self.calibration_error!r}")
            if self.perfect_calibration:
                raise ValueError("calibration_error: a calibration error size and perfect_calibration exclude "
                                 "each other")
        if not callable(getattr(self.executor, "run", None)):
            raise ValueError(f"executor must be an obact_jax.executor executor (SerialExecutor, RayExecutor), "
                             f"got {self.executor!r}")

    @property
    def media(self):
        """The ``evaluate.media.Media`` of ``video`` and ``save_views`` (None when both are off)."""
        if not (self.video or self.save_views):
            return None
        from obact_jax.evaluate.media import Media
        return Media(self.out, video=self.video, views=self.save_views)

    @property
    def view_cache_dir(self) -> str | None:
        """The view cache's folder: ``view_cache``, with "auto" resolved to ``views`` beside ``out``."""
        if self.view_cache == "auto":
            return os.path.join(os.path.dirname(os.path.normpath(self.out)), "views")
        return self.view_cache

    def absolute(self) -> "EvalConfig":
        """This config with its paths (out, the view cache, policy) absolute, for a worker process that may
        start in another directory (the same run settings)."""
        ab = lambda p: None if p is None else os.path.abspath(p)  # noqa: E731
        return dataclasses.replace(self, out=ab(self.out), view_cache=ab(self.view_cache_dir), policy=ab(self.policy))

    def robot_of(self, episode: int) -> int:
        """The robot (0..robots-1) of episode ``episode`` of every cell: episode mod robots (paired cells
        and both occlusions of one episode share the robot as they share the scene)."""
        return int(episode) % self.robots

    def distractors_in(self, episode: int) -> bool:
        """Whether episode ``episode``'s scene has distractors: never ("off"), always ("all"), or in the odd
        episodes ("half": exactly half of an even count, shared by the paired cells of one episode)."""
        return self.distractors == "all" or (self.distractors == "half" and int(episode) % 2 == 1)

    def run_settings(self, *, resolve: bool = True) -> dict:
        """What changes what an episode does (not which episodes run), as run.json stores it (JSON values;
        ``pipeline_config`` as its repr): a store's episodes are only resumed under the same values.
        resolve: store the pipeline configuration the episodes run with (``grid_pipeline_config``), so a
        changed default cannot resume into a store of the old one; False keeps None as "None" (the stores
        written before 2026-12-18, session 20, which did not say which default they ran with)."""
        pipeline = grid_pipeline_config(self.pipeline_config) if resolve else self.pipeline_config
        return {"protocol": PROTOCOL, "seed": self.seed, "paired": self.paired,
                "perfect_calibration": self.perfect_calibration, "reassign_actor": self.reassign_actor,
                "roles": self.roles, "sensor_noise": self.sensor_noise, "robots": self.robots,
                "distractors": self.distractors, "pipeline_config": repr(pipeline),
                "policy": None if self.policy is None else os.path.abspath(self.policy), "bc_yaw": self.bc_yaw,
                "calibration_error": (None if self.calibration_error is None
                                      else dataclasses.asdict(self.calibration_error)),
                "physics": self.physics}


def grid_pipeline_config(pipeline_config=None):
    """The ``active.pipeline.PipelineConfig`` a grid's AV plans run with: ``pipeline_config``, or for None the
    defaults without the held-out evaluation (``PipelineConfig.heldout``: the episode records do not keep
    its PSNR, and it cost 5.7 s of a 29 s fresh plan on this CPU, ``benchmarks/measured/2026-12-18/
    ablate_time_cpu``).  Its repr, and so every key, is the defaults' own."""
    if pipeline_config is not None:
        return pipeline_config
    from obact_jax.active.pipeline import PipelineConfig  # JAX: only when a run asks

    return PipelineConfig(heldout=False)


# run.json's keys with the value a run.json from before the key existed ran with: the keys the fair protocol
# added read as the protocol before it (one robot, no distractors; sensor noise was off by default then), so
# such a store is never resumed under it
RUN_SETTINGS: dict = {**EvalConfig().run_settings(resolve=False), "protocol": "pre-fair", "robots": 1,
                      "distractors": "off", "sensor_noise": "off", "policy": None}

__all__ = ["BC_YAW_MODES", "DISTRACTOR_MODES", "EvalConfig", "OCCLUSION_NAMES", "PHYSICS", "PROTOCOL", "RUN_SETTINGS",
           "grid_pipeline_config"]
