"""The public renderer: projection -> tile binning -> compositing.

    out = render(gaussians, camera, T_cam_world, config=RenderConfig(tile_capacity=K))
    out = render(gaussians, camera, T_cam_world, tile_capacity=K)     # the same: keyword overrides
    out.rgb (H, W, 3), out.depth (H, W), out.alpha (H, W), out.features (H, W, C), out.num_overflow ()

Stage 2, tile binning: the image is cut into ``tile_size`` x ``tile_size`` tiles (16 px).  Each tile
keeps the front-most ``tile_capacity`` (static K) Gaussians whose drawn ellipse reaches its pixel
centres (``RenderConfig.tile_test``; "square": whose square screen extent overlaps it), in depth
order.  Pairs beyond the capacity are dropped *and counted* in ``num_overflow``; when it is non-zero,
raise the capacity (the result is then exact again; callers that report it warn with
``RenderOverflowWarning``).  With ``binning="sort"`` (``splat/binning.py``) every tile instead gets
the exact range of its Gaussians in one (tile, depth)-sorted pair list: nothing is dropped,
``num_overflow`` is 0 and ``tile_capacity`` is unused.  Binning has no gradient (it only chooses indices).

Depth is the *normalised* expected depth (gsplat's "ED"): ``sum_i w_i z_i / sum_i w_i``, 0 where
nothing was drawn; ``depth_sum`` holds the unnormalised ``sum_i w_i z_i``.

``render`` composes with ``jit``, ``vmap`` (e.g. over poses) and ``grad`` (Gaussian parameters, the
intrinsics fx, fy, cx, cy, and ``T_cam_world``: differentiate ``render(g, cam, T @ SE3.exp(delta))``
with respect to ``delta`` for an SE(3) tangent gradient).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite, check_shape, is_concrete
from obact_jax.geometry.camera import Camera
from obact_jax.geometry.se3 import SE3
from obact_jax.splat.composite import get_backend
from obact_jax.splat.binning import bin_tiles, default_pair_budget, depth_order, ellipse_reaches, sort_bins  # noqa: F401
from obact_jax.splat.composite_sorted import SortStatic, composite_sorted, tiles_to_image
from obact_jax.splat.config import RenderConfig
from obact_jax.splat.gaussians import Gaussians, validate_gaussians
from obact_jax.splat.project import Projected, project_gaussians

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Render:
    """One rendered view (leading batch axes when poses are batched)."""

    rgb: Array  # (H, W, 3), background blended by the remaining transmittance
    depth: Array  # (H, W) normalised expected depth; 0 where alpha == 0
    depth_sum: Array  # (H, W) unnormalised sum_i w_i z_i
    alpha: Array  # (H, W) accumulated opacity, 1 - final transmittance
    features: Array  # (H, W, C) sum_i w_i f_i (no background)
    num_overflow: Array  # () int32, Gaussian-tile pairs dropped because a tile was full
    num_visible: Array  # () int32, Gaussians that survived culling


# ----------------------------------------------------------------------------- shared pieces
def payload_of(gaussians: Gaussians, proj: Projected) -> Array:
    """Per-Gaussian values blended by the compositor: (N, 3 + 1 + C) = rgb, depth, features."""
    return jnp.concatenate([proj.colors, proj.depths[:, None], gaussians.features.astype(proj.colors.dtype)], -1)


def finish_render(out: Array, trans: Array, background: Array, num_overflow, num_visible) -> Render:
    """Split the composited payload (H, W, 4 + C) into a Render."""
    alpha = 1.0 - trans
    rgb = out[..., :3] + trans[..., None] * background.astype(out.dtype)
    depth_sum = out[..., 3]
    drawn = alpha > 0
    depth = jnp.where(drawn, depth_sum / jnp.where(drawn, alpha, 1.0), 0.0)
    return Render(rgb, depth, depth_sum, alpha, out[..., 4:], jnp.asarray(num_overflow, jnp.int32),
                  jnp.asarray(num_visible, jnp.int32))


@dataclasses.dataclass(frozen=True)
class _Static:
    """What the jitted renders specialise on: a resolved RenderConfig whose background is neutral (the
    background stays a dynamic argument, so changing it does not recompile), and the SH degree."""

    config: RenderConfig
    sh_degree: int

    @staticmethod
    def of(config: RenderConfig, sh_degree: int) -> "_Static":
        # the background is a dynamic argument and pose batching acts outside the jit: neither is a key
        return _Static(dataclasses.replace(config, background=(0.0, 0.0, 0.0), pose_batching="map"), sh_degree)


@partial(jax.jit, static_argnames=("static",))
def _render_tiles(gaussians: Gaussians, camera: Camera, T_cam_world: SE3, background: Array, static: _Static):
    cfg = static.config
    w, h, ts = camera.width, camera.height, cfg.tile_size
    proj = project_gaussians(
        gaussians, camera, T_cam_world, sh_degree=static.sh_degree, near=cfg.near, far=cfg.far,
        eps2d=cfg.eps2d, antialiased=cfg.antialiased,
    )
    n_tiles = (-(-h // ts)) * (-(-w // ts))
    payload = payload_of(gaussians, proj)
    if cfg.binning == "sort":
        n = gaussians.means.shape[0]
        st = SortStatic(cfg.backend, w, h, ts, cfg.pair_budget or default_pair_budget(n), cfg.chunk, cfg.tile_test,
                        min(cfg.tile_batch, n_tiles))
        acc, trans = composite_sorted(st, sort_bins(proj, w, h, ts), proj.means2d, proj.conics, proj.opacities,
                                      payload)
        out, trans = tiles_to_image(acc, trans, w, h, ts)
        return finish_render(out, trans, background, 0, jnp.sum(proj.valid))
    tile_ids, overflow = bin_tiles(proj, w, h, ts, cfg.tile_capacity, cfg.bin_batch(n_tiles, gaussians.means.shape[0]),
                                   cfg.tile_test)
    composite = get_backend(cfg.backend)
    out, trans = composite(
        tile_ids, proj.means2d, proj.conics, proj.opacities, payload,
        width=w, height=h, tile_size=ts, tile_batch=min(cfg.tile_batch, n_tiles), chunk=cfg.chunk,
    )
    return finish_render(out, trans, background, overflow, jnp.sum(proj.valid))


# ----------------------------------------------------------------------------- boundary checks
def validate_inputs(gaussians, camera, T_cam_world) -> None:
    """Check the scene, camera and pose arguments of a render (raises ValueError naming the argument)."""
    validate_gaussians(gaussians)
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be an obact_jax.geometry.Camera, got {type(camera).__name__}")
    if not (isinstance(camera.width, (int, np.integer)) and isinstance(camera.height, (int, np.integer))):
        raise ValueError(f"camera width/height must be ints, got {camera.width!r} x {camera.height!r}")
    if camera.width <= 0 or camera.height <= 0:
        raise ValueError(f"camera image size must be positive, got {camera.width} x {camera.height}")
    for name in ("fx", "fy", "cx", "cy"):
        v = getattr(camera, name)
        check_shape(f"camera.{name}", v, ())
        check_finite(f"camera.{name}", v)
    for name in ("fx", "fy"):
        v = getattr(camera, name)
        if is_concrete(v) and not float(np.asarray(v)) > 0:
            raise ValueError(f"camera.{name} must be positive, got {float(np.asarray(v))}")
    if not isinstance(T_cam_world, SE3):
        raise ValueError(f"T_cam_world must be an obact_jax.geometry.SE3, got {type(T_cam_world).__name__}")
    check_shape("T_cam_world.wxyz_xyz", T_cam_world.wxyz_xyz, (..., 7))
    check_finite("T_cam_world", T_cam_world.wxyz_xyz)
    if is_concrete(T_cam_world.wxyz_xyz):
        qn = np.linalg.norm(np.asarray(T_cam_world.wxyz_xyz)[..., :4], axis=-1)
        if np.any(qn == 0):
            raise ValueError("T_cam_world has a zero-norm rotation quaternion")


_FIELDS = frozenset(f.name for f in dataclasses.fields(RenderConfig))


def settings(config: RenderConfig | None, overrides: dict, who: str = "render") -> tuple[RenderConfig, object]:
    """The resolved RenderConfig of a call (``config`` or the default, with keyword ``overrides`` applied)
    and its background as given: a ``background=`` override may be any (3,) array, traced included, so it
    does not enter the static config."""
    if config is None:
        config = RenderConfig()
    elif not isinstance(config, RenderConfig):
        raise ValueError(f"config must be an obact_jax.splat.RenderConfig, got {type(config).__name__}")
    unknown = sorted(set(overrides) - _FIELDS)
    if unknown:
        raise TypeError(f"{who}() got unexpected keyword argument(s) {unknown}; the render settings are the "
                        f"RenderConfig fields {sorted(_FIELDS)}")
    overrides = dict(overrides)
    background = overrides.pop("background", None)
    if overrides:
        config = dataclasses.replace(config, **overrides)
    return config.resolved(), (config.background if background is None else background)


def background_array(background, dtype) -> Array:
    """(3,) background in the scene's dtype, checked."""
    background = jnp.asarray(background, dtype)
    check_shape("background", background, (3,))
    check_finite("background", background)
    return background


