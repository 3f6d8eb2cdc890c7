"""Candidate scoring: rendered candidates matched against a demonstration view of a synthetic scene."""

import numpy as np
import pytest
from test_active_scene import CENTRE, RENDER, TILE_CAPACITY, camera, demo_view, make_scene

from obact_jax.active import INFEASIBLE_SCORE, filter_feasible, hemisphere_candidates, score_candidates
from obact_jax.geometry import pose_distance
from obact_jax.splat import RenderConfig, render


@pytest.fixture(scope="module")
def setup():
    g = make_scene()
    cam = camera(64)
    # off the candidate grid (r 0.37, el 44, az 67 vs the grid's 0.35 / 39, 51 / 60, 90)
    T_demo, rgb, mask = demo_view(g, cam, radius=0.37, elev=44.0, azim=67.0)
    cands = hemisphere_candidates(CENTRE)
    sc = score_candidates(g, cam, cands, rgb, mask, render=RENDER)
    return g, cam, T_demo, rgb, mask, cands, sc


def test_nearest_candidate_scores_top3(setup):
    g, cam, T_demo, rgb, mask, cands, sc = setup
    assert sc.valid, sc.reason
    d = np.asarray(pose_distance(cands.T_world_cam, T_demo))
    nearest = int(np.argmin(d))
    assert nearest in sc.order[:3], (nearest, sc.order[:5], sc.scores[sc.order[:5]], sc.scores[nearest])
    # the chosen start is close to the demo view, and scores separate near from far views
    assert d[sc.best_index] < 0.35
    far = d > 1.0
    assert sc.scores[sc.best_index] > 3.0 * np.median(sc.scores[far])
    assert np.all(np.isfinite(sc.scores)) and np.all(sc.scores >= 0)
    assert sc.scores.shape == (cands.count,) and sc.renders.rgb.shape == (cands.count, 64, 64, 3)


def test_batched_renders_equal_single_renders(setup):
    g, cam, _, _, _, cands, sc = setup
    b = sc.renders.rgb.shape[0]
    for i in (0, b - 1):  # the last one sits in the padded final batch
        out = render(g, cam, cands.T_world_cam[i].inverse(), tile_capacity=TILE_CAPACITY)
        np.testing.assert_allclose(sc.renders.rgb[i], np.clip(np.asarray(out.rgb), 0, 1), atol=1e-4)
        np.testing.assert_array_equal(sc.renders.obj_mask[i], np.asarray(out.features[..., 0]) > 0.5)
    assert np.all(sc.renders.num_overflow == 0) and sc.num_overflow == 0
    assert sc.renders.obj_mask.any(axis=(1, 2)).all()  # every candidate sees the object


def test_infeasible_candidates_are_never_chosen(setup):
    g, cam, T_demo, rgb, mask, cands, sc = setup
    top = set(sc.order[:5].tolist())
    keep = np.array([i not in top for i in range(cands.count)])
    f = filter_feasible(cands, lambda T: keep)
    sc2 = score_candidates(g, cam, f, rgb, mask, render=RENDER)
    assert sc2.valid
    assert np.all(sc2.scores[~keep] == INFEASIBLE_SCORE)
    assert keep[sc2.best_index]
    # only the feasible candidates are rendered; the others' rows stay empty
    np.testing.assert_array_equal(sc2.renders.rendered, keep)
    assert not sc2.renders.rgb[~keep].any() and sc2.renders.num_rendered == int(keep.sum())
    np.testing.assert_allclose(sc2.renders.rgb[keep], sc.renders.rgb[keep], atol=1e-6)
    np.testing.assert_allclose(sc2.scores[keep], sc.scores[keep], rtol=1e-5)  # deterministic matcher
    assert all(keep[i] for i in sc2.top_k(10))
    none = filter_feasible(cands, lambda T: np.zeros((cands.count,), bool))
    sc3 = score_candidates(g, cam, none, rgb, mask, render=RENDER)
    assert not sc3.valid and "feasible" in sc3.reason and sc3.top_k(3).size == 0


def test_overflow_of_the_candidate_renders_is_reported(setup):
    import jax

    g, cam, _, rgb, mask, cands, _ = setup
    few = jax.tree_util.tree_map(lambda x: x[:4], cands)
    sc = score_candidates(g, cam, few, rgb, mask, batch_size=4, render=RenderConfig(tile_capacity=8))
    assert isinstance(sc.num_overflow, int)
    assert sc.num_overflow == int(sc.renders.num_overflow.max()) > 0


def test_bad_inputs_raise(setup):
    g, cam, _, rgb, mask, cands, _ = setup
    with pytest.raises(ValueError, match="demo_mask"):
        score_candidates(g, cam, cands, rgb, mask[:10])
    with pytest.raises(ValueError, match="obj_channel"):
        score_candidates(g, cam, cands, rgb, mask, obj_channel=3)


def test_threaded_batches_render_the_same_images(setup):
    import jax

    from obact_jax.active.score import render_candidates
    g, cam, _, _, _, cands, _ = setup
    few = jax.tree_util.tree_map(lambda x: x[:7], cands)  # 7 poses in batches of 2: three threads, a padded last
    one = render_candidates(g, cam, few.T_world_cam, batch_size=2, render=RENDER, threads=1)
    many = render_candidates(g, cam, few.T_world_cam, batch_size=2, render=RENDER, threads=3)
    for a, b in ((one.rgb, many.rgb), (one.obj_mask, many.obj_mask), (one.alpha, many.alpha),
                 (one.num_overflow, many.num_overflow)):
        assert a.shape[0] == 7
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="threads"):
        render_candidates(g, cam, few.T_world_cam, render=RENDER, threads=0)
