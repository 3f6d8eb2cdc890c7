"""Dense, differentiable image descriptors: the stand-in for DINOv2's phi in eq. (7).

``DescriptorPyramid`` is a DAISY-like descriptor written in pure JAX:

1. a colour band at each scale sigma_s: ``blur(I, sigma_s) - blur(I, 2 sigma_s)`` (3
   channels a scale; zero over flat regions, so unrelated images are not similar merely
   because all colours are positive);
2. oriented gradient energies: the image luminance is pre-smoothed, its gradient is
   split into ``num_orientations`` half-wave rectified directional derivatives
   ``relu(cos(theta_k) gx + sin(theta_k) gy)`` (a smooth relu), and each orientation map is pooled with
   the same Gaussian sigma_s (the DAISY construction);
3. local normalisation: at each pixel and scale the orientation block is centred over
   orientations and divided by ``sqrt(|E|^2 + eps^2)``, which removes local contrast
   (lighting) while keeping flat regions near zero rather than amplifying noise;
4. area-average pooling by ``stride`` (fused with the blurs: each blur-then-pool is one
   small matrix per image axis; the normalisation acts on the pooled energies).

Output: (H/stride, W/stride, C) with C = len(sigmas) * (3 + num_orientations).  The map
is smooth in the image and (through a differentiable renderer) in the camera pose, which
is what local refinement needs.  ``descriptor_pyramid_reference`` is the same
computation written with NumPy/SciPy, for tests and the benchmark.

Any other extractor (e.g. a real DINOv2 in JAX) can implement ``FeatureExtractor``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from functools import partial
from typing import Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite
from obact_jax.vision.masks import pool_mask

Array = jax.Array

_LUMA = (0.299, 0.587, 0.114)


@runtime_checkable
class FeatureExtractor(Protocol):
    """image (H, W, 3) float in [0, 1] -> features (h, w, C) float; pure and differentiable."""

    def __call__(self, image: Array) -> Array: ...


@dataclasses.dataclass(frozen=True)
class PyramidConfig:
    """Static configuration (hashable; pass as a static argument).

    sigmas: Gaussian pooling scales in pixels; num_orientations: gradient directions over
    [0, 2 pi); stride: output downsampling (H and W must be multiples); gradient_sigma:
    pre-smoothing before differentiation; colour_weight: relative weight of the colour
    block; eps: contrast floor of the orientation normalisation (gradient units per pixel
    for an image in [0, 1]); truncate: Gaussian support in sigmas (as scipy's ``truncate``);
    softness: width of the smooth half-wave rectifier (a plain relu has a kink exactly at
    the zero gradient of flat regions, e.g. masked-out background, where the descriptor
    would then not be differentiable).
    """

    sigmas: tuple[float, ...] = (1.0, 2.0, 4.0)
    num_orientations: int = 8
    stride: int = 4
    gradient_sigma: float = 1.0
    colour_weight: float = 0.5
    eps: float = 0.01
    truncate: float = 3.0
    softness: float = 1e-3

    def __post_init__(self):
        if len(self.sigmas) == 0 or any(not s > 0 for s in self.sigmas):
            raise ValueError(f"sigmas must be a non-empty tuple of positive floats, got {self.sigmas}")
        if self.num_orientations < 1:
            raise ValueError(f"num_orientations must be >= 1, got {self.num_orientations}")
        if self.stride < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}")
        if not self.gradient_sigma > 0:
            raise ValueError(f"gradient_sigma must be positive, got {self.gradient_sigma}")
        if not self.eps > 0:
            raise ValueError(f"eps must be positive, got {self.eps}")
        if not self.softness > 0:
            raise ValueError(f"softness must be positive, got {self.softness}")
        if not self.colour_weight >= 0:
            raise ValueError(f"colour_weight must be >= 0, got {self.colour_weight}")

    @property
    def num_channels(self) -> int:
        return len(self.sigmas) * (3 + self.num_orientations)


def _gaussian_taps(sigma: float, truncate: float) -> np.ndarray:
    # Same kernel as scipy.ndimage.gaussian_filter1d, so the reference matches exactly.
    radius = int(truncate * float(sigma) + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def _reflect_index(i: int, n: int) -> int:
    # 'symmetric' padding (d c b a | a b c d | d c b a), repeated for kernels wider than n
    period = 2 * n
    i %= period
    return i if i < n else period - 1 - i


@functools.lru_cache(maxsize=256)
def _blur_pool_matrix(n: int, sigma: float, truncate: float, stride: int) -> np.ndarray:
    """(n // stride, n) matrix: a 1-D Gaussian blur with symmetric borders followed by
    area-average pooling by ``stride``.  Blurring then pooling is linear, so one small
    matrix product per axis does both; it is much faster than a grouped convolution on
    the CPU and runs on the MXU/tensor cores elsewhere."""
    taps = _gaussian_taps(sigma, truncate)
    r = (len(taps) - 1) // 2
    m = np.zeros((n, n), np.float64)
    for i in range(n):
        for k, wk in enumerate(taps):
            m[i, _reflect_index(i + k - r, n)] += wk
    if stride > 1:
        m = m.reshape(n // stride, stride, n).mean(axis=1)
    m.setflags(write=False)
    return m


def _separable(x: Array, mh: np.ndarray, mw: np.ndarray) -> Array:
    """Apply (h, H) along rows and (w, W) along columns of x (..., H, W, C) -> (..., h, w, C).

    The image axes are moved to the front so that each product is a plain
    (out, in) @ (in, everything else) matmul; with batch axes this is about twice as fast
    on the CPU as an einsum over a middle axis."""
    hi = jax.lax.Precision.HIGHEST  # no TF32 on GPUs: keep float32 accuracy
    nb = x.ndim - 3
    y = jnp.transpose(x, (nb, nb + 1, nb + 2, *range(nb)))  # (H, W, C, ...)
    hh, ww = y.shape[:2]
    rest = y.shape[2:]
    h, w = mh.shape[0], mw.shape[0]
    y = jnp.matmul(jnp.asarray(mh, x.dtype), y.reshape(hh, -1), precision=hi).reshape(h, ww, *rest)
    y = jnp.swapaxes(y, 0, 1).reshape(ww, -1)  # (W, h * C * ...)
    y = jnp.matmul(jnp.asarray(mw, x.dtype), y, precision=hi).reshape(w, h, *rest)
    y = jnp.swapaxes(y, 0, 1)  # (h, w, C, ...)
    return jnp.transpose(y, (*range(3, 3 + nb), 0, 1, 2))


def _blur_pool(x: Array, sigma: float, truncate: float, stride: int) -> Array:
    h, w = x.shape[-3:-1]
    return _separable(x, _blur_pool_matrix(h, float(sigma), float(truncate), stride),
                      _blur_pool_matrix(w, float(sigma), float(truncate), stride))


def _central_gradient(g: Array):
    """Central differences with edge replication. g: (..., H, W) -> gx, gy (..., H, W)."""
    pad = [(0, 0)] * (g.ndim - 2) + [(1, 1), (1, 1)]
    p = jnp.pad(g, pad, mode="edge")
    gx = 0.5 * (p[..., 1:-1, 2:] - p[..., 1:-1, :-2])
    gy = 0.5 * (p[..., 2:, 1:-1] - p[..., :-2, 1:-1])
    return gx, gy


def _soft_relu(x, delta):
    # 0.5 (x + sqrt(x^2 + d^2)) - d/2: smooth, 0 at 0, -> relu for |x| >> d.
    return 0.5 * (x + jnp.sqrt(x * x + delta * delta)) - 0.5 * delta


@partial(jax.jit, static_argnums=(1,))
def _pyramid(image: Array, config: PyramidConfig) -> Array:
    luma = jnp.asarray(_LUMA, image.dtype)
    gray = jnp.sum(image * luma, axis=-1, keepdims=True)
    gray = _blur_pool(gray, config.gradient_sigma, config.truncate, 1)[..., 0]
    gx, gy = _central_gradient(gray)
    k = config.num_orientations
    theta = 2.0 * math.pi * np.arange(k) / k
    cos_t = jnp.asarray(np.cos(theta), image.dtype)
    sin_t = jnp.asarray(np.sin(theta), image.dtype)
    orient = _soft_relu(gx[..., None] * cos_t + gy[..., None] * sin_t, config.softness)  # (..., H, W, K)
    st, tr = config.stride, config.truncate
    blocks = []
    for sigma in config.sigmas:
        # colour band (DoG): local contrast, zero over flat regions
        band = _blur_pool(image, sigma, tr, st) - _blur_pool(image, 2.0 * sigma, tr, st)
        blocks.append(config.colour_weight * band)
        energy = _blur_pool(orient, sigma, tr, st)
        # centre over orientations, then normalise: the shape of the local gradient distribution
        energy = energy - jnp.mean(energy, axis=-1, keepdims=True)
        norm = jnp.sqrt(jnp.sum(energy**2, axis=-1, keepdims=True) + config.eps**2)
        blocks.append(energy / norm)
    return jnp.concatenate(blocks, axis=-1)


def _check_image(name: str, image, config: PyramidConfig) -> Array:
    image = jnp.asarray(image)
    if image.ndim < 3 or image.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., H, W, 3), got {tuple(image.shape)}")
    if not jnp.issubdtype(image.dtype, jnp.floating):
        raise ValueError(f"{name} must be a float image in [0, 1], got dtype {image.dtype}")
    h, w = image.shape[-3:-1]
    if h % config.stride or w % config.stride:
        raise ValueError(f"{name} height and width {(h, w)} must be multiples of stride {config.stride}")
    check_finite(name, image)
    return image


def descriptor_pyramid(image: Array, config: PyramidConfig = PyramidConfig()) -> Array:
    """Dense descriptor map of an image (jitted; vmappable; differentiable).

    image: (..., H, W, 3) float in [0, 1] -> (..., H/stride, W/stride, config.num_channels).
    """
    return _pyramid(_check_image("image", image, config), config)


@dataclasses.dataclass(frozen=True)
class DescriptorPyramid:
    """The default ``FeatureExtractor``: ``DescriptorPyramid(config)(image)``."""

    config: PyramidConfig = PyramidConfig()

    def __call__(self, image: Array) -> Array:
        return descriptor_pyramid(image, self.config)

    def output_shape(self, height: int, width: int) -> tuple[int, int, int]:
        s = self.config.stride
        return height // s, width // s, self.config.num_channels


def cosine_similarity_map(feat_a: Array, feat_b: Array, eps: float = 1e-8) -> Array:
    """Per-location cosine similarity. feat_a, feat_b: (..., h, w, C) -> (..., h, w).

    A zero descriptor (e.g. masked-out background) has similarity 0 with anything.
    """
    dot = jnp.sum(feat_a * feat_b, axis=-1)
    na = jnp.sum(feat_a**2, axis=-1)
    nb = jnp.sum(feat_b**2, axis=-1)
    return dot / jnp.sqrt((na + eps) * (nb + eps))


def cosine_similarity(
    feat_a: Array, feat_b: Array, mask_a: Array | None = None, mask_b: Array | None = None, eps: float = 1e-8
) -> Array:
    """Mean per-location cosine similarity of two feature maps, in [-1, 1].

    feat_a, feat_b: (..., h, w, C).  Optional soft masks (..., H, W) at the feature
    resolution or any integer multiple of it (area-pooled down).  The mean is weighted by
    the soft union of the given masks, so background outside both objects does not count
    while object pixels that do not overlap count as dissimilar (eq. (7)'s L_sim).  No
    masks: a plain mean.  An empty weight gives 0.  Returns (...,).
    """
    feat_a, feat_b = jnp.asarray(feat_a), jnp.asarray(feat_b)
    if feat_a.ndim < 3 or feat_a.shape[-3:] != feat_b.shape[-3:]:
        raise ValueError(f"feat_a and feat_b must both have shape (..., h, w, C), got "
                         f"{tuple(feat_a.shape)} and {tuple(feat_b.shape)}")
    hw = feat_a.shape[-3:-1]
    sim = cosine_similarity_map(feat_a, feat_b, eps)
    ws = []
    for name, m in (("mask_a", mask_a), ("mask_b", mask_b)):
        if m is not None:
            m = jnp.asarray(m)
            if m.ndim < 2:
                raise ValueError(f"{name} must have shape (..., H, W), got {tuple(m.shape)}")
            ws.append(pool_mask(m, hw) if m.dtype != bool else pool_mask(m.astype(sim.dtype), hw))
    if not ws:
        return jnp.mean(sim, axis=(-2, -1))
    w = ws[0] if len(ws) == 1 else ws[0] + ws[1] - ws[0] * ws[1]
    total = jnp.sum(w, axis=(-2, -1))
    return jnp.sum(w * sim, axis=(-2, -1)) / jnp.where(total > 0, total, 1.0)


# --------------------------------------------------------------------------- reference twin
def descriptor_pyramid_reference(image: np.ndarray, config: PyramidConfig = PyramidConfig()) -> np.ndarray:
    """The same descriptor with NumPy/SciPy (float64 internally), for tests and benchmarks.

    image: (H, W, 3) float -> (H/stride, W/stride, C) float32.
    """
    from scipy import ndimage

    img = np.asarray(image, np.float64)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {img.shape}")

    def blur(x, sigma):  # x (H, W) ; scipy 'reflect' == numpy 'symmetric'
        y = ndimage.gaussian_filter1d(x, sigma, axis=0, mode="reflect", truncate=config.truncate)
        return ndimage.gaussian_filter1d(y, sigma, axis=1, mode="reflect", truncate=config.truncate)

    gray = img @ np.asarray(_LUMA)
    gray = blur(gray, config.gradient_sigma)
    gy = ndimage.correlate1d(gray, [-0.5, 0.0, 0.5], axis=0, mode="nearest")
    gx = ndimage.correlate1d(gray, [-0.5, 0.0, 0.5], axis=1, mode="nearest")
    k = config.num_orientations
    theta = 2.0 * np.pi * np.arange(k) / k
    d = config.softness
    orient = [0.5 * (x + np.sqrt(x * x + d * d)) - 0.5 * d for x in (np.cos(t) * gx + np.sin(t) * gy for t in theta)]
    s = config.stride
    h, w = gray.shape

    def pool(x):
        return x.reshape(h // s, s, w // s, s, *x.shape[2:]).mean(axis=(1, 3))

    blocks = []
    for sigma in config.sigmas:
        colour = np.stack([blur(img[..., c], sigma) - blur(img[..., c], 2.0 * sigma) for c in range(3)], -1)
        energy = pool(np.stack([blur(o, sigma) for o in orient], -1))
        energy = energy - energy.mean(-1, keepdims=True)
        energy = energy / np.sqrt(np.sum(energy**2, -1, keepdims=True) + config.eps**2)
        blocks += [config.colour_weight * pool(colour), energy]
    return np.concatenate(blocks, -1).astype(np.float32)
