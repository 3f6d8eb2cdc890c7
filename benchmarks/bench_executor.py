"""Episodes per second of one small real TT grid run three ways on this machine: serially (one `obact eval`),
as 2 processes split by hand (`--shard 0/2`, `--shard 1/2`, two `--out` folders) and on a local Ray with 2
workers (`--executor ray --ray-workers 2`), the variants one after the other.

    .venv/bin/python benchmarks/bench_executor.py [--episodes 12] [--tasks pick_mug] [--name executor]

The grid: static camera, occlusion off, ``--episodes`` per task, one robot (``--robots 1``, so each
process records one demo), ``--batch-size 1`` (each episode is appended as it finishes, which gives the
arrival times below; Ray's unit of work is then one episode), ``--view-cache none`` (no variant reuses
another's views), the other options the defaults (fair protocol, d405 noise).  Every process starts
fresh (Python, JAX, MuJoCo, the demo), all with one XLA cache filled by an untimed warm-up run first, so
"start-up" is what a second run of a grid pays, not a cold compile.

The benchmark polls the episodes.jsonl files and notes when each record lands.  Per variant:
``startup_s`` (command start to its first record: interpreter, Ray and worker start, demo, compile, the
first episode), ``total_s`` (command start to exit), ``overall_eps`` (episodes / total_s) and
``steady_eps`` (after each worker's first episode: (N - w) / (t_N - t_w), w the processes, t_k the
arrival of the k-th record).  The rows' ``median_s`` is the steady seconds per episode (1 / steady_eps),
``compile_s`` the start-up; the ratios are serial / candidate (steady and overall).  The records of the
three variants are checked to be the same episodes.  Writes ``results/<name>.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from harness import Bench, Timing  # noqa: E402

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLOCKS = ("times", "total_s", "wall_s")


def _lines(path: str) -> int:
    try:
        with open(path, "rb") as f:
            return f.read().count(b"\n")
    except FileNotFoundError:
        return 0


def run_variant(commands: list[list[str]], outs: list[str], n: int, env: dict) -> dict:
    """Start ``commands`` together, poll their episodes.jsonl under ``outs`` until they exit; returns the
    arrival times (s since start) of the records, the total wall and the processes' stderr tails."""
    t0 = time.perf_counter()
    procs = [subprocess.Popen(c, cwd=HERE, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for c in commands]
    arrivals, seen = [], 0
    while any(p.poll() is None for p in procs):
        count = sum(_lines(os.path.join(o, "episodes.jsonl")) for o in outs)
        now = time.perf_counter() - t0
        arrivals += [now] * (count - seen)
        seen = count
        time.sleep(0.1)
    total = time.perf_counter() - t0
    count = sum(_lines(os.path.join(o, "episodes.jsonl")) for o in outs)
    arrivals += [total] * (count - seen)
    errs = [p.communicate()[1] for p in procs]
    for p, e in zip(procs, errs):
        if p.returncode != 0:
            raise RuntimeError(f"{p.args} failed (rc {p.returncode}):\n{e[-3000:]}")
    if len(arrivals) != n:
        raise RuntimeError(f"expected {n} records, found {len(arrivals)}")
    return {"arrivals": arrivals, "total_s": total}


def _records(outs: list[str]) -> dict:
    recs = {}
    for o in outs:
        with open(os.path.join(o, "episodes.jsonl")) as f:
            for line in f:
                r = json.loads(line)
                recs[(r["task"], r["episode"])] = {k: v for k, v in r.items() if k not in CLOCKS}
    return recs


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=12, help="episodes per task")
    ap.add_argument("--tasks", default="pick_mug", help="comma list of tasks")
    ap.add_argument("--name", default="executor")
    args = ap.parse_args(argv)
    if args.episodes < 3:
        raise SystemExit("--episodes must be >= 3 (two workers' first episodes are start-up)")
    n = args.episodes * len(args.tasks.split(","))
    work = tempfile.mkdtemp(prefix="bench-executor-")
    env = dict(os.environ, PYTHONPATH=HERE, OBACT_JAX_CACHE=os.path.join(work, "xla"),
               MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    base = [sys.executable, "-m", "obact_jax.cli", "eval", "--method", "tt", "--camera", "static", "--occlusion", "off",
            "--tasks", args.tasks, "--robots", "1", "--batch-size", "1", "--view-cache", "none", "--no-progress",
            "--no-paper"]
    grid = [*base, "--episodes", str(args.episodes)]
    load = {"before": os.getloadavg()}
    try:
        # untimed: fill the XLA cache every variant then reads
        run_variant([[*base, "--episodes", "1", "--out", os.path.join(work, "warm")]], [os.path.join(work, "warm")],
                    len(args.tasks.split(",")), env)
        variants = {
            "serial": [[*grid, "--out", os.path.join(work, "serial")]],
            "shard_2proc": [[*grid, "--shard", f"{i}/2", "--out", os.path.join(work, f"shard{i}")] for i in range(2)],
            "ray_2workers": [[*grid, "--executor", "ray", "--ray-workers", "2", "--out", os.path.join(work, "ray")]],
        }
        outs = {"serial": [os.path.join(work, "serial")],
                "shard_2proc": [os.path.join(work, f"shard{i}") for i in range(2)],
                "ray_2workers": [os.path.join(work, "ray")]}
        procs = {"serial": 1, "shard_2proc": 2, "ray_2workers": 2}
        bench = Bench(args.name, config={"episodes": args.episodes, "tasks": args.tasks, "grid": grid[3:],
                                         "records": n, "xla_cache": "warm (one untimed run first)"})
        summary = {}
        for name, cmds in variants.items():
            r = run_variant(cmds, outs[name], n, env)
            a, w = r["arrivals"], procs[name]
            steady = (n - w) / (a[-1] - a[w - 1])
            gaps = [y - x for x, y in zip(a[w - 1:], a[w:])]
            summary[name] = {"startup_s": a[0], "total_s": r["total_s"], "overall_eps": n / r["total_s"],
                             "steady_eps": steady, "arrivals_s": a, "processes": w}
            bench.add(name, Timing(compile_s=a[0], median_s=1.0 / steady, min_s=min(gaps), max_s=max(gaps),
                                   repeats=n - w, times_s=gaps), processes=w, total_s=round(r["total_s"], 1))
            print(f"{name}: start-up {a[0]:.1f} s, total {r['total_s']:.1f} s, {n / r['total_s']:.3f} episodes/s "
                  f"overall, {steady:.3f} steady", flush=True)
        recs = {k: _records(v) for k, v in outs.items()}
        same = recs["serial"] == recs["shard_2proc"] == recs["ray_2workers"]
        for cand in ("shard_2proc", "ray_2workers"):
            bench.ratio("serial", cand, label="steady speed-up")
            bench.ratios.append({"label": "overall speed-up", "baseline": "serial", "candidate": cand,
                                 "ratio": summary["serial"]["total_s"] / summary[cand]["total_s"]})
        load["after"] = os.getloadavg()
        bench.finish(extra={"variants": summary, "same_records": same, "loadavg": load})
        if not same:
            raise SystemExit("the variants' records differ")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
