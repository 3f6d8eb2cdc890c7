"""Trajectory-transfer episodes on the simulated ALOHA (evaluate/tt.py): the frame chain against MuJoCo's own
poses, the relative object pose on a rendered Pick Mug scene, encoder error in ``Task.execute``, and a tiny
``obact eval --method tt`` grid end to end.

The synthetic-world version of the frame chain (both role assignments, the paper-literal equations) is in
test_transfer.py; here the same chain is checked against the simulator's poses (MuJoCo bodies, sites and
cameras), which catches convention slips between our kinematics and the scene.
"""

import argparse
import json
import os

import jax
import mujoco
import numpy as np
import pytest

from obact_jax.cli import add_eval_arguments, eval_config
from obact_jax.geometry import host
from obact_jax.geometry.host import pose_error
from obact_jax.evaluate import EvalConfig, TTContext, TTRecord, tt
from obact_jax.evaluate.config import PROTOCOL
from obact_jax.evaluate.grid import Cell, EpisodeSpec, episode_seed
from obact_jax.evaluate.tt_demo import MIN_OBJECT_PIXELS, record_tt_demo
from obact_jax.evaluate.tt_record import failure_label
from obact_jax.sim import aloha, control
from obact_jax.sim.sensor import SensorNoiseConfig
from obact_jax.sim.tasks import TaskConfig, get_task
from obact_jax.sim.tasks.base import EXPLORATION_ARMS, exploration_joints

TASK = "pick_mug"
# The record of the episode below (in the layout of 898c776's, before the TTRecord split: timings dropped),
# rewritten at 97bc372 because the IK's random starts moved from jax.random to NumPy, and again when the
# renderer's camera pose moved from float32 JAX to float64 NumPy (the wrist camera sits ~1e-7 m elsewhere, so
# a few pixels and one SIFT match differ: Delta^C 1.45 -> 1.70 deg, the same success)
MAIN_RECORD = os.path.join(os.path.dirname(__file__), "data", "tt_static_perfect_ep1_render64.json")


@pytest.fixture(scope="module")
def perfect():
    ctx = TTContext(tt.run_calibration(0, perfect=True))
    yield ctx, ctx.demo(TASK)
    ctx.close()


def _pose_err(a, b):
    return pose_error(a, b)


