"""The view cache (evaluate/plan_cache.py): stages 1-3 of an episode stored once and reused.

A hit must continue exactly as the run that stored it (the physics restored bitwise, the same records), a
changed key must miss, and an unreadable or mislabelled entry must be an error naming its file."""

import contextlib
import dataclasses
import os

import mujoco
import numpy as np
import pytest

from obact_jax.evaluate import TTContext, tt
from obact_jax.evaluate.grid import Cell, EpisodeSpec, episode_seed
from obact_jax._io import load_npz
from obact_jax.evaluate import plan_cache
from obact_jax.evaluate.plan_cache import (
    CachedView, ViewCache, ViewKey, physics_state, restore_physics,
)
from obact_jax.geometry import Camera
from obact_jax.robot import MapConfig, Observation, OccupancyMap
from obact_jax.sim.tasks import TaskConfig, get_task

TASK = "pick_mug"


def _key(**kw) -> ViewKey:
    base = dict(task=TASK, scene="TaskConfig(occluders=True)", seed=7, camera_mode="av", protocol="fair-v2",
                roles_method="location", robot="r0", pipeline="PipelineConfig()", demo="d0")
    return ViewKey(**{**base, **kw})


def _entry(rng) -> CachedView:
    obs = Observation(arm="left", rgb=rng.integers(0, 255, (6, 8, 3), dtype=np.uint8),
                      depth=rng.random((6, 8), dtype=np.float32), seg=rng.integers(0, 5, (6, 8), dtype=np.int32),
                      obj_mask=rng.random((6, 8)) > 0.5, camera=Camera.create(10.0, 11.0, 4.0, 3.0, 8, 6),
                      T_world_cam_reported=np.eye(4), T_world_cam_true=np.eye(4) * 1.0, q_true=rng.random(6),
                      key_visibility=0.5, key_pixels=12)
    cfg = MapConfig()
    occ = OccupancyMap(cfg, rng.random((5, 3), dtype=np.float32), rng.random((5, 3), dtype=np.float32),
                       rng.random(cfg.shape) > 0.99, 6)
    return CachedView({"observer": "left", "static_view": 2}, {"test_view": "av", "av_timings": {"fit": 1.5}}, obs,
                      occ, rng.random(17), {"explore": 1.0, "view": 2.0}, "abc1234", np.eye(4))


def test_round_trip_miss_and_key_mismatch(tmp_path):
    cache = ViewCache(tmp_path)
    key, entry = _key(), _entry(np.random.default_rng(0))
    assert cache.get(key) is None and cache.misses == 1
    path = cache.put(key, entry)
    assert path.startswith(os.path.join(str(tmp_path), TASK)) and os.path.exists(path)
    got = cache.get(key)
    assert cache.hits == 1
    assert got.roles == entry.roles and got.view == entry.view and got.times == entry.times and got.code == "abc1234"
    for f in ("rgb", "depth", "seg", "obj_mask", "T_world_cam_reported", "T_world_cam_true", "q_true"):
        np.testing.assert_array_equal(getattr(got.test, f), getattr(entry.test, f), err_msg=f)
    assert (got.test.arm, got.test.key_visibility, got.test.key_pixels) == ("left", 0.5, 12)
    assert (got.test.camera.width, got.test.camera.height, float(got.test.camera.fy)) == (8, 6, 11.0)
    np.testing.assert_array_equal(got.occupancy.occupied, entry.occupancy.occupied)
    assert got.occupancy.config == entry.occupancy.config and got.occupancy.num_views == 6
    np.testing.assert_array_equal(got.physics, entry.physics)
    # every field of the key is part of it
    for field, value in (("seed", 8), ("roles_method", "match"), ("robot", "r1"), ("pipeline", "x"), ("demo", "d1"),
                         ("scene", "TaskConfig(occluders=False)"), ("camera_mode", "static"), ("protocol", "fair-v1"),
                         ("scene", "TaskConfig(max_yaw_deg=45.0)")):
        assert cache.get(dataclasses.replace(key, **{field: value})) is None, field
    # an entry under another key's name is refused, naming the file
    other = dataclasses.replace(key, seed=9)
    os.makedirs(os.path.dirname(cache.path(other)), exist_ok=True)
    os.replace(path, cache.path(other))
    with pytest.raises(ValueError, match="another key") as e:
        cache.get(other)
    assert cache.path(other) in str(e.value)


def test_corrupt_entry_is_an_error_naming_the_file(tmp_path):
    cache = ViewCache(tmp_path)
    key = _key()
    path = cache.put(key, _entry(np.random.default_rng(1)))
    with open(path, "r+b") as f:
        f.truncate(100)
    with pytest.raises(ValueError, match="truncated or corrupt") as e:
        cache.get(key)
    assert path in str(e.value)


