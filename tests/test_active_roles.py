"""Role assignment: the arm whose exploration views are nearer the demonstration view becomes observer."""

import numpy as np
import pytest
from test_active_scene import CENTRE, TILE_CAPACITY, camera, eye_at, make_scene

from obact_jax.active import assign_roles, render_candidates
from obact_jax.geometry import SE3, look_at


@pytest.fixture(scope="module")
def scene():
    return make_scene(), camera(64)


def views(g, cam, azimuths, elev=35.0, radius=0.35):
    T = look_at(np.stack([eye_at(radius, elev, a) for a in azimuths]), np.broadcast_to(CENTRE, (len(azimuths), 3)))
    r = render_candidates(g, cam, T, batch_size=7, tile_capacity=TILE_CAPACITY)
    return list(r.rgb), list(r.obj_mask)


@pytest.mark.parametrize("seed", range(10))
def test_observer_is_the_arm_nearer_the_demo(scene, seed):
    g, cam = scene
    rng = np.random.default_rng(seed)
    demo_az = rng.uniform(0, 360)
    near = demo_az + np.array([-60.0, 0.0, 60.0]) + rng.uniform(-15, 15, 3)  # one view close to the demo
    far = demo_az + 180.0 + np.array([-60.0, 0.0, 60.0]) + rng.uniform(-15, 15, 3)
    # one batch of 7 renders: the demo plus both arms' exploration views
    imgs, masks = views(g, cam, [demo_az, *near, *far], elev=40.0)
    near_arm, far_arm = ("left", "right") if seed % 2 else ("right", "left")
    arm_images = {"left": None, "right": None}
    arm_masks = {"left": None, "right": None}
    arm_images[near_arm], arm_masks[near_arm] = imgs[1:4], masks[1:4]
    arm_images[far_arm], arm_masks[far_arm] = imgs[4:7], masks[4:7]
    ra = assign_roles(imgs[0], masks[0], arm_images, arm_masks)
    assert ra.valid
    assert ra.observer == near_arm and ra.actor == far_arm, ra.aggregate
    assert ra.view_scores["left"].shape == (3,)
    assert ra.aggregate[near_arm] == pytest.approx(float(ra.view_scores[near_arm].sum()), rel=1e-5)
    ra_max = assign_roles(imgs[0], masks[0], arm_images, arm_masks, aggregate="max")
    assert ra_max.observer == near_arm


def test_no_matches_is_invalid_and_bad_inputs_raise(scene):
    g, cam = scene
    imgs, masks = views(g, cam, [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
    blank = [np.full((64, 64, 3), 0.5, np.float32)] * 3
    ra = assign_roles(imgs[0], masks[0], {"a": blank, "b": blank})
    assert not ra.valid and ra.observer == "a" and ra.aggregate == {"a": 0.0, "b": 0.0}
    with pytest.raises(ValueError, match="two arms"):
        assign_roles(imgs[0], masks[0], {"a": imgs[1:3]})
    with pytest.raises(ValueError, match="aggregate"):
        assign_roles(imgs[0], masks[0], {"a": imgs[1:3], "b": imgs[3:5]}, aggregate="mean")
    with pytest.raises(ValueError, match="arm_masks"):
        assign_roles(imgs[0], masks[0], {"a": imgs[1:3], "b": imgs[3:5]}, {"a": masks[1:3]})
