"""Sensor noise of the wrist RGB-D cameras: what a D405 reports instead of the renderer's exact image.

The renderer gives exact depth and noiseless colour.  A RealSense D405 is an active-free stereo camera
(18 mm baseline), so its depth error grows with the square of the distance and it has no reading in
thin bands at depth edges (one camera sees what the other cannot) and at scattered pixels where the
stereo match fails.  ``SensorNoiseConfig`` models the three, plus Gaussian colour noise:

- depth: ``z + N(0, sigma_z)``, ``sigma_z = z^2 * subpixel_px / (focal_px * baseline_m)`` (the stereo
  depth-error law; D405 defaults give 1.1 mm at 0.4 m, 0.3 mm at 0.2 m);
- holes: a pixel next to a depth jump of more than ``edge_jump_m`` reads 0 with probability
  ``edge_dropout``; any pixel with probability ``random_dropout``;
- colour: ``rgb + N(0, rgb_sigma)`` levels, clipped to [0, 255].

Segmentation is untouched (it stands in for a mask model run on the image).  The noise is seeded per
capture from ``seed`` and a caller-given byte string (the renderer passes the camera and physics
state), so a capture of the same state is the same image, as resumable runs need.
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import numpy as np


@dataclasses.dataclass(frozen=True)
class SensorNoiseConfig:
    """D405-like noise (``d405()``) or none (``off()``).  All fields finite and >= 0; probabilities <= 1."""

    baseline_m: float = 0.018  # D405 stereo baseline
    focal_px: float = 674.0  # at the native 1280-px width, 87 deg horizontal field of view
    subpixel_px: float = 0.08  # RMS disparity error of the stereo match
    edge_jump_m: float = 0.01
    edge_dropout: float = 0.5
    random_dropout: float = 0.02
    rgb_sigma: float = 3.0  # levels of 255
    seed: int = 0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "seed":
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                    raise ValueError(f"SensorNoiseConfig.seed must be a non-negative int, got {v!r}")
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"SensorNoiseConfig.{f.name} must be finite and >= 0, got {v!r}")
        for name in ("edge_dropout", "random_dropout"):
            if getattr(self, name) > 1:
                raise ValueError(f"SensorNoiseConfig.{name} must be at most 1, got {getattr(self, name)}")
        if self.subpixel_px > 0 and (self.baseline_m <= 0 or self.focal_px <= 0):
            raise ValueError("SensorNoiseConfig.baseline_m and focal_px must be > 0 when subpixel_px > 0")

    @staticmethod
    def d405(seed: int = 0) -> "SensorNoiseConfig":
        return SensorNoiseConfig(seed=seed)

    @staticmethod
    def off() -> "SensorNoiseConfig":
        return SensorNoiseConfig(subpixel_px=0.0, edge_dropout=0.0, random_dropout=0.0, rgb_sigma=0.0)

    @property
    def is_off(self) -> bool:
        return self.subpixel_px == 0 and self.edge_dropout == 0 and self.random_dropout == 0 and self.rgb_sigma == 0

    def depth_sigma(self, z):
        """Depth noise standard deviation (m) at z-depth z (m), same shape as z."""
        z = np.asarray(z, np.float64)
        if self.subpixel_px == 0:
            return np.zeros_like(z)
        return z * z * self.subpixel_px / (self.focal_px * self.baseline_m)


SENSOR_PRESETS = ("off", "d405")


def sensor_preset(name: str, seed: int = 0) -> SensorNoiseConfig:
    """``SensorNoiseConfig`` by name: 'off' or 'd405'."""
    if name == "off":
        return SensorNoiseConfig.off()
    if name == "d405":
        return SensorNoiseConfig.d405(seed)
    raise ValueError(f"sensor noise must be one of {SENSOR_PRESETS}, got {name!r}")


def depth_edges(depth: np.ndarray, jump_m: float) -> np.ndarray:
    """(H, W) bool: pixels with a valid 4-neighbour whose depth differs by more than ``jump_m``, or a
    valid pixel next to one with no reading (both sides of every edge)."""
    d = np.asarray(depth, np.float32)
    out = np.zeros(d.shape, bool)
    jump = lambda a, b: (np.abs(a - b) > jump_m) & ((a > 0) | (b > 0))  # noqa: E731
    rows, cols = jump(d[:-1], d[1:]), jump(d[:, :-1], d[:, 1:])  # vertical / horizontal neighbour pairs
    out[:-1] |= rows
    out[1:] |= rows
    out[:, :-1] |= cols
    out[:, 1:] |= cols
    return out & (d > 0)


def active(sensor: "SensorNoiseConfig | None") -> "SensorNoiseConfig | None":
    """``sensor``, or None where it adds no noise (None or ``off()``): one form for caches and renderers."""
    return None if sensor is None or sensor.is_off else sensor


def apply_sensor_noise(config: SensorNoiseConfig, rgb: np.ndarray | None, depth: np.ndarray | None,
                       key: bytes = b"") -> tuple[np.ndarray | None, np.ndarray | None]:
    """The capture ``config``'s sensor would report.

    rgb: (H, W, 3) uint8 or None; depth: (H, W) float32 metres, 0 = no reading, or None.  key: bytes that
    name this capture (with ``config.seed`` they seed the noise).  Returns new arrays (inputs unchanged),
    of the same shapes and dtypes; depth stays > 0 wherever it is not dropped.
    """
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth is not None:
        depth = np.asarray(depth)
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"depth must be (H, W) float, got {depth.shape} {depth.dtype}")
        if rgb is not None and depth.shape != rgb.shape[:2]:
            raise ValueError(f"depth {depth.shape} and rgb {rgb.shape} must share (H, W)")
    if config.is_off:
        return (None if rgb is None else rgb.copy()), (None if depth is None else depth.copy())
    # one stream for depth, one for colour: the colour noise does not depend on whether depth was rendered
    h = zlib.crc32(bytes(key))
    out_rgb = out_depth = None
    if depth is not None:
        rng = np.random.default_rng([config.seed, h, 0])
        d = depth.astype(np.float32)
        valid = np.isfinite(d) & (d > 0)
        d = np.where(valid, d, np.float32(0.0))
        noisy = d + rng.standard_normal(d.shape, dtype=np.float32) * config.depth_sigma(d).astype(np.float32)
        drop = rng.random(d.shape, dtype=np.float32) < config.random_dropout
        if config.edge_dropout > 0:
            drop |= depth_edges(d, config.edge_jump_m) & (rng.random(d.shape, dtype=np.float32) < config.edge_dropout)
        # a reading is never <= 0 (that means "none"): noise that large (only many metres away) is clamped
        keep = valid & ~drop
        out_depth = np.where(keep, np.maximum(noisy, 1e-4), 0.0).astype(depth.dtype)
    if rgb is not None:
        rng = np.random.default_rng([config.seed, h, 1])
        noisy = rgb.astype(np.float32) + rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(config.rgb_sigma)
        out_rgb = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    return out_rgb, out_depth