def test_restored_physics_continues_bitwise():
    task = get_task(TASK)
    ts = task.build(TaskConfig(occluders=True))
    d = task.reset(ts, task.randomise(3, ts.config))
    model = ts.scene.model
    rng = np.random.default_rng(0)
    for _ in range(30):
        mujoco.mj_step(model, d)
    d2 = mujoco.MjData(model)
    restore_physics(model, d2, physics_state(model, d))
    ctrl = d.ctrl + 0.2 * rng.standard_normal(model.nu)  # the arms move: contacts and warm starts matter
    for data in (d, d2):
        data.ctrl[:] = ctrl
        for _ in range(200):
            mujoco.mj_step(model, data)
    assert np.array_equal(d.qpos, d2.qpos) and np.array_equal(d.qvel, d2.qvel)
    with pytest.raises(ValueError, match="shape"):
        restore_physics(model, d2, np.zeros(3))


@contextlib.contextmanager
def _one_episode(camera: str):
    """(context, demo, spec): a perfect-calibration TT context, its Pick Mug demo and episode 1 of the
    unoccluded ``camera`` cell; the context is closed on exit."""
    ctx = TTContext(tt.run_calibration(0, perfect=True))
    try:
        cell = Cell("tt", camera, False, TASK)
        yield ctx, ctx.demo(TASK), EpisodeSpec(cell, 1, episode_seed(0, cell, 1))
    finally:
        ctx.close()


def test_cached_episode_equals_the_computed_one(tmp_path):
    """A static TT episode stored by one run and replayed by the next gives the same record (clocks aside)."""
    with _one_episode("static") as (ctx, demo, spec):
        cache = ViewCache(tmp_path)
        first = tt.tt_episode(spec, ctx, demo=demo, view_cache=cache).to_json()
        assert cache.misses == 1 and cache.hits == 0 and "view_cached" not in first
        again = tt.tt_episode(spec, ctx, demo=demo, view_cache=cache).to_json()
        assert cache.hits == 1 and again.pop("view_cached") is True
        for rec in (first, again):
            rec.pop("total_s")
        t1, t2 = first.pop("times"), again.pop("times")
        assert again == first
        # the cached stages' clocks are the first run's; the others ran again
        assert all(t2[k] == t1[k] for k in ("explore", "roles", "view"))


def test_another_role_rule_that_assigns_the_same_arms_reuses_the_av_plan(tmp_path, monkeypatch):
    """An AV scene planned under --roles location is not planned again under --roles match when match assigns
    the same arms: its record equals a fresh match run's (clocks aside).  The plan itself is a stub here
    (invalid, so the episode falls back to the static view): what is tested is which runs plan."""
    import types

    from obact_jax.active import pipeline

    calls = []

    def stub_plan(*args, roles, **kw):
        calls.append(roles.observer)
        return types.SimpleNamespace(valid=False, reason="stub plan", timings={"reconstruction": 1.0},
                                     goal_source=None, render_overflow={}, reached=None)

    monkeypatch.setattr(pipeline, "plan_view", stub_plan)
    with _one_episode("av") as (ctx, demo, spec):
        cache = ViewCache(tmp_path)
        first = tt.tt_episode(spec, ctx, demo=demo, view_cache=cache, roles_method="location").to_json()
        assert len(calls) == 1 and cache.misses == 2  # neither the rule's key nor the arms' key was stored
        shared = tt.tt_episode(spec, ctx, demo=demo, view_cache=cache, roles_method="match").to_json()
        fresh = tt.tt_episode(spec, ctx, demo=demo, roles_method="match").to_json()
        assert (first["observer"], fresh["observer"]) == ("left", "left")  # this scene: the rules agree
        assert len(calls) == 2 and cache.hits == 1  # the shared run did not plan; the fresh one did
        assert shared.pop("view_cached") is True and shared["roles_method"] == "match"
        for rec in (shared, fresh):
            rec.pop("total_s"), rec.pop("times")
        assert shared == fresh
        again = tt.tt_episode(spec, ctx, demo=demo, view_cache=cache, roles_method="match").to_json()
        assert len(calls) == 2 and cache.hits == 2 and again["roles_method"] == "match"  # now under its own key


def test_eval_config_puts_the_cache_beside_the_output():
    from obact_jax.evaluate import EvalConfig

    assert EvalConfig(out="results/eval_tt").view_cache_dir == os.path.join("results", "views")
    assert EvalConfig(out="results/eval_tt/").view_cache_dir == os.path.join("results", "views")
    assert EvalConfig(out="x", view_cache=None).view_cache_dir is None
    assert EvalConfig(out="x", view_cache="/tmp/v").view_cache_dir == "/tmp/v"
    with pytest.raises(ValueError, match="view_cache"):
        EvalConfig(view_cache="")


