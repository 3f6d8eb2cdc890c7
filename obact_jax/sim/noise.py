"""Calibration noise: what the robot believes versus the simulator's truth.

The simulator is the truth (its model holds the nominal hand-eye mounts and base poses).  A sampled
``Calibration`` keeps both sides apart:
- hand-eye: the believed T_ee_cam of each arm is the true one times exp(delta), delta ~ N(0, sigma);
- joint encoders: a reading is the true angle plus a fixed per-joint offset (the servo holds the *reading*
  at the commanded value, so a command q_cmd puts the joint at ``q_cmd - offset``);
- base-to-base: the left base defines the robot's world frame (believed exactly); the believed right base
  is off by a small rigid error, so the believed left-to-right transform is wrong.
Everything the robot reports (camera and end-effector poses) goes through ``believed_*``; anything that
scores the result (success checks, ground-truth geometry) uses the truth.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp

from obact_jax._validate import check_shape
from obact_jax.geometry.se3 import SE3
from obact_jax.sim import aloha
from obact_jax.sim.kinematics import ArmParams, arm_params, fk_camera, fk_ee

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class CalibrationNoiseConfig:
    """Standard deviations (per axis) of the calibration errors.  All zero = perfect calibration."""

    hand_eye_trans_std: float = 0.002  # m
    hand_eye_rot_std_deg: float = 0.5
    encoder_offset_std_deg: float = 0.1
    base_trans_std: float = 0.003  # m, right base relative to the left one
    base_rot_std_deg: float = 0.3

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{f.name} must be finite and >= 0, got {v}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Calibration:
    """true / believed: {'left': ArmParams, 'right': ArmParams}; encoder_offset: {'left': (6,), 'right': (6,)}
    radians (reading = truth + offset)."""

    true: dict
    believed: dict
    encoder_offset: dict


def _perturb(key, T: SE3, trans_std: float, rot_std_deg: float) -> SE3:
    std = jnp.asarray([trans_std] * 3 + [math.radians(rot_std_deg)] * 3, jnp.float32)
    delta = std * jax.random.normal(key, (6,), jnp.float32)
    return T @ SE3.exp(delta)


def perfect_calibration() -> Calibration:
    """Belief equals truth, zero encoder offsets."""
    true = {a: arm_params(a) for a in aloha.ARMS}
    return Calibration(true, dict(true), {a: jnp.zeros(6, jnp.float32) for a in aloha.ARMS})


def _true_arms() -> dict:
    """{'left': ArmParams, 'right': ArmParams}, the true calibration; built outside any jit (its constants are
    cached, and a cache filled inside a trace would hold tracers)."""
    return {a: arm_params(a) for a in aloha.ARMS}


def _calibration(key: Array, true: dict, hand_eye, base, encoders) -> Calibration:
    """The calibration of one draw of errors: ``hand_eye(key, T_ee_cam)`` and ``base(key, T_world_base)`` give
    an arm's believed poses (the base only for the right arm: the left base defines the robot's world),
    ``encoders(key)`` its (6,) encoder offsets; the keys are split from ``key`` in one fixed order; ``true``:
    ``_true_arms()``."""
    k_he, k_enc, k_base = jax.random.split(key, 3)
    he_keys = jax.random.split(k_he, len(aloha.ARMS))
    enc_keys = jax.random.split(k_enc, len(aloha.ARMS))
    believed, offsets = {}, {}
    for i, a in enumerate(aloha.ARMS):
        T_world_base = true[a].T_world_base
        if a != aloha.ARMS[0]:
            T_world_base = base(k_base, T_world_base)
        believed[a] = ArmParams(T_world_base, hand_eye(he_keys[i], true[a].T_ee_cam))
        offsets[a] = encoders(enc_keys[i])
    return Calibration(true, believed, offsets)


def sample_calibration(key: Array, config: CalibrationNoiseConfig = CalibrationNoiseConfig()) -> Calibration:
    """A seeded calibration error.  key: PRNG key; the same key gives the same errors."""
    if not isinstance(config, CalibrationNoiseConfig):
        raise ValueError(f"config must be a CalibrationNoiseConfig, got {type(config).__name__}")
    return _sample_calibration(key, _true_arms(), config)


# one program, as is calibration_of_size's: eagerly, one draw compiled about 60 single operations on a cold run
@partial(jax.jit, static_argnames=("config",))
def _sample_calibration(key: Array, true: dict, config: CalibrationNoiseConfig) -> Calibration:
    return _calibration(
        key, true, lambda k, T: _perturb(k, T, config.hand_eye_trans_std, config.hand_eye_rot_std_deg),
        lambda k, T: _perturb(k, T, config.base_trans_std, config.base_rot_std_deg),
        lambda k: math.radians(config.encoder_offset_std_deg) * jax.random.normal(k, (6,), jnp.float32))


@dataclasses.dataclass(frozen=True)
class CalibrationErrorSize:
    """Calibration errors of a fixed size (the calibration sweep): each robot's hand-eye error is a translation
    of exactly ``hand_eye_mm`` and a rotation of exactly ``hand_eye_deg`` (each arm in its own random
    direction), the right base is off by exactly ``base_mm`` / ``base_deg`` relative to the left, and every
    joint encoder reads off by exactly ``encoder_deg`` (random sign per joint).  Sizes, not deviations:
    a sweep over them measures success against a known error, where ``CalibrationNoiseConfig`` draws a
    population whose sizes spread."""

    hand_eye_mm: float = 0.0
    hand_eye_deg: float = 0.0
    base_mm: float = 0.0
    base_deg: float = 0.0
    encoder_deg: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{f.name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, f.name, float(v))

    @staticmethod
    def scaled(mm: float, deg: float, encoder_deg: float) -> "CalibrationErrorSize":
        """Hand-eye and base-to-base both ``mm`` / ``deg``, encoders ``encoder_deg``."""
        return CalibrationErrorSize(mm, deg, mm, deg, encoder_deg)


def _fixed_step(key, T: SE3, trans_m: float, rot_deg: float) -> SE3:
    """T exp(delta) with |delta translation| = trans_m and rotation angle rot_deg, directions uniform."""
    k_t, k_r = jax.random.split(key)
    unit = lambda k: (lambda v: v / jnp.linalg.norm(v))(jax.random.normal(k, (3,), jnp.float32))  # noqa: E731
    zero = jnp.zeros(3, jnp.float32)
    # a pure translation, then a pure rotation: each of exactly its size (one exp of both would couple them)
    return T @ SE3.exp(jnp.concatenate([trans_m * unit(k_t), zero])) @ SE3.exp(
        jnp.concatenate([zero, math.radians(rot_deg) * unit(k_r)]))


def calibration_of_size(key: Array, size: CalibrationErrorSize) -> Calibration:
    """A calibration whose errors have exactly ``size``'s magnitudes, in directions drawn from ``key`` (the
    same key gives the same directions, so the robots of a sweep keep their directions as the size grows).
    ``CalibrationErrorSize()`` (all zero) is ``perfect_calibration()`` to float32 rounding."""
    if not isinstance(size, CalibrationErrorSize):
        raise ValueError(f"size must be a CalibrationErrorSize, got {type(size).__name__}")
    return _calibration_of_size(key, _true_arms(), size)


@partial(jax.jit, static_argnames=("size",))
def _calibration_of_size(key: Array, true: dict, size: CalibrationErrorSize) -> Calibration:
    return _calibration(
        key, true, lambda k, T: _fixed_step(k, T, size.hand_eye_mm / 1000.0, size.hand_eye_deg),
        lambda k, T: _fixed_step(k, T, size.base_mm / 1000.0, size.base_deg),
        lambda k: math.radians(size.encoder_deg)
        * jnp.where(jax.random.bernoulli(k, 0.5, (6,)), 1.0, -1.0).astype(jnp.float32))


def _check(arm, q):
    if arm not in aloha.ARMS:
        raise ValueError(f"arm must be one of {aloha.ARMS}, got {arm!r}")
    check_shape("q", q, (..., 6))


def measured_joints(calib: Calibration, arm: str, q_true: Array) -> Array:
    """Encoder readings of the true joints. q_true: (..., 6) -> (..., 6)."""
    _check(arm, q_true)
    return jnp.asarray(q_true) + calib.encoder_offset[arm]


def command_to_true(calib: Calibration, arm: str, q_command: Array) -> Array:
    """Where the joints really go for a commanded reading. q_command: (..., 6) -> true (..., 6)."""
    _check(arm, q_command)
    return jnp.asarray(q_command) - calib.encoder_offset[arm]


def believed_camera_pose(calib: Calibration, arm: str, q_true: Array) -> SE3:
    """The wrist camera pose the robot reports (believed FK of the encoder readings). (..., 6) -> SE3 (...,)."""
    return fk_camera(measured_joints(calib, arm, q_true), calib.believed[arm])


def true_camera_pose(calib: Calibration, arm: str, q_true: Array) -> SE3:
    """The wrist camera's real pose. q_true: (..., 6) -> SE3 (...,)."""
    _check(arm, q_true)
    return fk_camera(jnp.asarray(q_true), calib.true[arm])


def believed_ee_pose(calib: Calibration, arm: str, q_true: Array) -> SE3:
    """The end-effector pose the robot reports. q_true: (..., 6) -> SE3 (...,)."""
    return fk_ee(measured_joints(calib, arm, q_true), calib.believed[arm])
