"""The ``obact`` command: ``obact demo`` (the active-vision loop on an embedded scene) and ``obact eval``
(the Table I grid)."""

from __future__ import annotations

import argparse
import os
import sys

import obact_jax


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
    d.add_argument("--sensor-noise", choices=("off", "d405"), default="off",
                   help="wrist-camera noise: 'off' (default; exact renders) or 'd405' (sim.sensor)")
    from obact_jax.evaluate.grid import add_eval_arguments
    add_eval_arguments(sub.add_parser("eval", help="run the Table I evaluation grid (trajectory transfer)"))
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the user chose otherwise
    if args.command == "demo":
        from obact_jax.active.pipeline import PipelineConfig
        from obact_jax.demo import run_demo
        from obact_jax.sim.sensor import sensor_preset
        from obact_jax.sim.tasks import TASKS
        if args.task not in TASKS:
            parser.error(f"--task must be one of {sorted(TASKS)}, got {args.task!r}")
        run_demo(args.out, task_name=args.task, seed=args.seed, occluders=not args.no_occluder,
                 config=PipelineConfig.fast() if args.fast else PipelineConfig(),
                 sensor=sensor_preset(args.sensor_noise, seed=args.seed))
        return 0
    if args.command == "eval":
        from obact_jax.evaluate.tt import run_eval
        return int(run_eval(args))
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
