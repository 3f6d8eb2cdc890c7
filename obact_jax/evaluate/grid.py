"""The evaluation grid: cells (method x camera x occlusion x task), per-episode seeds, a resumable runner
with a progress bar, and ``eval_main``, the run of one ``EvalConfig`` (the ``obact eval`` command line
that builds it is ``cli.py``).

An *episode function* runs one rollout: ``episode_fn(spec: EpisodeSpec) -> Mapping`` returning at least
``{"success": bool}`` plus any per-episode diagnostics (pose errors, roles, stage times; numpy/JAX scalars
and arrays are converted to JSON).  A *batch episode function* does the same for a list of specs at once
(``batch_episode_fn(specs: list[EpisodeSpec]) -> list[Mapping]``, same order), for vectorised rollouts;
``run_grid`` hands it up to ``batch_size`` episodes of one cell (each shard runs the same episodes either way).
A *worker* builds the batch function where it runs, so that the batches can run on other processes: an
``obact_jax.executor`` (``SerialExecutor``, this process; ``RayExecutor``, Ray actors) runs them, while this
process alone writes the one resumable ``episodes.jsonl``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import platform
import subprocess
import time
import warnings
from typing import Callable, Iterable, Mapping, Sequence

from obact_jax.evaluate import paper as _paper
from obact_jax.evaluate.config import RUN_SETTINGS, EvalConfig
from obact_jax.evaluate.results import REQUIRED_FIELDS, EpisodeStore, atomic_write_bytes, record_key, to_jsonable
from obact_jax.executor import Executor, SerialExecutor, close_worker
from obact_jax.evaluate.stats import Z95, tally, wilson_interval

SEED_BITS = 31  # per-episode seeds fit in int32: valid for jax.random.key without x64 and for numpy


@dataclasses.dataclass(frozen=True, order=True)
class Cell:
    """One column-row intersection of Table I: ``method`` ("tt", "bc"), ``camera`` ("static", "av"),
    ``occlusion`` (bool), ``task`` (a name from ``paper.TASKS`` / ``obact_jax.sim.tasks.TASKS``)."""
    method: str
    camera: str
    occlusion: bool
    task: str

    def __post_init__(self):
        for f in ("method", "camera", "task"):
            v = getattr(self, f)
            if not isinstance(v, str) or not v or "|" in v:
                raise ValueError(f"{f} must be a non-empty string without '|', got {v!r}")
        if not isinstance(self.occlusion, bool):
            raise ValueError(f"occlusion must be a bool, got {self.occlusion!r}")


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """What an episode function is asked to run: episode ``episode`` (0-based) of ``cell``, with ``seed``
    (from ``episode_seed``) as the only source of randomness."""
    cell: Cell
    episode: int
    seed: int

    def key(self) -> tuple:
        c = self.cell
        return (c.method, c.camera, c.occlusion, c.task, self.episode)


def expand_grid(methods: Sequence[str], cameras: Sequence[str], occlusions: Sequence[bool],
                tasks: Sequence[str]) -> list[Cell]:
    """All cells of the product, in the order method, camera, task, occlusion (outer to inner).
    Raises ValueError on an empty or duplicated option list."""
    for name, opts in (("methods", methods), ("cameras", cameras), ("occlusions", occlusions), ("tasks", tasks)):
        if len(opts) == 0:
            raise ValueError(f"{name} must not be empty")
        if len(set(opts)) != len(opts):
            raise ValueError(f"{name} has duplicates: {list(opts)}")
    return [Cell(m, c, bool(o), t) for m in methods for c in cameras for t in tasks for o in occlusions]


def episode_seed(seed: int, cell: Cell, episode: int, paired: bool = True) -> int:
    """Deterministic per-episode seed in [0, 2**31).

    Formula: the first 8 bytes (little-endian) of
        SHA-256("obact-eval-v1|{seed}|{task}|{int(occlusion)}|{episode}")           (paired=True)
        SHA-256("obact-eval-v1|{seed}|{task}|{int(occlusion)}|{episode}|{method}|{camera}")  (paired=False)
    masked to the low 31 bits.  ``paired`` (the default) leaves method and camera out, so the static and
    AV arms (and TT and BC) of one (task, occlusion, episode) see the same randomised scene: a paired
    comparison, whose AV-minus-static difference has less variance than with independent scenes.
    Seeds are independent of the grid's size and order, so growing ``--episodes`` or adding a cell keeps
    every existing episode's seed.  Distinct (task, occlusion, episode) give distinct seeds barring a 2^-31
    hash collision (tests check a full 5 x 2 x 1000 grid).
    """
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    if isinstance(episode, bool) or int(episode) != episode or episode < 0:
        raise ValueError(f"episode must be a non-negative int, got {episode!r}")
    msg = f"obact-eval-v1|{int(seed)}|{cell.task}|{int(cell.occlusion)}|{int(episode)}"
    if not paired:
        msg += f"|{cell.method}|{cell.camera}"
    h = hashlib.sha256(msg.encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << SEED_BITS) - 1)


def episode_specs(cells: Sequence[Cell], episodes: int, seed: int, paired: bool = True) -> list[EpisodeSpec]:
    """Every (cell, episode) of the grid, cell-major in ``cells`` order."""
    if isinstance(episodes, bool) or int(episodes) != episodes or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    return [EpisodeSpec(c, e, episode_seed(seed, c, e, paired)) for c in cells for e in range(int(episodes))]


def _make_record(spec: EpisodeSpec, result: Mapping, wall_s: float) -> dict:
    if not isinstance(result, Mapping):
        raise ValueError(f"the episode function must return a mapping, got {type(result).__name__}")
    if "success" not in result:
        raise ValueError(f"the episode function's result lacks 'success' (keys: {sorted(result)})")
    c = spec.cell
    own = {"method": c.method, "camera": c.camera, "occlusion": c.occlusion, "task": c.task,
           "episode": spec.episode, "seed": spec.seed}
    for k, v in own.items():
        if k in result and result[k] != v:
            raise ValueError(f"the episode function returned {k}={result[k]!r} for an episode with {k}={v!r}")
    rec = dict(result)
    rec.update(own)
    s = rec["success"]
    if hasattr(s, "item"):
        s = s.item()
    if not isinstance(s, (bool, int)) or s not in (0, 1):
        raise ValueError(f"'success' must be a bool, got {rec['success']!r}")
    rec["success"] = bool(s)
    rec.setdefault("wall_s", float(wall_s))
    rec.setdefault("code", code_version())
    rec.setdefault("machine", machine())
    return rec


@functools.cache
def code_version() -> str:
    """Which code writes a record: ``git describe --always --dirty`` of the checkout obact_jax runs from
    (``-dirty``: with uncommitted changes), else ``obact_jax <version>`` (an installed copy).  A grid can
    run over several sessions and machines; each episode says which code ran it."""
    pkg = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        out = subprocess.run(["git", "-C", pkg, "describe", "--always", "--dirty", "--abbrev=7"],
                             capture_output=True, text=True, timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    import obact_jax
    return f"obact_jax {obact_jax.__version__}"


@functools.cache
def machine() -> str:
    """Where a record ran: the CPU model, the cores this process may use and JAX's default backend (with the
    device's name off the CPU), e.g. ``"AMD EPYC | 2 cores | jax cpu"``.  Floating-point results can differ
    across CPUs and backends, so a grid merged from several machines says which episode came from which."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    import jax
    backend = jax.default_backend()
    dev = "" if backend == "cpu" else f" ({jax.devices()[0].device_kind})"
    return f"{cpu} | {cores} cores | jax {backend}{dev}"


