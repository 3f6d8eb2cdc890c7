"""evaluate.views.observed_surface_mask: which pixels of a capture show surface another capture saw."""

import numpy as np
import pytest

from obact_jax.evaluate.views import observed_surface_mask
from obact_jax.geometry import Camera

CAM = Camera.create(50.0, 50.0, 20.0, 15.0, 40, 30)  # 43.6 x 33.4 deg


def _pose(x):
    T = np.eye(4)
    T[0, 3] = x
    return T


def _plane_depth(z=1.0):
    return np.full((CAM.height, CAM.width), z)


def test_seen_where_the_frusta_overlap_on_a_plane():
    # two cameras 0.3 m apart looking down +z at the plane z = 1: camera A sees x in [-0.4, 0.4]; camera B's
    # pixels with plane points x > 0.4 (world) lie outside A's image, so A never saw them
    seen = observed_surface_mask(_plane_depth(), CAM, _pose(0.3), [(_plane_depth(), CAM, _pose(0.0))])
    u = np.arange(CAM.width) + 0.5
    x_world = 0.3 + (u - 20.0) / 50.0  # plane point of each column
    expect_cols = x_world < 0.4 - 1e-9
    assert np.array_equal(seen, np.broadcast_to(expect_cols, seen.shape))
    assert 0 < seen.mean() < 1


def test_a_closer_surface_in_the_seeing_view_hides_the_point():
    d_a = _plane_depth()
    d_a[:, :10] = 0.5  # something in front of the plane on A's left
    seen = observed_surface_mask(_plane_depth(), CAM, _pose(0.0), [(d_a, CAM, _pose(0.0))])
    assert not seen[:, :10].any() and seen[:, 10:].all()
    # a second seeing capture that has the plane unobstructed there restores it
    seen2 = observed_surface_mask(_plane_depth(), CAM, _pose(0.0), [(d_a, CAM, _pose(0.0)),
                                                                    (_plane_depth(), CAM, _pose(0.0))])
    assert seen2.all()


def test_missing_depth_is_never_seen_and_shapes_are_checked():
    d = _plane_depth()
    d[0, 0] = 0.0
    seen = observed_surface_mask(d, CAM, _pose(0.0), [(_plane_depth(), CAM, _pose(0.0))])
    assert not seen[0, 0] and seen.sum() == seen.size - 1
    with pytest.raises(ValueError, match="depth"):
        observed_surface_mask(np.ones((5, 5)), CAM, _pose(0.0), [])
