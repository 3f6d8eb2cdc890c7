"""Hemisphere candidates: count, look-at geometry, valid rotations, image up = world up, feasibility mask."""

import numpy as np
import pytest

from obact_jax.active import CandidateConfig, filter_feasible, hemisphere_candidates
from obact_jax.geometry import Camera, project

CENTRE = np.array([0.1, -0.2, 0.05])


def test_default_count_and_grid():
    cfg = CandidateConfig()
    c = hemisphere_candidates(CENTRE, cfg)
    assert c.count == cfg.count >= 200
    assert c.T_world_cam.batch_shape == (c.count,)
    assert c.num_feasible == c.count
    d = np.linalg.norm(np.asarray(c.eye) - CENTRE, axis=1)
    np.testing.assert_allclose(d, np.asarray(c.radius), atol=1e-5)
    el = np.arcsin((np.asarray(c.eye)[:, 2] - CENTRE[2]) / d)
    np.testing.assert_allclose(el, np.asarray(c.elevation), atol=1e-4)
    assert set(np.round(np.degrees(np.asarray(c.elevation)), 3)) == set(cfg.elevations_deg)
    # all eyes distinct
    assert len(np.unique(np.round(np.asarray(c.eye), 5), axis=0)) == c.count


def test_every_candidate_looks_at_the_centre():
    c = hemisphere_candidates(CENTRE, CandidateConfig(radii=(0.2, 0.5), elevations_deg=(0.0, 30.0, 85.0),
                                                      azimuths_deg=(0.0, 45.0, 170.0, 300.0)))
    cam = Camera.from_fovy(60.0, 64, 48)
    p_cam = np.asarray(c.T_world_cam.inverse().apply(np.broadcast_to(CENTRE, (c.count, 3)).astype(np.float32)))
    assert np.all(p_cam[:, 2] > 0.19), "centre must be in front of every camera"
    uv = np.asarray(project(cam, p_cam)[0])
    np.testing.assert_allclose(uv, np.broadcast_to([32.0, 24.0], uv.shape), atol=1e-2)


def test_rotations_valid_and_image_up_is_world_up():
    c = hemisphere_candidates(CENTRE)
    m = np.asarray(c.T_world_cam.as_matrix())
    R = m[:, :3, :3]
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(c.T_world_cam.wxyz_xyz)[:, :4], axis=1), 1.0, atol=1e-5)
    # OpenCV: image x (right) is horizontal, image y (down) points against world z
    assert np.all(np.abs(R[:, 2, 0]) < 1e-5)
    assert np.all(R[:, 2, 1] < 0)
    np.testing.assert_allclose(m[:, :3, 3], np.asarray(c.eye), atol=1e-6)


def test_feasible_mask_respected_and_shapes_static():
    c = hemisphere_candidates(CENTRE)

    def high_and_front(T):  # a stand-in for batched IK: reachable if high enough and in front (+x)
        t = np.asarray(T.translation())
        return (t[:, 2] > 0.2) & (t[:, 0] > CENTRE[0])

    f = filter_feasible(c, high_and_front)
    expect = high_and_front(c.T_world_cam)
    assert f.count == c.count and f.T_world_cam.batch_shape == c.T_world_cam.batch_shape
    np.testing.assert_array_equal(np.asarray(f.feasible), expect)
    assert 0 < f.num_feasible < c.count
    # filters compose (AND), None keeps everything
    g = filter_feasible(f, lambda T: np.asarray(T.translation())[:, 1] > CENTRE[1])
    np.testing.assert_array_equal(np.asarray(g.feasible), expect & (np.asarray(c.eye)[:, 1] > CENTRE[1]))
    assert filter_feasible(c, None) is c


def test_bad_inputs_raise():
    c = hemisphere_candidates(CENTRE)
    with pytest.raises(ValueError, match="feasible_fn"):
        filter_feasible(c, lambda T: np.ones((3,), bool))
    with pytest.raises(ValueError, match="elevations_deg"):
        CandidateConfig(elevations_deg=(90.0,))
    with pytest.raises(ValueError, match="radii"):
        CandidateConfig(radii=(0.0,))
    with pytest.raises(ValueError, match="centre"):
        hemisphere_candidates(np.zeros(2))
    with pytest.raises(ValueError, match="centre"):
        hemisphere_candidates(np.array([0.0, np.nan, 0.0]))
