"""Shared benchmark harness: warm-up with compile time apart, block_until_ready, medians, ratios, JSON.

Usage from a benchmark script in this folder::

    from harness import Bench, time_fn

    bench = Bench("ransac", config={"n": 2000})
    r = time_fn(jitted_f, args, repeats=20)           # -> Timing(compile_s, median_s, ...)
    bench.add("jax_jit", r, n=2000)
    bench.add("numpy_loop", time_fn(np_f, args, jit=False), n=2000)
    bench.ratio("numpy_loop", "jax_jit", label="speed-up")  # baseline_median / candidate_median
    bench.finish()                                      # prints the table, writes results/ransac.json

Absolute times are only meaningful on a GPU; on the shared CPU report ratios, measured side by side in
one process.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from typing import Any, Callable

RESULTS_DIR = os.environ.get("OBACT_BENCH_DIR", os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))


def _block(x: Any) -> Any:
    try:
        import jax

        return jax.block_until_ready(x)
    except ImportError:  # pragma: no cover - numpy-only benchmarks
        return x


@dataclasses.dataclass
class Timing:
    compile_s: float  # first call (trace + compile + run), minus nothing: reported apart
    median_s: float
    min_s: float
    max_s: float
    repeats: int
    times_s: list[float]

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def time_fn(
    fn: Callable,
    args: tuple = (),
    kwargs: dict | None = None,
    *,
    repeats: int = 10,
    warmup: int = 1,
    min_time_s: float = 0.0,
    max_repeats: int = 1000,
) -> Timing:
    """Time ``fn(*args, **kwargs)``.

    The first call is timed on its own (for a jitted function: trace + compile + one run) and
    reported as ``compile_s``; ``warmup - 1`` further untimed calls follow; then ``repeats`` timed
    calls (more, up to ``max_repeats``, until ``min_time_s`` has elapsed), each ending in
    ``block_until_ready``.
    """
    kwargs = kwargs or {}
    t0 = time.perf_counter()
    _block(fn(*args, **kwargs))
    compile_s = time.perf_counter() - t0
    for _ in range(max(0, warmup - 1)):
        _block(fn(*args, **kwargs))
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeats or (time.perf_counter() - start < min_time_s and len(times) < max_repeats):
        t = time.perf_counter()
        _block(fn(*args, **kwargs))
        times.append(time.perf_counter() - t)
    return Timing(compile_s, statistics.median(times), min(times), max(times), len(times), times)


def machine_info() -> dict:
    info = {"python": sys.version.split()[0], "platform": platform.platform(), "cpu_count": os.cpu_count()}
    try:
        import jax

        info["jax"] = jax.__version__
        info["devices"] = [str(d) for d in jax.devices()]
        info["backend"] = jax.default_backend()
    except Exception as e:  # pragma: no cover
        info["jax_error"] = repr(e)
    return info


def provenance() -> dict:
    """What a record needs to be rerun: the command line, the commit of this tree and whether tracked files
    differed from it (``dirty``), the load average at the time (the shared CPU's timings depend on it)."""
    import shlex
    import subprocess

    here = os.path.dirname(os.path.abspath(__file__))

    def git(*a):
        try:
            return subprocess.run(["git", "-C", here, *a], capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    return {"command": shlex.join([os.path.basename(sys.executable), *sys.argv]), "cwd": os.getcwd(),
            "commit": git("rev-parse", "HEAD") or "unknown", "dirty": bool(git("status", "--porcelain", "-uno")),
            "load_avg": list(os.getloadavg())}


def write_json_atomic(path: str, payload: Any) -> None:
    """Write JSON atomically (temp file + rename: never a half-written file)."""
    from obact_jax._io import atomic_write_bytes

    atomic_write_bytes(path, json.dumps(payload, indent=2, default=float).encode("utf-8"))


class Bench:
    """Collects rows (name, timing, parameters) and ratios; prints a table; writes JSON."""

    def __init__(self, name: str, config: dict | None = None, out_dir: str | None = None):
        self.name = name
        self.config = dict(config or {})
        self.out_dir = out_dir or RESULTS_DIR
        self.rows: list[dict] = []
        self.ratios: list[dict] = []
        self.skipped: list[dict] = []
        self.provenance = provenance()  # at the start: the commit and command the rows were measured with

    def add(self, variant: str, timing: Timing, **params) -> dict:
        row = {"variant": variant, **params, **timing.as_dict()}
        row.pop("times_s", None)
        row["times_s"] = timing.times_s[:200]
        self.rows.append(row)
        return row

    def skip(self, variant: str, reason: str, **params) -> None:
        self.skipped.append({"variant": variant, "reason": reason, **params})

    def _find(self, variant: str, params: dict) -> dict | None:
        for r in self.rows:
            if r["variant"] == variant and all(r.get(k) == v for k, v in params.items()):
                return r
        return None

    def ratio(self, baseline: str, candidate: str, label: str = "speed-up", **params) -> float | None:
        """baseline median / candidate median for the rows matching ``params``."""
        b, c = self._find(baseline, params), self._find(candidate, params)
        if b is None or c is None:
            return None
        value = b["median_s"] / c["median_s"]
        self.ratios.append({"label": label, "baseline": baseline, "candidate": candidate, **params, "ratio": value})
        return value

    def table(self) -> str:
        keys = sorted({k for r in self.rows for k in r} - {"variant", "times_s", "min_s", "max_s", "repeats",
                                                             "median_s", "compile_s"})
        head = ["variant", *keys, "median_ms", "compile_s"]
        lines = [" | ".join(head)]
        for r in self.rows:
            lines.append(" | ".join([r["variant"], *[str(r.get(k, "")) for k in keys],
                                     f"{1e3 * r['median_s']:.3f}", f"{r['compile_s']:.2f}"]))
        for q in self.ratios:
            extra = ", ".join(f"{k}={v}" for k, v in q.items() if k not in ("label", "baseline", "candidate", "ratio"))
            lines.append(f"{q['label']}: {q['baseline']} / {q['candidate']} [{extra}] = {q['ratio']:.2f}x")
        for s in self.skipped:
            lines.append(f"skipped {s['variant']}: {s['reason']}")
        return "\n".join(lines)

    def write(self, extra: dict | None = None) -> str:
        """Write the JSON as it stands (a long benchmark calls this after each part, so a run cut short keeps
        what it finished); returns its path."""
        path = os.path.join(self.out_dir, f"{self.name}.json")
        write_json_atomic(path, {
            "benchmark": self.name, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "provenance": self.provenance, "machine": machine_info(), "config": self.config, "rows": self.rows,
            "ratios": self.ratios, "skipped": self.skipped, **(extra or {}),
        })
        return path

    def finish(self, extra: dict | None = None) -> str:
        path = self.write(extra)
        print(self.table())
        print(f"wrote {path}")
        return path

write_json = write_json_atomic
