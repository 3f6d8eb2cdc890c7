"""Where the grid's batches run (obact_jax/executor.py): a local Ray cluster with two workers gives the
serial run's records, a worker killed mid-batch loses and duplicates nothing, an episode function's error
stops the run with the finished batches on disk, and the options and their errors.

One local Ray (two CPUs) is shared by the module; the batch functions here are this module's, pickled by
value for the workers (which cannot import a test module)."""

import functools
import os
import random
import sys
import tempfile
import time
import warnings

import pytest
import ray

from obact_jax.evaluate import EvalConfig
from obact_jax.evaluate.grid import expand_grid, run_grid
from obact_jax.evaluate.results import EpisodeStore, record_key
from obact_jax.executor import RayExecutor, SerialExecutor

CELLS = expand_grid(["tt"], ["static", "av"], [False], ["pick_mug", "open_drawer"])
EPISODES = 3  # 4 cells x 3 episodes, batches of 2: 8 batches
# what differs between two runs of the same episodes by design: clocks, and the commit a record was stamped with
# (it moves when HEAD moves between two runs of one test session)
CLOCKS = ("wall_s", "pid", "code")


class Boom(RuntimeError):
    pass


def fake_batch(specs, sleep_s=0.05):
    """A deterministic stand-in for a batch of episodes: each outcome depends only on its spec; the pid
    says which process ran it; the sleep lets the two workers interleave."""
    time.sleep(sleep_s)
    out = []
    for s in specs:
        r = random.Random(s.seed)
        out.append({"success": r.random() < 0.5, "pose_err_m": r.random() * 0.01, "pid": os.getpid()})
    return out


def dying_batch(marker, specs):
    """``fake_batch``, except that the worker process dies (no exception: gone) the first time it is handed
    episode 1 of the first cell, i.e. mid-grid, while the other worker is busy."""
    if any(s.episode == 1 and s.cell == CELLS[0] for s in specs) and not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(1)
    return fake_batch(specs)


def always_dying_batch(specs):
    if any(s.episode == 2 for s in specs):
        os._exit(1)
    return fake_batch(specs, 0.0)


def raising_batch(specs):
    if any(s.episode == 1 and s.cell == CELLS[1] for s in specs):
        raise Boom("an episode failed")
    return fake_batch(specs)


def _build(fn, args):
    return functools.partial(fn, *args)


def make(fn, *args):
    """A worker: a zero-argument callable that builds the batch function where it runs."""
    return functools.partial(_build, fn, args)


@pytest.fixture(scope="module")
def cluster():
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    temp = tempfile.mkdtemp(prefix="obact-ray-test-")
    with warnings.catch_warnings():  # JAX warns on any fork; Ray's is an exec of its own processes
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
        ray.init(num_cpus=2, include_dashboard=False, _temp_dir=temp, log_to_driver=False)
    yield
    ray.shutdown()
    ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def _keyed(records):
    return {record_key(r): {k: v for k, v in r.items() if k not in CLOCKS} for r in records}


def _serial(tmp_path):
    return run_grid(None, CELLS, EPISODES, 0, EpisodeStore(tmp_path / "serial.jsonl"), progress=False,
                    batch_episode_fn=fake_batch, batch_size=2)


RAY2 = RayExecutor(workers=2, xla_cache=False)


def test_two_ray_workers_give_the_serial_records(cluster, tmp_path):
    serial = _serial(tmp_path)
    store = EpisodeStore(tmp_path / "ray.jsonl")
    recs = run_grid(None, CELLS, EPISODES, 0, store, progress=False, worker=make(fake_batch), batch_size=2,
                    executor=RAY2)
    assert len(recs) == len(serial) == len(CELLS) * EPISODES
    assert _keyed(recs) == _keyed(serial)  # the same records, whatever order they were appended in
    assert len({r["pid"] for r in recs}) == 2 and os.getpid() not in {r["pid"] for r in recs}
    assert {r["machine"] for r in recs} == {serial[0]["machine"]}  # named by the worker (here the same host)
    # resuming through Ray runs nothing more
    again = run_grid(None, CELLS, EPISODES, 0, store, progress=False, worker=make(always_dying_batch),
                     batch_size=2, executor=RAY2)
    assert _keyed(again) == _keyed(serial) and len(store.records(unique=False)) == len(serial)
    # a plain episode function (a lambda, pickled for the workers) does too
    recs = run_grid(lambda s: fake_batch([s], 0.0)[0], CELLS, EPISODES, 0, tmp_path / "e.jsonl", progress=False,
                    executor=RAY2)
    assert _keyed(recs) == _keyed(serial)


