"""Behaviour cloning end to end (issue 22): two tiny demonstrations, a few dozen training steps of the small
config, one closed-loop episode through ``obact eval --method bc``; and the episode's record and checks.

A policy trained this briefly does not do the task; what must hold is the wiring: the static camera where
the recordings had it, the policy's time limit, the record's fields and failure label, and resume."""

import json
import os
import shutil

import numpy as np
import pytest

from obact_jax.cli import main
from obact_jax.evaluate import bc
from obact_jax.imitation import collect
from obact_jax.imitation.bc_train import train_bc

TASK = "pick_mug"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("bc")
    data = root / "data"
    collect.collect(collect.CollectConfig(out=str(data), task=TASK, camera="static", demos=2, width=32, height=24,
                                          stride=10, progress=False))
    policies = root / "policies"
    rec = train_bc(str(data), bc.policy_dir(policies, TASK, "static"), config_name="small", steps=12,
                   batch_size=2, progress=False)
    return root, policies, rec


def test_load_policy_takes_the_datasets_settings(trained):
    _, policies, rec = trained
    p = bc.load_policy(bc.policy_dir(policies, TASK, "static"))
    assert (p.width, p.height, p.stride, p.frame, p.task, p.camera_mode) == (32, 24, 10, "camera", TASK, "static")
    mean_s = rec.dataset["frames"] / len(rec.dataset["episodes"]) * 10 / 50.0
    assert p.max_seconds == pytest.approx(bc.TIME_MARGIN * mean_s + bc.TIME_EXTRA_S)
    with pytest.raises(ValueError, match="no best.npz"):
        bc.load_policy(policies)


