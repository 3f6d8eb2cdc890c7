"""``obact collect``: demonstration datasets for behaviour cloning (imitation.collect).

Tiny demos (32 x 24 images, one frame every 25 control steps) of Pick Mug keep the file fast: two AV demos
on a population of two robots, one static demo through the command line, two in-memory recordings."""

import json
import math
import os
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax import cli
from obact_jax.evaluate.grid import Cell, episode_seed
from obact_jax.evaluate.tt_context import run_calibration
from obact_jax.evaluate.tt_demo import DEMO_MAX_TRIES, DEMO_SEED
from obact_jax.geometry import host
from obact_jax.imitation import collect as col
from obact_jax.imitation.frames import decode_actions, vector_to_pose
from obact_jax.sim import aloha, noise
from obact_jax.sim.kinematics import fk_ee_base
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.sensor import sensor_preset
from obact_jax.sim.tasks import get_task

SMALL = dict(width=32, height=24, stride=25, robots=2, progress=False)
TASK = "pick_mug"


def _config(out, camera="av", demos=2, **kw):
    return col.CollectConfig(str(out), TASK, camera, demos, **{**SMALL, **kw})


def _sidecar(out, d):
    with open(os.path.join(out, f"episode_{d:04d}.json")) as f:
        return json.load(f)


def _snapshot(out):
    return {n: (os.stat(os.path.join(out, n)).st_mtime_ns, open(os.path.join(out, n), "rb").read())
            for n in sorted(os.listdir(out))}


@pytest.fixture(scope="module")
def av(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("collect") / "av")
    return out, col.collect(_config(out))


@pytest.fixture(scope="module")
def static(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("collect") / "static")
    rc = cli.main(["collect", "--task", TASK, "--camera", "static", "--demos", "1", "--out", out, "--width", "32",
                   "--height", "24", "--stride", "25", "--robots", "2", "--no-progress"])
    assert rc == 0
    return out


def _record(demo_sidecar, calib, sensor=None):
    """Record an AV demo's scene again, in memory (its seed and view from the sidecar)."""
    task = get_task(TASK)
    ts = task.build(col.task_config("av"))
    state = task.randomise(demo_sidecar["seed"], ts.config)
    T_world_cam = state.T_world_obj @ np.asarray(demo_sidecar["view"])
    with SceneRenderer(ts.scene, sensor) as r:
        return col.record_demo(task, ts, state, calib, T_world_cam, renderer=r, width=32, height=24, stride=25,
                               ik_seed=demo_sidecar["seed"])


@pytest.fixture(scope="module")
def rec_sampled(av):
    """Demo 0 of the AV dataset recorded again on its robot (0), with its sensor noise."""
    s = _sidecar(av[0], 0)
    return s, _record(s, run_calibration(0, robot=0), sensor_preset("d405", seed=0))


@pytest.fixture(scope="module")
def rec_perfect(av):
    """Demo 1's scene (the other arm acting) with a perfect calibration."""
    s = _sidecar(av[0], 1)
    return s, _record(s, noise.perfect_calibration())


# ------------------------------------------------------------------------------------------ format
def test_av_dataset_format(av):
    out, info = av
    loaded, eps = col.load_dataset(out)
    assert loaded == info and info.episodes == (0, 1) and info.exhausted == ()
    assert info.format == "obact-bc-v1" and info.camera == "av" and info.policy_hz == pytest.approx(2.0)
    assert len(eps) == 2
    for d, e in enumerate(eps):
        T = len(e)
        assert T >= 10 and e.images.shape == (T, 1, 24, 32, 3) and e.images.dtype == np.uint8
        assert e.proprio.shape == (T, 10) and e.action.shape == (T, 10) and e.camera_pose.shape == (T, 9)
        assert e.proprio.dtype == e.action.dtype == e.camera_pose.dtype == np.float32
        assert e.camera_names == ("observer",)
        for v in (e.proprio, e.action, e.camera_pose):  # 6D rotations: two orthonormal columns
            a, b = v[:, 3:6], v[:, 6:9]
            np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1, atol=1e-5)
            np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1, atol=1e-5)
            np.testing.assert_allclose((a * b).sum(1), 0, atol=1e-5)
        assert (e.action[:, 9] >= 0).all() and (e.action[:, 9] <= 1).all()
        assert e.action[:, 9].min() == 0 and e.action[0, 9] == 1  # the oracle opens, closes on the handle
        assert (e.proprio[:, 9] > -0.05).all() and (e.proprio[:, 9] < 1.05).all()
        # the actor moves in the camera frame (0.1 m at least), the camera holds still in the actor base
        assert np.ptp(e.proprio[:, :3], axis=0).max() > 0.1
        assert np.ptp(e.camera_pose, axis=0).max() < 1e-4
        s = _sidecar(out, d)
        assert s["demo"] == d and s["robot_seed"] == d % 2 and s["success"] and s["n_frames"] == T
        assert s["seed"] == col.demo_seed(0, TASK, "av", d, s["tries"])
        assert {s["actor"], s["observer"]} == set(aloha.ARMS)
        assert len(s["key_hidden"]) == T and s["key_hidden_fraction"] == pytest.approx(np.mean(s["key_hidden"]))
        assert s["view_frame"] == "object" and s["camera_err"][0] < 0.005
        assert len(s["failed_tries"]) == s["tries"]
    # both arms act across the dataset (these two seeds give one each) and the aggregate adds up
    sides = [_sidecar(out, d) for d in info.episodes]
    assert info.actors == {a: sum(s["actor"] == a for s in sides) for a in aloha.ARMS}
    assert info.frames == sum(len(e) for e in eps)
    assert info.key_hidden_frames == sum(sum(s["key_hidden"]) for s in sides)
    assert info.key_hidden_fraction == pytest.approx(info.key_hidden_frames / info.frames)
    assert [f["seed"] for f in info.failures] == [f["seed"] for s in sides for f in s["failed_tries"]]
    assert info.setup["view"]["azimuth_deg"] == col.VIEW_AZIMUTH_DEG