def test_a_worker_killed_mid_batch_loses_and_duplicates_nothing(cluster, tmp_path):
    serial = _serial(tmp_path)
    marker = str(tmp_path / "died")
    store = EpisodeStore(tmp_path / "ray.jsonl")
    with pytest.warns(RuntimeWarning, match="worker died"):
        recs = run_grid(None, CELLS, EPISODES, 0, store, progress=False, worker=make(dying_batch, marker),
                        batch_size=2, executor=RAY2)
    assert os.path.exists(marker)  # a worker did die
    every = store.records(unique=False)
    assert len(every) == len(serial) and len({record_key(r) for r in every}) == len(serial)
    assert _keyed(recs) == _keyed(serial)
    # a batch whose workers keep dying ends the run; what the others finished is on disk
    store = EpisodeStore(tmp_path / "dead.jsonl")
    with pytest.warns(RuntimeWarning), pytest.raises(RuntimeError, match="died 2 times"):
        run_grid(None, CELLS, EPISODES, 0, store, progress=False, worker=make(always_dying_batch), batch_size=2,
                 executor=RayExecutor(workers=1, max_attempts=2, xla_cache=False))
    assert sorted(r["episode"] for r in store.records()) == [0] * 4 + [1] * 4  # one worker: in order


def test_an_episode_error_stops_the_run_with_the_finished_batches_stored(cluster, tmp_path):
    serial = _serial(tmp_path)
    store = EpisodeStore(tmp_path / "ray.jsonl")
    with pytest.raises(Boom, match="an episode failed"):  # the worker's exception, as the serial run raises it
        run_grid(None, CELLS, EPISODES, 0, store, progress=False, worker=make(raising_batch), batch_size=2,
                 executor=RAY2)
    done = store.records()
    assert done and len(done) < len(serial) and all(r["episode"] != 1 or r["task"] != CELLS[1].task for r in done)
    recs = run_grid(None, CELLS, EPISODES, 0, store, progress=False, worker=make(fake_batch), batch_size=2)  # resume
    assert _keyed(recs) == _keyed(serial) and len(store.records(unique=False)) == len(serial)


def test_serial_executor_builds_one_worker_and_closes_it():
    built, closed = [], []

    class W:
        def __init__(self):
            built.append(self)

        def __call__(self, items):
            return [x * 2 for x in items]

        def close(self):
            closed.append(self)

    got = {}
    SerialExecutor().run(W, [[1, 2], [3]], lambda i, r: got.__setitem__(i, r))
    assert got == {0: [2, 4], 1: [6]} and len(built) == 1 and closed == built
    SerialExecutor().run(W, [], lambda i, r: None)
    assert len(built) == 1  # nothing to run: nothing built
    with pytest.raises(ValueError, match="2 results for 1 items"):
        SerialExecutor().run(lambda: (lambda items: [0, 0]), [[1]], lambda i, r: None)


def test_ray_executor_and_its_options_validate():
    for kw, name in ((dict(workers=0), "workers"), (dict(cpus_per_worker=-1), "cpus_per_worker"),
                     (dict(gpus_per_worker=float("nan")), "gpus_per_worker"), (dict(max_attempts=0), "max_attempts"),
                     (dict(address=""), "address"), (dict(cpus_per_worker=0), "workers must be given")):
        with pytest.raises(ValueError, match=name):
            RayExecutor(**kw)
    with pytest.raises(ValueError, match="executor"):
        EvalConfig(executor="ray")
    from obact_jax.cli import build_parser, eval_config

    p = build_parser()
    a = p.parse_args(["eval", "--executor", "ray", "--address", "auto", "--ray-workers", "3",
                      "--ray-cpus-per-worker", "2", "--ray-gpus-per-worker", "0.5"])
    assert eval_config(a).executor == RayExecutor(address="auto", workers=3, cpus_per_worker=2.0,
                                                  gpus_per_worker=0.5)
    assert eval_config(a).run_settings() == eval_config(p.parse_args(["eval"])).run_settings()  # not a run setting
    assert eval_config(p.parse_args(["eval"])).executor == SerialExecutor()
    with pytest.raises(ValueError, match="--address: only with --executor ray"):
        eval_config(p.parse_args(["eval", "--address", "auto"]))
    with pytest.raises(ValueError, match="--ray-workers: workers must be"):
        eval_config(p.parse_args(["eval", "--executor", "ray", "--ray-workers", "0"]))