def run_grid(episode_fn: Callable[[EpisodeSpec], Mapping] | None, cells: Sequence[Cell], episodes: int,
             seed: int, store: EpisodeStore | str | os.PathLike, progress: bool = True, *,
             batch_episode_fn: Callable[[list[EpisodeSpec]], Sequence[Mapping]] | None = None,
             batch_size: int = 16, paired: bool = True, shard: tuple[int, int] = (0, 1),
             first_episode: int = 0, worker: Callable[[], Callable] | None = None,
             executor: Executor | None = None) -> list[dict]:
    """Run every (cell, episode) not yet in ``store``, appending each record as it finishes.

    ``shard=(i, n)``: run only the grid's episodes i, i+n, i+2n, ... (in run order), so n processes with their
    own stores share a grid; their episodes.jsonl files concatenated make one store (duplicates are dropped
    on read).  ``first_episode``: run episodes first_episode .. episodes-1 only (their seeds are unchanged), so
    separate machines can take separate episode ranges of one grid.

    What runs an episode, the first given of: ``worker``, a zero-argument callable building a batch episode
    function in the process that runs it (once per process: a Ray worker's set-up, e.g. compiling, is paid
    once; picklable for Ray, see ``obact_jax.executor``); ``batch_episode_fn``; ``episode_fn`` (one episode
    at a time).  A batch is at most ``batch_size`` episodes of one cell (one for ``episode_fn``), and the
    same shard runs the same episodes either way.  ``executor`` (``obact_jax.executor``; default
    ``SerialExecutor()``, this process) runs the batches; this process alone writes ``store``, each
    batch's records as the batch returns, an episode already stored never again.  Episodes whose
    key is in ``store.completed_keys()`` are skipped, so calling again after an interruption (an exception,
    Ctrl-C, a crash) resumes where it stopped; exceptions from the episode function propagate after the
    records already finished are safely on disk.  A record is the episode function's mapping plus
    method, camera, occlusion, task, episode, seed, ``code`` (``code_version()``), ``machine`` (``machine()``),
    both of the process that ran it, and ``wall_s`` (for a batch: its wall time / its size).
    Returns the store's records of this grid (every cell x episodes), in grid order.  Raises ValueError if
    the store already holds one of these episodes under a different seed (another grid seed or pairing).
    ``progress`` shows a tqdm bar over the whole grid (already-finished episodes counted as done; with
    several workers, the episodes done by all of them).
    """
    if episode_fn is None and batch_episode_fn is None and worker is None:
        raise ValueError("episode_fn, batch_episode_fn or worker must be given")
    if isinstance(batch_size, bool) or int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    executor = SerialExecutor() if executor is None else executor
    if not callable(getattr(executor, "run", None)):
        raise ValueError(f"executor must have a run(worker, batches, on_result) method, got {executor!r}")
    i_shard, n_shard = shard
    if not (isinstance(i_shard, int) and isinstance(n_shard, int) and 0 <= i_shard < n_shard):
        raise ValueError(f"shard must be (i, n) with 0 <= i < n, got {shard!r}")
    if not isinstance(store, EpisodeStore):
        store = EpisodeStore(store)
    if isinstance(first_episode, bool) or int(first_episode) != first_episode or not 0 <= first_episode < episodes:
        raise ValueError(f"first_episode must be an int in [0, episodes={episodes}), got {first_episode!r}")
    specs = [s for s in episode_specs(cells, episodes, seed, paired) if s.episode >= first_episode]
    if len({s.key() for s in specs}) != len(specs):
        raise ValueError("cells has duplicates")
    done = {record_key(r): r["seed"] for r in store.records()}
    clash = [s for s in specs if s.key() in done and done[s.key()] != s.seed]
    if clash:
        # Same cell and episode index but another seed: the store was written with a different --seed or
        # pairing, and resuming would silently mix two grids.
        raise ValueError(f"{store.path} holds {len(clash)} episode(s) of this grid with other seeds (e.g. "
                         f"{clash[0].key()}: stored {done[clash[0].key()]}, now {clash[0].seed}); it was written "
                         "with another seed or pairing: use another output folder")
    if worker is None:
        if batch_episode_fn is not None:
            worker = functools.partial(_const, batch_episode_fn)
        else:
            worker, batch_size = functools.partial(_one_by_one, episode_fn), 1
    # Episode-major (episode 0 of every cell, then episode 1, ...): a run stopped early, or one shard of
    # a time-limited parallel run, leaves the cells balanced.  Shards split this order, batched or not.
    run = sorted(specs, key=lambda s: s.episode)  # stable: cells keep the grid order
    todo = [s for s in run[i_shard::n_shard] if s.key() not in done]
    if batch_size > 1:
        # batches hold one cell: take batch_size rounds of the cells at a time and sort each such chunk by
        # cell, so the cells stay balanced to within one batch
        cell_index = {c: i for i, c in enumerate(dict.fromkeys(s.cell for s in specs))}
        chunk = int(batch_size) * len(cell_index)
        todo = [s for k in range(0, len(todo), chunk)
                for s in sorted(todo[k:k + chunk], key=lambda s: cell_index[s.cell])]
    batches = list(_batches(todo, int(batch_size)))

    from tqdm.auto import tqdm
    mine = len(run[i_shard::n_shard])
    bar = tqdm(total=mine, initial=mine - len(todo), disable=not progress, desc="obact eval",
               unit="ep", dynamic_ncols=True)
    written = set(done)

    def on_result(i: int, recs: list[dict]) -> None:
        # one writer: this process; a key already written (a rerun batch) is never written twice
        new = [r for r in recs if record_key(r) not in written]
        store.extend(new)
        written.update(record_key(r) for r in new)
        c = batches[i][0].cell
        bar.set_postfix_str(f"{c.method}/{c.camera}/{c.task}/{'occ' if c.occlusion else 'no occ'}", refresh=False)
        bar.update(len(new))

    try:
        executor.run(functools.partial(_RecordWorker, worker), batches, on_result)
    finally:
        bar.close()
    keys = {s.key(): i for i, s in enumerate(specs)}
    recs = [r for r in store.records() if record_key(r) in keys]
    recs.sort(key=lambda r: keys[record_key(r)])
    return recs