def test_static_episode_through_the_cli_records_and_resumes(trained, capsys):
    root, policies, _ = trained
    out = root / "eval"
    argv = ["eval", "--method", "bc", "--policy", str(policies), "--camera", "static", "--occlusion", "off",
            "--tasks", TASK, "--episodes", "1", "--robots", "1", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 1
    r = json.loads(lines[0])
    assert (r["method"], r["camera"], r["camera_mode"], r["policy_task"], r["policy_camera"]) == (
        "bc", "static", "static", TASK, "static")
    assert (r["observer"], r["actor"]) == ("right", "left") and r["static_ik_ok"] is True
    assert r["policy_steps"] >= 1 and 0.0 <= r["ik_ok"] <= 1.0 and r["stable"]
    assert r["failure"] in ("", "timeout", "ik") and r["success"] == (r["failure"] == "")
    if not r["success"]:  # it ran to the policy's time limit
        p = bc.load_policy(bc.policy_dir(policies, TASK, "static"))
        assert r["policy_steps"] == p.max_steps and r["timeout"]
    assert "bc" in (out / "table.md").read_text().lower()
    assert json.loads((out / "run.json").read_text())["policy"] == os.path.abspath(policies)
    # a rerun resumes: nothing new
    assert main(argv) == 0
    assert (out / "episodes.jsonl").read_text().splitlines() == lines
    # other policies into the same folder are refused
    shutil.copytree(policies, root / "policies2")
    with pytest.raises(ValueError, match="other settings"):
        main(argv[:4] + [str(root / "policies2")] + argv[5:])


def test_video_of_a_bc_episode(trained, tmp_path):
    """``--video`` on a BC episode (``bc_episodes`` with ``media``, four policy steps): the closed loop filmed
    from the observer's camera, one frame before the loop and one a policy step; the record names it."""
    from obact_jax.evaluate.config import EvalConfig
    from obact_jax.evaluate.grid import Cell, EpisodeSpec, episode_seed
    from obact_jax.evaluate.media import Media
    from obact_jax.evaluate.tt import robot_context
    from obact_jax.sim.video import read_mp4

    _, policies, _ = trained
    ctx = robot_context(EvalConfig(robots=1), 0)
    try:
        cell = Cell("bc", "static", False, TASK)
        spec = EpisodeSpec(cell, 3, episode_seed(0, cell, 3))
        p = bc.load_policy(bc.policy_dir(policies, TASK, "static"))
        rec, = bc.bc_episodes([spec], ctx, p, max_steps=4, media=Media(str(tmp_path), video=True))
    finally:
        ctx.close()
    r = rec.to_json()
    assert r["video"] == "videos/bc_static_pick_mug_noocc/0003.mp4" and r["times"]["video"] > 0
    frames, fps = read_mp4(tmp_path / r["video"])
    assert frames.shape == (r["policy_steps"] + 1, 240, 320, 3) and fps == pytest.approx(50 / 10)
    assert 1 <= r["policy_steps"] <= 4


def test_static_camera_is_where_the_recordings_put_it(trained):
    """The static BC episode's camera pose (truth, from the physics) is the recordings' (their sidecars'
    truth_T_world_cam at the first frame), to the IK's tolerance."""
    root, _, _ = trained
    from obact_jax.evaluate.grid import Cell, EpisodeSpec, episode_seed
    from obact_jax.evaluate.tt import robot_context
    from obact_jax.evaluate.config import EvalConfig

    cfg = EvalConfig(robots=1)
    ctx = robot_context(cfg, 0)
    try:
        cell = Cell("bc", "static", False, TASK)
        spec = EpisodeSpec(cell, 0, episode_seed(0, cell, 0))
        p = bc.load_policy(bc.policy_dir(root / "policies", TASK, "static"))
        fields, job = bc._prepare(spec, ctx, p, distractors=False, pipeline_config=None, roles_method="location",
                                     view_cache=None)
        T = job.renderer.camera_matrix(job.data, f"{job.observer}/wrist")
        T_want, arm = collect.static_camera()
        assert arm == job.observer
        assert np.linalg.norm(T[:3, 3] - T_want[:3, 3]) < 0.02  # believed IK with the robot's calibration error
    finally:
        ctx.close()


def test_bc_yaw_static_gives_av_the_static_cells_scenes():
    """--bc-yaw static: an AV cell's object pose is the static cell's (from the same seed);
    the paper's protocol keeps the position but draws the AV yaw from the full range."""
    from obact_jax.evaluate.config import EvalConfig
    from obact_jax.sim.tasks import get_task

    task = get_task(TASK)
    pose = lambda cfg, seed: task.placement(seed, cfg)[0]  # noqa: E731
    yaw = lambda T: np.degrees(np.arctan2(T[1, 0], T[0, 0]))  # noqa: E731
    static, paper_av, paired_av = (bc.scene_config("static"), bc.scene_config("av"),
                                   bc.scene_config("av", "static"))
    assert paired_av.max_yaw_deg == static.max_yaw_deg == collect.STATIC_MAX_YAW_DEG
    assert paper_av.max_yaw_deg > static.max_yaw_deg
    differ = 0
    for seed in range(6):
        s, a, p = pose(static, seed), pose(paired_av, seed), pose(paper_av, seed)
        np.testing.assert_allclose(a, s, atol=1e-12)
        np.testing.assert_allclose(p[:3, 3], s[:3, 3], atol=1e-12)
        differ += abs(yaw(p) - yaw(s)) > 1.0
    assert differ >= 3
    with pytest.raises(ValueError, match="bc_yaw"):
        bc.scene_config("av", "full")
    with pytest.raises(ValueError, match="bc_yaw"):
        EvalConfig(bc_yaw="full")


class _Replay:
    """Stands in for a policy: each episode's recorded action chunk from the current step."""

    def __init__(self, episodes, chunk):
        self.episodes, self.chunk, self.t = episodes, chunk, 0

    def __call__(self, images, proprio, camera_pose):
        idx = np.arange(self.t, self.t + self.chunk)
        self.t += 1
        return np.stack([e.action[np.minimum(idx, len(e.action) - 1)] for e in self.episodes]).astype(np.float32)


def test_recorded_actions_fed_back_through_the_closed_loop_succeed(trained):
    """The closed loop's frames, timing and IK against the recordings': each demo's own actions, given to
    ``run_policy`` in the demo's scene on the demo's robot with the static camera, do the task again."""
    import dataclasses

    from obact_jax import robot
    from obact_jax.evaluate.bc_loop import PolicyJob, run_policy
    from obact_jax.evaluate.tt_context import run_calibration
    from obact_jax.sim.render import SceneRenderer
    from obact_jax.sim.tasks import get_task

    root, policies, _ = trained
    info, episodes = collect.load_dataset(root / "data")
    task = get_task(TASK)
    ts = task.build(collect.task_config("static"))
    renderer = SceneRenderer(ts.scene)
    try:
        jobs = []
        for i in info.episodes:
            side = json.loads((root / "data" / f"episode_{i:04d}.json").read_text())
            calib = run_calibration(info.seed, robot=side["robot_seed"])
            state = task.randomise(side["seed"], ts.config)
            d = task.reset(ts, state)
            q, ok, _, _ = robot.camera_ik(calib, state.observer, np.asarray(side["view"])[None], seed=0)
            task.place_arm(ts, d, state.observer, robot.true_joints(calib, state.observer, q[0]))
            jobs.append(PolicyJob(task, ts, d, renderer, calib, state.actor, state.observer))
        policy = bc.load_policy(bc.policy_dir(policies, TASK, "static"))
        replay = dataclasses.replace(policy)
        object.__setattr__(replay, "chunks", _Replay(episodes, policy.config.chunk_size))
        res = run_policy(jobs, replay)
        assert [r.success for r in res] == [True] * len(jobs), [r.to_json() for r in res]
        assert all(r.ik_ok > 0.95 and r.steps < policy.max_steps for r in res)
    finally:
        renderer.close()