def test_av_views_vary_around_the_demo_view(av):
    """Each demo's view is a draw around its state's v*_demo: the camera within the ranges, not v*_demo."""
    task = get_task(TASK)
    for d in av[1].episodes:
        s = _sidecar(av[0], d)
        V = np.asarray(s["view"])
        V0 = task.demo_view(s["mirror"])
        o = s["view_offsets"]
        assert abs(o["azimuth_deg"]) <= 20 and abs(o["elevation_deg"]) <= 8 and abs(o["distance_m"]) <= 0.04
        assert not np.allclose(V, V0)
        tgt = np.asarray(task.demo_target)
        r = np.linalg.norm(V[:3, 3] - tgt)
        assert abs(r - task.demo_distance) <= 0.04 + 0.015 * math.sqrt(3) + 1e-9
        angle = math.degrees(math.acos(np.clip(np.dot(V[:3, 2], V0[:3, 2]), -1, 1)))
        assert angle < 30  # optical axes within the azimuth/elevation/look-at ranges of each other
        assert s["truth_view_err"][0] < 0.02  # the camera really is near the requested view (calibration error)


def test_static_dataset_one_fixed_camera(static):
    info, eps = col.load_dataset(static)
    assert info.camera == "static" and info.episodes == (0,) and len(eps) == 1
    T_static, arm = col.static_camera()
    assert arm == "right" and info.setup["view"]["exploration_view"] == col.STATIC_VIEW
    np.testing.assert_allclose(info.setup["view"]["T_world_cam"], T_static)
    assert info.setup["scene"]["max_yaw_deg"] == 45.0 and info.setup["scene"]["actor"] == "left"
    s = _sidecar(static, 0)
    assert s["observer"] == "right" and s["actor"] == "left" and s["view_frame"] == "world"
    np.testing.assert_allclose(s["view"], T_static)
    nominal = math.degrees(get_task(TASK).nominal_yaw)
    assert abs((s["truth_yaw_deg"] - nominal + 180) % 360 - 180) <= 45.0
    assert s["truth_view_err"][0] < 0.02  # the fixed world pose, up to the calibration error
    e = eps[0]
    assert e.images.shape[1:] == (1, 24, 32, 3) and np.ptp(e.camera_pose, axis=0).max() < 1e-4


def test_static_yaw_range_is_the_restricted_one():
    """The static scenes draw yaw within 45 deg of the nominal; the AV scenes over the full circle."""
    task = get_task(TASK)
    nominal = math.degrees(task.nominal_yaw)
    rel = lambda cfg: [abs((math.degrees(task.placement(s, cfg)[1]) - nominal + 180) % 360 - 180)  # noqa: E731
                       for s in range(200)]
    assert max(rel(col.task_config("static"))) <= 45.0
    assert max(rel(col.task_config("av"))) > 150.0