def _same(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_demo_record_is_consistent_and_cached(perfect):
    ctx, demo = perfect
    calib = ctx.calib
    assert demo.success and demo.task == TASK and {demo.observer, demo.actor} == set(aloha.ARMS)
    assert demo.T_C_EA.shape == (len(demo.times), 4, 4) and demo.obs.obj_mask.sum() >= MIN_OBJECT_PIXELS
    # with zero calibration error the reported camera pose is the true (MuJoCo) one
    assert max(_pose_err(demo.obs.T_world_cam_reported, demo.obs.T_world_cam_true)) < 1e-4
    # the camera-frame trajectory is the true keyframes seen from the true demo camera
    want = host.inv(demo.obs.T_world_cam_true)[None] @ demo.T_world_EA_true
    dt, dr = _pose_err(demo.T_C_EA, want)
    assert dt < 1e-4 and dr < 0.02, (dt, dr)
    assert ctx.demo(TASK) is demo  # kept by the context, per task
    # record_tt_demo itself caches nothing: a fresh recording, the same demonstration
    again = record_tt_demo(TASK, calib)
    assert again is not demo and again.seed == demo.seed and np.array_equal(again.T_C_EA, demo.T_C_EA)
    # one sampled calibration per run seed (what ``obact eval`` uses), deterministic and not the perfect one
    noisy = tt.run_calibration(0)
    assert not _same(noisy, calib)
    assert _same(noisy, tt.run_calibration(0))
    assert not _same(noisy, tt.run_calibration(1))


@pytest.mark.parametrize("observer", aloha.ARMS)
def test_frame_chain_matches_simulator_truth_for_both_role_assignments(perfect, observer):
    """Zero calibration error: true Delta^C from MuJoCo's camera and object poses, then the believed chain
    (our FK, hand-eye, bases) must land the demo keyframes rigidly on the moved object, in the actor's base
    as MuJoCo has it, whichever arm observes (one of the two is swapped w.r.t. the demo)."""
    ctx, demo = perfect
    calib = ctx.calib
    task = get_task(TASK)
    ts = task.build(TaskConfig())
    sc = ts.scene
    renderer = ctx.tools(ts).renderer
    actor = [a for a in aloha.ARMS if a != observer][0]
    state = task.randomise(7)
    d = task.reset(ts, state)
    # the observer at one of its exploration poses (teleported), the truth read from MuJoCo
    qn, _ = exploration_joints()
    view = 1 if observer == "left" else 4
    task.place_arm(ts, d, observer, qn[view])
    T_cam = host.to_matrix(renderer.camera_pose(d, f"{observer}/wrist"))
    T_obj = task.object_pose(ts, d)
    delta = tt.true_delta_cam(demo.obs.T_world_cam_true, demo.T_world_obj, T_cam, T_obj)
    T_A_EA, T_world_EA = tt.transferred_in_world(calib, demo, delta, observer, actor, qn[view])
    # direct: demo keyframes from MuJoCo's ee site (demo actor at its keyframe joints), moved with the object
    d2 = task.reset(ts, state)
    ee_demo = []
    for q in demo.q_actor_keyframes:
        d2.qpos[sc.arm_qpos_adr[demo.actor]] = q
        mujoco.mj_kinematics(ts.model, d2)
        ee_demo.append(control.ee_pose_world(sc, d2, demo.actor))
    want_world = T_obj @ host.inv(demo.T_world_obj) @ np.stack(ee_demo)
    base = control.body_pose(d, ts.model.body(f"{actor}/base_link").id)
    want_base = host.inv(base)[None] @ want_world
    dt, dr = _pose_err(T_A_EA, want_base)
    assert dt < 2e-4 and dr < 0.03, (observer, dt, dr)
    dt, dr = _pose_err(T_world_EA, want_world)
    assert dt < 2e-4 and dr < 0.03, (observer, dt, dr)
    # and a wrong role bookkeeping (actor base taken for the observer's) is far off: the check can fail
    bad, _ = tt.transferred_in_world(calib, demo, delta, observer, observer, qn[view])
    assert _pose_err(bad, want_base)[0] > 0.1


def test_execute_encoder_offset_moves_the_true_joints(perfect):
    """A commanded reading puts the joint at reading - offset: the same trajectory with a waist offset ends
    with the true waist shifted by -offset, and a zero offset equals none."""
    task = get_task(TASK)
    ts = task.build(TaskConfig())
    state = task.randomise(3)
    traj = task.oracle(ts, state)
    adr = ts.scene.arm_qpos_adr[state.actor]
    off = np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0])
    r0, d0 = task.execute(ts, state, traj)
    rz, dz = task.execute(ts, state, traj, encoder_offset=np.zeros(6))
    r1, d1 = task.execute(ts, state, traj, encoder_offset=off)
    np.testing.assert_array_equal(d0.qpos, dz.qpos)
    shift = d1.qpos[adr] - d0.qpos[adr]
    assert abs(shift[0] + 0.03) < 3e-3, shift
    # the readings differ only on the way from the (believed) start to the first keyframe
    k = int(round(traj.times[0] * aloha.CONTROL_HZ))
    np.testing.assert_allclose(r1.q[k:], r0.q[k:], atol=2e-3)


