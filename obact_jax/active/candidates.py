"""Candidate camera poses on a hemisphere around the object centre (§III-C "Candidate View Sampling").

Every candidate is a look-at pose ``T_world_cam`` (OpenCV axes: z forward, y down) whose optical axis
passes through the centre and whose image *up* is world +z.  The grid is radii x elevations x
azimuths, a static size, so the kinematic filter (the feasible set V of eq. 1) is a boolean mask
instead of a shrinking array: downstream jitted code keeps one shape.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite, check_shape
from obact_jax.geometry import SE3, look_at

Array = jax.Array
FeasibleFn = Callable[[SE3], Array]  # T_world_cam (B,) -> (B,) bool


@dataclasses.dataclass(frozen=True)
class CandidateConfig:
    """Static hemisphere grid.  radii: metres from the centre; elevations_deg: above the horizontal
    plane through the centre, in (0, 90); azimuths_deg: about world z (0 = +x).  Default: 3 x 6 x 12 =
    216 candidates between 0.25 and 0.45 m, 15..75 deg up, every 30 deg around."""

    radii: tuple[float, ...] = (0.25, 0.35, 0.45)
    elevations_deg: tuple[float, ...] = (15.0, 27.0, 39.0, 51.0, 63.0, 75.0)
    azimuths_deg: tuple[float, ...] = tuple(float(a) for a in range(0, 360, 30))

    def __post_init__(self):
        for name in ("radii", "elevations_deg", "azimuths_deg"):
            v = getattr(self, name)
            if not isinstance(v, tuple) or len(v) == 0:
                raise ValueError(f"{name} must be a non-empty tuple, got {v!r}")
            if not all(np.isfinite(x) for x in v):
                raise ValueError(f"{name} must be finite, got {v!r}")
        if any(r <= 0 for r in self.radii):
            raise ValueError(f"radii must be positive, got {self.radii}")
        # 90 deg would look straight down, where "image up = world up" is undefined.
        if any(not 0.0 <= e < 90.0 for e in self.elevations_deg):
            raise ValueError(f"elevations_deg must lie in [0, 90), got {self.elevations_deg}")

    @property
    def count(self) -> int:
        return len(self.radii) * len(self.elevations_deg) * len(self.azimuths_deg)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Candidates:
    """A static batch of B candidate views.

    T_world_cam: SE3 (B,); eye: (B, 3) camera centres (world); radius, elevation, azimuth: (B,)
    (metres, radians, radians); feasible: (B,) bool, the kinematic filter's verdict (all True
    until :func:`filter_feasible`).
    """

    T_world_cam: SE3
    eye: Array
    radius: Array
    elevation: Array
    azimuth: Array
    feasible: Array

    @property
    def count(self) -> int:
        return int(self.eye.shape[0])

    @property
    def num_feasible(self) -> int:
        return int(np.count_nonzero(np.asarray(self.feasible)))


def hemisphere_candidates(centre, config: CandidateConfig = CandidateConfig()) -> Candidates:
    """Look-at poses on the hemisphere grid around ``centre``.

    centre: (3,) world point the cameras aim at.  Returns Candidates with B = config.count, ordered
    radius-major, then elevation, then azimuth; float32 (float64 under x64).
    """
    check_shape("centre", centre, (3,))
    check_finite("centre", centre)
    if not isinstance(config, CandidateConfig):
        raise ValueError(f"config must be a CandidateConfig, got {type(config).__name__}")
    dtype = jnp.result_type(float)
    r, el, az = np.meshgrid(
        np.asarray(config.radii, np.float64),
        np.radians(np.asarray(config.elevations_deg, np.float64)),
        np.radians(np.asarray(config.azimuths_deg, np.float64)),
        indexing="ij",
    )
    r, el, az = r.ravel(), el.ravel(), az.ravel()
    direction = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    # NumPy in the working dtype (the same IEEE sums as jnp's): eager jnp operations here compiled on a cold run
    c = np.asarray(centre, dtype)
    eye = c + np.asarray(r[:, None] * direction, dtype)
    poses = look_at(eye, np.broadcast_to(c, eye.shape), up=(0.0, 0.0, 1.0))
    eye = jnp.asarray(eye)
    return Candidates(
        T_world_cam=poses, eye=eye, radius=jnp.asarray(r, dtype), elevation=jnp.asarray(el, dtype),
        azimuth=jnp.asarray(az, dtype), feasible=jnp.ones((r.shape[0],), bool),
    )


def filter_feasible(candidates: Candidates, feasible_fn: FeasibleFn | None) -> Candidates:
    """AND the candidates' feasible mask with ``feasible_fn(T_world_cam (B,)) -> (B,) bool``.

    The caller owns the kinematics (e.g. batched IK of the observer arm through ``T_ee_cam``);
    ``None`` keeps every candidate.  Shapes never change: infeasible ones stay, masked out.
    Raises ValueError if feasible_fn returns the wrong shape.
    """
    if feasible_fn is None:
        return candidates
    ok = np.asarray(feasible_fn(candidates.T_world_cam))
    if ok.shape != (candidates.count,):
        raise ValueError(f"feasible_fn must return shape ({candidates.count},), got {ok.shape}")
    return dataclasses.replace(candidates, feasible=jnp.asarray(candidates.feasible) & jnp.asarray(ok.astype(bool)))