def _const(fn):
    return fn


def _one_by_one(episode_fn):
    return lambda specs: [episode_fn(s) for s in specs]


class _RecordWorker:
    """Runs where the episodes run (this process or a Ray worker): the batch function built from ``worker``,
    its results made into JSON records there (with that process's code and machine, and its wall time)."""

    def __init__(self, worker: Callable[[], Callable]):
        self.fn = worker()

    def __call__(self, batch: list[EpisodeSpec]) -> list[dict]:
        t0 = time.perf_counter()
        results = list(self.fn(list(batch)))
        if len(results) != len(batch):
            raise ValueError(f"batch_episode_fn returned {len(results)} results for {len(batch)} episodes")
        dt = (time.perf_counter() - t0) / len(batch)
        return [to_jsonable(_make_record(s, r, dt)) for s, r in zip(batch, results)]

    def close(self) -> None:
        close_worker(self.fn)


def _batches(specs: list[EpisodeSpec], size: int) -> Iterable[list[EpisodeSpec]]:
    """Consecutive runs of at most ``size`` specs that share a cell (vectorised rollouts want one task)."""
    batch: list[EpisodeSpec] = []
    for s in specs:
        if batch and (s.cell != batch[0].cell or len(batch) == size):
            yield batch
            batch = []
        batch.append(s)
    if batch:
        yield batch


