"""Sparse-view (3-view) Gaussian Splatting from RGB-D, with optional joint camera-pose refinement.

The paper (section III-B) reconstructs the scene from the observer's three exploration images
with InstantSplat: MASt3R gives a dense geometric initialisation and the camera poses, and
Gaussians and poses are then optimised jointly.  No learned geometry model is available here,
so the RGB-D depth stands in for MASt3R's point maps (DESIGN.md section 2):

0. (before this module) ``geometry.register_views``: projective point-to-plane ICP makes the views'
   depth agree, correcting the reported relative poses (measured 4-12 mm / 0.4-1.5 deg off on Pick Mug)
   to a fraction of a millimetre.  The active pipeline runs it on the full frames.
1. ``init_from_rgbd``: lift a fixed number of depth pixels of all views into world points, colour from
   the image, object label channels from the segmentation, disc-shaped Gaussians (surfels) sized by the
   pixel footprint at the subsampling rate.
2. ``fit_gaussians``: Adam on every Gaussian parameter, with the 3DGS loss ``(1 - l) L1 + l D-SSIM`` plus
   a depth L1, for a fixed number of steps; the Gaussian count is fixed (no densification: static shapes
   under jit).  ``FitConfig.refine_poses`` adds InstantSplat's one SE(3) correction per view
   (``T_world_cam_v = T_v @ exp(delta_v)``, view 0 the gauge anchor) to the optimisation.  It is off:
   it moves registered poses *away* from the truth (Pick Mug seed 0: from 0.2 mm to 2.7 mm relative
   error in 30 steps; the photometric loss of three 60-deg-apart views does not pin a pose that finely).
3. ``align_scene_to_robot``: where the poses were corrected, a rigid Umeyama fit of the observed
   surface as placed by the corrected and by the reported poses maps the reconstruction frame to the
   robot frame (the paper's "Frame Alignment"; metric depth fixes the scale).  ``align_to_robot`` (camera
   centres, Sim3) is the classic variant; the centres pin the rotation too loosely here.

Everything after the boundary checks is one jitted ``lax.scan``.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp

from obact_jax import optim
from obact_jax._validate import check_finite, check_shape
from obact_jax.geometry.align import _umeyama_core
from obact_jax.geometry.camera import Camera, batch_cameras, depth_normals, depth_to_points
from obact_jax.geometry.se3 import SE3, Sim3
from obact_jax.splat import rasterize
from obact_jax.splat.config import RenderConfig
from obact_jax.splat.gaussians import Gaussians, rgb_to_sh0
from obact_jax.splat.losses import l1, psnr, ssim

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Static settings of the sparse-view fit (hashable; a jit static argument)."""

    num_gaussians: int = 8000
    steps: int = 300
    lr_means: float = 2e-4  # metres per step, about a tenth of a Gaussian's size
    lr_log_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacity: float = 5e-2
    lr_sh: float = 2.5e-3 / 0.28  # 3DGS's colour rate, in SH0 units
    lr_features: float = 1e-2
    lr_pose: float = 2e-4  # tangent units (m, rad) per step
    # Off: the photometric pose correction moved ICP-registered poses away from the truth (module docstring).
    refine_poses: bool = False
    lambda_dssim: float = 0.2
    lambda_depth: float = 0.5
    init_opacity: float = 0.7
    scale_factor: float = 1.0  # initial sigma = scale_factor * pixel footprint at the sampling rate
    surfels: bool = True  # initial Gaussians as discs in the depth map's tangent planes (init_from_rgbd)
    render: RenderConfig = RenderConfig()  # every render of the fit (tile capacity, background, ...)

    def __post_init__(self):
        if not isinstance(self.render, RenderConfig):
            raise ValueError(f"FitConfig.render must be a RenderConfig, got {type(self.render).__name__}")
        for name in ("num_gaussians", "steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < (1 if name != "steps" else 0):
                raise ValueError(f"FitConfig.{name} must be a positive int, got {v!r}")
        if not 0.0 < self.init_opacity < 1.0:
            raise ValueError(f"FitConfig.init_opacity must be in (0, 1), got {self.init_opacity}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FitResult:
    """Output of :func:`fit_gaussians` (V = number of views, S = steps)."""

    gaussians: Gaussians  # in the reconstruction frame
    T_world_cam: SE3  # (V,) refined camera poses, reconstruction frame
    T_world_cam_reported: SE3  # (V,) the input (robot-reported) poses
    T_robot_recon: Sim3  # () maps reconstruction-frame points to the robot (world) frame
    losses: Array  # (S,) total loss per step
    num_overflow: int  # host int, the largest tile overflow of any render of the fit (0 = exact renders)
    valid: Array  # () bool: finite losses and a well-posed alignment


def _check_views(images, depths, T_world_cam, camera, labels):
    check_shape("images", images, (None, camera.height, camera.width, 3))
    v = images.shape[0]
    check_shape("depths", depths, (v, camera.height, camera.width))
    check_finite("images", images)
    if not isinstance(T_world_cam, SE3):
        raise ValueError(f"T_world_cam must be an SE3 batch of shape ({v},), got {type(T_world_cam).__name__}")
    check_shape("T_world_cam.wxyz_xyz", T_world_cam.wxyz_xyz, (v, 7))
    check_finite("T_world_cam", T_world_cam.wxyz_xyz)
    if labels is not None:
        check_shape("labels", labels, (v, camera.height, camera.width, None))
        check_finite("labels", labels)
    if v < 1:
        raise ValueError("images must hold at least one view")


def _as_float_image(images) -> Array:
    images = jnp.asarray(images)
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


def init_from_rgbd(
    key: Array,
    images: Array,
    depths: Array,
    T_world_cam: SE3,
    camera: Camera,
    labels: Array | None = None,
    *,
    num_gaussians: int = 8000,
    init_opacity: float = 0.7,
    scale_factor: float = 1.0,
    surfels: bool = True,
) -> Gaussians:
    """Gaussians from subsampled depth pixels of V RGB-D views.

    images: (V, H, W, 3) uint8 or float in [0, 1]; depths: (V, H, W) metres (0/non-finite = none);
    T_world_cam: SE3 (V,) OpenCV camera poses; labels: optional (V, H, W, C) float channels (e.g. an
    object mask), copied to ``features``.  Exactly ``num_gaussians`` Gaussians are returned; when fewer
    valid pixels exist the surplus ones are placed at a valid point with opacity ~0 (logit -12), so the
    shape is fixed and they draw nothing.

    surfels: flat discs in the surface's tangent plane (normal from the depth map's neighbours), widened by
    1 / cos(angle between ray and normal), at most 4x, so a surface seen at a grazing angle stays closed
    when seen face-on from a novel view; thickness along the normal 0.3 x the footprint.  Pixels without a
    usable normal (an image border, a depth edge) keep the isotropic footprint, as with ``surfels=False``.
    Measured on Pick Mug (seed 0, held-out actor views, reported poses): 19.7 -> 20.7 dB on one view, no
    change on the two others, whose error is surface no training view saw.
    """
    _check_views(images, depths, T_world_cam, camera, labels)
    if num_gaussians > depths.shape[0] * depths.shape[1] * depths.shape[2]:
        raise ValueError(f"num_gaussians ({num_gaussians}) exceeds the pixel count of the views "
                         f"({depths.shape[0] * depths.shape[1] * depths.shape[2]})")
    return _init_from_rgbd(key, _as_float_image(images), jnp.asarray(depths, jnp.float32), T_world_cam,
                           batch_cameras(camera, depths.shape[0]),
                           None if labels is None else jnp.asarray(labels, jnp.float32),
                           num_gaussians, init_opacity, scale_factor, surfels)


# one program (it ran as ~80 separately compiled eager ops, ~3 s of a cold run)
@partial(jax.jit, static_argnums=(6, 7, 8, 9))
def _init_from_rgbd(key, imgs, depths, T_world_cam: SE3, cams: Camera, labels, num_gaussians: int,
                    init_opacity: float, scale_factor: float, surfels: bool) -> Gaussians:
    v, h, w = depths.shape
    pts_cam, valid = jax.vmap(lambda d, c: depth_to_points(d, c))(depths, cams)
    pts_world = T_world_cam[:, None, None] @ pts_cam  # (V, H, W, 3)
    flat_valid = valid.reshape(-1)
    num_valid = jnp.sum(flat_valid)
    # Uniform sample without replacement among valid pixels (Gumbel top-k).
    g = jax.random.gumbel(key, flat_valid.shape)
    _, idx = jax.lax.top_k(jnp.where(flat_valid, g, -jnp.inf), num_gaussians)
    chosen_valid = flat_valid[idx]
    means = pts_world.reshape(-1, 3)[idx]
    means = jnp.where(chosen_valid[:, None], means, means[0])
    colors = imgs.reshape(-1, 3)[idx]
    z = depths.reshape(-1)[idx]
    # Footprint: one pixel spans z / f metres; sampling 1 of every (valid / N) pixels widens it.
    stride = jnp.sqrt(jnp.maximum(num_valid / num_gaussians, 1.0))
    f = jnp.broadcast_to((0.5 * (cams.fx + cams.fy))[:, None, None], (v, h, w)).reshape(-1)[idx]
    sigma = scale_factor * jnp.where(chosen_valid, z, 1.0) / f * stride
    scales = jnp.broadcast_to(sigma[:, None], (num_gaussians, 3))
    quats = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32), (num_gaussians, 4))
    if surfels:
        n_cam, n_ok = jax.vmap(depth_normals)(pts_cam, valid)  # (V, H, W, 3), (V, H, W)
        n_world = (T_world_cam.rotation().as_matrix()[:, None, None] @ n_cam[..., None])[..., 0]
        n = n_world.reshape(-1, 3)[idx]
        ray = pts_world.reshape(-1, 3)[idx] - jnp.repeat(T_world_cam.translation(), h * w, axis=0)[idx]
        cos = jnp.abs(jnp.sum(n * ray, -1)) / jnp.maximum(jnp.linalg.norm(ray, axis=-1), 1e-9)
        ok = n_ok.reshape(-1)[idx] & chosen_valid
        widen = 1.0 / jnp.clip(cos, 0.25, 1.0)
        scales = jnp.where(ok[:, None], sigma[:, None] * jnp.stack([widen, widen, jnp.full_like(widen, 0.3)], -1),
                           scales)
        quats = jnp.where(ok[:, None], _quat_z_to(n), quats)
    log_scales = jnp.log(jnp.maximum(scales, 1e-5))
    logit = math.log(init_opacity / (1 - init_opacity))
    opacity_logits = jnp.where(chosen_valid, logit, -12.0)
    feats = (
        jnp.zeros((num_gaussians, 0), jnp.float32)
        if labels is None
        else labels.reshape(-1, labels.shape[-1])[idx]
    )
    return Gaussians(
        means=means.astype(jnp.float32),
        log_scales=log_scales.astype(jnp.float32),
        quats=quats,
        opacity_logits=opacity_logits.astype(jnp.float32),
        sh=rgb_to_sh0(colors)[:, None, :].astype(jnp.float32),
        features=feats,
    )


