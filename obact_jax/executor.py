"""Where the batches of a long run execute: in this process (``SerialExecutor``) or as tasks on a Ray
cluster (``RayExecutor``), behind one seam, ``executor.run(worker, batches, on_result)``.

The evaluation grid (``evaluate.grid.run_grid``: ``obact eval``), demonstration collection
(``imitation.collect``: ``obact collect``) and any later sweep of the same shape (the ablations: a list of
specs, a batch function, one resumable output) call it; the grid logic (order, resume, seeds, records) stays
with the caller, and only the caller writes its output (one writer; ``on_result`` runs in this process).

A *worker* is a zero-argument callable that builds the batch function in the process that runs it:
``fn = worker()``, then ``fn(items: list) -> list`` (one result per item, same order), optionally with
``fn.close()``.  It is built once per process (a Ray worker is a long-lived actor), so expensive set-up
(JAX compilation, demonstrations, scene handles) is paid once per worker, not per batch.  For Ray it must
pickle: a module-level function or class, or a ``functools.partial`` of one with picklable arguments (a
frozen config); its results must pickle too.

A worker process that dies mid-batch (a crash, the OOM killer, a lost node) returns nothing for that batch:
the batch is run again on a fresh worker, so every batch's results reach ``on_result`` exactly once.  An
exception raised by the batch function stops the run: the batches already running finish and are handed
over, then the exception propagates (as the serial executor's, whose earlier batches are handed over too).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import shutil
import tempfile
import warnings
from typing import Any, Callable, Protocol, Sequence

Worker = Callable[[], Callable[[list], Sequence[Any]]]
OnResult = Callable[[int, list], None]

# environment a Ray worker process needs as this one has it (a local Ray inherits it anyway; a cluster's
# workers get it through the runtime environment): headless rendering, the XLA cache, JAX's device flags
FORWARD_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "OBACT_JAX_CACHE", "XLA_FLAGS", "JAX_PLATFORMS")
RAY_HINT = "--executor ray needs Ray: pip install 'obact_jax[ray]' (or pip install 'ray>=2.9')"


class Executor(Protocol):
    def run(self, worker: Worker, batches: Sequence[list], on_result: OnResult) -> None:
        """Run ``worker()`` over every batch; ``on_result(i, results)`` (in this process) for batch i
        as it finishes.  Raises what the batch function raises."""


def close_worker(fn) -> None:
    """``fn.close()`` where a built batch function has one."""
    close = getattr(fn, "close", None)
    if callable(close):
        close()


def _checked(results, items: list) -> list:
    results = list(results)
    if len(results) != len(items):
        raise ValueError(f"the batch function returned {len(results)} results for {len(items)} items")
    return results


@dataclasses.dataclass(frozen=True)
class SerialExecutor:
    """Every batch in this process, in order, through one ``worker()`` (closed at the end)."""

    def run(self, worker: Worker, batches: Sequence[list], on_result: OnResult) -> None:
        if not batches:
            return
        fn = worker()
        try:
            for i, items in enumerate(batches):
                on_result(i, _checked(fn(list(items)), list(items)))
        finally:
            close_worker(fn)


class _Actor:
    """The Ray actor's body: builds the batch function once, then runs batches on it."""

    def __init__(self, worker: Worker, xla_cache: bool):
        if xla_cache:
            from obact_jax import compilation
            compilation.enable_cache()  # the worker's compiles are kept for its next run (OBACT_JAX_CACHE)
        self.fn = worker()

    def run(self, items: list) -> list:
        return _checked(self.fn(list(items)), list(items))


def import_ray():
    """The ``ray`` module; ModuleNotFoundError naming ``--executor ray`` and the extra when it is missing."""
    try:
        import ray
    except ModuleNotFoundError as e:
        raise ModuleNotFoundError(RAY_HINT) from e
    return ray


