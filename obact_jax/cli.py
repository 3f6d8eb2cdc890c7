"""The ``obact`` command: ``obact demo`` (the active-vision loop on an embedded scene), ``obact eval``
(the Table I grid, TT or BC), ``obact collect`` (BC demonstration datasets), ``obact train`` (a BC policy
from a dataset) and ``obact ablate`` (the paper's ablations, ``evaluate.ablate``).  The command line is parsed here, and only here: ``obact eval``'s options become one frozen
``evaluate.EvalConfig`` (``eval_config``), which is what the library sees; ``obact collect``'s an
``imitation.collect.CollectConfig``; ``obact train``'s go to ``imitation.bc_train.train_bc``."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

import obact_jax
from obact_jax.evaluate import paper as _paper
from obact_jax.evaluate.config import (
    BC_YAW_MODES, DISTRACTOR_MODES, OCCLUSION_NAMES, PHYSICS, ROLE_METHODS, SENSOR_NOISE, EvalConfig,
)
from obact_jax.executor import EXECUTORS

EVAL_METHODS = ("tt", "bc")  # one per run: the two grids share the view cache, not a process


def _csv(choices: Sequence[str], all_value: Sequence[str] | None = None):
    def parse(text: str) -> list[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        if all_value is not None and items == ["all"]:
            return list(all_value)
        bad = [t for t in items if t not in choices]
        if not items or bad:
            raise argparse.ArgumentTypeError(f"expected a comma list of {list(choices)}"
                                             + (" or 'all'" if all_value is not None else "") + f", got {text!r}")
        if len(set(items)) != len(items):
            raise argparse.ArgumentTypeError(f"duplicates in {text!r}")
        return items
    return parse


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard must be I/N with integers, got {text!r}") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard I/N needs 0 <= I < N, got {text!r}")
    return i, n


def add_executor_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``--executor serial|ray [--address ADDR] [--ray-workers N] [--ray-cpus-per-worker C]
    [--ray-gpus-per-worker G]`` (``obact_jax.executor``), shared by ``obact eval`` and ``obact collect``."""
    g = parser.add_argument_group("where the work runs")
    g.add_argument("--executor", choices=EXECUTORS, default="serial",
                   help="'serial' (default: this process) or 'ray': batches as tasks on Ray workers, this process "
                        "writing the one resumable output (pip install 'obact_jax[ray]')")
    g.add_argument("--address", default=None,
                   help="ray: the cluster to join ('auto', HOST:6379, ray://HOST:10001); default: a local Ray on "
                        "this machine for the run")
    g.add_argument("--ray-workers", type=int, default=None, metavar="N",
                   help="ray: worker processes (default: as many as the cluster's CPUs/GPUs hold)")
    g.add_argument("--ray-cpus-per-worker", type=float, default=1.0, metavar="C", help="ray: CPUs a worker declares")
    g.add_argument("--ray-gpus-per-worker", type=float, default=0.0, metavar="G", help="ray: GPUs a worker declares")
    return parser


def executor_of(args: argparse.Namespace):
    """The executor of parsed ``add_executor_arguments`` options; ValueError naming the option on a bad
    value, a Ray option without ``--executor ray``, or ``--executor ray`` without Ray installed."""
    from obact_jax.executor import RAY_HINT, RayExecutor, SerialExecutor

    if args.executor == "serial":
        given = [f for f, v, d in (("--address", args.address, None), ("--ray-workers", args.ray_workers, None),
                                   ("--ray-cpus-per-worker", args.ray_cpus_per_worker, 1.0),
                                   ("--ray-gpus-per-worker", args.ray_gpus_per_worker, 0.0)) if v != d]
        if given:
            raise ValueError(f"{', '.join(given)}: only with --executor ray")
        return SerialExecutor()
    import importlib.util
    if importlib.util.find_spec("ray") is None:
        raise ValueError(RAY_HINT)
    try:
        return RayExecutor(address=args.address, workers=args.ray_workers, cpus_per_worker=args.ray_cpus_per_worker,
                           gpus_per_worker=args.ray_gpus_per_worker)
    except ValueError as e:  # the dataclass names its field: name the option instead
        field = str(e).split(" ", 1)[0]
        flag = {"workers": "--ray-workers", "cpus_per_worker": "--ray-cpus-per-worker",
                "gpus_per_worker": "--ray-gpus-per-worker", "address": "--address"}.get(field, field)
        raise ValueError(f"{flag}: {e}") from None