def _quat_z_to(n: Array) -> Array:
    """wxyz quaternions (N, 4) rotating +z onto the unit vectors n (N, 3) (a disc's normal: its sign is
    free, so n is flipped to n_z >= 0, which keeps the half-angle formula away from its singularity)."""
    n = jnp.where((n[:, 2] < 0)[:, None], -n, n)
    q = jnp.stack([1.0 + n[:, 2], -n[:, 1], n[:, 0], jnp.zeros_like(n[:, 0])], -1)
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def _view_loss(g: Gaussians, camera: Camera, T_world_cam: SE3, image, depth, mask, config: FitConfig):
    out = rasterize.render(g, camera, T_world_cam.inverse(), config=config.render)
    rgb = out.rgb
    # masked-out pixels (e.g. a robot arm, which moves between views) take the render's own value, so the
    # SSIM windows around them see no foreign colour, and weigh nothing
    target = jnp.where(mask[..., None], image, jax.lax.stop_gradient(rgb))
    photo = (1 - config.lambda_dssim) * l1(rgb, target, mask) + config.lambda_dssim * (1 - ssim(rgb, target, mask))
    has_depth = jnp.isfinite(depth) & (depth > 0) & (out.alpha > 0.5)
    d_loss = l1(out.depth, jnp.where(has_depth, depth, 0.0), has_depth)
    return photo + config.lambda_depth * d_loss, out.num_overflow