# ------------------------------------------------------------------------------------------ eq. 6, belief
def test_recording_is_what_was_stored(av, rec_sampled):
    """Recording demo 0's scene again on its robot gives the stored episode exactly (the dataset is a
    function of its arguments, which resume relies on)."""
    _, rec = rec_sampled
    e = col.load_dataset(av[0])[1][0]
    np.testing.assert_array_equal(rec.episode.images, e.images)
    np.testing.assert_array_equal(rec.episode.proprio, e.proprio)
    np.testing.assert_array_equal(rec.episode.action, e.action)
    np.testing.assert_array_equal(rec.episode.camera_pose, e.camera_pose)


@pytest.mark.parametrize("which", ["rec_sampled", "rec_perfect"])
def test_eq6_round_trip(which, request):
    """A camera-frame action mapped to the actor base through the stored camera_pose is the believed FK
    target of the commanded joints; for both arms (the two recordings have different actors)."""
    _, rec = request.getfixturevalue(which)
    e = rec.episode
    T_A_EA, grip = decode_actions("camera", jnp.asarray(e.action), vector_to_pose(jnp.asarray(e.camera_pose)))
    want = host.to_matrix(fk_ee_base(jnp.asarray(rec.q_command, jnp.float32)))
    err_m, err_deg = host.pose_error(host.to_matrix(T_A_EA), want)
    assert err_m < 2e-5 and err_deg < 0.01
    np.testing.assert_allclose(np.asarray(grip), rec.gripper_command, atol=1e-6)


def test_both_arms_in_the_round_trips(rec_sampled, rec_perfect):
    assert {rec_sampled[1].actor, rec_perfect[1].actor} == set(aloha.ARMS)


def _true_T_C_EA(rec):
    return host.inv(rec.truth_T_world_cam) @ rec.truth_T_world_ee


def test_perfect_calibration_proprio_is_the_true_relative_pose(rec_perfect):
    _, rec = rec_perfect
    T_C_EA = host.to_matrix(vector_to_pose(jnp.asarray(rec.episode.proprio)))
    err_m, err_deg = host.pose_error(T_C_EA, _true_T_C_EA(rec))
    assert err_m < 1e-4 and err_deg < 0.02


def test_sampled_calibration_proprio_is_the_believed_pose(rec_sampled):
    """With a calibration error the proprio is the believed pose (encoders, hand-eye, base-to-base), which
    differs from the truth by that error: recomputed here from the true joints and the calibration."""
    s, rec = rec_sampled
    calib = run_calibration(0, robot=0)
    A, O = rec.actor, rec.observer
    bel = calib.believed

    def world(arm, q, params):  # believed world pose of the ee, from the true joints and the encoder offset
        q_read = jnp.asarray(q, jnp.float32) + calib.encoder_offset[arm]
        return host.to_matrix(params.T_world_base @ fk_ee_base(q_read))

    T_w_cam = world(O, rec.q_observer, bel[O]) @ host.to_matrix(bel[O].T_ee_cam)
    want = host.inv(T_w_cam) @ world(A, rec.q_actor, bel[A])
    T_C_EA = host.to_matrix(vector_to_pose(jnp.asarray(rec.episode.proprio)))
    err_m, err_deg = host.pose_error(T_C_EA, want)
    assert err_m < 1e-4 and err_deg < 0.02
    # ... and not the truth: off by millimetres and tenths of a degree, as the calibration error
    truth_m, truth_deg = host.pose_error(T_C_EA, _true_T_C_EA(rec))
    assert 1e-3 < truth_m < 0.03 and 0.05 < truth_deg < 3.0
    assert s["truth_proprio_err"] == pytest.approx([truth_m, truth_deg], rel=1e-3)


# ------------------------------------------------------------------------------------------ resume, errors
def test_rerun_writes_nothing(av):
    out, info = av
    before = _snapshot(out)
    assert col.collect(_config(out)) == info
    assert _snapshot(out) == before


def test_resume_records_only_what_is_missing(av, tmp_path):
    out = str(tmp_path / "ds")
    shutil.copytree(av[0], out)
    for ext in ("npz", "json"):
        os.remove(os.path.join(out, f"episode_0001.{ext}"))
    keep = os.stat(os.path.join(out, "episode_0000.npz")).st_mtime_ns
    info = col.collect(_config(out))
    assert info.episodes == (0, 1) and os.stat(os.path.join(out, "episode_0000.npz")).st_mtime_ns == keep
    a, b = col.load_dataset(av[0])[1][1], col.load_dataset(out)[1][1]
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.action, b.action)
    drop = ("wall_s", "code")
    assert ({k: v for k, v in _sidecar(out, 1).items() if k not in drop}
            == {k: v for k, v in _sidecar(av[0], 1).items() if k not in drop})


