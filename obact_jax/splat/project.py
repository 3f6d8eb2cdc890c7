"""Stage 1: project 3D Gaussians to screen-space 2D Gaussians (EWA splatting).

The maths follows 3DGS / gsplat's ``fully_fused_projection``:

- camera-frame mean ``p_c = R p + t`` from ``T_cam_world``;
- 3D covariance ``Sigma = R_q S S^T R_q^T`` (quaternion normalised here), camera-frame ``R Sigma R^T``;
- 2D covariance ``J Sigma_c J^T`` with the perspective Jacobian evaluated at a point whose x/z, y/z are
  clamped to 1.3x the half field of view (gsplat's clamp, keeps Gaussians far off-screen well-conditioned);
- a low-pass ``+ eps2d * I`` (0.3 px); in ``antialiased`` mode the opacity is multiplied by
  Mip-Splatting's compensation ``sqrt(det(cov) / det(cov + eps2d I))``;
- conic (inverse 2D covariance), depth z, and a screen radius.

The radius is opacity-aware: outside ``r = ceil(e * sqrt(lambda_max))`` with
``e = sqrt(2 log(255 * opacity))`` every pixel's alpha is below the 1/255 skip threshold, so binning
by this radius drops nothing that the compositing would have kept.  This is what lets the tile
renderer equal the dense reference exactly (gsplat's newer versions do the same).
Culled Gaussians (behind the near plane, degenerate, or wholly off-screen) get radius 0 and opacity 0.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from obact_jax.geometry.camera import Camera
from obact_jax.geometry.se3 import SE3, SO3
from obact_jax.splat.gaussians import Gaussians
from obact_jax.splat.sh import eval_sh

Array = jax.Array

ALPHA_THRESHOLD = 1.0 / 255.0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Projected:
    """Screen-space Gaussians, one row per input Gaussian (N)."""

    means2d: Array  # (N, 2) pixels (u, v)
    conics: Array  # (N, 3) upper triangle (a, b, c) of the inverse 2D covariance
    depths: Array  # (N,) camera z, metres
    radii: Array  # (N,) pixels, float; 0 = culled (no gradient)
    opacities: Array  # (N,) effective opacity (times the antialiasing compensation); 0 when culled
    colors: Array  # (N, 3) view-dependent RGB from SH
    valid: Array  # (N,) bool


def quat_to_rotmat(quats: Array) -> Array:
    """(N, 4) wxyz, any norm -> (N, 3, 3); a zero quaternion gives the identity.

    The formula is ``SO3.as_matrix``'s.  The normalisation stays here rather than ``SO3.normalize``:
    ``q * rsqrt(|q|^2)`` keeps a finite gradient at q = 0, where ``q / |q|`` (norm) has a NaN one.
    """
    n2 = jnp.sum(quats**2, axis=-1, keepdims=True)
    return SO3(quats * jax.lax.rsqrt(jnp.where(n2 > 0, n2, 1.0))).as_matrix()


def covariance_3d(log_scales: Array, quats: Array) -> Array:
    """World covariances ``R S S^T R^T``. log_scales: (N, 3), quats: (N, 4) -> (N, 3, 3)."""
    m = quat_to_rotmat(quats) * jnp.exp(log_scales)[..., None, :]
    return m @ jnp.swapaxes(m, -1, -2)


def _safe_sqrt(x: Array) -> Array:
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def project_gaussians(
    gaussians: Gaussians,
    camera: Camera,
    T_cam_world: SE3,
    *,
    sh_degree: int,
    near: float = 0.01,
    far: float = 1e10,
    eps2d: float = 0.3,
    antialiased: bool = False,
) -> Projected:
    """Project every Gaussian; see the module docstring. Works for N = 0.

    gaussians: N Gaussians; camera: intrinsics (fx, fy, cx, cy scalars); T_cam_world: SE3 ();
    sh_degree: static, <= gaussians.sh_degree. Dtype follows ``gaussians.means``.
    """
    dtype = gaussians.means.dtype
    fx, fy, cx, cy = (jnp.asarray(v).astype(dtype) for v in (camera.fx, camera.fy, camera.cx, camera.cy))
    width, height = camera.width, camera.height

    rot = T_cam_world.rotation().normalize().as_matrix().astype(dtype)  # (3, 3)
    trans = T_cam_world.translation().astype(dtype)  # (3,)
    p_cam = gaussians.means @ rot.T + trans  # (N, 3)
    x, y, z = p_cam[:, 0], p_cam[:, 1], p_cam[:, 2]
    in_depth = (z > near) & (z < far)
    zs = jnp.where(in_depth, z, 1.0)  # safe z: culled rows never divide by ~0
    rz = 1.0 / zs

    means2d = jnp.stack([fx * x * rz + cx, fy * y * rz + cy], axis=-1)

    cov_world = covariance_3d(gaussians.log_scales, gaussians.quats)
    cov_cam = rot @ cov_world @ rot.T  # (N, 3, 3)

    # Perspective Jacobian at a point clamped to 1.3x the half field of view (gsplat's persp_proj).
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    tx = zs * jnp.clip(x * rz, -lim_x_neg, lim_x_pos)
    ty = zs * jnp.clip(y * rz, -lim_y_neg, lim_y_pos)
    zero = jnp.zeros_like(zs)
    jac = jnp.stack(
        [
            jnp.stack([fx * rz, zero, -fx * tx * rz * rz], -1),
            jnp.stack([zero, fy * rz, -fy * ty * rz * rz], -1),
        ],
        axis=-2,
    )  # (N, 2, 3)
    cov2d = jac @ cov_cam @ jnp.swapaxes(jac, -1, -2)  # (N, 2, 2)
    a0, b, c0 = cov2d[:, 0, 0], 0.5 * (cov2d[:, 0, 1] + cov2d[:, 1, 0]), cov2d[:, 1, 1]
    det_orig = a0 * c0 - b * b
    a, c = a0 + eps2d, c0 + eps2d
    det = a * c - b * b
    ok_det = det > 0
    det_s = jnp.where(ok_det, det, 1.0)
    conics = jnp.stack([c / det_s, -b / det_s, a / det_s], axis=-1)

    opac = jax.nn.sigmoid(gaussians.opacity_logits)
    if antialiased:
        opac = opac * _safe_sqrt(det_orig / det_s)

    # Opacity-aware 3-sigma-like extent (no gradient: it only selects which pairs are evaluated).
    mid = 0.5 * (a + c)
    lam_max = mid + jnp.sqrt(jnp.maximum(0.01, mid * mid - det))
    op_sg = jax.lax.stop_gradient(opac)
    extent = jnp.sqrt(2.0 * jnp.log(jnp.maximum(op_sg * 255.0, 1.0)))
    radius = jnp.ceil(extent * jnp.sqrt(jax.lax.stop_gradient(lam_max)))
    mu = jax.lax.stop_gradient(means2d)
    on_screen = (
        (mu[:, 0] + radius > 0) & (mu[:, 0] - radius < width) & (mu[:, 1] + radius > 0) & (mu[:, 1] - radius < height)
    )
    valid = in_depth & ok_det & (radius > 0) & on_screen
    radius = jnp.where(valid, radius, 0.0)
    opac = jnp.where(valid, opac, 0.0)

    # View direction from the camera centre, for view-dependent colour.
    cam_center = -(rot.T @ trans)
    d = gaussians.means - cam_center
    dn2 = jnp.sum(d * d, axis=-1, keepdims=True)
    dirs = d * jax.lax.rsqrt(jnp.where(dn2 > 0, dn2, 1.0))
    colors = eval_sh(gaussians.sh, dirs, sh_degree)

    return Projected(means2d, conics, jnp.where(valid, z, 0.0), radius, opac, colors, valid)
