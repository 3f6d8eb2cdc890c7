"""Photometric losses and metrics for fitting Gaussians: L1, SSIM (D-SSIM = 1 - SSIM), PSNR.

Images are float (H, W, C) in [0, 1]. SSIM uses the standard 11 x 11 Gaussian window (sigma 1.5)
of Wang et al. 2004 and 3DGS, as a separable convolution with 'valid' borders.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

_C1 = 0.01**2
_C2 = 0.03**2


def _gaussian_window(size: int = 11, sigma: float = 1.5, dtype=jnp.float32) -> Array:
    x = jnp.arange(size, dtype=dtype) - (size - 1) / 2.0
    w = jnp.exp(-(x**2) / (2 * sigma**2))
    return w / jnp.sum(w)


def _blur(x: Array, w: Array) -> Array:
    """Separable 'valid' blur of (H, W, C) along H then W."""
    k = w.shape[0]
    h, wd = x.shape[0] - k + 1, x.shape[1] - k + 1
    rows = sum(w[i] * x[i : i + h] for i in range(k))
    return sum(w[j] * rows[:, j : j + wd] for j in range(k))


def ssim(a: Array, b: Array, mask: Array | None = None, window: int = 11) -> Array:
    """Mean structural similarity of two images. a, b: (H, W, C) in [0, 1], H, W >= window.

    mask: optional (H, W) weights; the SSIM map (cropped by the window) is averaged with the
    correspondingly cropped mask. Returns () in [-1, 1] (1 = identical).
    """
    w = _gaussian_window(window, dtype=a.dtype)
    mu_a, mu_b = _blur(a, w), _blur(b, w)
    saa = _blur(a * a, w) - mu_a**2
    sbb = _blur(b * b, w) - mu_b**2
    sab = _blur(a * b, w) - mu_a * mu_b
    num = (2 * mu_a * mu_b + _C1) * (2 * sab + _C2)
    den = (mu_a**2 + mu_b**2 + _C1) * (saa + sbb + _C2)
    smap = jnp.mean(num / den, axis=-1)
    if mask is None:
        return jnp.mean(smap)
    r = (window - 1) // 2
    m = mask[r : r + smap.shape[0], r : r + smap.shape[1]].astype(smap.dtype)
    return jnp.sum(smap * m) / jnp.maximum(jnp.sum(m), 1e-6)


def l1(a: Array, b: Array, mask: Array | None = None) -> Array:
    """Mean absolute error over pixels (and channels); mask (H, W) restricts and reweights."""
    err = jnp.abs(a - b)
    if err.ndim == 3:
        err = jnp.mean(err, axis=-1)
    if mask is None:
        return jnp.mean(err)
    m = mask.astype(err.dtype)
    return jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1e-6)


def psnr(a: Array, b: Array, mask: Array | None = None) -> Array:
    """Peak signal-to-noise ratio in dB for images in [0, 1]; mask (H, W) restricts the pixels."""
    err = (a - b) ** 2
    if err.ndim == 3:
        err = jnp.mean(err, axis=-1)
    if mask is None:
        mse = jnp.mean(err)
    else:
        m = mask.astype(err.dtype)
        mse = jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1e-6)
    return -10.0 * jnp.log10(jnp.maximum(mse, 1e-12))
