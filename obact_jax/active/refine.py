"""Gradient view refinement on SE(3) through the differentiable rasteriser (§III-C, eq. 7):

    L(v) = -l1 * sim(phi(I(v) * M_obj(v)), phi(I_demo * M_demo)) + l2 * IoU(M_obj(v), M_grip)

I(v), M_obj(v): the rendered image and soft object mask (label channel) at T_cam_world = v^-1;
phi: ``RefineConfig.features`` (default the descriptor pyramid, DINOv2's stand-in); sim: mask-weighted
cosine similarity.  As in the paper the rendered object is first re-centred in the image plane (onto the
demo mask's centroid), so an error in the estimated object centre does not count as dissimilarity; the
gripper IoU uses the un-shifted mask, since the gripper occludes where the object really is in the image.

Beyond the paper: K starts (the top-k candidates) are refined in parallel (vmap; lax.map on CPU) and the best
final loss wins.  The loop is one jitted ``lax.scan``; kinematic feasibility of the result is
checked on the host afterwards, reverting to the best feasible iterate.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax import optim
from obact_jax.active.candidates import FeasibleFn
from obact_jax.geometry import SE3, Camera
from obact_jax import splat
from obact_jax.splat import Gaussians, RenderConfig
from obact_jax.vision import (DescriptorPyramid, FeatureExtractor, cosine_similarity, mask_centroid, recentre,
                              soft_iou)


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Static settings.  steps: gradient steps; learning_rate: Adam step scale (constant); trans_scale,
    rot_scale: per-step size of the translation (m) and rotation (rad) tangent components relative
    to learning_rate (Adam steps are about lr per coordinate, so these set metres vs radians);
    lambda_sim, lambda_iou: eq. 7's l1, l2; recentre: re-centre the object before phi;
    min_mask_mass: object-mask mass (pixels) below which a view is invalid (object not seen);
    obj_channel: label channel of the Gaussians; features: phi, any ``vision.FeatureExtractor`` (image (H, W, 3)
    -> (h, w, C), pure JAX and differentiable; hashable, e.g. a frozen dataclass: the config is a static
    argument); default the descriptor pyramid (DINOv2's stand-in);
    render: the settings of every render (``splat.RenderConfig``: tile capacity, background, ...);
    parallel: how the K starts run: "vmap" (vectorised; for accelerators), "map" (one after another
    with ``lax.map``: on a CPU this keeps the rasteriser's per-view early exit, which vmap turns
    into computing both branches; measured 3.3x faster here), or "auto" (``render.resolved()``'s
    pose batching: map on CPU, else vmap)."""

    steps: int = 30
    learning_rate: float = 1.0
    trans_scale: float = 0.004
    rot_scale: float = 0.01
    lambda_sim: float = 1.0
    lambda_iou: float = 1.0
    recentre: bool = True
    min_mask_mass: float = 4.0
    obj_channel: int = 0
    features: FeatureExtractor = DescriptorPyramid()
    render: RenderConfig = RenderConfig()
    parallel: str = "auto"

    def __post_init__(self):
        if not isinstance(self.render, RenderConfig):
            raise ValueError(f"RefineConfig.render must be a RenderConfig, got {type(self.render).__name__}")
        if not isinstance(self.features, FeatureExtractor):
            raise ValueError(f"features must be a vision.FeatureExtractor (callable), got "
                             f"{type(self.features).__name__}")
        try:
            hash(self.features)
        except TypeError:
            raise ValueError("features must be hashable (e.g. a frozen dataclass): RefineConfig is a static "
                             "argument") from None
        if self.parallel not in ("auto", "vmap", "map"):
            raise ValueError(f"parallel must be 'auto', 'vmap' or 'map', got {self.parallel!r}")
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        for name in ("learning_rate", "trans_scale", "rot_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.lambda_sim < 0 or self.lambda_iou < 0:
            raise ValueError(f"lambda_sim and lambda_iou must be >= 0, got {self.lambda_sim}, {self.lambda_iou}")


class LossTerms(NamedTuple):
    """loss, sim, iou, mask_mass: () float each; valid: () bool (object visible, all finite);
    num_overflow: () int32, the render's tile overflow (0 = exact)."""

    loss: jax.Array
    sim: jax.Array
    iou: jax.Array
    mask_mass: jax.Array
    valid: jax.Array
    num_overflow: jax.Array


class DemoTarget(NamedTuple):
    """Precomputed demo side of eq. 7: features (h, w, C) of I_demo * M_demo, mask (H, W), centroid (2,)."""

    features: jax.Array
    mask: jax.Array
    centroid: jax.Array


def demo_target(demo_image, demo_mask, config: RefineConfig = RefineConfig()) -> DemoTarget:
    """phi(I_demo * M_demo) and the demo mask centroid.  demo_image: (H, W, 3) in [0, 1];
    demo_mask: (H, W) bool/float."""
    img = jnp.asarray(demo_image, jnp.result_type(float))
    m = jnp.asarray(demo_mask).astype(img.dtype)
    if img.ndim != 3 or img.shape[-1] != 3 or m.shape != img.shape[:2]:
        raise ValueError(f"demo_image must be (H, W, 3) and demo_mask (H, W); got {img.shape}, {m.shape}")
    c = mask_centroid(m)
    centre = jnp.array([img.shape[1] / 2.0, img.shape[0] / 2.0], img.dtype)
    return DemoTarget(config.features(img * m[..., None]), m, jnp.where(c.valid, c.uv, centre))


def view_loss(gaussians: Gaussians, camera: Camera, T_world_cam: SE3, demo: DemoTarget, grip_mask,
              config: RefineConfig = RefineConfig()) -> LossTerms:
    """Eq. 7 at one camera pose.  T_world_cam: SE3 (); grip_mask: (H, W) soft gripper mask.
    Differentiable in T_world_cam; finite for an empty object mask (then valid=False)."""
    out = splat.render(gaussians, camera, T_world_cam.inverse(), config=config.render)
    m = jnp.clip(out.features[..., config.obj_channel], 0.0, 1.0)
    img = out.rgb * m[..., None]
    if config.recentre:
        rc = recentre(img, m, demo.centroid)
        img_c, m_c = rc.image, rc.mask
    else:
        img_c, m_c = img, m
    sim = cosine_similarity(config.features(img_c), demo.features, m_c, demo.mask)
    iou = soft_iou(m, grip_mask)
    loss = -config.lambda_sim * sim + config.lambda_iou * iou
    mass = jnp.sum(m)
    valid = (mass >= config.min_mask_mass) & jnp.isfinite(loss)
    return LossTerms(loss, sim, iou, mass, valid, out.num_overflow)


class _Trace(NamedTuple):
    losses: jax.Array  # (steps + 1,)
    poses: jax.Array  # (steps + 1, 7)
    valid: jax.Array  # (steps + 1,)
    iou: jax.Array  # (steps + 1,)
    overflow: jax.Array  # (steps + 1,) tile overflow of the render at each iterate


def _scale_tangent(scale: jax.Array) -> optim.GradientTransformation:
    # Adam normalises each coordinate, so its step is ~lr in every one; this sets metres vs radians.
    def init(params):
        return optim.EmptyState()

    def update(updates, state, params=None):
        return updates * scale.astype(updates.dtype), state

    return optim.GradientTransformation(init, update)


@functools.partial(jax.jit, static_argnames=("config",))
def _refine_starts(gaussians, camera, starts_wxyz_xyz, demo, grip_mask, config):
    dtype = starts_wxyz_xyz.dtype
    scale = jnp.array([config.trans_scale] * 3 + [config.rot_scale] * 3, dtype)
    # constant steps (a cosine decay measured worse from far starts); overshoot near the optimum is
    # harmless because each start keeps its lowest-loss iterate
    opt = optim.se3_optimizer(optim.chain(optim.adam(config.learning_rate), _scale_tangent(scale)))

    def terms(pose):
        return view_loss(gaussians, camera, pose, demo, grip_mask, config)

    def one_start(q0):
        pose0 = SE3(q0)

        def step(carry, _):
            pose, state = carry

            def f(delta):
                t = terms(pose @ SE3.exp(delta))
                return t.loss, t

            (loss, t), g = jax.value_and_grad(f, has_aux=True)(jnp.zeros((6,), dtype))
            # a non-finite gradient (should not happen) must not poison the pose: skip the step
            g = jnp.where(jnp.all(jnp.isfinite(g)), g, 0.0)
            new_pose, state = opt.update(g, state, pose)
            return (new_pose, state), (loss, pose.wxyz_xyz, t.valid, t.iou, t.num_overflow)

        (last, _), (losses, poses, valid, iou, overflow) = jax.lax.scan(step, (pose0, opt.init(pose0)), None,
                                                                        length=config.steps)
        t_last = terms(last)
        return _Trace(
            losses=jnp.concatenate([losses, t_last.loss[None]]),
            poses=jnp.concatenate([poses, last.wxyz_xyz[None]]),
            valid=jnp.concatenate([valid, t_last.valid[None]]),
            iou=jnp.concatenate([iou, t_last.iou[None]]),
            overflow=jnp.concatenate([overflow, t_last.num_overflow[None]]),
        )

    parallel = config.parallel
    if parallel == "auto":
        parallel = config.render.resolved().pose_batching
    if parallel == "map":
        return jax.lax.map(one_start, starts_wxyz_xyz)
    return jax.vmap(one_start)(starts_wxyz_xyz)


@dataclasses.dataclass(frozen=True)
class RefineResult:
    """Host record of a multi-start refinement (K starts, S = steps).

    pose: SE3 () chosen T_world_cam; loss: float, its eq.-7 loss (inf if non-finite); start: int, which start won;
    step: int, which iterate of that start was kept (each start keeps its lowest-loss usable
    iterate: S = the last one, 0 = the start itself);
    initial_losses, final_losses: (K,) loss at each start's first / kept iterate (final <= initial
    whenever the start is usable);
    loss_curves: (K, S + 1) loss at every iterate (index 0 = the start pose);
    iou_curves: (K, S + 1) object/gripper soft IoU at every iterate;
    iterates: SE3 (K, S + 1) every iterate; final_poses: SE3 (K,) each start's chosen iterate;
    reverted: (K,) bool, the last iterate was infeasible (so an earlier feasible one was kept);
    num_overflow: int, the largest tile overflow of any render (every start and iterate; 0 = exact);
    valid: False if no start gives a finite loss with the object visible at a feasible pose;
    reason: '' or why not valid."""

    pose: SE3
    loss: float
    start: int
    step: int
    initial_losses: np.ndarray
    final_losses: np.ndarray
    loss_curves: np.ndarray
    iou_curves: np.ndarray
    iterates: SE3
    final_poses: SE3
    reverted: np.ndarray
    num_overflow: int
    valid: bool
    reason: str


def refine_views(
    gaussians: Gaussians,
    camera: Camera,
    starts: SE3,
    demo_image,
    demo_mask,
    grip_mask=None,
    *,
    config: RefineConfig = RefineConfig(),
    feasible_fn: FeasibleFn | None = None,
) -> RefineResult:
    """Refine K start poses in parallel by eq. 7 and keep the best.

    gaussians: scene with the object label in ``features[:, config.obj_channel]``; camera: H x W;
    starts: SE3 (K,) or () camera poses T_world_cam (e.g. the top-k scored candidates);
    demo_image: (H, W, 3) in [0, 1]; demo_mask: (H, W); grip_mask: (H, W) soft gripper mask of the
    observer's wrist camera (None = no gripper term); feasible_fn: T_world_cam (B,) -> (B,) bool,
    checked on the host after the jitted loop: a start whose final pose is infeasible falls back to
    its lowest-loss feasible iterate.  Raises ValueError on malformed inputs; degenerate ones
    (object not visible, NaN) give valid=False, never NaN poses.
    """
    if not isinstance(starts, SE3):
        raise ValueError(f"starts must be an SE3, got {type(starts).__name__}")
    if starts.batch_shape == ():
        starts = SE3(starts.wxyz_xyz[None])
    if len(starts.batch_shape) != 1:
        raise ValueError(f"starts must have batch shape (K,), got {starts.batch_shape}")
    q = np.asarray(starts.wxyz_xyz)
    if not np.all(np.isfinite(q)):
        raise ValueError("starts has non-finite values")
    if not 0 <= config.obj_channel < gaussians.num_features:
        raise ValueError(f"config.obj_channel must index gaussians.features (C={gaussians.num_features})")
    h, w = camera.height, camera.width
    dtype = gaussians.means.dtype
    demo_image = np.asarray(demo_image)
    if demo_image.shape != (h, w, 3):
        raise ValueError(f"demo_image must have shape {(h, w, 3)} (the camera's), got {demo_image.shape}")
    if demo_image.dtype == np.uint8:
        demo_image = demo_image.astype(np.float32) / 255.0
    demo_mask = np.asarray(demo_mask)
    if demo_mask.shape != (h, w):
        raise ValueError(f"demo_mask must have shape {(h, w)}, got {demo_mask.shape}")
    grip = np.zeros((h, w), np.float32) if grip_mask is None else np.asarray(grip_mask, np.float32)
    if grip.shape != (h, w) or not np.all(np.isfinite(grip)):
        raise ValueError(f"grip_mask must be a finite (H, W) = {(h, w)} mask, got {grip.shape}")
    demo = demo_target(demo_image.astype(dtype), demo_mask.astype(dtype), config)
    tr = jax.device_get(_refine_starts(gaussians, camera, jnp.asarray(q, dtype), demo, jnp.asarray(grip, dtype),
                                       config))
    losses = np.asarray(tr.losses)
    ok = np.asarray(tr.valid) & np.isfinite(losses) & np.all(np.isfinite(tr.poses), axis=-1)
    k, s1 = losses.shape
    iters = np.asarray(tr.poses)
    if feasible_fn is not None:
        feas = np.asarray(feasible_fn(SE3(jnp.asarray(iters.reshape(-1, 7))))).reshape(k, s1).astype(bool)
    else:
        feas = np.ones((k, s1), bool)
    # Each start ends at its lowest-loss usable (visible, finite, feasible) iterate: with a fixed
    # step count the last iterate may have stepped past the optimum, and an infeasible final pose
    # must fall back to a reachable one.  Ties prefer the later iterate.
    usable = ok & feas
    chosen = np.full((k,), s1 - 1)
    for i in range(k):
        if usable[i].any():
            masked = np.where(usable[i], losses[i], np.inf)[::-1]
            chosen[i] = s1 - 1 - int(np.argmin(masked))
    reverted = ok[:, -1] & ~feas[:, -1]
    final = losses[np.arange(k), chosen]
    good = usable[np.arange(k), chosen]
    final_q = iters[np.arange(k), chosen]
    if good.any():
        best = int(np.argmin(np.where(good, final, np.inf)))
        valid, reason = True, ""
    else:
        best = 0
        valid = False
        reason = ("object not visible (empty object mask) or non-finite loss" if not ok.any()
                  else "no kinematically feasible iterate")
    # Never hand back a NaN pose: an unusable result falls back to the start itself.
    pose_q = final_q[best] if np.all(np.isfinite(final_q[best])) else q[best]
    return RefineResult(
        pose=SE3(jnp.asarray(pose_q)), loss=float(final[best]) if np.isfinite(final[best]) else float("inf"),
        start=best, step=int(chosen[best]),
        initial_losses=losses[:, 0], final_losses=final, loss_curves=losses, iou_curves=np.asarray(tr.iou),
        iterates=SE3(jnp.asarray(iters)), final_poses=SE3(jnp.asarray(final_q)), reverted=reverted,
        num_overflow=int(np.max(tr.overflow)), valid=valid, reason=reason,
    )
