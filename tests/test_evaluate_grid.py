"""The grid runner: seeds, resume after an interruption, batching, and the `obact eval` entry point."""

import argparse
import dataclasses
import json
import os
import random

import pytest

from obact_jax.cli import add_eval_arguments, eval_config
from obact_jax.evaluate import EvalConfig, paper
from obact_jax.evaluate.config import PROTOCOL
from obact_jax.evaluate.grid import (
    Cell, EpisodeSpec, code_version, episode_seed, episode_specs, eval_main, expand_grid, machine, run_grid,
)
from obact_jax.evaluate.results import EpisodeStore

CELLS = expand_grid(["tt"], ["static", "av"], [False, True], ["pick_mug", "retrieve_pack"])


def fake_episode(spec: EpisodeSpec) -> dict:
    """A deterministic stand-in rollout: the outcome depends only on the spec."""
    r = random.Random(spec.seed)
    p = 0.7 if spec.cell.camera == "av" else 0.3
    return {"success": r.random() < p, "pose_err_m": r.random() * 0.01, "roles": ["left", "right"]}


def _strip(records):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in records]


class Boom(RuntimeError):
    pass


def test_expand_grid_order_and_validation():
    assert len(CELLS) == 8
    assert CELLS[0] == Cell("tt", "static", False, "pick_mug")
    assert CELLS[1] == Cell("tt", "static", True, "pick_mug")
    assert CELLS[-1] == Cell("tt", "av", True, "retrieve_pack")
    with pytest.raises(ValueError, match="cameras"):
        expand_grid(["tt"], [], [False], ["pick_mug"])
    with pytest.raises(ValueError, match="tasks"):
        expand_grid(["tt"], ["av"], [False], ["pick_mug", "pick_mug"])
    with pytest.raises(ValueError, match="occlusion"):
        Cell("tt", "av", "on", "pick_mug")


def test_episode_seeds_deterministic_distinct_and_paired():
    cells = expand_grid(["tt", "bc"], ["static", "av"], [False, True], list(paper.TASKS))
    a = episode_specs(cells, 1000, seed=0)
    b = episode_specs(list(reversed(cells)), 1000, seed=0)
    seed_of = {s.key(): s.seed for s in a}
    assert all(seed_of[s.key()] == s.seed for s in b)  # independent of grid order
    # Paired: one seed per (task, occlusion, episode), shared by every method/camera; all of those distinct.
    scene = {}
    for s in a:
        scene.setdefault((s.cell.task, s.cell.occlusion, s.episode), set()).add(s.seed)
    assert all(len(v) == 1 for v in scene.values())
    assert len({next(iter(v)) for v in scene.values()}) == len(scene) == 5 * 2 * 1000
    assert all(0 <= s.seed < 2**31 for s in a)
    # Another grid seed changes every episode seed; unpaired seeds differ across method/camera too.
    c = episode_specs(cells, 50, seed=1)
    assert all(seed_of[s.key()] != s.seed for s in c)
    unp = episode_specs(cells, 50, seed=0, paired=False)
    assert len({s.seed for s in unp}) == len(unp)
    # Documented formula, recomputed independently.
    import hashlib
    h = hashlib.sha256(b"obact-eval-v1|7|pick_mug|1|3").digest()
    assert episode_seed(7, Cell("tt", "av", True, "pick_mug"), 3) == int.from_bytes(h[:8], "little") % 2**31
    with pytest.raises(ValueError):
        episode_seed(-1, CELLS[0], 0)


