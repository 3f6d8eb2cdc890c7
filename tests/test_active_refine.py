"""Eq.-7 view refinement through the rasteriser on a synthetic scene (multi-start, vmapped, scanned)."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from test_active_scene import CENTRE, RENDER, TILE_CAPACITY, camera, demo_view, eye_at, make_scene

from obact_jax.active import RefineConfig, refine_views
from obact_jax.geometry import SE3, look_at, pose_distance
from obact_jax.vision import disk_mask, mask_centroid

# One config and K = 3 starts everywhere, so the jitted loop compiles once for the whole file.
CFG = RefineConfig(steps=12, render=RENDER)
K = 3
GRIP_UV = (33.0, 34.0)


@pytest.fixture(scope="module")
def scene():
    g = make_scene()
    cam = camera(48)  # small so the file stays fast on 2 shared cores
    T_demo, rgb, mask = demo_view(g, cam)
    return g, cam, T_demo, rgb, mask


def perturbed_starts(seed):
    """Look-at views about 10 deg / 3 cm from the demo view (orbit + radius + aim-point jitter)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(K):
        e = eye_at(0.35 + rng.uniform(-0.03, 0.03), 39.0 + rng.uniform(-8, 8), 60.0 + rng.uniform(-10, 10))
        out.append(np.asarray(look_at(e, CENTRE + rng.uniform(-0.01, 0.01, 3)).wxyz_xyz))
    return SE3(jnp.asarray(np.stack(out), jnp.float32))


def stack(*poses):
    return SE3(jnp.stack([p.wxyz_xyz for p in poses]))


def test_refinement_lowers_loss_and_approaches_demo(scene):
    g, cam, T_demo, rgb, mask = scene
    starts = perturbed_starts(0)
    r = refine_views(g, cam, starts, rgb, mask, None, config=CFG)
    assert r.valid, r.reason
    assert r.loss_curves.shape == (K, CFG.steps + 1) and r.iterates.batch_shape == (K, CFG.steps + 1)
    assert np.all(np.isfinite(r.loss_curves))
    # every start improves, by a margin
    assert np.all(r.final_losses < r.initial_losses - 1e-3), (r.initial_losses, r.final_losses)
    # the best final loss is the one chosen
    assert r.start == int(np.argmin(r.final_losses)) and r.loss == pytest.approx(float(r.final_losses.min()))
    d0 = np.asarray(pose_distance(starts, T_demo))
    d1 = np.asarray(pose_distance(r.final_poses, T_demo))
    assert np.count_nonzero(d1 < d0) >= 2, (d0, d1)
    np.testing.assert_allclose(np.asarray(r.pose.wxyz_xyz), np.asarray(r.final_poses.wxyz_xyz)[r.start])
    assert not r.reverted.any() and 0 < r.step <= CFG.steps
    assert r.num_overflow == 0


def test_refinement_reports_tile_overflow(scene):
    import dataclasses

    from obact_jax.splat import RenderConfig
    g, cam, T_demo, rgb, mask = scene
    tiny = dataclasses.replace(CFG, steps=1, render=RenderConfig(tile_capacity=4))
    r = refine_views(g, cam, T_demo, rgb, mask, None, config=tiny)
    assert isinstance(r.num_overflow, int) and r.num_overflow > 0


def test_gripper_term_moves_object_out_of_the_gripper_mask(scene):
    g, cam, T_demo, rgb, mask = scene
    # a gripper blob in the lower right, overlapping the object at the demo view
    grip = disk_mask(48, 48, GRIP_UV, 12)
    away = look_at(np.array([0.3, 0.3, 0.3]), np.array([1.0, 1.0, 0.3]))  # sees no object
    r = refine_views(g, cam, stack(T_demo, T_demo, away), rgb, mask, grip, config=CFG)
    assert r.valid and r.start in (0, 1)
    iou0, iou1 = r.iou_curves[0, 0], r.iou_curves[0, -1]
    assert iou0 > 0.05, "the gripper mask must overlap the object at the start"
    assert iou1 < 0.5 * iou0, (iou0, iou1)
    # the demo view matches itself: L = -sim + IoU with sim ~ 1 at iterate 0
    assert -1.0001 < r.loss_curves[0, 0] - iou0 < -0.97
    assert r.final_losses[0] < r.initial_losses[0]
    # the object's centroid moved away from the gripper blob's centre
    from obact_jax.splat import render
    m0 = render(g, cam, T_demo.inverse(), tile_capacity=TILE_CAPACITY).features[..., 0]
    m1 = render(g, cam, r.pose.inverse(), tile_capacity=TILE_CAPACITY).features[..., 0]
    c0, c1 = np.asarray(mask_centroid(m0).uv), np.asarray(mask_centroid(m1).uv)
    assert np.linalg.norm(c1 - GRIP_UV) > np.linalg.norm(c0 - GRIP_UV) + 1.0
    # the start that never sees the object is flagged, finite, and not chosen
    assert np.all(np.isfinite(r.loss_curves[2])) and r.final_losses[2] > r.final_losses[r.start]