def add_eval_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``obact eval`` options to ``parser`` (e.g. a subparser) and return it:
    --method tt  --camera static,av  --occlusion off,on  --tasks all|pick_mug,...  --episodes 100
    --seed 0  --out DIR  --batch-size 8  --unpaired  --no-progress  --no-paper  --perfect-calibration
    --reassign-actor  --roles location|match|reach  --sensor-noise d405|off  --robots 5  --distractors half|off|all
    --first-episode F  --shard I/N  --view-cache DIR|none  --physics mujoco|mjx  --report  --policy ROOT
    --bc-yaw paper|static  --video  --save-views, and those of ``add_executor_arguments``.
    ``eval_config`` turns the parsed options into an ``EvalConfig``."""
    parser.add_argument("--method", type=_csv(EVAL_METHODS), default=["tt"],
                        help="tt (trajectory transfer) or bc (behaviour cloning: needs --policy); one per run")
    parser.add_argument("--policy", default=None, metavar="ROOT",
                        help="bc: the folder of trained policies, ROOT/<task>_<camera>/ each an obact train --out")
    parser.add_argument("--bc-yaw", choices=BC_YAW_MODES, default="paper",
                        help="bc: object yaw of the scenes: 'paper' (default; static cells within 45 deg of the demo, "
                             "AV cells the full range) or 'static' (AV cells too within 45 deg: the static cells' "
                             "scenes, a paired comparison beside the paper's)")
    parser.add_argument("--camera", type=_csv(_paper.CAMERAS), default=list(_paper.CAMERAS),
                        help="comma list of static, av")
    parser.add_argument("--occlusion", type=_csv(tuple(OCCLUSION_NAMES)), default=list(OCCLUSION_NAMES),
                        help="comma list of off, on")
    parser.add_argument("--tasks", type=_csv(_paper.TASKS, _paper.TASKS), default=list(_paper.TASKS),
                        help=f"'all' or a comma list of {', '.join(_paper.TASKS)}")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per cell")
    parser.add_argument("--seed", type=int, default=0, help="grid seed; per-episode seeds derive from it")
    parser.add_argument("--out", default="results/eval", help="output folder (episodes.jsonl, table.md, ...)")
    parser.add_argument("--batch-size", type=int, default=8,
                        help="episodes of one cell whose physics runs as one batched rollout (they are all "
                             "prepared first, so an interrupted batch is rerun); 1: one episode at a time")
    parser.add_argument("--unpaired", action="store_true",
                        help="independent scenes per method/camera instead of shared (paired) ones")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--no-paper", action="store_true", help="leave the paper's numbers out of the table")
    parser.add_argument("--perfect-calibration", action="store_true",
                        help="no calibration error on any robot (default: each robot of --robots its own sampled error)")
    parser.add_argument("--reassign-actor", action="store_true",
                        help="let the observer execute when only it can reach the transferred trajectory "
                             "(not in the paper)")
    parser.add_argument("--roles", choices=ROLE_METHODS, default="location",
                        help="observer choice: 'location' (default; the arm nearer to where registration puts the "
                             "demo view, beyond the paper), 'match' (the paper's aggregated match score) or 'reach' "
                             "(location, then swap when only the observer reaches the transferred keyframes)")
    parser.add_argument("--sensor-noise", choices=SENSOR_NOISE, default="d405",
                        help="wrist-camera noise: 'd405' (default; stereo depth noise growing with distance squared, "
                             "holes at depth edges, colour noise; sim.sensor) or 'off' (exact renders)")
    parser.add_argument("--robots", type=int, default=5,
                        help="robot population K: episode i runs on robot i mod K, each with its own calibration "
                             "error and its own demo (default 5; 1: one robot for the whole grid)")
    parser.add_argument("--distractors", choices=DISTRACTOR_MODES, default="half",
                        help="distractors in the test scenes: 'half' (default; the odd episodes), 'off' or 'all'")
    parser.add_argument("--first-episode", type=int, default=0,
                        help="run episodes FIRST..EPISODES-1 of every cell only (seeds unchanged; for splitting a "
                             "grid between machines)")
    parser.add_argument("--view-cache", default="auto", metavar="DIR",
                        help="folder of the view cache: each scene's exploration, roles and test view, stored once "
                             "and reused by every grid over the same scenes (TT, BC, the ablations); 'none': compute every view; default 'auto': views/ beside --out, so grids written side by side "
                             "share it")
    parser.add_argument("--physics", choices=PHYSICS, default="mujoco",
                        help="TT's open-loop execution: 'mujoco' (default; C MuJoCo, faster on a CPU) or 'mjx' (the "
                             "scene's MJX variant, for large batches on a GPU; sim.tasks.rollout_mjx)")
    parser.add_argument("--report", action="store_true",
                        help="run nothing: write the table, chart and summary from the episodes already in --out")
    parser.add_argument("--video", action="store_true",
                        help="write an MP4 of each episode's execution from the observer's wrist camera into "
                             "OUT/videos/<cell>/<episode>.mp4 (linked from table.md; about 2 s an episode; needs "
                             "pip install -e '.[video]')")
    parser.add_argument("--save-views", action="store_true",
                        help="write the viewer data of every AV plan computed in this run into "
                             "OUT/viewer/<cell>/<episode>/ (obact view OUT serves it; about 1.5 MB an episode; a view "
                             "cache hit has no plan: use --view-cache none to recompute)")
    parser.add_argument("--shard", type=_shard, default=(0, 1), metavar="I/N",
                        help="run only episodes I, I+N, ... of the grid (parallel processes, one --out each; "
                             "concatenate their episodes.jsonl into one folder and write the merged table "
                             "with --report; for schedulers such as Slurm arrays; one machine or a Ray cluster: "
                             "--executor ray)")
    return add_executor_arguments(parser)


def eval_config(args: argparse.Namespace) -> EvalConfig:
    """The ``EvalConfig`` of parsed ``add_eval_arguments`` options (raises ValueError on a bad value, e.g.
    ``--episodes 0``)."""
    return EvalConfig(
        out=args.out, methods=tuple(args.method), cameras=tuple(args.camera),
        occlusions=tuple(OCCLUSION_NAMES[o] for o in args.occlusion), tasks=tuple(args.tasks),
        episodes=args.episodes, seed=args.seed, paired=not args.unpaired, batch_size=args.batch_size,
        first_episode=args.first_episode, shard=tuple(args.shard), progress=not args.no_progress,
        paper=not args.no_paper, report=args.report, perfect_calibration=args.perfect_calibration,
        reassign_actor=args.reassign_actor, roles=args.roles, sensor_noise=args.sensor_noise, robots=args.robots,
        distractors=args.distractors, view_cache=None if args.view_cache.lower() == "none" else args.view_cache,
        policy=args.policy, bc_yaw=args.bc_yaw, executor=executor_of(args), video=args.video,
        save_views=args.save_views, physics=args.physics)


def add_collect_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``obact collect`` options to ``parser`` and return it: --task --camera av|static --demos N
    --out DIR  --seed 0  --robots 5  --sensor-noise d405|off  --width 128 --height 96 --stride 5
    --perfect-calibration  --no-progress  --video, and those of ``add_executor_arguments``
    (``imitation.collect.CollectConfig``)."""
    parser.add_argument("--task", required=True, choices=_paper.TASKS, help="task name")
    parser.add_argument("--camera", required=True, choices=("av", "static"),
                        help="'av': the observer at a demonstration view around v*_demo per demo; 'static': one "
                             "fixed exploration pose, object yaw within 45 deg")
    parser.add_argument("--demos", type=int, required=True, help="demonstrations to record (successful ones)")
    parser.add_argument("--out", required=True, help="dataset folder (rerun with the same arguments to resume)")
    parser.add_argument("--seed", type=int, default=0, help="run seed: demo scenes and the robot population")
    parser.add_argument("--robots", type=int, default=5, help="robot population K: demo d on robot d mod K")
    parser.add_argument("--sensor-noise", choices=SENSOR_NOISE, default="d405", help="wrist-camera noise")
    parser.add_argument("--width", type=int, default=128, help="policy image width (default 128)")
    parser.add_argument("--height", type=int, default=96, help="policy image height (default 96)")
    parser.add_argument("--stride", type=int, default=5, help="control steps per policy step (default 5: 10 Hz)")
    parser.add_argument("--perfect-calibration", action="store_true", help="no calibration error on any robot")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--video", action="store_true",
                        help="also write DIR/videos/episode_XXXX.mp4 per demo: the observer's wrist camera at 320 x "
                             "240 (needs pip install -e '.[video]')")
    return add_executor_arguments(parser)