@partial(jax.jit, static_argnames=("config",))
def _fit(g0: Gaussians, images, depths, masks, T_reported: SE3, camera: Camera, config: FitConfig):
    v = images.shape[0]
    params = {"g": g0, "delta": jnp.zeros((v, 6), jnp.float32)}
    lr = dict(means=config.lr_means, log_scales=config.lr_log_scales, quats=config.lr_quats,
              opacity_logits=config.lr_opacity, sh=config.lr_sh, features=config.lr_features)
    labels = {"g": Gaussians(**{k: k for k in lr}), "delta": "pose"}
    transforms = {k: optim.adam(val) for k, val in lr.items()}
    transforms["pose"] = optim.adam(config.lr_pose if config.refine_poses else 0.0)
    opt = optim.multi_transform(transforms, labels)
    # View 0 anchors the gauge (the scene may otherwise drift with all cameras together).
    pose_mask = jnp.arange(v)[:, None] > 0

    def total_loss(p):
        T = T_reported @ SE3.exp(p["delta"] * pose_mask)
        # lax.map, not vmap, on the CPU (RenderConfig.pose_batching): vmap turns the compositor's per-tile early exit into
        # computing every chunk (measured 2.4 s vs ~0.5 s per step for 3 views of 96 x 72)
        per_view = lambda args: _view_loss(p["g"], args[3], args[0], args[1], args[2], args[4], config)  # noqa: E731
        views = (T, images, depths, camera, masks)
        if config.render.resolved().pose_batching == "map":
            losses, overflow = jax.lax.map(per_view, views)
        else:
            losses, overflow = jax.vmap(per_view)(views)
        return jnp.mean(losses), jnp.max(overflow)

    def step(carry, _):
        p, s = carry
        (loss, overflow), grads = jax.value_and_grad(total_loss, has_aux=True)(p)
        upd, s = opt.update(grads, s, p)
        return (optim.apply_updates(p, upd), s), (loss, overflow)

    (p, _), (losses, overflows) = jax.lax.scan(step, (params, opt.init(params)), None, length=config.steps)
    T_refined = T_reported @ SE3.exp(p["delta"] * pose_mask)
    max_overflow = jnp.max(overflows, initial=0)
    return p["g"], T_refined, losses, max_overflow


