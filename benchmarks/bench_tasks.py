"""The five simulated ObAct tasks: scripted-oracle success and wall time per episode over N seeds, with and
without occluders; key-part visibility from the six exploration views (the static baseline's handicap)
and from the demonstration view; demo-view reachability; PNGs of every task from its demo view.

    .venv/bin/python benchmarks/bench_tasks.py [--seeds 100] [--vis-seeds 20] [--tasks pick_mug,...]

CPU MuJoCo (C) physics at 50 Hz control, IK in JAX.  Episode wall time includes randomise (role
assignment by IK), reset, dense IK of the oracle trajectory and the physics; the first episode of a
process (JAX compiles) is reported apart as compile_s.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from harness import RESULTS_DIR, Bench, Timing  # noqa: E402

from obact_jax.sim.tasks import TASKS, TaskConfig, get_task  # noqa: E402


def _timing(times: list[float], compile_s: float) -> Timing:
    return Timing(compile_s, float(np.median(times)), float(np.min(times)), float(np.max(times)), len(times),
                  [float(t) for t in times])


def oracle_rows(bench: Bench, name: str, seeds: int, occluders: bool, log) -> dict:
    task = get_task(name)
    cfg = TaskConfig(occluders=occluders)
    t0 = time.perf_counter()
    ts = task.build(cfg)
    ok, times, fails = [], [], []
    compile_s = 0.0
    for s in range(seeds):
        t = time.perf_counter()
        st = task.randomise(s, cfg)
        res, _ = task.execute(ts, st, task.oracle(ts, st))
        dt = time.perf_counter() - t
        if s == 0:
            compile_s = dt + (t - t0)
        else:
            times.append(dt)
        ok.append(res.success)
        if not res.success:
            fails.append(s)
    rate = float(np.mean(ok))
    variant = f"{name}/{'occ' if occluders else 'clean'}"
    bench.add(variant, _timing(times or [compile_s], compile_s), task=name, occluders=occluders, seeds=seeds,
              success=round(rate, 3))
    log(f"{variant}: success {sum(ok)}/{seeds}, median episode {1e3 * np.median(times or [0]):.0f} ms, "
        f"failed seeds {fails}")
    return {"task": name, "occluders": occluders, "success_rate": rate, "failed_seeds": fails,
            "median_episode_s": float(np.median(times or [compile_s]))}


def visibility_rows(name: str, seeds: int, log) -> dict:
    task = get_task(name)
    out = {}
    for occluders in (False, True):
        cfg = TaskConfig(occluders=occluders)
        ts = task.build(cfg)
        vis = []
        for s in range(seeds):
            st = task.randomise(s, cfg)
            d = task.reset(ts, st)
            vis.append(task.exploration_visibility(ts, d))
        vis = np.array(vis)
        out["occ" if occluders else "clean"] = {
            "mean_per_view": vis.mean(0).round(3).tolist(),
            "mean_views_below_30pct": float((vis < 0.3).sum(1).mean()),
            "best_view_mean": float(vis.max(1).mean()),
        }
    reach, dvis = {}, []
    for max_yaw in (45.0, 180.0):
        cfg = TaskConfig(max_yaw_deg=max_yaw)
        ts = task.build(cfg)
        r = []
        for s in range(seeds):
            st = task.randomise(s, cfg)
            q, ok, _, _ = task.observer_joints(st)
            r.append(ok)
            if ok and max_yaw == 45.0:
                d = task.reset(ts, st)
                task.place_arm(ts, d, st.observer, q)
                dvis.append(task.wrist_visibility(ts, d, st.observer))
        reach[str(int(max_yaw))] = float(np.mean(r))
    out["demo_reachable"] = reach
    out["demo_visibility_mean"] = float(np.mean(dvis)) if dvis else None
    log(f"{name}: exploration visibility clean {out['clean']['mean_per_view']} occ {out['occ']['mean_per_view']}; "
        f"views <30% clean {out['clean']['mean_views_below_30pct']:.1f} occ {out['occ']['mean_views_below_30pct']:.1f}; "
        f"demo view reachable {reach}, demo visibility {out['demo_visibility_mean']}")
    return out


def save_pngs(names, folder: str, log) -> None:
    import cv2

    os.makedirs(folder, exist_ok=True)
    for name in names:
        task = get_task(name)
        for occluders in (False, True):
            cfg = TaskConfig(occluders=occluders, max_yaw_deg=45.0)
            ts = task.build(cfg)
            st = task.randomise(0, cfg)
            q, ok, _, _ = task.observer_joints(st)
            d = task.reset(ts, st)
            task.place_arm(ts, d, st.observer, q)
            rgb = ts.renderer.render(d, f"{st.observer}/wrist", width=320, height=240, depth=False, seg=False).rgb
            path = os.path.join(folder, f"{name}_{'occ' if occluders else 'clean'}_demo_view.png")
            cv2.imwrite(path + ".tmp.png", rgb[..., ::-1])
            os.replace(path + ".tmp.png", path)
    log(f"PNGs of each task from its demonstration view: {folder}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--vis-seeds", type=int, default=20)
    ap.add_argument("--tasks", default=",".join(TASKS))
    args = ap.parse_args()
    names = [n for n in args.tasks.split(",") if n]
    bench = Bench("tasks", config={"seeds": args.seeds, "vis_seeds": args.vis_seeds, "tasks": names})
    lines: list[str] = []

    def log(msg):
        print(msg, flush=True)
        lines.append(msg)

    folder = os.path.join(RESULTS_DIR, "tasks_png")
    save_pngs(names, folder, log)
    oracle, vis = [], {}
    for name in names:
        for occ in (False, True):
            oracle.append(oracle_rows(bench, name, args.seeds, occ, log))
        bench.ratio(f"{name}/clean", f"{name}/occ", label=f"{name} clean/occ episode time")
        vis[name] = visibility_rows(name, args.vis_seeds, log)
    print()
    print("task | clean success | occ success | median episode s (clean/occ) | expl. views <30% (clean/occ) | "
          "demo reach (45/180 deg) | demo vis")
    for name in names:
        c = next(o for o in oracle if o["task"] == name and not o["occluders"])
        o = next(o for o in oracle if o["task"] == name and o["occluders"])
        v = vis[name]
        print(f"{name} | {c['success_rate']:.2f} | {o['success_rate']:.2f} | {c['median_episode_s']:.2f}/"
              f"{o['median_episode_s']:.2f} | {v['clean']['mean_views_below_30pct']:.1f}/"
              f"{v['occ']['mean_views_below_30pct']:.1f} | {v['demo_reachable']['45']:.2f}/"
              f"{v['demo_reachable']['180']:.2f} | {v['demo_visibility_mean']}")
    bench.finish({"oracle": oracle, "visibility": vis, "png_folder": folder, "log": lines})


if __name__ == "__main__":
    main()
