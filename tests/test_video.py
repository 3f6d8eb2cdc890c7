"""sim.video: MP4s written and read back (frame count, size, rate, content), and filming states."""

import numpy as np
import pytest

from obact_jax.sim import video


def test_write_and_read_back(tmp_path):
    t = np.arange(12)
    frames = np.zeros((12, 48, 64, 3), np.uint8)
    frames[..., 0] = (t * 20)[:, None, None]  # a red ramp over time
    frames[:, :, 32:, 2] = 200  # blue right half
    path = tmp_path / "v" / "ep.mp4"
    video.write_mp4(path, frames, fps=10)
    back, fps = video.read_mp4(path)
    assert back.shape == (12, 48, 64, 3) and back.dtype == np.uint8
    assert fps == pytest.approx(10.0)
    err = np.abs(back.astype(int) - frames.astype(int)).mean()
    assert err < 8, f"mean abs error {err}"
    assert back[:, :, 40:, 2].mean() > 150 and back[:, :, :20, 2].mean() < 50
    assert back[-1, ..., 0].mean() > back[0, ..., 0].mean() + 150


def test_odd_sizes_are_padded_and_bad_input_refused(tmp_path):
    video.write_mp4(tmp_path / "odd.mp4", np.full((3, 25, 31, 3), 90, np.uint8), fps=5)
    back, fps = video.read_mp4(tmp_path / "odd.mp4")
    assert back.shape == (3, 26, 32, 3) and fps == pytest.approx(5.0)
    with pytest.raises(ValueError, match="frames must be"):
        video.write_mp4(tmp_path / "x.mp4", np.zeros((3, 8, 8), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        video.write_mp4(tmp_path / "x.mp4", np.zeros((3, 8, 8, 3), np.float32))
    with pytest.raises(ValueError, match="fps"):
        video.write_mp4(tmp_path / "x.mp4", np.zeros((3, 8, 8, 3), np.uint8), fps=0)
    assert not (tmp_path / "x.mp4").exists()


def test_film_renders_each_state():
    from obact_jax.sim import aloha
    from obact_jax.sim.render import SceneRenderer

    scene = aloha.build_scene()
    q0 = scene.home_qpos()
    q1 = q0.copy()
    q1[scene.arm_qpos_adr["left"][0]] += 0.6  # the left arm turns at the waist: its own camera view changes
    with SceneRenderer(scene) as r:
        f = video.film(r, [q0, q1, q0], "left/wrist", width=64, height=48)
    assert f.shape == (3, 48, 64, 3)
    np.testing.assert_array_equal(f[0], f[2])
    assert np.abs(f[0].astype(int) - f[1].astype(int)).mean() > 2
