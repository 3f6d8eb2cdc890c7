"""Open-loop trajectory execution, one episode at a time (``Task.execute``) against a batch in one threaded
``mujoco.rollout`` call (``sim.tasks.rollout.execute_many``), side by side on the same jobs.

    .venv/bin/python benchmarks/bench_execute.py [--batch 16] [--repeats 3] [--tasks pick_mug,hammer_nail]
        [--mjx] [--out-dir D] [--name execute]

Each job is a task's scripted-oracle trajectory on a seeded scene (with occluders), as the TT grid runs
transferred ones.  Every timing covers the same work: dense IK of the trajectory (``plan``, JAX, the same
in both) and the physics; the ``plan`` row alone shows how much of it is IK.  Fresh scenes each repeat;
the first call of a process (JAX compiles the IK) is excluded and reported as compile_s.  Also checks
that the batch ends in the same states as the one-by-one run.  ``--mjx`` adds the batch on MJX
(``execute_many_mjx``: the scenes' MJX variants; its compilation is timed apart as ``mjx_compile_s``) and
its agreement with C MuJoCo: successes, the object's final position, and how many episodes fell back to C.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from harness import Bench, Timing  # noqa: E402

from obact_jax.sim.tasks import TaskConfig, get_task  # noqa: E402
from obact_jax.sim.mjx_model import MjxConfig  # noqa: E402
from obact_jax.sim.tasks.rollout import ExecutionJob, execute_many, execute_many_mjx  # noqa: E402
from obact_jax.sim.tasks.rollout_mjx import mjx_variant  # noqa: E402


def _jobs(name: str, n: int, first_seed: int):
    task = get_task(name)
    cfg = TaskConfig(occluders=True)
    ts = task.build(cfg)
    out = []
    for s in range(first_seed, first_seed + n):
        st = task.randomise(s, cfg)
        out.append(ExecutionJob(task, ts, st, task.oracle(ts, st), task.reset(ts, st)))
    return out


def _timed(fn, repeats: int, make):
    times, last = [], None
    for r in range(repeats):
        jobs = make(r)
        t0 = time.perf_counter()
        last = fn(jobs)
        times.append(time.perf_counter() - t0)
    return times, last


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tasks", default="pick_mug,hammer_nail")
    ap.add_argument("--mjx", action="store_true", help="also the batch on MJX (compiles for minutes on a CPU)")
    ap.add_argument("--out-dir", default=None)
    ap.add_argument("--name", default="execute")
    args = ap.parse_args()
    if args.batch < 1 or args.repeats < 1:
        raise SystemExit("--batch and --repeats must be >= 1")
    ncpu = len(os.sched_getaffinity(0))
    bench = Bench(args.name, out_dir=args.out_dir, config={"batch": args.batch, "repeats": args.repeats,
                                                          "tasks": args.tasks, "cores": ncpu, "mjx": args.mjx,
                                                          "load_avg_at_start": os.getloadavg()})
    agree, mjx_agree = {}, {}
    for name in [t for t in args.tasks.split(",") if t]:
        t0 = time.perf_counter()
        warm = _jobs(name, 1, 10_000)[0]
        warm.task.execute(warm.ts, warm.state, warm.traj, data=warm.data)  # compiles the IK
        compile_s = time.perf_counter() - t0
        make = lambda r: _jobs(name, args.batch, 1000 * r)  # noqa: E731  the same scenes for every variant

        def one_by_one(jobs):
            return [j.task.execute(j.ts, j.state, j.traj, data=j.data) for j in jobs]

        def plan_only(jobs):
            return [j.task.plan_execution(j.ts, j.state, j.traj, j.data) for j in jobs]

        variants = {"one_by_one": one_by_one, "plan_only": plan_only,
                    "execute_many_1thread": lambda jobs: execute_many(jobs, nthread=0),
                    f"execute_many_{ncpu}threads": lambda jobs: execute_many(jobs, nthread=ncpu)}
        first = {}
        if args.mjx:
            variants["execute_many_mjx"] = lambda jobs: execute_many_mjx(jobs, nthread=ncpu)
            t0 = time.perf_counter()
            execute_many_mjx(make(0))  # compiles this scene's MJX runner for this batch
            first["execute_many_mjx"] = time.perf_counter() - t0
            # the runner compiles once per length bucket (rollout_mjx.STEP_BUCKET): every repeat's jobs once
            # untimed, so no compilation falls inside the timed calls (checked below by the cache size)
            for r in range(1, args.repeats):
                execute_many_mjx(make(r))
            runner = mjx_variant(warm.ts.scene, MjxConfig())[1]
            cache_before = runner._cache_size()
        finals, results = {}, {}
        for v, fn in variants.items():
            times, last = _timed(fn, args.repeats, make)
            med = float(np.median(times))
            extra = {}
            if v == "execute_many_mjx":
                extra = dict(mjx_cache_size=runner._cache_size(), mjx_compiled_while_timed=runner._cache_size() - cache_before)
            bench.add(f"{name}/{v}", Timing(first.get(v, compile_s), med, float(np.min(times)), float(np.max(times)),
                                            len(times), times), task=name, batch=args.batch,
                      episodes_per_s=round(args.batch / med, 2), **extra)
            if v == "execute_many_mjx":
                last = [(e.result, e.data, e.fallback) for e in last]
            if v != "plan_only":
                finals[v] = [copy.copy(x[1].qpos) for x in last]
                results[v] = last
        ref = finals["one_by_one"]
        agree[name] = {v: float(max(np.abs(a - b).max() for a, b in zip(q, ref))) for v, q in finals.items()}
        for v in variants:
            if v not in ("one_by_one", "plan_only"):
                bench.ratio(f"{name}/one_by_one", f"{name}/{v}", label=f"{name} batch speed-up")
        print(f"{name}: max |qpos - one_by_one| {agree[name]}", flush=True)
        if args.mjx:
            jobs = make(args.repeats - 1)  # the last repeat's scenes: object poses read on the C model
            task, ts = jobs[0].task, jobs[0].ts
            c, mx = results["one_by_one"], results["execute_many_mjx"]
            dpos = [float(np.linalg.norm(task.object_pose(ts, a[1])[:3, 3] - task.object_pose(ts, b[1])[:3, 3]))
                    for a, b in zip(c, mx)]
            mjx_agree[name] = {
                "success_agree": int(sum(a[0].success == b[0].success for a, b in zip(c, mx))), "episodes": len(c),
                "successes_mujoco": int(sum(a[0].success for a in c)), "successes_mjx": int(sum(b[0].success for b in mx)),
                "object_pos_diff_mm_max": 1e3 * max(dpos), "object_pos_diff_mm_median": 1e3 * float(np.median(dpos)),
                "fallbacks": [b[2] for b in mx if b[2] is not None]}
            print(f"{name}: MJX vs C {mjx_agree[name]}", flush=True)
    bench.finish({"max_final_qpos_difference": agree, "mjx_vs_mujoco": mjx_agree,
                  "load_avg_at_end": os.getloadavg()})


if __name__ == "__main__":
    main()
