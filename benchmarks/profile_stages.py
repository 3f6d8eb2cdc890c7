"""Where a plan's time goes below its stages: ``plan_view``'s callees (the fit, ICP, candidate IK and scoring,
the registration, eq. 7, the held-out metrics, ...) wrapped in wall-clock timers that block on their results,
over occluded Pick Mug scenes after one warm-up scene (its compiles), on this CPU.

    python benchmarks/profile_stages.py --scenes 3 [--tile-size 8 --tile-capacity 512] [--out JSON]

Prints per scene and the medians over the steady scenes; ``--out`` writes them as JSON with the command and
commit.  The scenes and demonstrations are ``bench_pipeline.py``'s (``run_scene``: the demonstration recorded
in another scene of the task, sensor noise off).  A probe for choosing what to optimise, not a benchmark of
record: ``bench_pipeline.py`` and ``obact ablate time`` are those.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import bench_pipeline as B  # noqa: E402
from harness import provenance, write_json_atomic  # noqa: E402

from obact_jax.active import pipeline as P  # noqa: E402
from obact_jax.sim import motion  # noqa: E402
from obact_jax.sim.render import SceneRenderer  # noqa: E402
from obact_jax.sim.sensor import sensor_preset  # noqa: E402
from obact_jax.sim.tasks import get_task  # noqa: E402
from obact_jax.sim.tasks.base import TaskConfig  # noqa: E402

# plan_view's callees, as the pipeline module names them (score_candidates holds the candidate rendering and
# matching; bench_pipeline splits those two)
CALLEES = ("explore", "exploration_roles", "register_views", "fit_gaussians", "heldout_metrics", "filter_feasible",
           "gripper_mask", "score_candidates", "register_to_demo", "match_scores", "_render_view", "refine_views")


def timed(times: dict, name: str):
    """Replace ``pipeline.<name>`` by a version that adds its blocking wall time to ``times[name]``."""
    f = getattr(P, name)

    @functools.wraps(f)
    def g(*a, **k):
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(*a, **k))
        times[name].append(time.perf_counter() - t0)
        return out

    setattr(P, name, g)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=3, help="steady scenes after the warm-up one")
    ap.add_argument("--tile-size", type=int, default=None, help="RenderConfig.tile_size (default: the config's)")
    ap.add_argument("--tile-capacity", type=int, default=None,
                    help="RenderConfig.tile_capacity (default: the config's)")
    ap.add_argument("--out", default=None, help="write the rows and medians as JSON here")
    args = ap.parse_args()
    config = B.with_tiles(P.PipelineConfig(), args.tile_size, args.tile_capacity)
    times: dict = collections.defaultdict(list)
    for name in CALLEES:
        if hasattr(P, name):
            timed(times, name)
    task = get_task("pick_mug")
    ts = task.build(TaskConfig(occluders=True))
    renderer = SceneRenderer(ts.scene, sensor=sensor_preset("off", seed=0))
    demo_renderer = SceneRenderer(task.build(TaskConfig()).scene, sensor=sensor_preset("off", seed=0))
    checker = motion.CollisionChecker(ts.scene)
    rows = []
    for i, seed in enumerate(B.demo_reachable_seeds(task, ts.config, args.scenes + 1, 0, [])):
        times.clear()
        rec = B.run_scene(task, ts, seed, True, config, renderer, checker, demo_renderer)
        row = {"seed": seed, "warm_up": i == 0, **{k: sum(v) for k, v in times.items()},
               **{f"stage_{k}": v for k, v in rec["timings_s"].items()}, "compute": rec["compute_s"],
               "feasible": rec.get("feasible_candidates"), "psnr_aligned_db": rec.get("heldout_psnr_aligned_db"),
               "refined_error_cm": 100 * rec.get("refined_error_m", float("nan"))}
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
        rows.append(row)
    steady = [r for r in rows if not r["warm_up"]]
    # the timed and measured numbers (the seed and the warm-up flag are labels)
    keys = sorted({k for r in steady for k, v in r.items() if isinstance(v, (int, float))} - {"seed", "warm_up"})
    medians = {k: float(np.median([r.get(k, 0.0) for r in steady])) for k in keys}
    print(f"medians over {len(steady)} steady scenes:")
    for k, v in medians.items():
        print(f"  {k:28s} {v:8.3f}")
    if args.out:
        write_json_atomic(args.out, {"benchmark": "profile_stages", "provenance": provenance(), "config": repr(config),
                                     "rows": rows, "medians": medians})


if __name__ == "__main__":
    main()