def align_to_robot(T_world_cam_recon: SE3, T_world_cam_reported: SE3) -> tuple[Sim3, Array]:
    """Sim3 taking reconstruction-frame points to the robot frame, from camera centres (Umeyama).

    T_world_cam_recon, T_world_cam_reported: SE3 (V,), V >= 3.  Returns (T_robot_recon, valid) where
    valid is False when the centres are (nearly) collinear and the similarity is not determined.
    """
    src = T_world_cam_recon.translation()
    dst = T_world_cam_reported.translation()
    sim = _umeyama_core(src, dst, jnp.ones(src.shape[:1], src.dtype), True)
    c = src - jnp.mean(src, axis=0)
    sv = jnp.linalg.svd(c, compute_uv=False)
    well_posed = (src.shape[0] >= 3) & (sv[1] > 1e-3 * jnp.maximum(sv[0], 1e-12))
    return sim, well_posed


# one program (eagerly, about 30 operations compiled one by one: about 2 s of a cold demo)
@partial(jax.jit, static_argnames=("stride",))
def align_scene_to_robot(T_world_cam_recon: SE3, T_world_cam_reported: SE3, depths: Array, camera: Camera,
                         stride: int = 8) -> tuple[Sim3, Array]:
    """Rigid transform taking reconstruction-frame points to the robot frame such that the surface each view
    sees lands, in the least-squares sense, where that view's reported pose puts it (Umeyama on the depth
    pixels, every ``stride``-th row and column, lifted through both poses).

    T_world_cam_recon, T_world_cam_reported: SE3 (V,); depths: (V, H, W) metres; camera: one Camera or (V,).
    Returns (T_robot_recon Sim3 with scale 1, valid).  Unlike aligning the camera centres, a rotation error
    of the fit is weighed where the scene is: three centres 20-30 cm apart with reported errors of ~1 cm fix
    the rotation to ~2 deg, which moves an object 40 cm in front of the cameras by over a centimetre.
    """
    v = depths.shape[0]
    cams = batch_cameras(camera, v)
    pts, valid = jax.vmap(depth_to_points)(jnp.asarray(depths, jnp.float32), cams)
    pts, valid = pts[:, ::stride, ::stride].reshape(v, -1, 3), valid[:, ::stride, ::stride].reshape(v, -1)
    src = (T_world_cam_recon[:, None] @ pts).reshape(-1, 3)
    dst = (T_world_cam_reported[:, None] @ pts).reshape(-1, 3)
    w = valid.reshape(-1).astype(jnp.float32)
    sim = _umeyama_core(src, dst, w, False)
    c = jnp.where(w[:, None] > 0, src - jnp.sum(w[:, None] * src, 0) / jnp.maximum(jnp.sum(w), 1.0), 0.0)
    sv = jnp.linalg.svd(c, compute_uv=False)
    return sim, (jnp.sum(w) >= 3) & (sv[1] > 1e-3 * jnp.maximum(sv[0], 1e-12))