@dataclasses.dataclass(frozen=True)
class RayExecutor:
    """Batches as tasks on long-lived Ray actors, each with declared resources.

    address: None (start a local Ray on this machine for the run, stopped at the end) or a cluster's
    address ("auto", "host:6379", "ray://host:10001"; every node needs obact_jax installed).  When Ray is
    already initialised in this process (e.g. by a caller), it is used as it is and left running.
    workers: actors (None: as many as the cluster's CPUs, and GPUs when ``gpus_per_worker`` > 0, hold, at
    most one per batch); cpus_per_worker / gpus_per_worker: each actor's ``num_cpus`` / ``num_gpus`` (Ray's
    scheduling units: a GPU worker sees only its GPUs, but a worker's XLA and MuJoCo threads are not capped);
    max_attempts: tries of one batch whose workers keep dying before the run gives up (RuntimeError);
    xla_cache: each worker turns on the persistent XLA cache (``compilation.enable_cache``, its
    ``OBACT_JAX_CACHE``), as the ``obact`` command does in this process."""

    address: str | None = None
    workers: int | None = None
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0
    max_attempts: int = 3
    xla_cache: bool = True

    def __post_init__(self):
        if self.address is not None and (not isinstance(self.address, str) or not self.address):
            raise ValueError(f"address must be None or a non-empty string, got {self.address!r}")
        if self.workers is not None and (isinstance(self.workers, bool) or not isinstance(self.workers, int)
                                         or self.workers < 1):
            raise ValueError(f"workers must be None or an int >= 1, got {self.workers!r}")
        for name, lo in (("cpus_per_worker", 0.0), ("gpus_per_worker", 0.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= lo or v != v or v == float("inf"):
                raise ValueError(f"{name} must be a finite number >= {lo}, got {v!r}")
        if self.cpus_per_worker == 0 and self.gpus_per_worker == 0 and self.workers is None:
            raise ValueError("workers must be given when an actor declares neither CPUs nor GPUs")
        if isinstance(self.max_attempts, bool) or not isinstance(self.max_attempts, int) or self.max_attempts < 1:
            raise ValueError(f"max_attempts must be an int >= 1, got {self.max_attempts!r}")
        if not isinstance(self.xla_cache, bool):
            raise ValueError(f"xla_cache must be a bool, got {self.xla_cache!r}")

    def _num_workers(self, ray, batches: int) -> int:
        if self.workers is not None:
            return max(1, min(self.workers, batches))
        have = ray.cluster_resources()
        fits = []
        if self.cpus_per_worker > 0:
            fits.append(int(have.get("CPU", 0) // self.cpus_per_worker))
        if self.gpus_per_worker > 0:
            fits.append(int(have.get("GPU", 0) // self.gpus_per_worker))
        n = min(fits)
        if n < 1:
            raise ValueError(f"the Ray cluster ({have.get('CPU', 0)} CPUs, {have.get('GPU', 0)} GPUs) has no room for "
                             f"one worker of {self.cpus_per_worker} CPUs and {self.gpus_per_worker} GPUs")
        return min(n, batches)

    def run(self, worker: Worker, batches: Sequence[list], on_result: OnResult) -> None:
        if not batches:
            return
        ray = import_ray()
        from ray.exceptions import ObjectLostError, RayActorError, RayTaskError, WorkerCrashedError

        temp, actors = None, []
        if not ray.is_initialized():
            with warnings.catch_warnings():
                # JAX warns on any fork; Ray's fork is an exec of its own processes, which is safe
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
                if self.address is None:
                    # a local cluster for this run; its CPUs are the actors' (oversubscribing is the user's call)
                    want = math.ceil((self.workers or 1) * self.cpus_per_worker)
                    temp = tempfile.mkdtemp(prefix="obact-ray-")
                    ray.init(num_cpus=max(os.cpu_count() or 1, want), include_dashboard=False, _temp_dir=temp)
                else:
                    ray.init(address=self.address)
        try:
            env = {k: os.environ[k] for k in FORWARD_ENV if k in os.environ}
            actor_cls = ray.remote(_Actor).options(
                num_cpus=self.cpus_per_worker, num_gpus=self.gpus_per_worker, max_restarts=0,
                runtime_env={"env_vars": env} if env else None)

            def spawn():
                actors.append(actor_cls.remote(worker, self.xla_cache))
                return actors[-1]

            idle = [spawn() for _ in range(self._num_workers(ray, len(batches)))]
            queue = collections.deque(range(len(batches)))
            attempts = collections.Counter()
            running: dict = {}  # ObjectRef -> (actor, batch index)
            error: Exception | None = None
            while True:
                while queue and idle and error is None:
                    a, i = idle.pop(), queue.popleft()
                    attempts[i] += 1
                    running[a.run.remote(list(batches[i]))] = (a, i)
                if not running:
                    break
                (ref,), _ = ray.wait(list(running), num_returns=1)
                a, i = running.pop(ref)
                try:
                    results = ray.get(ref)
                except RayTaskError as e:  # the batch function raised: finish what runs, then raise it
                    error = error or e
                    idle.append(a)
                    continue
                except (RayActorError, WorkerCrashedError, ObjectLostError) as e:
                    if isinstance(e, RayActorError) and e.actor_init_failed:
                        error = error or e  # building the worker raised: every new actor would too
                        continue
                    # the worker process died: nothing of this batch came back; a fresh actor runs it again
                    ray.kill(a, no_restart=True)
                    if error is not None:  # stopping anyway
                        continue
                    if attempts[i] >= self.max_attempts:
                        error = error or RuntimeError(f"batch {i}: its worker died {attempts[i]} times "
                                                      f"(last: {type(e).__name__}: {str(e).splitlines()[0]})")
                        continue
                    warnings.warn(f"batch {i}: its worker died ({type(e).__name__}); running it again "
                                  f"(attempt {attempts[i] + 1} of {self.max_attempts})", RuntimeWarning,
                                  stacklevel=2)
                    queue.appendleft(i)
                    idle.append(spawn())
                    continue
                idle.append(a)
                try:  # after an error too: what finished while the run stops is kept (resumable outputs)
                    on_result(i, results)
                except Exception as e:  # e.g. a record the store refuses: stop, as the serial run does
                    error = error or e
            if error is not None:
                raise error
        finally:
            for a in actors:  # a Ray worker's batch function is not closed: its process ends here
                try:
                    ray.kill(a, no_restart=True)
                except Exception:  # already gone
                    pass
            if temp is not None:
                ray.shutdown()
                shutil.rmtree(temp, ignore_errors=True)


EXECUTORS = ("serial", "ray")

__all__ = ["EXECUTORS", "Executor", "FORWARD_ENV", "RAY_HINT", "RayExecutor", "SerialExecutor", "close_worker",
           "import_ray"]