def test_slim_entry_keeps_what_replays_and_its_map_cannot_grow(tmp_path):
    """export_slim copies AV entries stored under the roles' outcome that carry their capture state, without
    the test pixels and map points; what it leaves out is counted, and a second export writes nothing."""
    from obact_jax.evaluate.plan_cache import export_slim, observation_digest

    rng = np.random.default_rng(1)
    src, dst = ViewCache(tmp_path / "full"), ViewCache(tmp_path / "slim")
    entry = dataclasses.replace(_entry(rng), capture_physics=rng.random(17))
    src.put(_key(roles_method="assigned:abc"), entry)
    src.put(_key(), entry)  # the rule's own key: a copy
    src.put(_key(roles_method="assigned:abc", camera_mode="static", seed=8), entry)
    src.put(_key(roles_method="assigned:def", seed=9), dataclasses.replace(entry, capture_physics=None))
    assert export_slim(src.root, dst.root) == plan_cache.SlimExport(written=1, present=0, skipped=3)
    assert export_slim(src.root, dst.root) == plan_cache.SlimExport(written=0, present=1, skipped=3)
    got = dst.get(_key(roles_method="assigned:abc"))
    assert got.slim and got.test is None and got.test_info["digest"] == observation_digest(entry.test)
    assert got.test_info["arm"] == "left" and got.test_info["camera"] == [10.0, 11.0, 4.0, 3.0, 8, 6]
    np.testing.assert_array_equal(got.capture_physics, entry.capture_physics)
    np.testing.assert_array_equal(got.physics, entry.physics)
    np.testing.assert_array_equal(got.occupancy.occupied, entry.occupancy.occupied)
    assert got.occupancy.points.shape == (0, 3) and not got.occupancy.points_kept
    with pytest.raises(ValueError, match="without its points"):
        got.occupancy.add(np.zeros((1, 3), np.float32), np.zeros((1, 3), np.float32))
    with pytest.raises(ValueError, match="capture_physics"):
        plan_cache._pack(_key(), dataclasses.replace(entry, capture_physics=None), slim=True)
    with pytest.raises(ValueError, match="no test capture"):
        plan_cache._pack(_key(), got)


def _capturing_plan(calls):
    """A stand-in for ``pipeline.plan_view`` that captures where the observer already is: a valid plan
    with a real test image, without the fit (what is tested is the store, not the plan)."""
    import types

    from obact_jax import robot

    def plan(task, ts, data, calib, demo_obs, *, roles, renderer, **kw):
        calls.append(roles.observer)
        obs = robot.capture(renderer, task, ts, data, calib, roles.observer, demo_obs.camera)
        return types.SimpleNamespace(valid=True, reason="", timings={"reconstruction": 1.0}, goal_source="stub",
                                     render_overflow={}, reached=obs, move=object())

    return plan


def test_a_slim_plan_replays_the_episode_of_the_full_one(tmp_path, monkeypatch):
    """An AV episode continued from the slim copy of its plan (the test image rendered again at its capture
    state) gives the record of the run that planned it, without planning; a capture state that does not
    give the stored image is an error."""
    from obact_jax.active import pipeline
    from obact_jax.evaluate.plan_cache import export_slim

    calls = []
    monkeypatch.setattr(pipeline, "plan_view", _capturing_plan(calls))
    with _one_episode("av") as (ctx, demo, spec):
        full = ViewCache(tmp_path / "full")
        first = tt.tt_episode(spec, ctx, demo=demo, view_cache=full).to_json()
        assert first["test_view"] == "av" and len(calls) == 1
        assert export_slim(full.root, tmp_path / "slim").written == 1
        slim = ViewCache(tmp_path / "slim")
        again = tt.tt_episode(spec, ctx, demo=demo, view_cache=slim).to_json()
        assert len(calls) == 1 and slim.hits == 1 and again.pop("view_cached") is True
        for rec in (first, again):
            rec.pop("total_s"), rec.pop("times")
        assert again == first
        # the run stored the plan under its rule's key too, in full
        entries = [plan_cache._unpack(str(p), load_npz(p, "x")) for p in sorted((tmp_path / "slim" / TASK).iterdir())]
        assert sorted((k["roles_method"][:9], e.slim) for k, e in entries) == [("assigned:", True), ("location", False)]
        # a capture state that does not render the stored image: the observer's first joint 0.05 rad off
        ((key, entry),) = [(k, e) for k, e in (plan_cache._unpack(str(p), load_npz(p, "x"))
                                                for p in (tmp_path / "full" / TASK).iterdir())
                           if k["roles_method"].startswith("assigned:")]
        wrong = np.array(entry.capture_physics)
        wrong[1 + get_task(TASK).build(TaskConfig()).scene.arm_qpos_adr[entry.test.arm][0]] += 0.05
        plan_cache.atomic_write_bytes(
            str(ViewCache(tmp_path / "wrong").path(ViewKey(**key))),
            plan_cache._pack(ViewKey(**key), dataclasses.replace(entry, capture_physics=wrong), slim=True))
        with pytest.raises(ValueError, match="renders its test image differently"):
            tt.tt_episode(spec, ctx, demo=demo, view_cache=ViewCache(tmp_path / "wrong"))
