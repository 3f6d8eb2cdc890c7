"""`obact demo` as a new user waits for it: cold (an empty XLA cache) and on a second run (the cache the
cold run filled), this checkout beside a baseline checkout, the runs interleaved so drift of a shared
machine falls on both alike.

    .venv/bin/python benchmarks/bench_demo.py [--baseline /path/to/other/checkout] [--repeats 2]

Each run is `python -c "from obact_jax.cli import main; main(['demo', ...])"` in a fresh process with
``PYTHONPATH`` at the checkout and ``OBACT_JAX_CACHE`` at a temporary directory of its own (a new one
for every cold run; one per checkout, filled by a first untimed run, for the second runs).  The wall
seconds include Python and JAX start-up, as a user's do.  Each row also keeps the demo's own
"compute (stages 2-7)" figure.  Writes ``results/demo.json`` (rows ``<checkout>_cold`` /
``<checkout>_second``) with the baseline / this ratios.  A baseline checkout: ``git worktree add
/tmp/base <commit>``.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from harness import Bench, Timing  # noqa: E402

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_demo(checkout: str, cache: str, out: str) -> tuple[float, float]:
    """(wall seconds, the demo's compute seconds) of one `obact demo` of ``checkout`` with the XLA cache
    ``cache``."""
    env = dict(os.environ, PYTHONPATH=checkout, OBACT_JAX_CACHE=cache, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", "from obact_jax.cli import main; main(['demo', '--out', %r])" % out],
                       cwd=checkout, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"obact demo failed in {checkout} (rc {p.returncode}):\n{p.stderr[-2000:]}")
    m = re.search(r"\*\*compute \(stages 2-7\)\*\* \| \*\*([\d.]+)\*\*", p.stdout + p.stderr)
    return wall, float(m.group(1)) if m else float("nan")


def _timing(values: list[float]) -> Timing:
    return Timing(compile_s=0.0, median_s=statistics.median(values), min_s=min(values), max_s=max(values),
                  repeats=len(values), times_s=list(values))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default=None, help="another checkout to run beside this one")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--name", default="demo")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    trees = {"this": HERE}
    if args.baseline is not None:
        if not os.path.isfile(os.path.join(args.baseline, "obact_jax", "cli.py")):
            ap.error(f"--baseline {args.baseline!r} is not an obact_jax checkout")
        trees = {"baseline": os.path.abspath(args.baseline), **trees}
    work = tempfile.mkdtemp(prefix="obact-bench-demo-")
    walls = {f"{t}_{k}": [] for t in trees for k in ("cold", "second")}
    computes = {k: [] for k in walls}
    try:
        out = os.path.join(work, "out")
        for r in range(args.repeats):
            for t, path in trees.items():
                cache = os.path.join(work, f"cold_{t}_{r}")
                w, c = run_demo(path, cache, out)
                walls[f"{t}_cold"].append(w), computes[f"{t}_cold"].append(c)
                shutil.rmtree(cache, ignore_errors=True)
                print(f"[{r}] {t} cold {w:.1f} s (compute {c:.1f} s)", flush=True)
        for t, path in trees.items():
            run_demo(path, os.path.join(work, f"warm_{t}"), out)  # fills the checkout's cache
        for r in range(args.repeats):
            for t, path in trees.items():
                w, c = run_demo(path, os.path.join(work, f"warm_{t}"), out)
                walls[f"{t}_second"].append(w), computes[f"{t}_second"].append(c)
                print(f"[{r}] {t} second run {w:.1f} s (compute {c:.1f} s)", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    commits = {}
    for t, path in trees.items():
        q = subprocess.run(["git", "-C", path, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        commits[t] = q.stdout.strip() or "unknown"
    bench = Bench(args.name, {"repeats": args.repeats, "trees": trees, "commits": commits})
    for k, v in walls.items():
        bench.add(k, _timing(v), compute_s=computes[k])
    if "baseline" in trees:
        for k in ("cold", "second"):
            bench.ratio(f"baseline_{k}", f"this_{k}", label=f"{k} run, baseline / this")
    bench.finish()


if __name__ == "__main__":
    main()