ABLATIONS = ("action-frame", "data-efficiency", "views", "time", "calibration")  # evaluate.ablate.ABLATIONS


def _ints(text: str) -> list[int]:
    try:
        out = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of integers, got {text!r}") from None
    if not out:
        raise argparse.ArgumentTypeError(f"expected a comma list of integers, got {text!r}")
    return out


def add_ablate_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``obact ablate NAME [--out DIR] [--variants a,b] [--list] [--episodes N] [--tasks ...] [--camera ...]
    [--occlusion ...] [--method tt,bc] [--seed S] [--robots K] [--batch-size B] [--policy ROOT] [--data ROOT]
    [--train-config small|default] [--train-steps N] [--train-seeds 0,1] [--view-cache DIR|none] [--report]
    [--no-progress]`` and the executor options (``evaluate.ablate.AblateOptions``)."""
    parser.add_argument("name", choices=ABLATIONS, metavar="NAME", help=f"one of {', '.join(ABLATIONS)}")
    parser.add_argument("--out", default=None, help="the ablation's folder (default results/ablate/NAME): one "
                                                    "subfolder a variant, ablation.json, table.md, figure.png")
    parser.add_argument("--variants", type=lambda t: [x.strip() for x in t.split(",") if x.strip()], default=None,
                        help="comma list of the variants to run (default all; --list names them); the report "
                             "covers every variant with stored episodes")
    parser.add_argument("--list", action="store_true", help="print the ablation's variants and exit")
    parser.add_argument("--episodes", type=int, default=None, help="episodes a cell (default: the ablation's)")
    parser.add_argument("--tasks", type=_csv(_paper.TASKS, _paper.TASKS), default=None,
                        help="'all' or a comma list of tasks (default: the ablation's, the paper's where it says)")
    parser.add_argument("--camera", type=_csv(_paper.CAMERAS), default=None, help="comma list of static, av")
    parser.add_argument("--occlusion", type=_csv(tuple(OCCLUSION_NAMES)), default=None, help="comma list of off, on")
    parser.add_argument("--method", type=_csv(EVAL_METHODS), default=None,
                        help="calibration, views: tt and/or bc (default tt, and bc too with --policy)")
    parser.add_argument("--seed", type=int, default=0, help="grid seed, shared by every variant (paired scenes)")
    parser.add_argument("--robots", type=int, default=5, help="robot population K (as obact eval)")
    parser.add_argument("--batch-size", type=int, default=8, help="episodes of one cell a batch (as obact eval)")
    parser.add_argument("--policy", default=None, metavar="ROOT",
                        help="BC policies: ROOT/<task>_<camera>/ (calibration, views), <task>_av and <task>_av_robot "
                             "(action-frame), <task>_<camera>_d<N>_s<seed> (data-efficiency)")
    parser.add_argument("--data", default=None, metavar="ROOT",
                        help="action-frame, data-efficiency: datasets ROOT/<task>_<camera>/ (obact collect) to train "
                             "the policies from, into --policy ROOT or OUT/policies (resumable)")
    parser.add_argument("--train-config", choices=("small", "default"), default="small", help="training preset")
    parser.add_argument("--train-steps", type=int, default=None, help="training steps (default: the preset's)")
    parser.add_argument("--train-seeds", type=_ints, default=[0, 1], help="data-efficiency: training seeds (>= 2)")
    parser.add_argument("--view-cache", default="auto", metavar="DIR",
                        help="the view cache of every variant (default 'auto': OUT/views; a Table I grid's views/ "
                             "to reuse its plans; 'none'); time: default none (fresh timings)")
    parser.add_argument("--report", action="store_true", help="run nothing: rebuild the report from stored episodes")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return add_executor_arguments(parser)


def ablate_options(args: argparse.Namespace):
    """The ``evaluate.ablate.AblateOptions`` of parsed ``add_ablate_arguments`` options (ValueError on a bad
    value)."""
    from obact_jax.evaluate.ablate import AblateOptions

    none = lambda v: None if v is None else tuple(v)  # noqa: E731
    return AblateOptions(
        name=args.name, out=args.out or os.path.join("results", "ablate", args.name), variants=none(args.variants),
        episodes=args.episodes, tasks=none(args.tasks), cameras=none(args.camera),
        occlusions=None if args.occlusion is None else tuple(OCCLUSION_NAMES[o] for o in args.occlusion),
        methods=none(args.method), seed=args.seed, robots=args.robots, batch_size=args.batch_size,
        progress=not args.no_progress, view_cache=None if args.view_cache.lower() == "none" else args.view_cache,
        policy=args.policy, data=args.data, train_config=args.train_config, train_steps=args.train_steps,
        train_seeds=tuple(args.train_seeds), report=args.report, executor=executor_of(args))


def run_ablate(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """``obact ablate``: a bad option is a usage error naming it; the run is ``evaluate.ablate.ablate``."""
    from obact_jax.evaluate import ablate as _ablate

    flags = {"episodes": "--episodes", "robots": "--robots", "batch_size": "--batch-size", "seed": "--seed",
             "variants": "--variants", "train_seeds": "--train-seeds", "train_steps": "--train-steps",
             "policy": "--policy", "data": "--data", "methods": "--method", "cameras": "--camera",
             "calibration_error": "--variants", "first_episode": "--episodes"}

    def usage(e: ValueError):
        field = str(e).split(" ", 1)[0].rstrip(":")
        parser.error(f"{flags.get(field, field)}: {e}")
    try:
        opts = ablate_options(args)
        variants = _ablate.variants_of(opts)
        _ablate.selected(opts, variants)
    except ValueError as e:
        usage(e)
    if args.list:
        for v in variants:
            print(f"{v.name:<22} {v.label}  ->  {v.config.out}")
        return 0
    _ablate.ablate(opts)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="obact",
        description="Observer-Actor active-vision imitation learning with sparse-view 3D Gaussian Splatting (JAX).",
    )
    p.add_argument("--version", action="version", version=f"obact_jax {obact_jax.__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    d = sub.add_parser("demo", help="run the active-vision loop on Pick Mug with an occluder, write PNGs and timings")
    d.add_argument("--out", default="obact_demo", help="output folder (default: ./obact_demo)")
    d.add_argument("--task", default="pick_mug", help="task name (default: pick_mug)")
    d.add_argument("--seed", type=int, default=0, help="scene and calibration seed (default: 0)")
    d.add_argument("--no-occluder", action="store_true", help="leave the occluders out")
    d.add_argument("--fast", action="store_true", help="a cheaper pipeline preset (fewer Gaussians and steps)")
    d.add_argument("--sensor-noise", choices=SENSOR_NOISE, default="d405",
                   help="wrist-camera noise: 'd405' (default; sim.sensor) or 'off' (exact renders)")
    d.add_argument("--video", action="store_true",
                   help="also write OUT/videos/demo.mp4: the observer's wrist camera through the robot's moves "
                        "(needs pip install -e '.[video]')")
    add_eval_arguments(sub.add_parser("eval", help="run the Table I evaluation grid (trajectory transfer or behaviour "
                                                   "cloning)"))
    add_collect_arguments(sub.add_parser("collect", help="record oracle demonstrations for behaviour cloning"))
    add_train_arguments(sub.add_parser("train", help="train an ACT policy on an obact collect dataset"))
    add_ablate_arguments(sub.add_parser("ablate", help="run one of the paper's ablations (Table II, Fig. 4, Fig. 5, "
                                                       "Table III) or the calibration sweep, resumable; --report "
                                                       "rebuilds its table and figure"))
    v = sub.add_parser("view", help="serve a browser viewer (viser) of a stored run: the Gaussians, the cameras, "
                                    "the robot")
    v.add_argument("run_dir", metavar="RUN_DIR",
                   help="a folder holding viewer data (views.json) at or below it: an obact demo --out, or an "
                        "obact eval --out run with --save-views")
    v.add_argument("--port", type=int, default=8080, help="port to serve on (default 8080)")
    v.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 for every interface)")
    return p


TRAIN_FLAGS = {"data": "--data", "out": "--out", "config_name": "--config", "frame": "--frame", "steps": "--steps",
               "batch_size": "--batch-size", "seed": "--seed", "val_fraction": "--val-fraction",
               "backbone_weights": "--backbone-weights", "demos": "--demos"}


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``obact train --data DIR --out CKPT [--config default|small] [--frame camera|robot] [--steps N]
    [--batch-size B] [--seed S] [--val-fraction F] [--backbone-weights NPZ] [--demos N] [--no-progress]``."""
    parser.add_argument("--data", required=True, help="dataset directory written by obact collect")
    parser.add_argument("--out", required=True,
                        help="checkpoint directory: best.npz, last.npz, train.json, curves.png (an interrupted "
                        "run leaves resume.npz there: rerun with the same arguments to continue it)")
    # The names are imitation.presets.PRESETS and imitation.frames.FRAMES (not imported here: parsing stays
    # free of JAX); tests/test_train_cli.py checks that they agree.
    parser.add_argument("--config", choices=("default", "small"), default="small",
                        help="'small' (default; small CNN, trains on a CPU in minutes) or 'default' (ACT's: "
                             "ResNet-18, hidden 512; for a GPU)")
    parser.add_argument("--frame", choices=("camera", "robot"), default="camera",
                        help="'camera' (default; eq. 6 camera-frame proprio/actions) or 'robot' (actor-base frame "
                             "plus the camera pose as input; the Table II ablation)")
    parser.add_argument("--steps", type=int, default=None, help="train steps (default: the config's)")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="batch size, split over every local device (default: the config's, 8)")
    parser.add_argument("--seed", type=int, default=0, help="train/validation split, initialisation, batch order")
    parser.add_argument("--val-fraction", type=float, default=0.1, help="share of episodes held out (default 0.1)")
    parser.add_argument("--backbone-weights", default=None,
                        help="torchvision ResNet-18 state dict as .npz, for --config default")
    parser.add_argument("--demos", type=int, default=None, metavar="N",
                        help="train on the dataset's first N demonstrations only (in recording order; the data "
                             "efficiency ablation; default all)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def run_train(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from obact_jax.evaluate.grid import code_version
    from obact_jax.imitation.bc_train import TrainInputError, train_bc

    try:
        rec = train_bc(args.data, args.out, config_name=args.config, frame=args.frame, steps=args.steps,
                       batch_size=args.batch_size, seed=args.seed, val_fraction=args.val_fraction,
                       progress=not args.no_progress, backbone_weights=args.backbone_weights, code=code_version(),
                       demos=args.demos)
    except TrainInputError as e:
        parser.error(f"{TRAIN_FLAGS.get(e.argument, e.argument)}: {e}")
    last = rec.history[-1]
    val = f", val L1 {last['val_l1_z0']:.4f} acting (z = 0)" if "val_l1_z0" in last else ""
    print(f"trained {rec.config_name} ({rec.frame} frame) for {rec.train_config['num_steps']} steps on "
          f"{len(rec.train_episodes)} episodes: train L1 {last['train_l1']:.4f}{val}; best step {rec.best_step}; "
          f"{rec.steps_per_s:.2f} steps/s on {len(rec.devices)} device(s)"
          f"{f', continued from step {rec.resumed_from}' if rec.resumed_from else ''}; wrote {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the user chose otherwise
    from obact_jax import compilation
    compilation.enable_cache()  # a second run reuses the first one's XLA programs (OBACT_JAX_CACHE=off: not)
    if args.command == "demo":
        from obact_jax.active.pipeline import PipelineConfig
        from obact_jax.demo import run_demo
        from obact_jax.sim.sensor import sensor_preset
        from obact_jax.sim.tasks import TASKS
        if args.task not in TASKS:
            parser.error(f"--task must be one of {sorted(TASKS)}, got {args.task!r}")
        run_demo(args.out, task_name=args.task, seed=args.seed, occluders=not args.no_occluder,
                 config=PipelineConfig.fast() if args.fast else PipelineConfig(),
                 sensor=sensor_preset(args.sensor_noise, seed=args.seed), video=args.video)
        return 0
    if args.command == "eval":
        try:
            config = eval_config(args)
        except ValueError as e:
            parser.error(str(e))
        if len(config.methods) > 1:
            parser.error("--method: one of tt, bc per run (run the other as its own grid; they share --view-cache)")
        if config.methods == ("bc",):
            if config.policy is None and not config.report:
                parser.error("--method bc needs --policy ROOT (ROOT/<task>_<camera>/, each an obact train --out)")
            from obact_jax.evaluate.bc import run_eval as run_bc
            try:
                return int(run_bc(config, config.policy))
            except ValueError as e:
                if str(e).startswith("policy"):
                    parser.error(str(e))
                raise
        from obact_jax.evaluate.tt import run_eval
        return int(run_eval(config))
    if args.command == "collect":
        from obact_jax.imitation import collect as _collect
        try:
            config = _collect.CollectConfig(
                out=args.out, task=args.task, camera=args.camera, demos=args.demos, seed=args.seed,
                robots=args.robots, sensor_noise=args.sensor_noise, width=args.width, height=args.height,
                stride=args.stride, perfect_calibration=args.perfect_calibration, progress=not args.no_progress,
                executor=executor_of(args), video=args.video)
        except ValueError as e:
            parser.error(str(e))
        try:
            info = _collect.collect(config)
        except _collect.DatasetMismatch as e:
            parser.error(str(e))
        print(_collect.summary(info, args.out))
        return 0
    if args.command == "train":
        return run_train(parser, args)
    if args.command == "ablate":
        return run_ablate(parser, args)
    if args.command == "view":
        from obact_jax.viewer.server import serve
        if not 0 < args.port < 65536:
            parser.error(f"--port must be in 1..65535, got {args.port}")
        try:
            serve(args.run_dir, host=args.host, port=args.port, stream=sys.stderr)
        except FileNotFoundError as e:
            parser.error(str(e))
        return 0
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
