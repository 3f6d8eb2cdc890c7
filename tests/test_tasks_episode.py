"""A recorded demonstration episode has consistent shapes, timestamps and poses, and round-trips to disk."""

import numpy as np
import pytest

from obact_jax.sim import aloha
from obact_jax.sim.tasks import TaskConfig, get_task
from obact_jax.sim.tasks.episode import Episode, record_episode


@pytest.fixture(scope="module")
def episode():
    return record_episode(get_task("pick_mug"), 1, TaskConfig(max_yaw_deg=45.0), width=64, height=48, stride=5)


def test_episode_shapes_and_timestamps(episode):
    e = episode
    T = len(e)
    assert T > 20
    assert e.rgb.shape == (T, 48, 64, 3) and e.rgb.dtype == np.uint8
    assert e.depth.shape == (T, 48, 64) and e.depth.dtype == np.float32
    assert e.seg.shape == (T, 48, 64) and e.key_mask.shape == (T, 48, 64) and e.key_mask.dtype == bool
    assert e.joints.shape == (T, 2, 6) and e.fingers.shape == (T, 2) and e.ee_world.shape == (T, 2, 4, 4)
    assert e.action.shape == (T, 7) and e.T_world_cam.shape == (T, 4, 4) and e.T_world_obj.shape == (T, 4, 4)
    assert e.dt == pytest.approx(5 / aloha.CONTROL_HZ)
    np.testing.assert_allclose(np.diff(e.t), e.dt, atol=1e-9)
    assert e.t[0] == 0.0
    assert e.success
    assert ((e.action[:, 6] >= 0) & (e.action[:, 6] <= 1)).all()
    assert e.seg.max() < len(e.labels)


def test_episode_content_is_consistent(episode):
    e = episode
    obs = aloha.ARMS.index(e.observer)
    act = aloha.ARMS.index(e.actor)
    # The observer holds its joints at the demo view; the camera stays at T_world_obj0 @ T_obj_cam_demo.
    assert np.abs(e.joints[:, obs] - e.joints[0, obs]).max() < 0.02
    np.testing.assert_allclose(e.T_world_cam[0], e.T_world_obj[0] @ e.T_obj_cam_demo, atol=0.01)
    # The actor moves and ends lifted; its commanded joints lead its measured joints.
    assert np.abs(np.diff(e.joints[:, act], axis=0)).sum() > 1.0
    assert np.abs(e.joints[-1, act] - e.action[-1, :6]).max() < 0.1
    assert e.T_world_obj[-1, 2, 3] - e.T_world_obj[0, 2, 3] > 0.05
    # Key part seen at the first frame; depth positive where something was rendered.
    assert e.key_mask[0].sum() > 10
    assert (e.depth[0][e.seg[0] > 0] > 0).all()
    # Intrinsics are the wrist camera's (the captures' frustum) at the render size: 87 deg across.
    fx, fy, cx, cy = e.intrinsics
    cam = aloha.wrist_camera(64, 48)
    assert fx == pytest.approx(fy) and cx == 32 and cy == 24
    assert fx == pytest.approx(float(cam.fx)) and fx == pytest.approx(32 / np.tan(np.radians(43.5)))


def test_episode_round_trips(episode, tmp_path):
    p = tmp_path / "ep.npz"
    episode.save(str(p))
    e2 = Episode.load(str(p))
    assert e2.task == episode.task and e2.actor == episode.actor and e2.labels == episode.labels
    assert e2.success == episode.success and e2.seed == episode.seed
    np.testing.assert_array_equal(e2.rgb, episode.rgb)
    np.testing.assert_array_equal(e2.action, episode.action)
    assert not list(tmp_path.glob("*.tmp*"))


def test_record_refuses_an_unreachable_view():
    """A demo view the observer cannot reach is refused instead of silently recording another view."""
    far = np.eye(4)
    far[:3, 3] = (0.0, -1.5, 0.3)  # 1.5 m in front of the object: out of reach of both arms
    with pytest.raises(ValueError, match="not reachable"):
        record_episode(get_task("pick_mug"), 1, T_obj_cam=far, stride=50)


def test_record_rejects_bad_arguments():
    with pytest.raises(ValueError, match="stride"):
        record_episode(get_task("pick_mug"), 0, stride=0)
    with pytest.raises(ValueError, match="width"):
        record_episode(get_task("pick_mug"), 0, width=2)
