"""What ``--video`` and ``--save-views`` add to the evaluation and the datasets (``evaluate.media``): episode
videos read back, the table's links, the options (the traced rollout: tests/test_tasks_rollout.py)."""

import numpy as np
import pytest

from obact_jax.evaluate import media
from obact_jax.evaluate.grid import Cell, EpisodeSpec
from obact_jax.evaluate.tables import table_markdown, video_links
from obact_jax.sim.tasks import TaskConfig, get_task
from obact_jax.sim.video import read_mp4

CFG = TaskConfig(occluders=True)


def test_episode_video_reads_back(tmp_path):
    task = get_task("pick_mug")
    ts = task.build(CFG)
    q = ts.scene.home_qpos()
    states = np.repeat(q[None], 12, axis=0)
    states[:, ts.scene.arm_qpos_adr["right"][0]] += np.linspace(0.0, 0.5, 12)  # the actor's waist turns
    spec = EpisodeSpec(Cell("tt", "av", True, "pick_mug"), 7, 123)
    rel = media.video_path(spec)
    assert rel == "videos/tt_av_pick_mug_occ/0007.mp4"
    s = media.write_video(str(tmp_path), rel, ts.renderer, states, "left")
    frames, fps = read_mp4(tmp_path / rel)
    assert frames.shape == (12, 240, 320, 3) and fps == pytest.approx(10.0) and s > 0
    assert frames.std() > 5  # a picture, not a blank
    assert media.viewer_path(spec) == "viewer/tt_av_pick_mug_occ/0007"
    with pytest.raises(ValueError, match="out"):
        media.Media("")


def _rec(episode, success, video=True, camera="av", occlusion=True):
    r = {"method": "tt", "camera": camera, "occlusion": occlusion, "task": "pick_mug", "episode": episode,
         "seed": episode, "success": success}
    if video:
        r["video"] = f"videos/tt_{camera}_pick_mug_{'occ' if occlusion else 'noocc'}/{episode:04d}.mp4"
    return r


def test_table_links_a_few_videos_a_cell():
    recs = [_rec(0, True), _rec(1, True), _rec(2, True), _rec(3, False), _rec(4, False), _rec(5, True),
            _rec(0, False, camera="static"), _rec(1, True, video=False, camera="static")]
    text = video_links(recs)
    av = next(ln for ln in text.splitlines() if ln.startswith("| TT AV"))
    # failures and successes in turn, the first of each by episode: 3 ✗, 0 ✓, 4 ✗
    assert "[0 ✓](videos/tt_av_pick_mug_occ/0000.mp4)" in av and "[3 ✗]" in av and "[4 ✗]" in av
    assert "[1 ✓]" not in av and "(6 filmed)" in av
    assert "| TT static (3-view), Pick Mug occ | [0 ✗]" in text
    assert video_links([_rec(0, True, video=False)]) == ""
    assert "Videos (observer's view" in table_markdown(recs)
    assert "Videos" not in table_markdown([_rec(0, True, video=False)])


def test_video_and_views_options_are_media_not_run_settings(tmp_path):
    from obact_jax.cli import build_parser, eval_config

    a = build_parser().parse_args(["eval", "--video", "--save-views", "--out", str(tmp_path)])
    c = eval_config(a)
    assert c.media == media.Media(str(tmp_path), video=True, views=True)
    b = eval_config(build_parser().parse_args(["eval", "--out", str(tmp_path)]))
    assert b.media is None and b.run_settings() == c.run_settings()
    d = build_parser().parse_args(["demo", "--video"])
    assert d.video
    e = build_parser().parse_args(["collect", "--task", "pick_mug", "--camera", "av", "--demos", "1", "--out", "x",
                                   "--video"])
    assert e.video
    v = build_parser().parse_args(["view", "some/run", "--port", "9001"])
    assert (v.run_dir, v.port, v.host) == ("some/run", 9001, "127.0.0.1")