@jax.jit
def _prepare_views(images, depths, masks):
    """(float images, depths with masked-out pixels 0, bool masks (all True when None))."""
    depths = jnp.asarray(depths, jnp.float32)
    if masks is None:
        return _as_float_image(images), depths, jnp.ones(depths.shape, bool)
    masks = jnp.asarray(masks, bool)
    return _as_float_image(images), jnp.where(masks, depths, 0.0), masks


def fit_gaussians(
    key: Array,
    images: Array,
    depths: Array,
    T_world_cam: SE3,
    camera: Camera,
    labels: Array | None = None,
    config: FitConfig = FitConfig(),
    *,
    T_world_cam_reported: SE3 | None = None,
    masks: Array | None = None,
) -> FitResult:
    """Reconstruct a scene from V (typically 3) RGB-D views.

    images: (V, H, W, 3) uint8 or float; depths: (V, H, W) metres; T_world_cam: SE3 (V,) OpenCV camera
    poses in the robot frame to place the Gaussians with: the reported (noisy) ones, or ones corrected
    before, e.g. by ``geometry.register_views``; then pass the reported ones as ``T_world_cam_reported``.
    camera: one Camera for every view, or a batch with (V,) leaves (e.g. a crop window per view,
    ``Camera.crop``); labels: optional (V, H, W, C) channels; masks: optional (V, H, W) bool, True where a
    pixel shows the static scene: pixels outside (e.g. the robot's arms, which move between the views)
    lift no Gaussian and weigh nothing in the loss or the alignment.

    When the poses differ from the reported ones (corrected before, or ``config.refine_poses``), the
    reconstruction frame is aligned to the reported poses (the paper's "Frame Alignment"), rigidly (metric
    depth fixes the scale) and by the observed surface (``align_scene_to_robot``).  Otherwise the
    reconstruction frame is the robot frame.  Returns a :class:`FitResult`; ``valid`` is False if the loss
    became non-finite or an alignment is needed and the depth cannot fix it (no or degenerate depth);
    ``T_robot_recon`` is then identity.
    """
    _check_views(images, depths, T_world_cam, camera, labels)
    v = images.shape[0]
    if T_world_cam_reported is not None:
        if not isinstance(T_world_cam_reported, SE3):
            raise ValueError(f"T_world_cam_reported must be an SE3 batch of shape ({v},)")
        check_shape("T_world_cam_reported.wxyz_xyz", T_world_cam_reported.wxyz_xyz, (v, 7))
        check_finite("T_world_cam_reported", T_world_cam_reported.wxyz_xyz)
    if masks is not None:
        check_shape("masks", masks, depths.shape)
    imgs, depths, masks = _prepare_views(images, depths, masks)
    g0 = init_from_rgbd(key, imgs, depths, T_world_cam, camera, labels, num_gaussians=config.num_gaussians,
                        init_opacity=config.init_opacity, scale_factor=config.scale_factor,
                        surfels=config.surfels)
    g, T_refined, losses, overflow = _fit(g0, imgs, depths, masks, T_world_cam, batch_cameras(camera, v), config)
    reported = T_world_cam if T_world_cam_reported is None else T_world_cam_reported
    if not (config.refine_poses or T_world_cam_reported is not None):
        # the poses were not moved: the reconstruction frame is the robot frame, exactly (any V)
        sim, well_posed = Sim3.identity(), jnp.asarray(True)
    else:
        sim, well_posed = align_scene_to_robot(T_refined, reported, depths, camera)
    sim, ok = _checked_alignment(losses, g.means, sim, well_posed)
    return FitResult(g, T_refined, reported, sim, losses, int(overflow), ok)


