"""The Gaussian scene: a frozen pytree of per-Gaussian parameters.

Parameters are stored in their unconstrained form, as in 3DGS and gsplat, so any real
value is a valid scene and an optimiser can step them freely:

- ``means``          (N, 3)     world-frame centres, metres;
- ``log_scales``     (N, 3)     log of the standard deviations along the local axes;
- ``quats``          (N, 4)     wxyz rotation of the local axes (any non-zero norm; normalised when used);
- ``opacity_logits`` (N,)       opacity = sigmoid(logit);
- ``sh``             (N, K, 3)  spherical-harmonic colour coefficients, K = (degree + 1)^2 in {1, 4, 9, 16};
- ``features``       (N, C)     extra channels composited like colour (object labels, descriptors); C may be 0.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite, check_shape

Array = jax.Array

SH_C0 = 0.28209479177387814

_SH_COUNTS = {1: 0, 4: 1, 9: 2, 16: 3}


def rgb_to_sh0(rgb: Array) -> Array:
    """Colour in [0, 1] -> degree-0 SH coefficient, the inverse of ``C0 * sh + 0.5``. (..., 3) -> (..., 3)."""
    return (jnp.asarray(rgb) - 0.5) / SH_C0


def sh0_to_rgb(sh0: Array) -> Array:
    """Degree-0 SH coefficient -> colour (unclamped). (..., 3) -> (..., 3)."""
    return jnp.asarray(sh0) * SH_C0 + 0.5


def num_sh_bases(degree: int) -> int:
    """(degree + 1)^2 coefficients per colour channel."""
    if degree not in (0, 1, 2, 3):
        raise ValueError(f"sh_degree must be 0, 1, 2 or 3, got {degree}")
    return (degree + 1) ** 2


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Gaussians:
    """A 3D Gaussian Splatting scene (see the module docstring for the fields and shapes)."""

    means: Array  # (N, 3)
    log_scales: Array  # (N, 3)
    quats: Array  # (N, 4) wxyz, unnormalised allowed
    opacity_logits: Array  # (N,)
    sh: Array  # (N, K, 3)
    features: Array  # (N, C), C >= 0

    # -- derived properties ---------------------------------------------------------
    @property
    def num_gaussians(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        """Degree stored in ``sh`` (0..3), from K = sh.shape[1]."""
        return _SH_COUNTS[self.sh.shape[1]]

    @property
    def num_features(self) -> int:
        return self.features.shape[1]

    @property
    def opacities(self) -> Array:
        """(N,) in (0, 1)."""
        return jax.nn.sigmoid(self.opacity_logits)

    @property
    def scales(self) -> Array:
        """(N, 3) standard deviations, metres."""
        return jnp.exp(self.log_scales)

    def replace(self, **kwargs) -> "Gaussians":
        return dataclasses.replace(self, **kwargs)

    # -- constructors -----------------------------------------------------------------
    @staticmethod
    def create(means, log_scales, quats, opacity_logits, sh, features=None) -> "Gaussians":
        """Validated constructor (use outside jit). Shapes as in the module docstring.

        ``sh`` may also be given as (N, 3) (degree 0). ``features=None`` gives C = 0.
        Raises ValueError naming the argument on a wrong shape or a non-finite value.
        """
        means = jnp.asarray(means)
        if not jnp.issubdtype(means.dtype, jnp.floating):
            means = means.astype(jnp.float32)
        dtype = means.dtype
        check_shape("means", means, (None, 3))
        n = means.shape[0]
        log_scales = jnp.asarray(log_scales, dtype)
        quats = jnp.asarray(quats, dtype)
        opacity_logits = jnp.asarray(opacity_logits, dtype)
        sh = jnp.asarray(sh, dtype)
        if sh.ndim == 2:
            sh = sh[:, None, :]
        features = jnp.zeros((n, 0), dtype) if features is None else jnp.asarray(features, dtype)
        g = Gaussians(means, log_scales, quats, opacity_logits, sh, features)
        validate_gaussians(g)
        return g

    @staticmethod
    def from_points(
        points,
        colors,
        *,
        scales=0.01,
        opacity=0.9,
        quats=None,
        features=None,
        sh_degree: int = 0,
    ) -> "Gaussians":
        """Isotropic Gaussians at points with given colours.

        points: (N, 3); colors: (N, 3) RGB in [0, 1] (or (3,), broadcast);
        scales: scalar, (N,) or (N, 3) standard deviations in metres (> 0);
        opacity: scalar or (N,) in (0, 1); quats: optional (N, 4) wxyz (identity by default);
        features: optional (N, C); sh_degree: 0..3 (higher coefficients start at zero).
        """
        points = jnp.asarray(points)
        if not jnp.issubdtype(points.dtype, jnp.floating):
            points = points.astype(jnp.float32)
        check_shape("points", points, (None, 3))
        dtype = points.dtype
        n = points.shape[0]
        colors = jnp.broadcast_to(jnp.asarray(colors, dtype), (n, 3))
        scales = jnp.asarray(scales, dtype)
        if scales.ndim == 1:
            scales = scales[:, None]
        scales = jnp.broadcast_to(scales, (n, 3))
        opacity = jnp.broadcast_to(jnp.asarray(opacity, dtype), (n,))
        check_finite("points", points)
        check_finite("colors", colors)
        if bool(np.any(np.asarray(scales) <= 0)):
            raise ValueError("scales must be positive")
        op = np.asarray(opacity)
        if np.any(op <= 0) or np.any(op >= 1):
            raise ValueError("opacity must lie strictly between 0 and 1")
        k = num_sh_bases(sh_degree)
        sh = jnp.zeros((n, k, 3), dtype).at[:, 0, :].set(rgb_to_sh0(colors))
        q = jnp.zeros((n, 4), dtype).at[:, 0].set(1.0) if quats is None else jnp.asarray(quats, dtype)
        logits = jnp.log(opacity) - jnp.log1p(-opacity)
        return Gaussians.create(points, jnp.log(scales), q, logits, sh, features)

    @staticmethod
    def empty(sh_degree: int = 0, num_features: int = 0, dtype=jnp.float32) -> "Gaussians":
        """A scene with N = 0."""
        k = num_sh_bases(sh_degree)
        z = lambda *s: jnp.zeros(s, dtype)  # noqa: E731
        return Gaussians(z(0, 3), z(0, 3), z(0, 4), z(0), z(0, k, 3), z(0, num_features))


def validate_gaussians(g: Gaussians, name: str = "gaussians") -> None:
    """Shape checks always; finiteness and non-zero quaternions only on concrete arrays."""
    if not isinstance(g, Gaussians):
        raise ValueError(f"{name} must be a Gaussians, got {type(g).__name__}")
    check_shape(f"{name}.means", g.means, (None, 3))
    n = g.means.shape[0]
    check_shape(f"{name}.log_scales", g.log_scales, (n, 3))
    check_shape(f"{name}.quats", g.quats, (n, 4))
    check_shape(f"{name}.opacity_logits", g.opacity_logits, (n,))
    check_shape(f"{name}.sh", g.sh, (n, None, 3))
    if g.sh.shape[1] not in _SH_COUNTS:
        raise ValueError(f"{name}.sh must have 1, 4, 9 or 16 coefficients per channel, got {g.sh.shape[1]}")
    check_shape(f"{name}.features", g.features, (n, None))
    for field in ("means", "log_scales", "quats", "opacity_logits", "sh", "features"):
        check_finite(f"{name}.{field}", getattr(g, field))
    try:
        q = np.asarray(g.quats)
    except Exception:  # a tracer: value checks happen outside jit only
        return
    if n and np.any(np.linalg.norm(q, axis=-1) == 0):
        raise ValueError(f"{name}.quats has zero-norm quaternion(s)")
