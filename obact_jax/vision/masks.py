"""Soft-mask utilities for eq. (7): IoU, centroid, re-centring by an image-plane shift, pooling.

Masks are float arrays in [0, 1] (soft) or bools, shaped ``(..., H, W)``; images are
``(..., H, W, C)``.  Pixel coordinates follow the OpenCV / geometry convention of this
package: pixel (row i, col j) has its centre at uv = (j + 0.5, i + 0.5).

Everything here is pure jnp, jittable, vmappable and differentiable.  Degenerate inputs
(an empty mask) give finite outputs and ``valid=False``, never NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite

Array = jax.Array

_EPS = 1e-6


def _check_mask(name: str, m, min_ndim: int = 2) -> Array:
    m = jnp.asarray(m)
    if m.ndim < min_ndim:
        raise ValueError(f"{name} must have shape (..., H, W), got {tuple(m.shape)}")
    if m.dtype == bool:
        m = m.astype(jnp.float32)
    elif not jnp.issubdtype(m.dtype, jnp.floating):
        raise ValueError(f"{name} must be bool or float, got dtype {m.dtype}")
    check_finite(name, m)
    return m


def soft_iou(mask_a: Array, mask_b: Array, eps: float = _EPS) -> Array:
    """Soft intersection over union ``sum(a b) / sum(a + b - a b)``.

    mask_a, mask_b: (..., H, W) in [0, 1] (broadcastable) -> (...,) float.  Two empty masks
    give 0 (no overlap to penalise), not NaN.
    """
    a = _check_mask("mask_a", mask_a)
    b = _check_mask("mask_b", mask_b)
    inter = jnp.sum(a * b, axis=(-2, -1))
    union = jnp.sum(a + b - a * b, axis=(-2, -1))
    return inter / (union + eps)


class Centroid(NamedTuple):
    """uv: (..., 2) pixel coordinates of the mask's centre of mass; mass: (...,) sum of the
    mask; valid: (...,) bool, False for an (almost) empty mask, whose uv is the image centre."""

    uv: Array
    mass: Array
    valid: Array


def mask_centroid(mask: Array, min_mass: float = 1e-3) -> Centroid:
    """Centre of mass of a soft mask. mask: (..., H, W) -> Centroid(uv (..., 2), mass, valid)."""
    m = _check_mask("mask", mask)
    h, w = m.shape[-2:]
    u = jnp.arange(w, dtype=m.dtype) + 0.5
    v = jnp.arange(h, dtype=m.dtype) + 0.5
    mass = jnp.sum(m, axis=(-2, -1))
    valid = mass > min_mass
    safe = jnp.where(valid, mass, 1.0)
    cu = jnp.sum(m * u[None, :], axis=(-2, -1)) / safe
    cv = jnp.sum(m * v[:, None], axis=(-2, -1)) / safe
    centre = jnp.array([w / 2.0, h / 2.0], m.dtype)
    uv = jnp.where(valid[..., None], jnp.stack([cu, cv], -1), centre)
    return Centroid(uv, mass, valid)


def _bilinear_sample_hw(img: Array, x: Array, y: Array) -> Array:
    """img (H, W, C); x, y (H', W') continuous *array-index* coordinates (col, row).
    Bilinear, zero outside the image.  Returns (H', W', C)."""
    h, w = img.shape[:2]
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    fx = x - x0
    fy = y - y0
    x0i = x0.astype(jnp.int32)
    y0i = y0.astype(jnp.int32)
    out = 0.0
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            xi, yi = x0i + dx, y0i + dy
            inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            val = img[jnp.clip(yi, 0, h - 1), jnp.clip(xi, 0, w - 1)]
            out = out + (wx * wy * inside)[..., None] * val
    return out


def shift_image(image: Array, shift_uv: Array) -> Array:
    """Translate an image in the image plane by ``shift_uv`` pixels, bilinearly.

    ``out(u, v) = image(u - du, v - dv)``: content moves by +shift; what enters from
    outside is 0.  Differentiable with respect to both the image and the shift.

    image: (H, W) or (H, W, C) float; shift_uv: (2,) = (du, dv) -> same shape as image.
    Batch with vmap.
    """
    image = jnp.asarray(image)
    if image.ndim not in (2, 3):
        raise ValueError(f"image must have shape (H, W) or (H, W, C), got {tuple(image.shape)}")
    shift_uv = jnp.asarray(shift_uv)
    if shift_uv.shape != (2,):
        raise ValueError(f"shift_uv must have shape (2,), got {tuple(shift_uv.shape)}")
    squeeze = image.ndim == 2
    img = image[..., None] if squeeze else image
    if img.dtype == bool:
        img = img.astype(jnp.float32)
    h, w = img.shape[:2]
    cols = jnp.arange(w, dtype=img.dtype)
    rows = jnp.arange(h, dtype=img.dtype)
    xx, yy = jnp.meshgrid(cols, rows, indexing="xy")
    out = _bilinear_sample_hw(img, xx - shift_uv[0].astype(img.dtype), yy - shift_uv[1].astype(img.dtype))
    return out[..., 0] if squeeze else out


class Recentred(NamedTuple):
    """image: shifted image; mask: shifted mask; shift: (2,) applied (du, dv); valid: () bool
    (False for an empty mask, in which case nothing was shifted)."""

    image: Array
    mask: Array
    shift: Array
    valid: Array


def recentre(image: Array, mask: Array, target_uv: Array | None = None, *,
             stop_gradient_shift: bool = False) -> Recentred:
    """Shift image and mask together so the mask centroid lands on ``target_uv``.

    This is eq. (7)'s "re-centre the object's mask in the image plane": a candidate view
    aimed at a slightly wrong object centre sees the object off-centre; re-centring removes
    that in-plane offset before features are compared.

    image: (H, W, C) float; mask: (H, W) soft; target_uv: (2,) pixels, default the image
    centre (W/2, H/2).  With ``stop_gradient_shift`` the shift is treated as a constant
    (the gradient then flows only through the resampled pixels).
    Returns Recentred(image (H, W, C), mask (H, W), shift (2,), valid ()).
    """
    image = jnp.asarray(image)
    m = _check_mask("mask", mask)
    if image.ndim != 3 or image.shape[:2] != m.shape:
        raise ValueError(f"image must have shape (H, W, C) with (H, W) = mask.shape {tuple(m.shape)}, "
                         f"got {tuple(image.shape)}")
    h, w = m.shape
    target = jnp.array([w / 2.0, h / 2.0], m.dtype) if target_uv is None else jnp.asarray(target_uv, m.dtype)
    if target.shape != (2,):
        raise ValueError(f"target_uv must have shape (2,), got {tuple(target.shape)}")
    c = mask_centroid(m)
    shift = jnp.where(c.valid, target - c.uv, 0.0)
    if stop_gradient_shift:
        shift = jax.lax.stop_gradient(shift)
    return Recentred(shift_image(image, shift), shift_image(m, shift), shift, c.valid)


def pool_mask(mask: Array, shape: tuple[int, int]) -> Array:
    """Area-average a mask (..., H, W) down to (..., h, w); H, W must be multiples of h, w."""
    m = _check_mask("mask", mask)
    h, w = int(shape[0]), int(shape[1])
    hh, ww = m.shape[-2:]
    if h <= 0 or w <= 0 or hh % h or ww % w:
        raise ValueError(f"mask of size {(hh, ww)} cannot be pooled to {(h, w)}: sizes must divide evenly")
    if (hh, ww) == (h, w):
        return m
    fy, fx = hh // h, ww // w
    return m.reshape(*m.shape[:-2], h, fy, w, fx).mean(axis=(-3, -1))


def mask_area_fraction(mask: Array) -> Array:
    """Mean of a soft mask over the image, (..., H, W) -> (...,) in [0, 1]."""
    return jnp.mean(_check_mask("mask", mask), axis=(-2, -1))


def disk_mask(height: int, width: int, centre_uv, radius: float, softness: float = 1.0) -> np.ndarray:
    """A soft disk (H, W) float32 (a logistic edge of ``softness`` pixels); handy for tests
    and for simple gripper masks."""
    if height <= 0 or width <= 0:
        raise ValueError(f"height and width must be positive, got {(height, width)}")
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    d = np.hypot(u[None, :] - centre_uv[0], v[:, None] - centre_uv[1])
    return (1.0 / (1.0 + np.exp((d - radius) / max(softness, 1e-6)))).astype(np.float32)