def test_static_episode_pose_within_bounds_and_succeeds(perfect):
    """Perfect calibration, static camera, unoccluded Pick Mug.  With the six-face object textures this
    episode (seed 0 grid, episode 1) gives Delta^C 11.4 mm / 2.40 deg at the camera origin: just outside
    issue 7's 1 cm / 2 deg, which 8 of the 10 unoccluded Pick Mug episodes of the 2026-12-14 grid met (sampled
    calibration; worst 2.1 cm / 7.5 deg).  The rotation error times the ~0.3 m camera distance dominates the
    Delta^C translation; the key-part centre, what the grasp needs, moved by at most 7 mm there (0.3-3.4 mm
    for static).  The bounds below are those measurements with margin.

    The record was written under the old tool-arm rule (the least joint travel), which decided this demo's
    arms; the fair protocol draws the arm at random (``TaskConfig.actor_rule``), so the comparison runs the
    demo and the scene under the old rule: everything else must be as main had it."""
    from obact_jax.active.pipeline import PipelineConfig
    from obact_jax.sim.tasks.base import Task

    split = Task._split_roles
    mp = pytest.MonkeyPatch()
    mp.setattr(Task, "_split_roles", lambda self, T, actor, rng, rule="random": split(self, T, actor, rng, "travel"))
    ctx = TTContext(perfect[0].calib)
    try:
        demo = ctx.demo(TASK)
        cell = Cell("tt", "static", False, TASK)
        spec = EpisodeSpec(cell, 1, episode_seed(0, cell, 1))
        # planned on the simulator's state, as main planned it then (the perceived world plans other detours)
        record = tt.tt_episode(spec, ctx, demo=demo, pipeline_config=PipelineConfig(planner_world="truth"))
    finally:
        mp.undo()
        ctx.close()
    assert isinstance(record, TTRecord) and record.success == record.execution.success
    rec = record.to_json()
    json.dumps(rec, allow_nan=False)  # JSON-able
    # the same keys and values as the dict main wrote before the split (clocks aside)
    with open(MAIN_RECORD) as f:
        want = json.load(f)
    assert set(rec["times"]) == set(want.pop("time_keys"))
    # the fair protocol's fields (issue 21) came after it
    fair = {"protocol", "robot_seed", "distractors", "demo_view_occluded", "demo_view_visibility", "planner_world"}
    # and the test camera's reported-pose error (issue 23's calibration sweep): zero with perfect calibration
    sweep = {"test_cam_err_m", "test_cam_err_deg", "exploration_sim_s"}  # and Table III's simulated motion time
    assert set(rec) == set(want) | {"times", "total_s"} | fair | sweep
    assert rec["test_cam_err_m"] < 1e-4 and rec["test_cam_err_deg"] < 0.02 and rec["exploration_sim_s"] > 1.0
    assert (rec["protocol"], rec["robot_seed"], rec["distractors"], rec["planner_world"]) == (PROTOCOL, 0, False,
                                                                                              "truth")
    assert rec["demo_view_occluded"] is False and 0.0 < rec["demo_view_visibility"] <= 1.0
    # key-part visibility is truth measured through the wrist camera's frustum, which the one-wrist-camera
    # fix (sim.aloha.wrist_camera, after this record was saved) widened to the captures' own: it moves,
    # nothing the method sees or does does
    for k in ("exploration_visibility", "key_visibility"):
        assert np.all((np.asarray(rec[k]) >= 0.0) & (np.asarray(rec[k]) <= 1.0)), k
        want.pop(k)
    # to float32 rounding (1e-5 relative, or 1e-6 absolute: a micrometre, a microdegree): fusing the host FK and
    # calibration into jitted programs (bc482c1) moved transfer_err_m by 9e-8 m and transfer_err_deg by 2e-6
    # deg; a change of behaviour moves these by orders more
    for k, v in want.items():
        got = json.loads(json.dumps(rec[k]))
        if isinstance(v, float):
            assert got == pytest.approx(v, rel=1e-5, abs=1e-6), k
        elif isinstance(v, dict) and any(isinstance(x, list) for x in v.values()):
            assert set(got) == set(v) and all(np.allclose(got[a], v[a], rtol=1e-5) for a in v), k
        elif isinstance(v, list) and v and isinstance(v[0], float):
            np.testing.assert_allclose(got, v, rtol=1e-5, atol=1e-12, err_msg=k)
        else:
            assert got == v, k
    assert rec["pose_valid"] and rec["num_inliers"] >= 6
    assert rec["delta_err_m"] < 0.02 and rec["delta_err_deg"] < 4.0, (rec["delta_err_m"], rec["delta_err_deg"])
    assert rec["key_point_err_m"] < 0.005, rec["key_point_err_m"]
    assert rec["transfer_err_truedelta_m"] < 1e-3  # no calibration error: only the estimate is off
    assert rec["transfer_err_m"] < 0.01
    assert rec["success"] and rec["failure"] == "" and rec["ik_ok"] > 0.95
    assert rec["test_view"] == f"exploration{rec['static_view']}"
    assert EXPLORATION_ARMS[rec["static_view"]] == rec["observer"]
    assert set(rec["times"]) >= {"explore", "roles", "view", "match", "pose", "transfer", "execute"}