def test_executor_ray_without_ray_names_the_option(monkeypatch, capsys):
    import importlib.util

    from obact_jax.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    with pytest.raises(SystemExit):
        main(["eval", "--executor", "ray", "--no-progress"])
    assert "--executor ray needs Ray: pip install 'obact_jax[ray]'" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ the real commands
TT_ARGS = ["eval", "--method", "tt", "--camera", "static", "--occlusion", "off", "--tasks", "pick_mug",
           "--episodes", "2", "--perfect-calibration", "--robots", "1", "--sensor-noise", "off", "--view-cache",
           "none", "--no-progress", "--no-paper"]
TT_CLOCKS = ("times", "total_s", "wall_s", "code")


def _jsonl(path):
    import json
    with open(path) as f:
        return [json.loads(x) for x in f]


@pytest.mark.slow  # ~80 s cold, most of it the TT episode's compile in three processes; the seam is the fast
# tests' (run_grid through RayExecutor) and TTWorker is test_tt_eval's (the serial path runs it too)
def test_obact_eval_tt_through_ray_gives_the_serial_records(cluster, tmp_path, monkeypatch):
    from obact_jax.cli import main

    # the workers compile into the suite's XLA cache (conftest), as this process does
    monkeypatch.setenv("OBACT_JAX_CACHE", os.environ["OBACT_TEST_JAX_CACHE"])
    assert main([*TT_ARGS, "--out", str(tmp_path / "ray"), "--executor", "ray", "--ray-workers", "2"]) == 0
    assert main([*TT_ARGS, "--out", str(tmp_path / "serial")]) == 0
    strip = lambda r: {k: v for k, v in r.items() if k not in TT_CLOCKS}  # noqa: E731
    ray_recs = {record_key(r): strip(r) for r in _jsonl(tmp_path / "ray" / "episodes.jsonl")}
    serial = {record_key(r): strip(r) for r in _jsonl(tmp_path / "serial" / "episodes.jsonl")}
    assert len(ray_recs) == 2 and ray_recs == serial
    assert (tmp_path / "ray" / "run.json").read_text() == (tmp_path / "serial" / "run.json").read_text()


def test_obact_collect_through_ray_writes_the_serial_dataset(cluster, tmp_path, monkeypatch):
    import numpy as np

    from obact_jax.cli import main

    monkeypatch.setenv("OBACT_JAX_CACHE", os.environ["OBACT_TEST_JAX_CACHE"])
    args = ["collect", "--task", "pick_mug", "--camera", "static", "--demos", "2", "--width", "32", "--height", "24",
            "--stride", "25", "--robots", "2", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "ray"), "--executor", "ray", "--ray-workers", "1"]) == 0
    assert main([*args, "--out", str(tmp_path / "serial")]) == 0
    names = sorted(os.listdir(tmp_path / "serial"))
    assert sorted(os.listdir(tmp_path / "ray")) == names and "episode_0001.npz" in names
    import json
    for n in names:
        a, b = tmp_path / "ray" / n, tmp_path / "serial" / n
        if n.endswith(".npz"):
            with np.load(a) as x, np.load(b) as y:
                assert sorted(x.files) == sorted(y.files) and all(np.array_equal(x[k], y[k]) for k in x.files)
        else:
            strip = lambda d: {k: v for k, v in d.items() if k != "wall_s"}  # noqa: E731
            assert strip(json.loads(a.read_text())) == strip(json.loads(b.read_text())), n
