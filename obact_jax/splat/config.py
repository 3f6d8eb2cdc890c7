"""The render settings (``RenderConfig``), and the one place the CPU-vs-accelerator render policy is decided.

    cfg = RenderConfig(tile_capacity=K)             # hashable: a jit static argument, a config field
    out = render(gaussians, camera, T_cam_world, config=cfg)

Every automatic setting (``None`` / ``"auto"``) is filled by :meth:`RenderConfig.resolved` from
``jax.default_backend()``: on a CPU the renderer works one tile and one view at a time, so the
compositor's per-chunk early exit really skips work (under ``vmap`` a ``lax.cond`` becomes a select
that computes both branches); on accelerators it vectorises wide batches instead.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import numpy as np

from obact_jax._repr import added, stable_repr

MODES = ("classic", "antialiased")
POSE_BATCHING = ("auto", "map", "vmap")
PLATFORMS = ("auto", "cpu", "accelerator")
TILE_TESTS = ("ellipse", "square")
BINNINGS = ("auto", "capacity", "sort")

# Pairs held live at once by one batch on an accelerator: Gaussian-pixel pairs when compositing
# (tile_batch x tile_capacity x tile_size^2), Gaussian-tile overlap tests when binning (tiles x N).
PAIR_BUDGET = 1 << 23
# On a CPU: tiles binned together (cache-friendly), Gaussians per early-exit step of the compositor.
CPU_BIN_BATCH = 8
CPU_CHUNK = 32
ACCELERATOR_CHUNK = 512


class RenderOverflowWarning(UserWarning):
    """A render dropped Gaussian-tile pairs because a tile held more than ``tile_capacity`` Gaussians
    (``Render.num_overflow`` > 0): the image is truncated; raise the capacity to make it exact again."""


def _positive_int(name: str, v, optional: bool = False):
    if optional and v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"RenderConfig.{name} must be a positive int{' or None' if optional else ''}, got {v!r}")
    return int(v)


def _real(name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or math.isnan(v):
        raise ValueError(f"RenderConfig.{name} must be a real number, got {v!r}")
    return float(v)


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Static settings of one render (frozen and hashable: a jit static argument and a config field).

    tile_capacity: K, Gaussians kept per tile (the front-most); pairs beyond it are dropped and
      counted in ``Render.num_overflow`` (raise K when that is non-zero);
    tile_size: tile edge in pixels;
    mode: "classic", or "antialiased" (Mip-Splatting's opacity compensation);
    near, far: depth culling planes (m), 0 <= near < far;
    eps2d: screen-space low-pass added to every 2D covariance (px^2);
    background: (3,) RGB behind the scene;
    backend: tile compositor name (``composite.register_backend``);
    tile_batch: tiles composited together (None: automatic, see ``resolved``);
    chunk: Gaussians per early-exit step of the compositor (None: automatic);
    pose_batching: how a batch of poses runs: "map" (one after another, ``lax.map``), "vmap", or
      "auto" (map on CPU, vmap on accelerators); also used for the fit's views and refinement's starts;
    platform: which policy the automatic choices follow: "cpu", "accelerator", or "auto"
      (from ``jax.default_backend()``);
    tile_test: which tiles a Gaussian is binned to: "ellipse" (its drawn ellipse reaches the tile's
      pixel centres; fewer pairs, the same image) or "square" (the square of its largest radius);
    binning: "capacity" (each tile keeps its front-most ``tile_capacity`` Gaussians, a static table),
      "sort" (gsplat's: pairs sorted by (tile, depth), exact per-tile ranges, nothing dropped,
      ``tile_capacity`` unused and ``num_overflow`` 0), or "auto": "capacity" when the backend composites
      it (the measured faster path on CPU, see ``benchmarks/measured/2026-12-18``), else "sort";
    pair_budget: with binning "sort", (Gaussian, tile) pairs sorted together in one window (None: 4 per
      Gaussian, ``binning.default_pair_budget``); any value gives the same image, more pairs take more windows.
    """

    tile_capacity: int = 512
    tile_size: int = 16
    mode: Literal["classic", "antialiased"] = "classic"
    near: float = 0.01
    far: float = 1e10
    eps2d: float = 0.3
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    backend: str = "jax"
    tile_batch: int | None = None
    chunk: int | None = None
    pose_batching: Literal["auto", "map", "vmap"] = "auto"
    platform: Literal["auto", "cpu", "accelerator"] = "auto"
    tile_test: Literal["ellipse", "square"] = "ellipse"
    # added after reprs of this config were stored in keys (view cache, run.json): shown only when set
    binning: Literal["auto", "capacity", "sort"] = added("auto")
    pair_budget: int | None = added(None)
    __repr__ = stable_repr

    def __post_init__(self):
        # normalise numpy scalars and sequences, so equal settings hash equal
        put = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731
        put("tile_capacity", _positive_int("tile_capacity", self.tile_capacity))
        put("tile_size", _positive_int("tile_size", self.tile_size))
        put("tile_batch", _positive_int("tile_batch", self.tile_batch, optional=True))
        put("chunk", _positive_int("chunk", self.chunk, optional=True))
        put("pair_budget", _positive_int("pair_budget", self.pair_budget, optional=True))
        if self.mode not in MODES:
            raise ValueError(f"RenderConfig.mode must be one of {MODES}, got {self.mode!r}")
        near, far, eps2d = _real("near", self.near), _real("far", self.far), _real("eps2d", self.eps2d)
        if not (math.isfinite(near) and 0.0 <= near < far):
            raise ValueError(f"RenderConfig.near and RenderConfig.far must satisfy 0 <= near < far (near finite), "
                             f"got near={self.near!r}, far={self.far!r}")
        if not (math.isfinite(eps2d) and eps2d >= 0.0):
            raise ValueError(f"RenderConfig.eps2d must be a finite number >= 0, got {self.eps2d!r}")
        put("near", near), put("far", far), put("eps2d", eps2d)
        try:
            bg = tuple(float(c) for c in np.asarray(self.background, np.float64).reshape(-1))
        except (TypeError, ValueError):
            bg = ()
        if len(bg) != 3 or not all(math.isfinite(c) for c in bg):
            raise ValueError(f"RenderConfig.background must be 3 finite numbers (RGB), got {self.background!r}")
        put("background", bg)
        if not isinstance(self.backend, str) or not self.backend:
            raise ValueError(f"RenderConfig.backend must be a compositor name (str), got {self.backend!r}")
        if self.pose_batching not in POSE_BATCHING:
            raise ValueError(f"RenderConfig.pose_batching must be one of {POSE_BATCHING}, got {self.pose_batching!r}")
        if self.platform not in PLATFORMS:
            raise ValueError(f"RenderConfig.platform must be one of {PLATFORMS}, got {self.platform!r}")
        if self.tile_test not in TILE_TESTS:
            raise ValueError(f"RenderConfig.tile_test must be one of {TILE_TESTS}, got {self.tile_test!r}")
        if self.binning not in BINNINGS:
            raise ValueError(f"RenderConfig.binning must be one of {BINNINGS}, got {self.binning!r}")

    @property
    def antialiased(self) -> bool:
        return self.mode == "antialiased"

    def resolved(self) -> "RenderConfig":
        """This config with every automatic choice made (``platform``, ``tile_batch``, ``chunk``,
        ``pose_batching``, ``binning``): the only place the render policy reads ``jax.default_backend()``.

        cpu: one tile composited at a time, chunks of CPU_CHUNK (32), poses mapped (each keeps its early exit);
        accelerator: as many tiles as fit ``PAIR_BUDGET`` live Gaussian-pixel pairs, chunks of 512,
        poses vmapped.  Explicit values are kept.  ``tile_batch`` is clipped to the tile count at render time.
        """
        platform = self.platform
        if platform == "auto":
            platform = "cpu" if jax.default_backend() == "cpu" else "accelerator"
        cpu = platform == "cpu"
        tile_batch = self.tile_batch
        if tile_batch is None:
            tile_batch = 1 if cpu else max(1, PAIR_BUDGET // (self.tile_capacity * self.tile_size**2))
        chunk = self.chunk if self.chunk is not None else (CPU_CHUNK if cpu else ACCELERATOR_CHUNK)
        pose_batching = self.pose_batching
        if pose_batching == "auto":
            pose_batching = "map" if cpu else "vmap"
        from obact_jax.splat.composite import backend_binnings  # late: composite's registry fills on import

        binnings = backend_binnings(self.backend)
        binning = self.binning
        if binning == "auto":
            binning = "capacity" if "capacity" in binnings else "sort"
        elif binning not in binnings:
            raise ValueError(f"RenderConfig.backend {self.backend!r} composites the {binnings[0]} binning, "
                             f"not binning={binning!r}")
        return dataclasses.replace(self, platform=platform, tile_batch=tile_batch, chunk=chunk,
                                   pose_batching=pose_batching, binning=binning)

    def bin_batch(self, n_tiles: int, num_gaussians: int) -> int:
        """Tiles binned together for N = ``num_gaussians`` (a resolved config): a few on CPU, on
        accelerators as many as fit ``PAIR_BUDGET`` Gaussian-tile tests."""
        if self.platform == "auto":
            raise ValueError("RenderConfig.bin_batch needs a resolved config (call .resolved() first)")
        per_batch = CPU_BIN_BATCH if self.platform == "cpu" else PAIR_BUDGET // max(num_gaussians, 1)
        return int(max(1, min(n_tiles, per_batch)))


__all__ = ["BINNINGS", "RenderConfig", "RenderOverflowWarning", "MODES", "PAIR_BUDGET", "TILE_TESTS"]