def test_static_episode_with_d405_sensor_noise(perfect):
    """The same episode with D405-like camera noise on the demo and on every test capture
    (``tt_episode(sensor=...)``): the demo is its own recording, and the transfer still holds."""
    exact, exact_demo = perfect
    ctx = TTContext(exact.calib, sensor=SensorNoiseConfig.d405())
    demo = ctx.demo(TASK)
    assert demo is not exact_demo and ctx.demo(TASK) is demo
    assert np.array_equal(demo.obs.seg, exact_demo.obs.seg)
    assert not np.array_equal(demo.obs.rgb, exact_demo.obs.rgb)
    holes = (exact_demo.obs.depth > 0) & (demo.obs.depth == 0)
    assert 0.01 < holes.sum() / (exact_demo.obs.depth > 0).sum() < 0.2
    cell = Cell("tt", "static", False, TASK)
    rec = tt.tt_episode(EpisodeSpec(cell, 1, episode_seed(0, cell, 1)), ctx)
    ctx.close()
    assert rec.pose.valid and rec.pose.num_inliers >= 6
    assert rec.pose.key_point_err_m < 0.01, rec.pose.key_point_err_m
    assert rec.success, rec.failure


def _args(tmp_path, *extra, population=("--robots", "1", "--sensor-noise", "off", "--distractors", "off")
          ) -> EvalConfig:
    p = add_eval_arguments(argparse.ArgumentParser())
    return eval_config(p.parse_args(["--method", "tt", "--camera", "static", "--occlusion", "off", "--tasks", TASK,
                                     "--episodes", "3", "--seed", "0", "--out", str(tmp_path), "--no-progress",
                                     "--view-cache", "none", *population, *extra]))


def test_tiny_grid_end_to_end_writes_all_outputs_and_resumes(tmp_path, perfect):
    ctx, _ = perfect
    args = _args(tmp_path, "--perfect-calibration")
    assert tt.run_eval(args, ctx) == 0  # the module's context: its demo is reused
    assert json.loads((tmp_path / "run.json").read_text())["perfect_calibration"] is True
    with pytest.raises(ValueError, match="another robot"):  # a context of another calibration is refused
        tt.run_eval(_args(tmp_path / "other"), ctx)
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    assert len(recs) == 3 and sorted(r["episode"] for r in recs) == [0, 1, 2]
    for r in recs:
        assert r["method"] == "tt" and r["camera"] == "static" and r["occlusion"] is False
        for k in ("success", "observer", "actor", "num_matches", "delta_err_m", "times", "failure", "seed"):
            assert k in r, k
    n_ok = sum(r["success"] for r in recs)
    table = (tmp_path / "table.md").read_text()
    assert f"{n_ok}/3" in table
    assert (tmp_path / "success.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["cells"][0]["episodes"] == 3
    # a second run resumes: nothing new is run or appended
    assert tt.run_eval(args, ctx) == 0
    assert (tmp_path / "episodes.jsonl").read_text().splitlines() == lines
    # the default runs the three executions as one batched rollout; one by one gives the same records
    one = _args(tmp_path / "one", "--batch-size", "1", "--perfect-calibration")
    assert tt.run_eval(one, ctx) == 0
    clocks = ("times", "total_s", "wall_s")
    strip = lambda r: {k: v for k, v in r.items() if k not in clocks}  # noqa: E731
    singles = [json.loads(x) for x in (tmp_path / "one" / "episodes.jsonl").read_text().splitlines()]
    assert [strip(r) for r in singles] == [strip(r) for r in recs]


def test_bc_is_refused_clearly(tmp_path):
    config = EvalConfig(out=str(tmp_path), methods=("tt", "bc"), progress=False)  # a Python caller
    with pytest.raises(ValueError, match="runs 'tt' only"):
        tt.run_eval(config)
    assert not os.path.exists(tmp_path / "episodes.jsonl")


def test_bad_camera_mode_raises(perfect):
    ctx, demo = perfect
    cell = Cell("tt", "static", False, TASK)
    with pytest.raises(ValueError, match="camera_mode"):
        tt.tt_episode(EpisodeSpec(cell, 0, 1), ctx, demo=demo, camera_mode="moving")
    with pytest.raises(ValueError, match="context"):  # neither a context nor a calibration
        tt.tt_episode(EpisodeSpec(cell, 0, 1), demo=demo)
    with pytest.raises(ValueError, match="from the context"):  # both: ambiguous
        tt.tt_episode(EpisodeSpec(cell, 0, 1), ctx, calib=ctx.calib, demo=demo)


@pytest.mark.slow
def test_av_episode_runs_end_to_end(perfect):
    """One AV episode with the cheap pipeline preset: either the reached view is used or the static
    fallback is flagged with the pipeline's reason."""
    from obact_jax.active.pipeline import PipelineConfig

    ctx, demo = perfect
    cell = Cell("tt", "av", False, TASK)
    rec = tt.tt_episode(EpisodeSpec(cell, 0, episode_seed(0, cell, 0)), calib=ctx.calib, demo=demo,
                        pipeline_config=PipelineConfig.fast()).to_json()  # a one-off call: its own context
    json.dumps(rec, allow_nan=False)
    if rec["av_fallback"]:
        assert rec["av_reason"] and rec["test_view"].startswith("exploration")
    else:
        assert rec["test_view"] == "av" and rec["observer_moved"]
    assert "reconstruction" in rec["av_timings"]
    # the plan's render overflow reaches the record (AV mode only), one non-negative int per stage that rendered
    assert "reconstruction" in rec["av_render_overflow"]
    assert all(isinstance(v, int) and v >= 0 for v in rec["av_render_overflow"].values())


def test_failure_labels_follow_the_documented_order():
    ok = dict(success=False, roles_valid=True, pose_valid=True, test_view_ok=True, transfer_err_m=0.002,
              transfer_err_deg=1.0, ik_ok=1.0)
    assert failure_label(**{**ok, "success": True}) == ""
    assert failure_label(**{**ok, "roles_valid": False, "pose_valid": False}) == "roles"
    assert failure_label(**{**ok, "pose_valid": False}) == "pose"
    assert failure_label(**{**ok, "pose_valid": False, "test_view_ok": False}) == "view"
    assert failure_label(**{**ok, "transfer_err_m": 0.02, "ik_ok": 0.5}) == "transfer"
    assert failure_label(**{**ok, "transfer_err_deg": 9.0}) == "transfer"
    assert failure_label(**{**ok, "ik_ok": 0.9}) == "ik"
    assert failure_label(**ok) == "physics"


def test_pose_error_is_precise_near_identity_and_symmetric():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    for ang in (1e-5, 1e-3, 0.5, 3.0):
        axis = rng.normal(size=3)
        R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * ang).as_matrix()
        a, b = np.eye(4), np.eye(4)
        a[:3, :3], a[:3, 3] = R, [0.1, 0.0, 0.0]
        dt, dr = pose_error(a, b)
        assert dt == pytest.approx(0.1) and dr == pytest.approx(np.degrees(ang), rel=1e-6, abs=1e-9)
        assert pose_error(b, a) == pytest.approx((dt, dr))


