"""Registration of candidate renders to an RGB-D demonstration (active.register) on the synthetic box scene."""

import jax
import numpy as np
import pytest
from test_active_scene import CENTRE, RENDER, TILE_CAPACITY, camera, eye_at, make_scene

from obact_jax.active.register import register_to_demo
from obact_jax.geometry import look_at
from obact_jax.splat import render
from obact_jax.vision import SiftMatcher


def _dist(T_a, T_b):
    d = T_a[:3, :3].T @ T_b[:3, :3]
    return np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]), np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def scene():
    g = make_scene()
    cam = camera(96)
    T_demo = np.asarray(look_at(eye_at(0.37, 44.0, 67.0), CENTRE).as_matrix(), np.float64)
    out = render(g, cam, look_at(eye_at(0.37, 44.0, 67.0), CENTRE).inverse(), tile_capacity=TILE_CAPACITY)
    rgb = np.clip(np.asarray(out.rgb), 0, 1)
    mask = np.asarray(out.features[..., 0]) > 0.5
    depth = np.where(np.asarray(out.alpha) > 0.5, np.asarray(out.depth), 0.0).astype(np.float32)
    return g, cam, T_demo, rgb, mask, depth


def test_registration_jumps_from_grid_candidates_to_the_demo_view(scene):
    g, cam, T_demo, rgb, mask, depth = scene
    # grid neighbours of the demo view, 5-13 cm / 9-24 deg away
    cands = np.stack([np.asarray(look_at(eye_at(r, e, a), CENTRE).as_matrix(), np.float64)
                      for r, e, a in ((0.35, 39.0, 60.0), (0.35, 51.0, 90.0), (0.25, 39.0, 60.0))])
    reg = register_to_demo(jax.random.PRNGKey(0), g, cam, cands, rgb, depth, mask, cam, SiftMatcher(),
                           render=RENDER)
    assert reg.valid.all(), reg
    for i in range(len(cands)):
        before = _dist(cands[i], T_demo)
        after = _dist(reg.T_recon_cam[i], T_demo)
        assert before[0] > 0.04
        assert after[0] < 0.015 and after[1] < 3.0, (i, before, after, reg.num_inliers[i])
        assert np.isclose(reg.jump_m[i], _dist(cands[i], reg.T_recon_cam[i])[0])
    assert (reg.num_inliers >= 8).all() and (reg.num_inliers <= reg.num_matches).all()
    assert np.all(reg.rmse_m < 0.008)
    assert reg.num_overflow == 0
    from obact_jax.splat import RenderConfig
    tiny = register_to_demo(jax.random.PRNGKey(0), g, cam, cands[:1], rgb, depth, mask, cam, SiftMatcher(),
                            render=RenderConfig(tile_capacity=4))
    assert isinstance(tiny.num_overflow, int) and tiny.num_overflow > 0


def test_registration_without_demo_object_is_invalid_and_keeps_the_candidate(scene):
    g, cam, T_demo, rgb, mask, depth = scene
    cands = np.asarray(look_at(eye_at(0.35, 39.0, 60.0), CENTRE).as_matrix(), np.float64)[None]
    reg = register_to_demo(jax.random.PRNGKey(0), g, cam, cands, rgb, depth, np.zeros_like(mask), cam,
                           SiftMatcher(), render=RENDER)
    assert not reg.valid[0] and reg.num_inliers[0] == 0
    np.testing.assert_array_equal(reg.T_recon_cam[0], cands[0])
    # a limit on the jump turns a correct registration into a refused one
    reg2 = register_to_demo(jax.random.PRNGKey(0), g, cam, cands, rgb, depth, mask, cam, SiftMatcher(),
                            render=RENDER, max_jump_m=0.01)
    assert not reg2.valid[0] and reg2.jump_m[0] > 0.01
    np.testing.assert_array_equal(reg2.T_recon_cam[0], cands[0])


def test_registration_rejects_bad_shapes(scene):
    g, cam, T_demo, rgb, mask, depth = scene
    with pytest.raises(ValueError, match="T_recon_cand"):
        register_to_demo(jax.random.PRNGKey(0), g, cam, T_demo, rgb, depth, mask, cam, SiftMatcher())
    with pytest.raises(ValueError, match="demo_depth"):
        register_to_demo(jax.random.PRNGKey(0), g, cam, T_demo[None], rgb, depth[:10], mask, cam, SiftMatcher())