def test_empty_object_mask_is_invalid_not_nan(scene):
    g, cam, _, rgb, mask = scene
    away = look_at(np.array([0.3, 0.3, 0.3]), np.array([1.0, 1.0, 0.3]))
    r = refine_views(g, cam, stack(away, away, away), rgb, mask, None, config=CFG)
    assert not r.valid and "empty object mask" in r.reason
    assert np.all(np.isfinite(np.asarray(r.pose.wxyz_xyz)))
    assert np.all(np.isfinite(r.loss_curves)) and np.all(np.isfinite(np.asarray(r.iterates.wxyz_xyz)))
    assert r.loss == r.loss  # not NaN


def test_infeasible_final_pose_reverts_to_best_feasible_iterate(scene):
    g, cam, T_demo, rgb, mask = scene
    starts = perturbed_starts(1)
    t_start = np.asarray(starts.translation())

    def near_start(T):  # reachable only within 1 cm of some start's position
        t = np.asarray(T.translation())
        return np.min(np.linalg.norm(t[:, None, :] - t_start[None], axis=-1), axis=1) < 0.01

    r = refine_views(g, cam, starts, rgb, mask, None, config=CFG, feasible_fn=near_start)
    assert r.valid
    assert near_start(SE3(r.pose.wxyz_xyz[None]))[0]
    assert near_start(r.final_poses).all()
    assert r.reverted.any(), "the free optimum moves > 1 cm, so some start must have been reverted"
    assert np.all(r.final_losses <= r.initial_losses + 1e-6)
    np.testing.assert_allclose(r.final_losses, r.loss_curves[np.arange(K), [int(np.argmin(
        np.where(near_start(SE3(r.iterates.wxyz_xyz[i])), r.loss_curves[i], np.inf))) for i in range(K)]])
    for i in np.nonzero(r.reverted)[0]:  # the revert picks the lowest-loss feasible iterate
        feas = near_start(SE3(r.iterates.wxyz_xyz[i]))
        assert r.final_losses[i] == pytest.approx(r.loss_curves[i][feas].min())


def test_bad_inputs_raise(scene):
    g, cam, T_demo, rgb, mask = scene
    with pytest.raises(ValueError, match="demo_image"):
        refine_views(g, cam, T_demo, rgb[:16], mask, config=CFG)
    with pytest.raises(ValueError, match="grip_mask"):
        refine_views(g, cam, T_demo, rgb, mask, np.zeros((8, 8)), config=CFG)
    with pytest.raises(ValueError, match="starts"):
        refine_views(g, cam, SE3(jnp.full((2, 7), jnp.nan)), rgb, mask, config=CFG)
    with pytest.raises(ValueError, match="steps"):
        RefineConfig(steps=0)


@pytest.mark.slow
def test_vmap_and_map_over_starts_agree(scene):
    import dataclasses

    g, cam, T_demo, rgb, mask = scene
    starts = perturbed_starts(2)
    a = refine_views(g, cam, starts, rgb, mask, None, config=dataclasses.replace(CFG, parallel="map"))
    b = refine_views(g, cam, starts, rgb, mask, None, config=dataclasses.replace(CFG, parallel="vmap"))
    np.testing.assert_allclose(a.loss_curves, b.loss_curves, atol=2e-4)
    # float32 reassociation under vmap, amplified by Adam's normalisation of near-zero gradients over
    # 12 steps, moves poses by a few 1e-4 (measured 3.6e-4); the losses agree to 2e-4
    np.testing.assert_allclose(np.asarray(a.iterates.wxyz_xyz), np.asarray(b.iterates.wxyz_xyz), atol=2e-3)


@dataclasses.dataclass(frozen=True)
class _Luma:
    """A minimal FeatureExtractor: one channel, the grey level (hashable, so a RefineConfig can carry it)."""

    def __call__(self, image):
        return jnp.mean(image, axis=-1, keepdims=True)


def test_the_feature_extractor_of_the_config_is_phi(scene):
    from obact_jax.active import demo_target, view_loss
    from obact_jax.vision import DescriptorPyramid
    g, cam, T_demo, rgb, mask = scene
    assert CFG.features == DescriptorPyramid()  # the default: the descriptor pyramid
    luma = dataclasses.replace(CFG, features=_Luma())
    target = demo_target(rgb, mask, luma)
    assert target.features.shape == (*mask.shape, 1)  # phi(I_demo * M_demo) is the plugged-in extractor's
    np.testing.assert_allclose(np.asarray(target.features[..., 0]),
                               np.asarray(jnp.mean(rgb * mask[..., None], -1)), atol=1e-6)
    t = view_loss(g, cam, T_demo, target, jnp.zeros(mask.shape), luma)
    assert bool(t.valid) and float(t.sim) > 0.8  # the demo view matches itself
    assert float(t.sim) != pytest.approx(float(view_loss(g, cam, T_demo, demo_target(rgb, mask, CFG),
                                                         jnp.zeros(mask.shape), CFG).sim), abs=1e-4)
    with pytest.raises(ValueError, match="FeatureExtractor"):
        RefineConfig(features="pyramid")
    with pytest.raises(ValueError, match="hashable"):
        RefineConfig(features=_Unhashable())


class _Unhashable:
    __hash__ = None

    def __call__(self, image):
        return image