def test_robot_population_runs_episode_i_on_robot_i_mod_k_with_distractors_in_half(tmp_path, monkeypatch):
    # run_eval's wiring, with the episodes faked: which robot (context) and scene each episode gets
    seen = {}

    def fake(spec, context, *, distractors, **kw):
        seen[(spec.cell.camera, spec.episode)] = (context.robot, context, distractors)
        return {"success": spec.episode % 3 == 0, "robot_seed": context.robot, "distractors": distractors}

    class Rec(dict):
        def to_json(self):
            return dict(self)

    monkeypatch.setattr(tt, "tt_episode", lambda spec, context, **kw: Rec(fake(spec, context, **kw)))
    monkeypatch.setattr(tt, "tt_episodes", lambda specs, contexts, *, distractors, **kw: [
        Rec(fake(s, c, distractors=d, **kw)) for s, c, d in zip(specs, contexts, distractors)])
    for batch in ("1", "4"):
        seen.clear()
        config = _args(tmp_path / batch, "--episodes", "10", "--camera", "static,av", "--batch-size", batch,
                       population=())
        assert (config.robots, config.sensor_noise, config.distractors) == (5, "d405", "half")
        assert tt.run_eval(config) == 0
        assert len(seen) == 20
        for (cam, i), (r, ctx, d) in seen.items():
            assert r == i % 5 and ctx.robot == r
            assert d == (i % 2 == 1)
            assert seen[("static", i)][1] is seen[("av", i)][1]  # paired cells: the same robot
        assert sum(d for _, _, d in seen.values()) == 10  # half of the scenes
        ctxs = {r: c for r, c, _ in seen.values()}
        assert sorted(ctxs) == [0, 1, 2, 3, 4]
        for a in range(5):  # each robot its own calibration error and sensor seed
            for b in range(a + 1, 5):
                assert not _same(ctxs[a].calib, ctxs[b].calib)
                assert ctxs[a].sensor != ctxs[b].sensor
        assert _same(ctxs[0].calib, tt.run_calibration(0))  # robot 0: the draw of the single-robot runs
        recs = [json.loads(x) for x in (tmp_path / batch / "episodes.jsonl").read_text().splitlines()]
        assert {(r["episode"], r["robot_seed"]) for r in recs} == {(i, i % 5) for i in range(10)}
        run = json.loads((tmp_path / batch / "run.json").read_text())
        assert (run["robots"], run["distractors"], run["sensor_noise"], run["protocol"]) == (5, "half", "d405",
                                                                                           PROTOCOL)
    # the switches: one robot, no distractors, no sensor noise
    seen.clear()
    assert tt.run_eval(_args(tmp_path / "off", "--episodes", "4")) == 0
    assert {r for r, _, _ in seen.values()} == {0} and not any(d for _, _, d in seen.values())
    assert all(c.sensor is None for _, c, _ in seen.values())
    with pytest.raises(ValueError, match="robot"):
        tt.robot_context(config, 5)


