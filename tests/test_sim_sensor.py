"""Sensor noise: the stereo depth law, holes at edges and at random, colour noise, seeding, the renderer."""

import numpy as np
import pytest

from obact_jax.sim import aloha
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.sensor import SensorNoiseConfig, apply_sensor_noise, depth_edges, sensor_preset

D405 = SensorNoiseConfig.d405()


def _flat(z, shape=(200, 300)):
    return np.full(shape, z, np.float32)


def test_depth_noise_follows_the_stereo_law_and_is_unbiased():
    cfg = SensorNoiseConfig(edge_dropout=0.0, random_dropout=0.0, rgb_sigma=0.0)
    # sigma_z = z^2 * subpixel / (f * b): 1.055 mm at 0.4 m, a quarter of it at 0.2 m
    assert cfg.depth_sigma(0.4) == pytest.approx(0.4**2 * 0.08 / (674.0 * 0.018))
    for z in (0.2, 0.4):
        _, d = apply_sensor_noise(cfg, None, _flat(z), b"flat")
        err = d.astype(np.float64) - z
        assert np.all(d > 0)
        assert np.std(err) == pytest.approx(float(cfg.depth_sigma(z)), rel=0.05), z
        assert abs(np.mean(err)) < 4 * float(cfg.depth_sigma(z)) / np.sqrt(err.size)


def test_holes_at_depth_edges_and_at_random_and_none_read_stays_none():
    depth = _flat(0.4)
    depth[:, 150:] = 0.6  # a 20 cm step: an edge along column 149/150
    depth[:20, :20] = 0.0  # no reading
    _, d = apply_sensor_noise(D405, None, depth, b"step")
    edge = depth_edges(depth, D405.edge_jump_m)
    assert edge[:, 149].all() and edge[:, 150].all() and not edge[:, 100].any()
    assert np.all(d[:20, :20] == 0.0)
    dropped = d == 0
    far = ~edge & (depth > 0)
    # edge pixels: 1 - (1 - 0.5)(1 - 0.02) = 0.51 dropped; elsewhere 0.02
    assert dropped[edge].mean() == pytest.approx(0.51, abs=0.06)
    assert dropped[far].mean() == pytest.approx(0.02, abs=0.005)
    assert np.all(np.isfinite(d)) and d.dtype == np.float32


def test_colour_noise_level_clipping_and_dtype():
    rgb = np.full((100, 100, 3), 128, np.uint8)
    rgb[:50] = 255
    out, _ = apply_sensor_noise(D405, rgb, None, b"rgb")
    assert out.dtype == np.uint8 and out.shape == rgb.shape
    assert np.std(out[50:].astype(float) - 128) == pytest.approx(3.0, rel=0.05)
    assert out[:50].max() == 255 and out[:50].mean() < 255  # clipped at the top, never wrapped around
    assert np.all(rgb[:50] == 255), "the input is not modified"


def test_seeding_is_per_capture_and_streams_are_independent():
    rgb = np.full((40, 60, 3), 100, np.uint8)
    depth = _flat(0.3, (40, 60))
    a_rgb, a_d = apply_sensor_noise(D405, rgb, depth, b"capture-1")
    b_rgb, b_d = apply_sensor_noise(D405, rgb, depth, b"capture-1")
    assert np.array_equal(a_rgb, b_rgb) and np.array_equal(a_d, b_d)
    c_rgb, c_d = apply_sensor_noise(D405, rgb, depth, b"capture-2")
    assert not np.array_equal(a_rgb, c_rgb) and not np.array_equal(a_d, c_d)
    other_seed, _ = apply_sensor_noise(SensorNoiseConfig.d405(seed=1), rgb, depth, b"capture-1")
    assert not np.array_equal(a_rgb, other_seed)
    rgb_only, none = apply_sensor_noise(D405, rgb, None, b"capture-1")
    assert none is None and np.array_equal(rgb_only, a_rgb), "colour noise must not depend on depth being rendered"