def test_video_of_a_demo(av, tmp_path):
    """``video=True`` films each newly recorded demo from the observer's camera (320 x 240, one frame a
    policy step); the dataset itself is the same as without it."""
    from obact_jax.sim.video import read_mp4

    out = str(tmp_path / "ds")
    shutil.copytree(av[0], out)
    for ext in ("npz", "json"):
        os.remove(os.path.join(out, f"episode_0001.{ext}"))
    col.collect(_config(out, video=True))
    side = _sidecar(out, 1)
    assert side["video"] == "videos/episode_0001.mp4" and "video" not in _sidecar(out, 0)
    frames, fps = read_mp4(os.path.join(out, side["video"]))
    assert frames.shape == (side["n_frames"], 240, 320, 3) and fps == pytest.approx(50 / SMALL["stride"])
    np.testing.assert_array_equal(col.load_dataset(out)[1][1].images, col.load_dataset(av[0])[1][1].images)


def test_other_arguments_are_refused(av, tmp_path):
    out = av[0]
    before = _snapshot(out)
    with pytest.raises(col.DatasetMismatch, match="width: stored 32, asked 40"):
        col.collect(_config(out, width=40))
    with pytest.raises(col.DatasetMismatch, match=r"seed.*sensor_noise"):
        col.collect(_config(out, seed=1, sensor_noise="off"))
    with pytest.raises(col.DatasetMismatch, match="camera"):
        col.collect(_config(out, camera="static"))
    with pytest.raises(col.DatasetMismatch, match="demos=2"):
        col.collect(_config(out, demos=1))
    assert _snapshot(out) == before
    with pytest.raises(SystemExit):  # the command line names the field too (argparse's error, exit 2)
        cli.main(["collect", "--task", TASK, "--camera", "av", "--demos", "2", "--out", out, "--stride", "5",
                  "--width", "32", "--height", "24", "--robots", "2", "--no-progress"])
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    with pytest.raises(col.DatasetMismatch, match="no dataset.json"):
        col.collect(_config(other))


def test_config_and_info_validation(av):
    with pytest.raises(ValueError, match="camera"):
        col.CollectConfig("x", TASK, "wrist", 2)
    with pytest.raises(ValueError, match="task"):
        col.CollectConfig("x", "pick_cup", "av", 2)
    with pytest.raises(ValueError, match="demos"):
        col.CollectConfig("x", TASK, "av", 0)
    with pytest.raises(ValueError, match="stride"):
        col.CollectConfig("x", TASK, "av", 2, stride=0)
    info = av[1]
    assert col.DatasetInfo.from_json(json.loads(json.dumps(info.to_json()))) == info
    with pytest.raises(ValueError, match="format"):
        col.DatasetInfo.from_json({**info.to_json(), "format": "other"})


def test_unreachable_view_is_a_failed_try():
    task = get_task(TASK)
    ts = task.build(col.task_config("av"))
    state = task.randomise(col.demo_seed(0, TASK, "av", 0), ts.config)
    far = np.eye(4)
    far[:3, 3] = (0.0, -1.5, 0.3)  # 2 m from the observer's base
    with pytest.raises(col.DemoFailed, match="unreachable"):
        col.record_demo(task, ts, state, noise.perfect_calibration(), far)


# ------------------------------------------------------------------------------------------ seeds
def test_demo_seeds_are_disjoint_from_the_evaluation_seeds():
    """No demo scene (5 tasks x 2 cameras x 70 demos x every try) is a scene of the paper's evaluation grid
    (5 tasks x 2 occlusions x 100 episodes, paired and unpaired) or a TT demonstration seed."""
    tasks = ("pick_mug", "hammer_nail", "open_drawer", "retrieve_pack", "insert_coin")
    demo = {col.demo_seed(0, t, c, d, a) for t in tasks for c in col.CAMERAS for d in range(70)
            for a in range(col.MAX_TRIES)}
    assert len(demo) == 5 * 2 * 70 * col.MAX_TRIES  # distinct among themselves too
    ev = {episode_seed(0, Cell(m, c, o, t), e, paired) for t in tasks for o in (False, True) for e in range(100)
          for m in ("tt", "bc") for c in ("static", "av") for paired in (True, False)}
    assert len(ev) == 5 * 2 * 100 * (1 + 4)
    assert not demo & ev
    assert not demo & set(range(DEMO_SEED, DEMO_SEED + DEMO_MAX_TRIES))
    assert col.demo_seed(0, TASK, "av", 3) != col.demo_seed(1, TASK, "av", 3) != col.demo_seed(0, TASK, "static", 3)