# ---- obact eval -------------------------------------------------------------------------------------------

OUTPUT_FILES = {"episodes": "episodes.jsonl", "table": "table.md", "chart": "success.png",
                "summary": "summary.json"}
RUN_FILE = "run.json"


def check_run_settings(out: str, settings: Mapping, store: EpisodeStore) -> None:
    """Refuse to add episodes to ``out`` under settings other than those its episodes ran with
    (``out``/run.json, written on the first run); a store from before run.json existed is adopted."""
    path = os.path.join(out, RUN_FILE)
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        diff = [k for k in RUN_SETTINGS if old.get(k, RUN_SETTINGS[k]) != settings[k]]
        if diff:
            said = "; ".join(f"{k}: {old.get(k, RUN_SETTINGS[k])!r} there, {settings[k]!r} now" for k in diff)
            raise ValueError(f"--out {out} holds episodes run with other settings ({said}): use another --out, "
                             f"or the same settings to resume")
        return
    if len(store):
        # each record names its protocol: a store copied without its run.json (a shard's resume file) must
        # not slip episodes of another protocol into this grid
        other = sorted({str(r["protocol"]) for r in store.records(unique=False)
                        if "protocol" in r and r["protocol"] != settings["protocol"]})
        if other:
            raise ValueError(f"--out {out}: {store.path} holds episodes of protocol {', '.join(other)}, this run is "
                             f"{settings['protocol']!r}: use another --out")
        warnings.warn(f"{out} has episodes but no {RUN_FILE}: assuming they ran with the current settings",
                      RuntimeWarning, stacklevel=3)
    atomic_write_bytes(path, (json.dumps(dict(settings), indent=1) + "\n").encode())