def test_tt_episodes_takes_one_context_per_spec_and_checks_the_lengths(perfect):
    ctx, _ = perfect
    cell = Cell("tt", "static", False, TASK)
    specs = [EpisodeSpec(cell, i, i) for i in range(2)]
    with pytest.raises(ValueError, match="one TTContext per spec"):
        tt.tt_episodes(specs, [ctx])
    with pytest.raises(ValueError, match="one per spec"):
        tt.tt_episodes(specs, ctx, distractors=[True])


def test_new_record_fields_round_trip_through_json():
    from obact_jax.evaluate.results import EpisodeStore
    from obact_jax.evaluate.tt_record import RolesStage

    roles = RolesStage(observer="left", actor="right", task_actor="right", swapped=False, valid=False, method="match",
                       decided_by="match", view_scores={"left": (0.0, 1.0, 2.0)}, exploration_reached=(True,) * 6,
                       exploration_visibility=(1.0,) * 6, static_view=0, yaw_rel_deg=3.0)
    rec = TTRecord(camera_mode="av", demo_seed=3, demo_observer="left", demo_actor="right", roles=roles,
                   protocol=PROTOCOL, robot_seed=4, distractors=True, demo_view_occluded=True,
                   demo_view_visibility=0.25, planner_world="perceived")
    out = json.loads(json.dumps(rec.to_json(), allow_nan=False))
    want = {"protocol": PROTOCOL, "robot_seed": 4, "distractors": True, "demo_view_occluded": True,
            "demo_view_visibility": 0.25, "planner_world": "perceived"}
    assert {k: out[k] for k in want} == want
    assert out["failure"] == "roles"
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        store = EpisodeStore(os.path.join(d, "e.jsonl"))
        store.append({**rec.to_json(), "method": "tt", "camera": "av", "occlusion": True, "task": TASK,
                      "episode": 0, "seed": 1})
        back = store.records()[0]
    assert {k: back[k] for k in want} == want


def test_physics_is_checked_before_any_work(perfect):
    ctx, _ = perfect
    spec = EpisodeSpec(Cell("tt", "static", False, TASK), 0, 0)
    with pytest.raises(ValueError, match="physics"):
        tt.tt_episode(spec, ctx, physics="warp")
    with pytest.raises(ValueError, match="physics"):
        tt.tt_episodes([spec], ctx, physics="warp")


@pytest.mark.slow
def test_tt_episodes_on_mjx_match_mujoco(perfect):
    """The same two static episodes with the open-loop execution on MJX: everything before the execution is
    the same record, and the execution agrees within ``test_sim_mjx``'s tolerance (success, stability)."""
    ctx, demo = perfect
    cell = Cell("tt", "static", False, TASK)
    specs = [EpisodeSpec(cell, i, episode_seed(0, cell, i)) for i in range(2)]
    c = [r.to_json() for r in tt.tt_episodes(specs, ctx, demo=demo)]
    m = [r.to_json() for r in tt.tt_episodes(specs, ctx, demo=demo, physics="mjx")]
    for a, b in zip(c, m):
        assert (a["success"], a["stable"]) == (b["success"], b["stable"])
        assert a["pose_valid"] == b["pose_valid"] and a["delta_err_m"] == b["delta_err_m"]
        assert abs(a["progress"] - b["progress"]) <= 0.1