def sh_degree_of(gaussians: Gaussians, sh_degree) -> int:
    """The SH degree to evaluate: all stored bands by default, else 0..gaussians.sh_degree."""
    if sh_degree is None:
        return gaussians.sh_degree
    if isinstance(sh_degree, bool) or not isinstance(sh_degree, (int, np.integer)) \
            or not 0 <= sh_degree <= gaussians.sh_degree:
        raise ValueError(f"sh_degree must be an int in 0..{gaussians.sh_degree} (stored degree), got {sh_degree!r}")
    return int(sh_degree)


def map_poses(fn, T_cam_world: SE3, pose_batching: str):
    """Apply fn(pose) over any leading batch axes of T_cam_world, by ``lax.map`` or ``vmap``
    (``pose_batching`` of a resolved RenderConfig).

    ``lax.map`` runs the views one after another, so each keeps the compositor's early exit (under
    ``vmap`` a ``lax.cond`` becomes a select that computes both branches); ``vmap`` vectorises them.
    ``jax.vmap(render)`` by the caller also works, with vmap cost.
    """
    batch = T_cam_world.batch_shape
    if not batch:
        return fn(T_cam_world)
    flat = SE3(T_cam_world.wxyz_xyz.reshape(-1, 7))
    out = jax.lax.map(fn, flat) if pose_batching == "map" else jax.vmap(fn)(flat)
    return jax.tree_util.tree_map(lambda x: x.reshape(*batch, *x.shape[1:]), out)