def eval_main(config: EvalConfig, episode_fn: Callable[[EpisodeSpec], Mapping] | None = None, *,
              batch_episode_fn: Callable[[list[EpisodeSpec]], Sequence[Mapping]] | None = None,
              worker: Callable[[], Callable] | None = None) -> int:
    """Run the grid of ``config`` (an ``EvalConfig``) through ``worker`` / ``batch_episode_fn`` /
    ``episode_fn`` (see ``run_grid``) on ``config.executor``; returns the exit status (0).

    Writes into ``config.out``: episodes.jsonl (every episode, appended as it finishes; a rerun resumes),
    table.md (Table I shape, Wilson 95 % intervals, paper values), success.png (grouped bar chart) and
    summary.json (per-cell successes, episodes, rate, Wilson interval); the last three atomically; and
    run.json, ``config.run_settings()``: a rerun with other settings into the same folder raises instead
    of mixing episodes of two setups.  ``config.report``: run nothing, write the outputs from the store.
    """
    if not isinstance(config, EvalConfig):
        raise ValueError(f"config must be an EvalConfig, got {type(config).__name__}")
    cells = expand_grid(config.methods, config.cameras, config.occlusions, config.tasks)
    out = config.out
    os.makedirs(out, exist_ok=True)
    store = EpisodeStore(os.path.join(out, OUTPUT_FILES["episodes"]))
    if config.report:
        # tables from what the store holds (e.g. merged shards or episode ranges), nothing run
        order = {s.key(): (i, s.seed) for i, s in enumerate(episode_specs(cells, config.episodes, config.seed,
                                                                         config.paired))}
        recs = sorted((r for r in store.records() if order.get(record_key(r), (0, None))[1] == r["seed"]),
                      key=lambda r: order[record_key(r)][0])
        if not recs:
            raise ValueError(f"report: {store.path} holds no episode of this grid")
    else:
        check_run_settings(out, config.run_settings(), store)
        recs = run_grid(episode_fn, cells, config.episodes, config.seed, store, progress=config.progress,
                        batch_episode_fn=batch_episode_fn, batch_size=config.batch_size, paired=config.paired,
                        shard=config.shard, first_episode=config.first_episode, worker=worker,
                        executor=config.executor)
    text = write_outputs(out, recs, methods=list(config.methods), cameras=list(config.cameras),
                         tasks=list(config.tasks), paper=_paper.PAPER_TABLE_I if config.paper else None)
    print(text)
    print(f"wrote {', '.join(os.path.join(out, f) for f in OUTPUT_FILES.values())}")
    return 0


def write_outputs(out: str | os.PathLike, records: Sequence[Mapping], *, methods=None, cameras=None, tasks=None,
                  paper=_paper.PAPER_TABLE_I) -> str:
    """Write table.md, success.png and summary.json for ``records`` into folder ``out`` (each atomically);
    returns the table's Markdown."""
    from obact_jax.evaluate.plots import write_bar_chart
    from obact_jax.evaluate.tables import write_table

    out = os.fspath(out)
    text = write_table(os.path.join(out, OUTPUT_FILES["table"]), records, methods=methods, cameras=cameras,
                       tasks=tasks, paper=paper)
    write_bar_chart(os.path.join(out, OUTPUT_FILES["chart"]), records, methods=methods, cameras=cameras,
                    tasks=tasks, paper=paper)
    cells = []
    for (m, c, o, t), tl in sorted(tally(records).items()):
        lo, hi = wilson_interval(tl.successes, tl.episodes, Z95)
        cells.append({"method": m, "camera": c, "occlusion": o, "task": t, "successes": tl.successes,
                      "episodes": tl.episodes, "rate": tl.rate, "wilson95": [lo, hi]})
    atomic_write_bytes(os.path.join(out, OUTPUT_FILES["summary"]),
                       (json.dumps({"cells": cells}, indent=1) + "\n").encode())
    return text


__all__ = ["Cell", "EpisodeSpec", "OUTPUT_FILES", "REQUIRED_FIELDS", "RUN_FILE", "check_run_settings", "episode_seed",
           "episode_specs", "eval_main", "expand_grid", "machine", "run_grid", "write_outputs"]
