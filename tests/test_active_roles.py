"""Role assignment: the arm whose exploration views are nearer the demonstration view becomes observer."""

import jax
import numpy as np
import pytest
from test_active_scene import CENTRE, RENDER, TILE_CAPACITY, camera, eye_at, make_scene

from obact_jax.active import RoleAssignment, assign_roles, locate_demo_view, reassign_by_location, render_candidates
from obact_jax.geometry import look_at
from obact_jax.splat import render
from obact_jax.vision import SiftMatcher


@pytest.fixture(scope="module")
def scene():
    return make_scene(), camera(64)


def views(g, cam, azimuths, elev=35.0, radius=0.35):
    T = look_at(np.stack([eye_at(radius, elev, a) for a in azimuths]), np.broadcast_to(CENTRE, (len(azimuths), 3)))
    r = render_candidates(g, cam, T, batch_size=7, render=RENDER)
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


def _rgbd(g, cam, T):
    out = render(g, cam, T.inverse(), tile_capacity=TILE_CAPACITY)
    alpha = np.asarray(out.alpha)
    return (np.clip(np.asarray(out.rgb), 0, 1), np.where(alpha > 0.5, np.asarray(out.depth), 0.0).astype(np.float32),
            np.asarray(out.features[..., 0]) > 0.5)


def test_located_demo_view_overrides_a_misleading_match_score():
    """The demo camera is found from the best-registering exploration view (within 1.5 cm), and the
    observer becomes the arm nearer to it even when the match score (here: a faked one) says otherwise."""
    g, cam = make_scene(), camera(96)
    T_demo = look_at(eye_at(0.36, 42.0, 70.0), CENTRE)
    d_rgb, d_dep, d_mask = _rgbd(g, cam, T_demo)
    arms = {"left": (40.0, 100.0, 160.0), "right": (220.0, 280.0, 340.0)}
    views, eyes = [], {}
    for arm, azs in arms.items():
        eyes[arm] = np.stack([eye_at(0.35, 38.0, a) for a in azs])
        for a in azs:
            T = look_at(eye_at(0.35, 38.0, a), CENTRE)
            views.append((*_rgbd(g, cam, T), cam, np.asarray(T.as_matrix(), np.float64)))
    loc = locate_demo_view(jax.random.PRNGKey(0), d_rgb, d_dep, d_mask, cam, views, matcher=SiftMatcher())
    assert loc.valid and loc.view in (0, 1) and loc.num_inliers >= 8
    assert np.linalg.norm(loc.T_world_cam[:3, 3] - np.asarray(T_demo.translation())) < 0.015
    wrong = RoleAssignment("right", "left", {"left": np.zeros(3), "right": np.ones(3)}, {"left": 0.0, "right": 3.0},
                           True, "")
    fixed = reassign_by_location(wrong, loc, eyes)
    assert (fixed.observer, fixed.actor, fixed.method) == ("left", "right", "location")
    assert fixed.view_scores is wrong.view_scores  # the static baseline still picks views by match score
    # no registration (no object in the demo) leaves the match-score roles as they were
    none = locate_demo_view(jax.random.PRNGKey(0), d_rgb, d_dep, np.zeros_like(d_mask), cam, views)
    assert not none.valid and none.view == -1
    assert reassign_by_location(wrong, none, eyes) is wrong
    with pytest.raises(ValueError, match="arm_eyes"):
        reassign_by_location(wrong, loc, {"left": eyes["left"]})



def test_pipeline_roles_option_is_checked():
    from obact_jax.active import PipelineConfig

    assert PipelineConfig().roles == "location"  # beyond the paper: 18/20 nearer arm vs 15/20 by match score
    assert PipelineConfig(roles="match").roles == "match"
    with pytest.raises(ValueError, match="roles"):
        PipelineConfig(roles="nearest")
    from obact_jax.active.roles import exploration_roles
    with pytest.raises(ValueError, match="method"):
        exploration_roles(jax.random.PRNGKey(0), None, None, method="nearest")


def test_reassign_by_reach_swaps_only_when_the_observer_alone_reaches():
    from obact_jax.active.roles import DemoLocation, exploration_roles, reassign_by_reach
    from obact_jax.geometry import host

    roles = RoleAssignment("left", "right", {"left": np.ones(3), "right": np.zeros(3)}, {"left": 3.0, "right": 0.0},
                           True, "", method="location")
    T_cam = host.pose(None, (0.0, 0.3, 0.4))
    loc = DemoLocation(T_cam, 1, 20, True)
    T_cam_ee = np.stack([host.pose(None, (0.0, 0.0, z)) for z in (0.2, 0.3)])
    asked = []

    def reach_if(arms_ok):
        def reach(arm, T_world_ee):
            asked.append(arm)
            # the keyframes arrive in the world through the located demo camera
            np.testing.assert_allclose(T_world_ee[:, :3, 3], [[0.0, 0.3, 0.6], [0.0, 0.3, 0.7]], atol=1e-12)
            return np.array([arm in arms_ok, True])
        return reach

    swapped = reassign_by_reach(roles, loc, T_cam_ee, reach_if({"left"}))
    assert (swapped.observer, swapped.actor, swapped.method) == ("right", "left", "reach")
    assert swapped.view_scores is roles.view_scores
    assert reassign_by_reach(roles, loc, T_cam_ee, reach_if({"left", "right"})) is roles  # the actor reaches
    assert reassign_by_reach(roles, loc, T_cam_ee, reach_if(set())) is roles  # neither: no help in swapping
    asked.clear()
    assert reassign_by_reach(roles, DemoLocation(np.eye(4), -1, 0, False), T_cam_ee, reach_if(set())) is roles
    assert asked == []  # no location: nothing known about where the keyframes are
    with pytest.raises(ValueError, match="reach"):
        exploration_roles(jax.random.PRNGKey(0), None, None, method="reach")