# ----------------------------------------------------------------------------- public entry
def render(
    gaussians: Gaussians,
    camera: Camera,
    T_cam_world: SE3,
    *,
    config: RenderConfig | None = None,
    sh_degree: int | None = None,
    **overrides,
) -> Render:
    """Render a Gaussian scene with the tile rasteriser.

    Args:
        gaussians: N Gaussians (float32, or float64 under x64).
        camera: pinhole intrinsics (fx, fy, cx, cy scalars), image H x W.
        T_cam_world: SE3 world -> camera (OpenCV axes), batch shape () or (B,) / (B1, B2, ...).
        config: the render settings (:class:`RenderConfig`; default ``RenderConfig()``).
        sh_degree: SH bands to evaluate, 0..gaussians.sh_degree (default: all stored).
        **overrides: any RenderConfig field, replacing the config's value for this call
            (e.g. ``tile_capacity=K``); ``background`` may be any (3,) array, traced included.

    Returns:
        A :class:`Render`, leading axes = the pose batch axes; check ``num_overflow`` (pairs dropped
        because a tile held more than ``tile_capacity`` Gaussians).

    Raises ValueError naming the argument for invalid inputs (checked when concrete: inside jit only
    shapes are checked), TypeError for an unknown keyword.
    """
    cfg, background = settings(config, overrides)
    validate_inputs(gaussians, camera, T_cam_world)
    background = background_array(background, gaussians.means.dtype)
    static = _Static.of(cfg, sh_degree_of(gaussians, sh_degree))
    return map_poses(lambda T: _render_tiles(gaussians, camera, T, background, static), T_cam_world,
                     cfg.pose_batching)


__all__ = ["Render", "bin_tiles", "ellipse_reaches", "render"]