def test_resume_after_interruption_matches_uninterrupted_run(tmp_path):
    full = run_grid(fake_episode, CELLS, 5, 3, EpisodeStore(tmp_path / "full.jsonl"), progress=False)
    assert len(full) == 40
    # every record names the code that ran it (a grid may span sessions): here this checkout's commit
    assert {r["code"] for r in full} == {code_version()} and code_version()
    assert {r["machine"] for r in full} == {machine()} and "| jax " in machine()

    calls = []

    def flaky(spec, k=[13]):
        if len(calls) == k[0]:
            raise Boom("simulated crash")
        calls.append(spec.key())
        return fake_episode(spec)

    store = EpisodeStore(tmp_path / "resumed.jsonl")
    with pytest.raises(Boom):
        run_grid(flaky, CELLS, 5, 3, store, progress=False)
    assert len(store.records()) == 13  # every finished episode is on disk
    # episode-major: episode 0 of all 8 cells ran before any cell's episode 1
    assert sorted(r["episode"] for r in store.records()) == [0] * 8 + [1] * 5

    resumed_calls = []

    def counting(spec):
        resumed_calls.append(spec.key())
        return fake_episode(spec)

    out = run_grid(counting, CELLS, 5, 3, store, progress=False)
    assert len(resumed_calls) == 27 and not set(resumed_calls) & set(calls)  # only the missing ones ran
    assert _strip(out) == _strip(full)
    # Running again does nothing.
    resumed_calls.clear()
    assert _strip(run_grid(counting, CELLS, 5, 3, store, progress=False)) == _strip(full)
    assert resumed_calls == []
    # Growing --episodes keeps the old seeds and runs only the new episodes.
    more = run_grid(counting, CELLS, 6, 3, store, progress=False)
    assert len(resumed_calls) == 8 and len(more) == 48
    assert _strip([r for r in more if r["episode"] < 5]) == _strip(full)


def test_batched_matches_single_and_respects_cells(tmp_path):
    single = run_grid(fake_episode, CELLS, 5, 0, EpisodeStore(tmp_path / "a.jsonl"), progress=False)
    batches = []

    def batch_fn(specs):
        batches.append(specs)
        return [fake_episode(s) for s in specs]

    batched = run_grid(None, CELLS, 5, 0, EpisodeStore(tmp_path / "b.jsonl"), progress=False,
                       batch_episode_fn=batch_fn, batch_size=2)
    assert _strip(batched) == _strip(single)
    assert all(len({s.cell for s in b}) == 1 and len(b) <= 2 for b in batches)
    assert len(batches) == 8 * 3  # 5 episodes a cell -> 2 + 2 + 1


def test_batched_shards_run_the_same_episodes_as_one_by_one_shards(tmp_path):
    # so shards of one grid may mix the two modes (e.g. a resumed store) without overlaps or gaps
    for i in range(3):
        one = run_grid(fake_episode, CELLS, 5, 2, EpisodeStore(tmp_path / f"o{i}.jsonl"), progress=False,
                       shard=(i, 3))
        many = run_grid(None, CELLS, 5, 2, EpisodeStore(tmp_path / f"b{i}.jsonl"), progress=False, shard=(i, 3),
                        batch_episode_fn=lambda specs: [fake_episode(s) for s in specs], batch_size=2)
        assert _strip(many) == _strip(one)


def test_shards_cover_the_grid_once_and_merge_to_the_unsharded_store(tmp_path):
    full = run_grid(fake_episode, CELLS, 5, 2, EpisodeStore(tmp_path / "full.jsonl"), progress=False)
    parts = [run_grid(fake_episode, CELLS, 5, 2, EpisodeStore(tmp_path / f"s{i}.jsonl"), progress=False,
                      shard=(i, 3)) for i in range(3)]
    keys = [{(r["camera"], r["occlusion"], r["task"], r["episode"]) for r in p} for p in parts]
    assert sum(map(len, keys)) == 40 and len(set().union(*keys)) == 40  # disjoint, complete
    assert max(map(len, keys)) - min(map(len, keys)) <= 1
    merged = tmp_path / "merged.jsonl"
    merged.write_text("".join((tmp_path / f"s{i}.jsonl").read_text() for i in range(3)))
    calls = []
    again = run_grid(lambda s: calls.append(s) or fake_episode(s), CELLS, 5, 2, EpisodeStore(merged),
                     progress=False)
    assert calls == [] and _strip(again) == _strip(full)  # nothing left to run; same records
    with pytest.raises(ValueError, match="shard"):
        run_grid(fake_episode, CELLS, 5, 2, EpisodeStore(tmp_path / "x.jsonl"), progress=False, shard=(3, 3))
    # an episode range: the same seeds as in the full grid, only episodes 3 and 4
    tail = run_grid(fake_episode, CELLS, 5, 2, EpisodeStore(tmp_path / "t.jsonl"), progress=False, first_episode=3)
    assert _strip(tail) == _strip([r for r in full if r["episode"] >= 3])
    with pytest.raises(ValueError, match="first_episode"):
        run_grid(fake_episode, CELLS, 5, 2, EpisodeStore(tmp_path / "y.jsonl"), progress=False, first_episode=5)


