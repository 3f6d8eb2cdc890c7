"""Where the XLA compile time of a run goes: every program JAX traces, lowers and compiles, by name, with the
persistent cache's hits apart, for an ``obact`` command or a pytest selection run in this process.

    .venv/bin/python benchmarks/profile_compiles.py [--name NAME] -- demo --out /tmp/demo
    .venv/bin/python benchmarks/profile_compiles.py --pytest [--name NAME] -- tests/test_splat_fit.py -q

JAX reports each compile's three phases to ``jax.monitoring`` duration listeners with the function's name
(``jaxpr_trace_duration``, ``jaxpr_to_mlir_module_duration``, ``backend_compile_duration``); the backend phase
of a program found in the persistent cache is its load from disk, counted as a hit.  The listener sums the
phases per name and, with ``--pytest``, per test (the test running when the compile happened: a module
fixture's compiles fall on the module's first test).  ``OBACT_JAX_CACHE`` / the suite's cache decide whether
the run is cold: for a cold profile point it at an empty directory.

Writes ``results/compiles.json`` (``--name``): the run's wall seconds, the totals per phase, every program
(calls, seconds per phase, cache hits, the project lines that asked for it) sorted by total seconds, the XLA
compile seconds per asking line over all programs, and with ``--pytest`` each test's compile
seconds beside its wall seconds.  Prints the 25 largest of each.
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import threading
import time
import traceback

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

from harness import RESULTS_DIR, provenance, write_json_atomic  # noqa: E402

PHASES = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
          "/jax/core/compile/backend_compile_duration": "compile_s"}
CACHE_HIT = "/jax/compilation_cache/cache_hits"


# the Lie-group and camera helpers are leaves that every module calls eagerly: a compile is charged to the
# line that called them, which is the one to change
LEAVES = ("/obact_jax/geometry/se3.py", "/obact_jax/geometry/camera.py")


def _caller() -> str:
    """``file:line`` of the innermost frame of this project (obact_jax, tests, examples) outside ``LEAVES`` on
    the stack: where an eager operation or a jitted call asked for the compile."""
    for fr in reversed(traceback.extract_stack()[:-3]):
        f = fr.filename.replace(os.sep, "/")
        if "/site-packages/" not in f and not f.endswith(LEAVES) and \
                any(k in f for k in ("/obact_jax/", "/tests/", "/examples/", "/kernels/")):
            return f"{f.rsplit('/', 2)[-2]}/{f.rsplit('/', 1)[-1]}:{fr.lineno}"
    return "?"


class CompileProfile:
    """Sums of the compile phases per program name (and per current ``label``), from jax.monitoring."""

    def __init__(self) -> None:
        self.programs: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.labels: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.label = "(outside)"
        self.callers: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self._hit = threading.local()  # per thread: the load and its duration come from one thread

    def install(self) -> None:
        import jax

        jax.monitoring.register_event_duration_secs_listener(self._on_duration)
        jax.monitoring.register_event_listener(self._on_event)

    def uninstall(self) -> None:
        from jax._src import monitoring  # the public module has no unregister (jax 0.10)

        monitoring.unregister_event_duration_listener(self._on_duration)
        monitoring.unregister_event_listener(self._on_event)

    def _on_event(self, event: str, **kw) -> None:
        if event == CACHE_HIT:
            self._hit.pending = True  # the next backend "compile" of this thread is the cache's load

    def _on_duration(self, event: str, duration: float, **kw) -> None:
        phase = PHASES.get(event)
        if phase is None:
            return
        name = str(kw.get("fun_name", "?"))
        if phase == "compile_s":
            if getattr(self._hit, "pending", False):
                phase, self._hit.pending = "cache_load_s", False
                self.programs[name]["hits"] += 1
            self.programs[name]["compiles"] += 1
            self.callers[name][_caller()] += duration
        self.programs[name][phase] += duration
        self.labels[self.label][phase] += duration

    def report(self, wall_s: float, label_walls: dict[str, float] | None = None) -> dict:
        def row(c: collections.Counter) -> dict:
            d = {k: round(float(c[k]), 3) for k in ("trace_s", "lower_s", "compile_s", "cache_load_s")}
            d["total_s"] = round(sum(d.values()), 3)
            return d

        progs = sorted(({"name": n, "compiles": int(c["compiles"]), "hits": int(c["hits"]), **row(c),
                         "callers_s": {k: round(v, 3) for k, v in self.callers[n].most_common(8)}}
                        for n, c in self.programs.items()), key=lambda r: -r["total_s"])
        totals = row(sum(self.programs.values(), collections.Counter()))
        by_caller = sum(self.callers.values(), collections.Counter())
        out = {"wall_s": round(wall_s, 2), "totals": totals, "programs": progs,
               "distinct_programs": len(progs),
               "by_caller_s": {k: round(v, 3) for k, v in by_caller.most_common(40)}, "compiles": sum(p["compiles"] for p in progs)}
        if label_walls is not None:
            out["tests"] = sorted(({"test": t, "wall_s": round(w, 2), **row(self.labels.get(t, collections.Counter()))}
                                   for t, w in label_walls.items()), key=lambda r: -r["wall_s"])
        return out


def _pytest_plugin(prof: CompileProfile):
    """A pytest plugin: names the running test in the profile and keeps each test's wall seconds (setup, call
    and teardown together) in its ``walls``."""
    import pytest

    class Labels:
        walls: dict[str, float] = {}

        @pytest.hookimpl(hookwrapper=True)
        def pytest_runtest_protocol(self, item, nextitem):
            prof.label = item.nodeid
            t0 = time.perf_counter()
            yield
            self.walls[item.nodeid] = time.perf_counter() - t0
            prof.label = "(outside)"

    return Labels()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pytest", action="store_true", help="run pytest on the arguments (in this process, one worker)")
    ap.add_argument("--name", default="compiles")
    ap.add_argument("args", nargs=argparse.REMAINDER, help="after --: the obact command's or pytest's arguments")
    args = ap.parse_args(argv)
    rest = args.args[1:] if args.args[:1] == ["--"] else args.args
    if not rest:
        ap.error("give the obact command (e.g. -- demo --out /tmp/demo) or, with --pytest, the tests")
    os.environ.setdefault("MUJOCO_GL", "egl")
    prof = CompileProfile()
    prof.install()
    t0 = time.perf_counter()
    if args.pytest:
        import pytest

        labels = _pytest_plugin(prof)
        rc = pytest.main(["-n", "0", "-p", "no:cacheprovider", *rest], plugins=[labels])  # in this process
        report = prof.report(time.perf_counter() - t0, labels.walls)
    else:
        from obact_jax.cli import main as obact

        rc = obact(rest) or 0
        report = prof.report(time.perf_counter() - t0)
    report.update(command=("pytest " if args.pytest else "obact ") + " ".join(rest), rc=int(rc),
                  provenance=provenance())
    os.makedirs(RESULTS_DIR, exist_ok=True)
    path = os.path.join(RESULTS_DIR, f"{args.name}.json")
    write_json_atomic(path, report)
    t = report["totals"]
    print(f"\nwall {report['wall_s']:.1f} s; {report['compiles']} compiles of {report['distinct_programs']} programs: "
          f"trace {t['trace_s']:.1f} s, lower {t['lower_s']:.1f} s, XLA {t['compile_s']:.1f} s, "
          f"cache loads {t['cache_load_s']:.1f} s")
    for p in report["programs"][:25]:
        print(f"  {p['total_s']:7.2f} s  x{p['compiles']:<3d} (hits {p['hits']})  trace {p['trace_s']:.2f}  "
              f"lower {p['lower_s']:.2f}  XLA {p['compile_s']:.2f}  {p['name']}")
    for k, v in list(report["by_caller_s"].items())[:15]:
        print(f"  {v:7.2f} s XLA compile asked for at {k}")
    for r in report.get("tests", [])[:25]:
        print(f"  {r['wall_s']:7.2f} s wall, {r['total_s']:6.2f} s compiling  {r['test']}")
    print(f"wrote {path}")
    return int(rc)


if __name__ == "__main__":
    sys.exit(main())
