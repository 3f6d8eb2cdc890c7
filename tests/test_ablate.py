"""``obact ablate`` (issue 23): a tiny calibration ablation end to end through the CLI (two variants, one static
TT episode each), resumed without running anything, its report rebuilt identically from the stored episodes;
the variants each ablation defines, the view cache key of the views ablation, the sizes of the calibration
sweep, and bad options named."""

import dataclasses
import json
import os
import types

import jax
import numpy as np
import pytest

from obact_jax.cli import main
from obact_jax.evaluate import ablate as A
from obact_jax.evaluate import tt
from obact_jax.geometry import host

TASK = "pick_mug"


@pytest.fixture
def no_xla_cache_in_home(monkeypatch):
    monkeypatch.setenv("OBACT_JAX_CACHE", os.environ.get("OBACT_TEST_JAX_CACHE", "off"))  # not ~/.cache


def test_tiny_calibration_ablation_runs_resumes_and_rebuilds_its_report(tmp_path, monkeypatch, capsys,
                                                                        no_xla_cache_in_home):
    out = tmp_path / "cal"
    argv = ["ablate", "calibration", "--variants", "tt-0mm,tt-10mm", "--tasks", TASK, "--camera", "static",
            "--occlusion", "off", "--episodes", "1", "--robots", "1", "--view-cache", "none", "--out", str(out),
            "--no-progress"]
    assert main(argv) == 0
    recs = {}
    for v in ("tt-0mm", "tt-10mm"):
        lines = (out / v / "episodes.jsonl").read_text().splitlines()
        assert len(lines) == 1
        recs[v] = json.loads(lines[0])
        assert json.loads((out / v / "variant.json").read_text())["name"] == v
    assert recs["tt-0mm"]["seed"] == recs["tt-10mm"]["seed"]  # the same scene in both variants
    size = json.loads((out / "tt-10mm" / "run.json").read_text())["calibration_error"]
    assert size == {"hand_eye_mm": 10.0, "hand_eye_deg": 3.0, "base_mm": 10.0, "base_deg": 3.0, "encoder_deg": 1.0}
    assert json.loads((out / "tt-0mm" / "run.json").read_text())["calibration_error"]["hand_eye_mm"] == 0.0
    # the test camera's reported-pose error follows the calibration error (truth, recorded per episode)
    assert recs["tt-0mm"]["test_cam_err_m"] < 1e-4
    assert recs["tt-10mm"]["test_cam_err_m"] > 0.005
    report = json.loads((out / "ablation.json").read_text())
    assert report["name"] == "calibration" and [c["variant"] for c in report["cells"]] == ["tt-0mm", "tt-10mm"]
    c0, c10 = report["cells"]
    assert (c0["successes"], c0["episodes"]) == (int(recs["tt-0mm"]["success"]), 1)
    assert c10["pairs"] == 1 and c10["this_only"] + c10["reference_only"] == int(
        recs["tt-0mm"]["success"] != recs["tt-10mm"]["success"])
    assert c10["metrics"]["test_cam_err_mm"] == pytest.approx(1000 * recs["tt-10mm"]["test_cam_err_m"])
    table = (out / "table.md").read_text()
    assert "Calibration sweep" in table and "10 mm / 3 deg" in table and f"{int(recs['tt-10mm']['success'])}/1" in table
    assert (out / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # a rerun resumes: nothing is run (an episode would raise) and nothing appended
    def boom(*a, **k):
        raise AssertionError("an episode ran on resume")
    monkeypatch.setattr(tt, "tt_episodes", boom)
    monkeypatch.setattr(tt, "tt_episode", boom)
    before = {v: (out / v / "episodes.jsonl").read_text() for v in recs}
    assert main(argv) == 0
    assert {v: (out / v / "episodes.jsonl").read_text() for v in recs} == before
    # --report rebuilds the same table and report from the stored episodes
    (out / "table.md").unlink()
    (out / "ablation.json").unlink()
    assert main(argv + ["--report"]) == 0
    assert (out / "table.md").read_text() == table
    assert json.loads((out / "ablation.json").read_text()) == report
    # other settings into the same folder are refused (run.json / variant.json), naming --out
    with pytest.raises(ValueError, match="--out .* other settings"):
        main(argv[:-3] + ["--robots", "2", "--out", str(out), "--no-progress"])


def test_each_ablation_defines_its_variants_on_shared_scenes(tmp_path):
    from obact_jax.active.pipeline import PipelineConfig

    out = str(tmp_path)
    views = A.variants_of(A.AblateOptions("views", out))
    assert [v.config.pipeline_config.exploration_views for v in views] == [2, 3, 4, 5]
    assert all(v.reference == "tt-3views" and v.config.occlusions == (True,) and v.config.tasks == (TASK,)
               for v in views)
    # every variant shares the view cache and the grid seed (paired scenes)
    assert {v.config.view_cache_dir for v in views} == {os.path.join(out, "views")}
    # the paper's count keeps the default config's repr: its plans are the Table I grid's cached ones
    assert repr(views[1].config.pipeline_config) == repr(PipelineConfig())
    assert "exploration_views" not in repr(PipelineConfig())
    # BC too, where policies are given
    both = A.variants_of(A.AblateOptions("views", out, policy=out))
    assert [v.method for v in both].count("bc") == 4 and all(v.config.policy == out for v in both if v.method == "bc")
    # data efficiency: 3 counts x 2 seeds, each trained on the first N demos of the dataset
    de = A.variants_of(A.AblateOptions("data-efficiency", out, data=os.path.join(out, "data")))
    assert [v.name for v in de] == [f"d{n}-s{s}" for n in (30, 50, 70) for s in (0, 1)]
    jobs = de[2].train  # d50-s0
    assert len(jobs) == 3 * 2 and {(j.demos, j.seed) for j in jobs} == {(50, 0)}
    assert jobs[0].data == os.path.join(out, "data", "pick_mug_av")
    assert jobs[0].out == os.path.join(out, A.POLICIES, "pick_mug_av_d50_s0")
    # action frame: the robot-frame policy beside the camera-frame one
    af = A.variants_of(A.AblateOptions("action-frame", out, policy=os.path.join(out, "pol")))
    assert [(v.name, v.policy_suffix, v.config.tasks) for v in af] == [
        ("camera", "", ("pick_mug", "hammer_nail")), ("robot", "_robot", ("pick_mug", "hammer_nail"))]
    # time: fresh plans (no view cache) unless one is named
    (t,) = A.variants_of(A.AblateOptions("time", out))
    assert t.config.view_cache_dir is None and t.config.episodes == 20
    cal = A.variants_of(A.AblateOptions("calibration", out))
    assert [v.x for v in cal] == [None, 0.0, 2.5, 5.0, 10.0, 10.0, 10.0, 10.0]
    assert cal[0].config.calibration_error is None and all(v.reference == "tt-0mm" for v in cal)


def test_views_variant_changes_the_view_cache_key():
    from obact_jax.active.pipeline import PipelineConfig
    from obact_jax.sim.noise import perfect_calibration
    from obact_jax.sim.tasks import TaskConfig

    ctx = types.SimpleNamespace(calib=perfect_calibration(), sensor=None)
    scene = types.SimpleNamespace(task=types.SimpleNamespace(name=TASK), ts=types.SimpleNamespace(config=TaskConfig()),
                                  seed=7)
    z = np.zeros((4, 4))
    cam = types.SimpleNamespace(fx=1.0, fy=1.0, cx=2.0, cy=2.0, width=4, height=4)
    demo = types.SimpleNamespace(obs=types.SimpleNamespace(rgb=np.zeros((4, 4, 3), np.uint8), depth=z, obj_mask=z > 0,
                                                           camera=cam, T_world_cam_reported=np.eye(4)))
    keys = {n: tt.view_key(ctx, scene, demo, "av", "location", PipelineConfig(exploration_views=n)).file_digest()
            for n in (2, 3, 4, 5)}
    assert len(set(keys.values())) == 4
    assert keys[3] == tt.view_key(ctx, scene, demo, "av", "location", PipelineConfig()).file_digest()


def test_exploration_views_per_arm_are_evenly_spaced_and_validated():
    from obact_jax.active.explore import PAIRS, view_pairs
    from obact_jax.active.pipeline import PipelineConfig
    from obact_jax.sim.tasks.base import (EXPLORATION_ARMS, EXPLORATION_AZIMUTHS_DEG, WORKSPACE_CENTRE,
                                          exploration_azimuths, exploration_poses)

    assert exploration_azimuths(3) == (EXPLORATION_AZIMUTHS_DEG, EXPLORATION_ARMS) and view_pairs(3) == PAIRS
    for n in (2, 4, 5):
        poses, arms = exploration_poses(n)
        assert poses.shape == (2 * n, 4, 4) and arms == ("left",) * n + ("right",) * n
        rel = poses[:, :3, 3] - WORKSPACE_CENTRE
        az = np.sort(np.degrees(np.arctan2(rel[:, 1], rel[:, 0])) % 360)
        assert np.allclose(np.diff(np.append(az, az[0] + 360)), 360 / (2 * n))  # evenly spaced
        assert all((rel[i, 0] < 0) == (a == "left") for i, a in enumerate(arms))  # each arm on its side
        assert view_pairs(n) == tuple((k, n + k) for k in range(n))
    assert not PipelineConfig(exploration_views=2).aligns_views and PipelineConfig().aligns_views
    for bad in (1, 7, 2.0, True):
        with pytest.raises(ValueError, match="exploration_views"):
            PipelineConfig(exploration_views=bad)


def test_calibration_of_size_has_exactly_the_asked_errors():
    from obact_jax.sim.noise import CalibrationErrorSize, calibration_of_size

    size = CalibrationErrorSize(hand_eye_mm=5, hand_eye_deg=1.5, base_mm=2.5, base_deg=0.75, encoder_deg=0.5)
    cal = calibration_of_size(jax.random.PRNGKey(3), size)
    for a in ("left", "right"):
        dt, dr = host.pose_error(host.to_matrix(cal.true[a].T_ee_cam), host.to_matrix(cal.believed[a].T_ee_cam))
        assert dt == pytest.approx(0.005, abs=1e-6) and dr == pytest.approx(1.5, abs=1e-3)
        assert np.allclose(np.abs(np.degrees(np.asarray(cal.encoder_offset[a]))), 0.5, atol=1e-5)
    dt, dr = host.pose_error(host.to_matrix(cal.true["right"].T_world_base), host.to_matrix(cal.believed["right"].T_world_base))
    assert dt == pytest.approx(0.0025, abs=1e-6) and dr == pytest.approx(0.75, abs=1e-3)
    assert host.pose_error(host.to_matrix(cal.true["left"].T_world_base),
                           host.to_matrix(cal.believed["left"].T_world_base)) == (0.0, 0.0)  # the world's frame
    # a robot keeps its directions as the size grows (run_calibration seeds them by robot, not by size)
    big = tt.run_calibration(0, robot=2, size=CalibrationErrorSize.scaled(10, 3, 1))
    small = tt.run_calibration(0, robot=2, size=CalibrationErrorSize.scaled(5, 1.5, 0.5))
    d = lambda c: np.asarray(c.believed["left"].T_ee_cam.translation() - c.true["left"].T_ee_cam.translation())  # noqa: E731
    assert np.allclose(d(big), 2 * d(small), atol=1e-6)
    with pytest.raises(ValueError, match="hand_eye_mm"):
        CalibrationErrorSize(hand_eye_mm=-1)
    with pytest.raises(ValueError, match="size"):
        tt.run_calibration(0, perfect=True, size=size)


@pytest.mark.parametrize("argv, flag, text", [
    (["ablate", "nonsense"], "NAME", "invalid choice"),
    (["ablate", "views", "--variants", "tt-9views"], "--variants", "not variants of views"),
    (["ablate", "calibration", "--episodes", "0"], "--episodes", "int >= 1"),
    (["ablate", "data-efficiency", "--data", "d", "--train-seeds", "3"], "--train-seeds", "at least two"),
    (["ablate", "action-frame"], "--policy", "need --policy ROOT or --data ROOT"),
    (["ablate", "time", "--camera", "static"], "--camera", "'av' only"),
    (["ablate", "calibration", "--data", "d"], "--data", "trains nothing"),
    (["ablate", "data-efficiency", "--data", "d", "--method", "tt"], "--method", "behaviour cloning"),
])
def test_bad_ablate_options_name_the_argument(argv, flag, text, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv + ["--out", str(tmp_path / "x")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and text in err, err
    assert not (tmp_path / "x").exists()


def test_report_without_episodes_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="no variant of views has stored episodes"):
        A.ablate(A.AblateOptions("views", str(tmp_path), report=True), say=lambda *a: None)


def test_bc_variants_evaluate_their_own_policies(tmp_path, monkeypatch):
    """The action-frame variants run BC on the same scenes with ROOT/<task>_av/ and ROOT/<task>_av_robot/; a
    variant folder keeps its description and refuses another (variant.json)."""
    from obact_jax.evaluate import bc

    calls = []
    monkeypatch.setattr(bc, "run_eval", lambda config, root, context=None, *, policy_suffix="": calls.append(
        (config.out, config.seed, root, policy_suffix)) or 0)
    root = str(tmp_path / "pol")
    opts = A.AblateOptions("action-frame", str(tmp_path / "af"), policy=root, episodes=3)
    for v in A.variants_of(opts):
        assert A.run_variant(v, say=lambda *a: None) == 0
    assert calls == [(str(tmp_path / "af" / "camera"), 0, root, ""), (str(tmp_path / "af" / "robot"), 0, root, "_robot")]
    assert bc.policy_dir(root, "pick_mug", "av", "_robot") == os.path.join(root, "pick_mug_av_robot")
    other = A.variants_of(A.AblateOptions("action-frame", str(tmp_path / "af"), policy=str(tmp_path / "other")))
    with pytest.raises(ValueError, match="holds variant camera run with other settings"):
        A.run_variant(other[0], say=lambda *a: None)


def test_time_report_gives_each_stage_median_and_quartiles_from_stored_episodes(tmp_path):
    """Table III from stored TT-AV records (written here, nothing run): each row's median and quartiles over
    the episodes, per machine, the paper's seconds beside; a plan that stopped early counts only where it has
    the row's stages."""
    from obact_jax.evaluate.grid import episode_specs, expand_grid
    from obact_jax.evaluate.results import EpisodeStore

    opts = A.AblateOptions("time", str(tmp_path), episodes=5)
    (v,) = A.variants_of(opts)
    specs = episode_specs(expand_grid(("tt",), ("av",), (True,), (TASK,)), 5, 0)
    store = EpisodeStore(os.path.join(v.config.out, "episodes.jsonl"))
    for i, s in enumerate(specs):
        t = {"reconstruction": 10.0 * (i + 1), "centre": 0.1, "candidates": 1.0, "initialisation": 2.0,
             "refinement": 3.0, "move": 0.5, "heldout_eval": 4.0}
        if i == 4:  # stopped after the reconstruction
            t = {"reconstruction": 50.0}
        store.append({"method": "tt", "camera": "av", "occlusion": True, "task": TASK, "episode": s.episode,
                      "seed": s.seed, "success": i % 2 == 0, "machine": "cpu-x | 2 cores", "av_timings": t,
                      "times": {"explore": float(i + 1), "roles": 0.5}, "exploration_sim_s": 6.0})
    rep = A.ablate(dataclasses.replace(opts, report=True), say=lambda *a: None)
    rows = {r.row.split(" (")[0]: r for r in rep.stages}
    rec = rows["InstantSplat init + 3DGS training"]
    assert (rec.episodes, rec.median_s, rec.q25_s, rec.q75_s, rec.paper_s) == (5, 30.0, 20.0, 40.0, 43.0)
    tot = rows["Total"]  # explore + reconstruction + centre + candidates + initialisation + refinement
    assert tot.episodes == 4 and tot.median_s == pytest.approx(np.median([(i + 1) + 10 * (i + 1) + 6.1 for i in range(4)]))
    assert tot.paper_s == 76.0 and rows["Six-view Exploration, simulated arm motion"].median_s == 6.0
    assert {r.machine for r in rep.stages} == {"cpu-x | 2 cores"}
    table = (tmp_path / "table.md").read_text()
    assert "| Total (the paper's components) |" in table and "30.0 [20.0, 40.0] | 43 |" in table
    # the machine's own pipe is escaped: every row of the stage table has the header's six cells
    stage_rows = [ln for ln in table.splitlines() if ln.startswith("| Table III row") or "| cpu-x" in ln]
    assert len(stage_rows) == 1 + len(rep.stages)
    assert {ln.replace("\\|", "").count("|") for ln in stage_rows} == {7}
    assert (tmp_path / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