def test_bad_episode_results_rejected(tmp_path):
    with pytest.raises(ValueError, match="success"):
        run_grid(lambda s: {"ok": True}, CELLS[:1], 1, 0, EpisodeStore(tmp_path / "e.jsonl"), progress=False)
    with pytest.raises(ValueError, match="task"):
        run_grid(lambda s: {"success": True, "task": "other"}, CELLS[:1], 1, 0, tmp_path / "f.jsonl",
                 progress=False)
    with pytest.raises(ValueError, match="results for"):
        run_grid(None, CELLS[:1], 3, 0, tmp_path / "g.jsonl", progress=False, batch_episode_fn=lambda s: [])


def _args(argv):
    return add_eval_arguments(argparse.ArgumentParser()).parse_args(argv)


def _parse(argv) -> EvalConfig:
    return eval_config(_args(argv))


def test_eval_arguments():
    a = _args(["--method", "tt", "--camera", "static,av", "--occlusion", "off,on", "--tasks", "all",
                "--episodes", "100", "--seed", "0", "--out", "DIR"])
    assert a.method == ["tt"] and a.camera == ["static", "av"] and a.occlusion == ["off", "on"]
    assert a.tasks == list(paper.TASKS) and a.episodes == 100 and a.seed == 0 and a.out == "DIR"
    assert _args(["--tasks", "pick_mug,insert_coin"]).tasks == ["pick_mug", "insert_coin"]
    assert a.roles == "location" and a.shard == (0, 1)
    assert _args(["--shard", "3/16", "--roles", "match"]).shard == (3, 16)
    for bad in (["--camera", "static,moving"], ["--tasks", "pick_mugg"], ["--occlusion", "off,off"],
                ["--shard", "16/16"], ["--shard", "a/2"], ["--roles", "nearest"], ["--method", "rl"]):
        with pytest.raises(SystemExit):
            _args(bad)
    # the parsed options become one frozen EvalConfig, the defaults the same as EvalConfig's own
    c = eval_config(a)
    assert (c.methods, c.cameras, c.occlusions, c.tasks) == (("tt",), ("static", "av"), (False, True), paper.TASKS)
    assert (c.episodes, c.seed, c.out, c.paired, c.progress, c.report) == (100, 0, "DIR", True, True, False)
    assert _parse(["--out", "DIR"]) == EvalConfig(out="DIR")
    assert _parse(["--view-cache", "none"]).view_cache is None and _parse(["--view-cache", "V"]).view_cache == "V"
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.seed = 1
    assert _parse(["--unpaired", "--no-progress", "--shard", "1/4", "--sensor-noise", "off"]) == EvalConfig(
        paired=False, progress=False, shard=(1, 4), sensor_noise="off")
    assert _parse(["--robots", "1", "--distractors", "all"]) == EvalConfig(robots=1, distractors="all")


def test_eval_config_refuses_bad_values():
    for bad, name in (({"episodes": 0}, "episodes"), ({"seed": -1}, "seed"), ({"methods": ("dp",)}, "methods"),
                      ({"cameras": ()}, "cameras"), ({"occlusions": ("off",)}, "occlusions"),
                      ({"shard": (2, 2)}, "shard"), ({"first_episode": 100}, "first_episode"),
                      ({"roles": "nearest"}, "roles"), ({"batch_size": 0}, "batch_size"),
                      ({"sensor_noise": "d435"}, "sensor_noise"), ({"paired": 1}, "paired"),
                      ({"robots": 0}, "robots"), ({"robots": True}, "robots"), ({"distractors": "some"}, "distractors")):
        with pytest.raises(ValueError, match=name):
            EvalConfig(**bad)
    with pytest.raises(ValueError, match="EvalConfig"):
        eval_main(_args(["--out", "DIR"]), fake_episode)  # a Namespace is not a config


