"""Resident memory a grid process pays per scene config: building each TaskScene of a task, then rendering a
wrist view at the three image sizes a TT / BC episode uses (policy 128 x 96, fit 112 x 84, capture 320 x 240)
through its ``robot.SceneTools`` renderer.  A Table I grid holds 20 configs (5 tasks x occluders x
distractors) for its whole run, so this times 20 is most of its RSS.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_scene_memory.py [--tasks pick_mug hammer_nail]

Writes ``results/scene_memory.json``: RSS (MB, from /proc/self/statm) before and after each config's build and
renders, and the medians of both increments.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("MUJOCO_GL", "egl")

from harness import RESULTS_DIR, provenance, write_json_atomic  # noqa: E402

SIZES = ((128, 96), (112, 84), (320, 240))


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def main() -> None:
    from obact_jax import robot
    from obact_jax.sim import aloha
    from obact_jax.sim.tasks import get_task
    from obact_jax.sim.tasks.base import TaskConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["pick_mug", "hammer_nail"])
    ap.add_argument("--out-dir", default=RESULTS_DIR)
    args = ap.parse_args()
    rows, keep = [], []
    start = rss_mb()
    for name in args.tasks:
        task = get_task(name)
        for occ in (False, True):
            for dis in (False, True):
                before = rss_mb()
                ts = task.build(TaskConfig(occluders=occ, distractors=dis))
                built = rss_mb()
                data = task.reset(ts, task.randomise(0, ts.config))
                tools = robot.SceneTools.open(ts)
                for w, h in SIZES:
                    tools.renderer.render(data, "left/wrist", intrinsics=aloha.wrist_camera(w, h))
                after = rss_mb()
                keep.append((ts, tools))  # a grid keeps them all
                rows.append({"task": name, "occluders": occ, "distractors": dis, "build_mb": built - before,
                             "renders_mb": after - built, "rss_mb": after})
                print(f"{name} occ={occ} dis={dis}: build +{built - before:.0f} MB, renders +{after - built:.0f} MB, "
                      f"RSS {after:.0f} MB", flush=True)
    # the first config also pays the process's one-time GL and MuJoCo set-up: medians from the others
    later = rows[1:] or rows
    summary = {"start_rss_mb": start, "median_build_mb": statistics.median(r["build_mb"] for r in later),
               "median_renders_mb": statistics.median(r["renders_mb"] for r in later), "configs": len(rows)}
    os.makedirs(args.out_dir, exist_ok=True)
    path = os.path.join(args.out_dir, "scene_memory.json")
    write_json_atomic(path, {"benchmark": "scene_memory", "provenance": provenance(), "sizes": SIZES, "rows": rows,
                             "summary": summary})
    print(summary, "\nwrote", path)


if __name__ == "__main__":
    main()