@jax.jit
def _checked_alignment(losses, means, sim: Sim3, well_posed) -> tuple[Sim3, Array]:
    """(sim, or identity when the fit is not valid; valid): finite losses and means and a well-posed alignment."""
    ok = jnp.all(jnp.isfinite(losses)) & jnp.all(jnp.isfinite(means)) & well_posed
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), sim, Sim3.identity()), ok


def render_in_robot_frame(result: FitResult, camera: Camera, T_robot_cam: SE3, *,
                          render: RenderConfig = RenderConfig()) -> rasterize.Render:
    """Render the fitted scene from a camera pose given in the robot frame.

    result: the fit; camera: intrinsics (H x W); T_robot_cam: SE3 () or (B,) camera poses (robot frame);
    render: the render settings.  Returns a Render (leading axes = the pose batch axes).
    """
    T_recon_cam = result.T_robot_recon.inverse().transform_pose(T_robot_cam)
    return rasterize.render(result.gaussians, camera, T_recon_cam.inverse(), config=render)


@partial(jax.jit, static_argnames=("steps", "render"))
def _align_view(g: Gaussians, camera: Camera, image, depth, mask, T_recon_cam: SE3, steps: int, lr, lambda_depth,
                render: RenderConfig):
    opt = optim.adam(lr)

    def loss_fn(delta):
        out = rasterize.render(g, camera, (T_recon_cam @ SE3.exp(delta)).inverse(), config=render)
        drawn = (out.alpha > 0.5) & mask
        has_d = drawn & jnp.isfinite(depth) & (depth > 0)
        loss = l1(out.rgb, image, drawn) + lambda_depth * l1(out.depth, jnp.where(has_d, depth, 0.0), has_d)
        return loss, out.num_overflow

    def step(carry, _):
        d, st = carry
        (loss, overflow), grad = jax.value_and_grad(loss_fn, has_aux=True)(d)
        upd, st = opt.update(grad, st, d)
        return (optim.apply_updates(d, upd), st), (loss, overflow)

    d0 = jnp.zeros((6,), jnp.float32)
    (d, _), (losses, overflows) = jax.lax.scan(step, (d0, opt.init(d0)), None, length=steps)
    return T_recon_cam @ SE3.exp(d), losses, jnp.max(overflows)


