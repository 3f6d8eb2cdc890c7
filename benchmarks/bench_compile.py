"""XLA compile time against run time for the loop's largest CPU programs, at LLVM optimisation level 2
(XLA's default) and 1, side by side in one process.

    .venv/bin/python benchmarks/bench_compile.py [--repeats 3]

Programs (shapes of the active-vision loop, ``PipelineConfig()``):
- ``ik``: the batched camera IK (``sim.ik._solve_rows``, 16 seeds x 60 Gauss-Newton steps) at 8 and 256
  targets (512 and 4096 rows), the feasibility checks of the exploration, candidates, registration and refinement;
- ``fit``: the sparse-view fit (``splat.fit._fit`` under ``PipelineConfig().fit``: its steps of forward + backward
  over 3 views of 112 x 84, 4000 Gaussians, its tiles) on a synthetic textured floor seen from three cameras
  (30 steps in the records up to ``2026-12-18/compile_fusion_emitters``).
Each program is lowered once and compiled at each level (``Lowered.compile(compiler_options=...)``), so the
compile times compare the same HLO; the run time is the median of ``--repeats`` calls after one warm call.
Writes ``results/compile.json`` (``--name``) with compile and run seconds per setting and the level-2 / level-1
ratios.  ``--variant NAME`` times one setting in this process (run each in a fresh process with
``OBACT_JAX_CACHE=off`` to compare settings without order effects); ``no_fusion_emitters`` is XLA's older
elemental emitters (``measured/2026-12-18/compile_fusion_emitters/``: the fit compiles in 0.64x the time but
runs 1.34x as long).
Measured idle on 2026-12-17 (``measured/2026-12-17/compile_levels_cpu.json``): level 1 compiled no faster (IK
2.9 vs 2.7 s, fit 8.4 vs 9.4 s) at the same run time, so obact_jax keeps XLA's level; the earlier 30-40 %
gains came from a loaded machine and from timing the default level's compile first in a process.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from harness import Bench, Timing  # noqa: E402

from obact_jax.active.pipeline import PipelineConfig  # noqa: E402
from obact_jax.geometry import SE3, Camera, look_at  # noqa: E402
from obact_jax.geometry.camera import batch_cameras  # noqa: E402
from obact_jax.sim import ik  # noqa: E402
from obact_jax.splat import Gaussians, render  # noqa: E402
from obact_jax.splat import fit as F  # noqa: E402

# compiler settings compared (Lowered.compile(compiler_options=...)); "level2" is XLA's default
LEVELS = {"level2": {"xla_backend_optimization_level": 2}, "level1": {"xla_backend_optimization_level": 1},
          "no_fusion_emitters": {"xla_cpu_use_fusion_emitters": False}}


def ik_program(n: int):
    """The lowered IK of n camera targets (``sim.ik._solve_rows``: n x 16 seeds padded to their row bucket) and
    its arguments."""
    cfg = PipelineConfig().candidate_ik
    rng = np.random.default_rng(0)
    rows = ik._row_bucket(n * cfg.n_seeds)
    xyz = np.c_[rng.uniform(0.15, 0.35, rows), rng.uniform(-0.1, 0.1, rows), rng.uniform(0.15, 0.3, rows)]
    T = SE3(jnp.asarray(np.c_[np.tile([1.0, 0.0, 0.0, 0.0], (rows, 1)), xyz], jnp.float32))
    seeds = jnp.asarray(rng.uniform(-1.0, 1.0, (rows, 6)), jnp.float32)
    knobs = jnp.asarray([cfg.n_iters, cfg.damping, cfg.max_step, cfg.rot_weight], jnp.float32)
    args = (seeds, T, SE3.identity(), knobs)
    return ik._solve_rows.lower(*args), args


def fit_program():
    """The lowered sparse-view fit of three synthetic 112 x 84 RGB-D views and its arguments."""
    cfg = PipelineConfig().fit
    rng = np.random.default_rng(0)
    n = 6000
    p = np.c_[rng.uniform(-0.12, 0.12, (n, 2)), np.zeros(n)].astype(np.float32)
    c = np.stack([0.5 + 0.4 * np.sin(p[:, 0] * 40), 0.5 + 0.4 * np.cos(p[:, 1] * 30), 0.3 * np.ones(n)], -1)
    scene = Gaussians.from_points(jnp.asarray(p), jnp.asarray(c, jnp.float32), scales=0.006, opacity=0.95)
    cam = Camera.d405(112, 84)
    eyes = [(0.3 * np.cos(a), 0.3 * np.sin(a), 0.3) for a in np.radians([0, 50, 100])]
    T = SE3(jnp.stack([look_at(jnp.array(e, jnp.float32), jnp.zeros(3)).wxyz_xyz for e in eyes]))
    out = render(scene, cam, T.inverse(), config=cfg.render)
    imgs, deps = out.rgb, out.depth
    masks = jnp.ones(deps.shape, bool)
    g0 = F.init_from_rgbd(jax.random.key(0), imgs, deps, T, cam, None, num_gaussians=cfg.num_gaussians,
                          init_opacity=cfg.init_opacity, scale_factor=cfg.scale_factor, surfels=cfg.surfels)
    args = (g0, imgs, deps, masks, T, batch_cameras(cam, 3))
    return F._fit.lower(*args, cfg), args


def measure(lowered, args, options: dict, repeats: int) -> tuple[float, Timing]:
    t0 = time.perf_counter()
    compiled = lowered.compile(compiler_options=options)
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    run = Timing(compile_s=compile_s, median_s=statistics.median(times), min_s=min(times), max_s=max(times),
                 repeats=repeats, times_s=times)
    return compile_s, run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variant", choices=tuple(LEVELS), default=None,
                    help="compile with this setting only (one fresh process a setting: no order effects or "
                         "in-process caches between settings); default: every setting, level2 and level1 compared")
    ap.add_argument("--name", default="compile")
    args = ap.parse_args()
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    bench = Bench(args.name, config={"repeats": args.repeats, "xla_flags": os.environ.get("XLA_FLAGS", ""),
                                     "variant": args.variant})
    variants = {args.variant: LEVELS[args.variant]} if args.variant else LEVELS
    # the process's one-time compiler set-up, paid before any timed compile
    jax.jit(lambda x: jnp.sin(x) * 2.0).lower(jnp.ones(3)).compile(
        compiler_options=next(iter(variants.values())))
    programs = {"ik8": lambda: ik_program(8), "ik256": lambda: ik_program(256), "fit": fit_program}
    summary = {}
    for name, make in programs.items():
        lowered, call_args = make()
        for level, options in variants.items():
            compile_s, run = measure(lowered, call_args, options, args.repeats)
            bench.add(f"{name}_{level}", run, program=name)
            summary[f"{name}_{level}"] = {"compile_s": compile_s, "run_median_s": run.median_s}
            print(f"{name:6s} {level}: compile {compile_s:6.2f} s, run {run.median_s:.4f} s", flush=True)
        if args.variant is None:
            summary[f"{name}_compile_ratio_level2_over_level1"] = (summary[f"{name}_level2"]["compile_s"]
                                                                   / summary[f"{name}_level1"]["compile_s"])
            bench.ratio(f"{name}_level2", f"{name}_level1", label="run time level2/level1", program=name)
    bench.finish(extra={"summary": summary})


if __name__ == "__main__":
    main()