def test_off_is_exact_and_bad_settings_raise():
    rgb = np.random.default_rng(0).integers(0, 256, (8, 8, 3), dtype=np.uint8)
    depth = np.random.default_rng(1).uniform(0.2, 0.5, (8, 8)).astype(np.float32)
    off = sensor_preset("off")
    assert off.is_off and not D405.is_off
    o_rgb, o_d = apply_sensor_noise(off, rgb, depth)
    assert np.array_equal(o_rgb, rgb) and np.array_equal(o_d, depth)
    with pytest.raises(ValueError, match="edge_dropout"):
        SensorNoiseConfig(edge_dropout=1.5)
    with pytest.raises(ValueError, match="rgb_sigma"):
        SensorNoiseConfig(rgb_sigma=-1.0)
    with pytest.raises(ValueError, match="subpixel_px"):
        SensorNoiseConfig(subpixel_px=float("nan"))
    with pytest.raises(ValueError, match="seed"):
        SensorNoiseConfig(seed=-1)
    with pytest.raises(ValueError, match="sensor noise"):
        sensor_preset("kinect")
    with pytest.raises(ValueError, match="rgb"):
        apply_sensor_noise(D405, rgb.astype(np.float32), depth)
    with pytest.raises(ValueError, match="share"):
        apply_sensor_noise(D405, rgb, depth[:4])


def test_renderer_reports_the_sensor_image_and_keeps_segmentation_exact():
    box = aloha.ObjectSpec("box", (aloha.GeomSpec("box", (0.03, 0.03, 0.03), rgba=(0.2, 0.6, 0.2, 1)),),
                           pos=(0.0, 0.45, 0.03), free=False)
    scene = aloha.build_scene(objects=[box])
    q = scene.home_qpos()
    with SceneRenderer(scene) as exact, SceneRenderer(scene, sensor=D405) as noisy:
        a = exact.render(q, "left/wrist", width=160, height=120)
        b = noisy.render(q, "left/wrist", width=160, height=120)
        again = noisy.render(q, "left/wrist", width=160, height=120)
        other = noisy.render(q, "right/wrist", width=160, height=120)
        e = exact.render(q, "right/wrist", width=160, height=120)
    assert np.array_equal(a.seg, b.seg), "segmentation stands in for a mask model: no noise"
    assert np.array_equal(b.rgb, again.rgb) and np.array_equal(b.depth, again.depth), "same state, same image"
    kept = (a.depth > 0) & (b.depth > 0)
    assert 0.8 < kept.sum() / (a.depth > 0).sum() < 1.0, "a few holes, not many"
    err = (b.depth - a.depth)[kept]
    assert 0 < np.std(err) < 3 * float(D405.depth_sigma(a.depth[kept].max()))
    assert np.abs(b.rgb.astype(int) - a.rgb.astype(int)).mean() > 1.0
    assert not np.array_equal(other.rgb - e.rgb, b.rgb - a.rgb), "each camera draws its own noise"
    assert SceneRenderer(scene, sensor=SensorNoiseConfig.off()).sensor is None
    with pytest.raises(ValueError, match="sensor"):
        SceneRenderer(scene, sensor="d405")


def test_renderers_of_one_scene_with_other_noise_share_its_gl_contexts():
    box = aloha.ObjectSpec("box", (aloha.GeomSpec("box", (0.03, 0.03, 0.03), rgba=(0.2, 0.6, 0.2, 1)),),
                           pos=(0.0, 0.45, 0.03), free=False)
    scene = aloha.build_scene(objects=[box])
    q = scene.home_qpos()
    other_noise = sensor_preset("d405", seed=7)
    with SceneRenderer(scene) as base, SceneRenderer(scene, sensor=other_noise) as alone:
        robots = [base.with_sensor(D405), base.with_sensor(other_noise), base.with_sensor(None)]
        imgs = [r.render(q, "left/wrist", width=160, height=120) for r in robots]
        want = alone.render(q, "left/wrist", width=160, height=120)
        exact = base.render(q, "left/wrist", width=160, height=120)
        # the same images as renderers of their own: the noise is the sensor's, not the context's
        assert np.array_equal(imgs[1].rgb, want.rgb) and np.array_equal(imgs[1].depth, want.depth)
        assert np.array_equal(imgs[2].rgb, exact.rgb) and robots[2].sensor is None
        assert not np.array_equal(imgs[0].rgb, imgs[1].rgb)
        assert len(base._renderers) == 1  # one context for the three robots and the base, at this size
        robots[0].close()  # frees nothing: the base still renders
        assert np.array_equal(base.render(q, "left/wrist", width=160, height=120).rgb, exact.rgb)
    with pytest.raises(ValueError, match="sensor"):
        base.with_sensor("d405")