def test_eval_main_tiny_grid_writes_all_outputs(tmp_path, capsys):
    out = tmp_path / "eval"
    args = _parse(["--tasks", "pick_mug", "--episodes", "3", "--out", str(out), "--no-progress"])
    assert eval_main(args, fake_episode) == 0
    names = sorted(os.listdir(out))
    assert names == ["episodes.jsonl", "run.json", "success.png", "summary.json", "table.md"]
    assert len(open(out / "episodes.jsonl").read().splitlines()) == 2 * 2 * 3
    summary = json.load(open(out / "summary.json"))
    assert sum(c["episodes"] for c in summary["cells"]) == 12
    assert "| TT AV |" in open(out / "table.md").read()
    assert "TT AV" in capsys.readouterr().out


def test_rerun_with_other_settings_is_refused_and_the_same_settings_resume(tmp_path):
    out = tmp_path / "eval"
    base = ["--tasks", "pick_mug", "--episodes", "2", "--out", str(out), "--no-progress", "--camera", "av"]
    eval_main(_parse(base), fake_episode)
    lines = open(out / "episodes.jsonl").read().splitlines()
    run = json.load(open(out / "run.json"))
    assert (run["sensor_noise"], run["robots"], run["distractors"], run["protocol"]) == ("d405", 5, "half", PROTOCOL)
    for extra, name in ((["--sensor-noise", "off"], "sensor_noise"), (["--roles", "match"], "roles"),
                        (["--unpaired"], "paired"), (["--reassign-actor"], "reassign_actor"),
                        (["--robots", "1"], "robots"), (["--distractors", "off"], "distractors")):
        with pytest.raises(ValueError, match=name):
            eval_main(_parse(base + extra), lambda s: pytest.fail("ran an episode under other settings"))
    assert open(out / "episodes.jsonl").read().splitlines() == lines, "nothing appended"
    # the same settings with more episodes extend the store
    eval_main(_parse(base[:3] + ["3"] + base[4:]), fake_episode)
    assert len(open(out / "episodes.jsonl").read().splitlines()) == len(lines) + 2
    # a store from before run.json is adopted, with a warning
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "episodes.jsonl").write_text(open(out / "episodes.jsonl").read())
    with pytest.warns(RuntimeWarning, match="no run.json"):
        eval_main(_parse(["--tasks", "pick_mug", "--episodes", "3", "--out", str(legacy), "--no-progress",
                          "--camera", "av"]), lambda s: pytest.fail("resumed episodes rerun"))
    assert (legacy / "run.json").exists()
    # ... but not when its records name another protocol (a shard's resume file of an older grid)
    stale = tmp_path / "stale"
    stale.mkdir()
    recs = [json.loads(x) for x in open(out / "episodes.jsonl").read().splitlines()]
    (stale / "episodes.jsonl").write_text("".join(json.dumps({**r, "protocol": "fair-v1"}) + "\n" for r in recs))
    with pytest.raises(ValueError, match="protocol fair-v1"):
        eval_main(_parse(["--tasks", "pick_mug", "--episodes", "3", "--out", str(stale), "--no-progress",
                          "--camera", "av"]), lambda s: pytest.fail("ran an episode of a mixed store"))
    assert not (stale / "run.json").exists()
    # a run.json from before the fair protocol (no protocol, robots or distractors keys) is not resumed under it
    old = tmp_path / "old"
    old.mkdir()
    (old / "episodes.jsonl").write_text(open(out / "episodes.jsonl").read())
    settings = {k: v for k, v in json.load(open(out / "run.json")).items()
                if k not in ("protocol", "robots", "distractors")}
    (old / "run.json").write_text(json.dumps({**settings, "sensor_noise": "off"}))
    with pytest.raises(ValueError, match="protocol"):
        eval_main(_parse(["--tasks", "pick_mug", "--episodes", "2", "--out", str(old), "--no-progress", "--camera",
                          "av"]), lambda s: pytest.fail("ran an episode under other settings"))