@dataclasses.dataclass(frozen=True)
class HeldoutAlignment:
    """Result of :func:`align_heldout_pose`: pose SE3 () the aligned camera pose (robot frame); losses
    (steps,) the loss per step; num_overflow: host int, the largest tile overflow of its renders."""

    pose: SE3
    losses: Array
    num_overflow: int


def align_heldout_pose(result: FitResult, camera: Camera, image: Array, depth: Array, T_robot_cam: SE3, *,
                       steps: int = 60, learning_rate: float = 5e-4, lambda_depth: float = 1.0,
                       render: RenderConfig = RenderConfig(), mask: Array | None = None) -> HeldoutAlignment:
    """Test-time pose alignment of a held-out view with the Gaussians frozen (the usual protocol of sparse-view
    novel-view evaluation with noisy poses, e.g. InstantSplat's): Adam on the SE(3) tangent of the view,
    masked L1 + depth L1 where the scene is drawn.

    image: (H, W, 3); depth: (H, W) metres (0 = none); T_robot_cam: SE3 () the reported pose (robot frame);
    render: the render settings (its background is what the image shows where the scene is empty);
    mask: optional (H, W) bool, the pixels to align on (e.g. not the robot's arms; default all).
    Returns a :class:`HeldoutAlignment`.  Every reported pose carries the calibration error of its arm, so
    without this a held-out PSNR on textured surfaces mostly measures the misregistration between the two
    arms, not the reconstruction.
    """
    img = _as_float_image(image)
    check_shape("image", img, (camera.height, camera.width, 3))
    dep = jnp.asarray(depth, jnp.float32)
    check_shape("depth", dep, (camera.height, camera.width))
    if steps < 1 or not learning_rate > 0:
        raise ValueError(f"steps must be >= 1 and learning_rate > 0, got {steps}, {learning_rate}")
    if not isinstance(render, RenderConfig):
        raise ValueError(f"render must be a RenderConfig, got {type(render).__name__}")
    m = jnp.ones(dep.shape, bool) if mask is None else jnp.asarray(mask, bool)
    check_shape("mask", m, dep.shape)
    T_recon_cam = result.T_robot_recon.inverse().transform_pose(T_robot_cam)
    T_al, losses, overflow = _align_view(result.gaussians, camera, img, dep, m, T_recon_cam, int(steps),
                                         jnp.float32(learning_rate), jnp.float32(lambda_depth), render)
    return HeldoutAlignment(result.T_robot_recon.transform_pose(T_al), losses, int(overflow))


def heldout_psnr(result: FitResult, camera: Camera, image: Array, T_robot_cam: SE3, mask: Array | None = None, *,
                 render: RenderConfig = RenderConfig()) -> Array:
    """PSNR (dB, () array) of the fitted scene rendered at a held-out view against its image.

    image: (H, W, 3) uint8 or float in [0, 1]; T_robot_cam: SE3 () (robot frame; for a pose-aligned PSNR pass
    ``align_heldout_pose(...).pose``); mask: optional (H, W) pixels to count; render: the render settings.
    """
    img = _as_float_image(image)
    check_shape("image", img, (camera.height, camera.width, 3))
    out = render_in_robot_frame(result, camera, T_robot_cam, render=render)
    return psnr(out.rgb, img, mask)