def test_a_store_of_another_pipeline_default_is_not_resumed(tmp_path, monkeypatch):
    """run.json holds the pipeline configuration the episodes ran with, not "None" for the default: a
    changed default (here the fit's steps) and a store that said only "None" are both refused."""
    import dataclasses

    from obact_jax.active import pipeline

    out = tmp_path / "eval"
    base = ["--tasks", "pick_mug", "--episodes", "1", "--out", str(out), "--no-progress", "--camera", "av"]
    eval_main(_parse(base), fake_episode)
    assert json.load(open(out / "run.json"))["pipeline_config"] == repr(pipeline.PipelineConfig())
    default = pipeline.PipelineConfig()
    changed = dataclasses.replace(default, fit=dataclasses.replace(default.fit, steps=default.fit.steps + 1))
    monkeypatch.setattr(pipeline, "PipelineConfig", lambda **kw: dataclasses.replace(changed, **kw))
    with pytest.raises(ValueError, match="pipeline_config"):
        eval_main(_parse(base[:3] + ["2"] + base[4:]), lambda s: pytest.fail("resumed under another default"))
    monkeypatch.undo()
    old = tmp_path / "old"
    old.mkdir()
    (old / "episodes.jsonl").write_text(open(out / "episodes.jsonl").read())
    (old / "run.json").write_text(json.dumps({**json.load(open(out / "run.json")), "pipeline_config": "None"}))
    with pytest.raises(ValueError, match="pipeline_config: 'None' there"):
        eval_main(_parse(["--tasks", "pick_mug", "--episodes", "2", "--out", str(old), "--no-progress", "--camera",
                          "av"]), lambda s: pytest.fail("resumed a store that did not say its pipeline"))


def test_report_writes_tables_from_a_partial_store_without_running(tmp_path):
    out = tmp_path / "eval"
    args = _parse(["--tasks", "pick_mug", "--episodes", "4", "--first-episode", "2", "--out", str(out),
                   "--no-progress", "--camera", "av"])
    eval_main(args, fake_episode)
    rep = _parse(["--tasks", "pick_mug", "--episodes", "4", "--out", str(out), "--no-progress", "--report"])
    assert eval_main(rep, lambda s: pytest.fail("--report ran an episode")) == 0
    summary = json.load(open(out / "summary.json"))
    assert sum(c["episodes"] for c in summary["cells"]) == 2 * 2  # 2 occlusion cells x episodes 2, 3
    other = _parse(["--tasks", "pick_mug", "--episodes", "4", "--out", str(out), "--report", "--seed", "9"])
    with pytest.raises(ValueError, match="no episode"):
        eval_main(other, fake_episode)


def test_resume_refuses_a_store_from_another_seed(tmp_path):
    store = EpisodeStore(tmp_path / "e.jsonl")
    run_grid(fake_episode, CELLS[:2], 2, 0, store, progress=False)
    with pytest.raises(ValueError, match="another seed"):
        run_grid(fake_episode, CELLS[:2], 2, 1, store, progress=False)
    with pytest.raises(ValueError, match="another seed"):
        run_grid(fake_episode, CELLS[:2], 2, 0, store, progress=False, paired=False)
    assert len(store.records()) == 4  # nothing appended by the refused runs


def test_progress_bar_counts_the_whole_grid(tmp_path, capsys):
    store = EpisodeStore(tmp_path / "e.jsonl")
    run_grid(fake_episode, CELLS[:1], 2, 0, store, progress=False)
    run_grid(fake_episode, CELLS[:2], 2, 0, store, progress=True)
    err = capsys.readouterr().err
    assert "obact eval" in err and "4/4" in err and "2/4" in err  # starts at the 2 already done
