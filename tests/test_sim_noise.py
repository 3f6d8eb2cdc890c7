"""Calibration noise keeps belief and truth apart, seeded."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry.se3 import rotation_angle
from obact_jax.sim import aloha, noise
from obact_jax.sim import kinematics as K

Q = jnp.asarray(aloha.HOME_JOINTS + 0.1, jnp.float32)


def _leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_seeded_and_distinct():
    a = noise.sample_calibration(jax.random.key(3))
    assert _leaves_equal(a, noise.sample_calibration(jax.random.key(3)))
    assert not _leaves_equal(a, noise.sample_calibration(jax.random.key(4)))


def test_truth_is_the_simulator_and_belief_differs():
    cal = noise.sample_calibration(jax.random.key(0))
    for arm in aloha.ARMS:
        T_true = noise.true_camera_pose(cal, arm, Q)
        np.testing.assert_allclose(np.asarray(T_true.wxyz_xyz), np.asarray(K.fk_camera(Q, K.arm_params(arm)).wxyz_xyz),
                                   atol=1e-6)
        T_bel = noise.believed_camera_pose(cal, arm, Q)
        dt = float(jnp.linalg.norm(T_bel.translation() - T_true.translation()))
        assert 1e-5 < dt < 0.05
    # Left base defines the robot's world (exact); the right base is believed with an error.
    np.testing.assert_array_equal(np.asarray(cal.believed["left"].T_world_base.wxyz_xyz),
                                  np.asarray(cal.true["left"].T_world_base.wxyz_xyz))
    assert np.abs(np.asarray(cal.believed["right"].T_world_base.wxyz_xyz - cal.true["right"].T_world_base.wxyz_xyz)).max() > 1e-5


def test_error_magnitudes_follow_config():
    cfg = noise.CalibrationNoiseConfig(hand_eye_trans_std=0.004, hand_eye_rot_std_deg=1.0, encoder_offset_std_deg=0.0,
                                       base_trans_std=0.0, base_rot_std_deg=0.0)
    t_err, r_err = [], []
    for k in range(200):
        cal = noise.sample_calibration(jax.random.key(k), cfg)
        d = cal.true["left"].T_ee_cam.inverse() @ cal.believed["left"].T_ee_cam
        t_err.append(np.asarray(d.translation()))
        r_err.append(float(rotation_angle(d.rotation())))
        assert np.all(np.asarray(cal.encoder_offset["left"]) == 0)
    # Per-axis std of the translation error ~ 4 mm; rotation angle ~ chi(3) * 1 deg (mean ~1.6 deg).
    assert 0.003 < np.std(np.stack(t_err)) < 0.005
    assert 1.2 < math.degrees(np.mean(r_err)) < 2.0


def test_perfect_and_encoder_round_trip():
    cal = noise.perfect_calibration()
    for arm in aloha.ARMS:
        np.testing.assert_allclose(np.asarray(noise.believed_camera_pose(cal, arm, Q).wxyz_xyz),
                                   np.asarray(noise.true_camera_pose(cal, arm, Q).wxyz_xyz), atol=1e-7)
    cal = noise.sample_calibration(jax.random.key(1))
    q_cmd = noise.measured_joints(cal, "right", Q)
    np.testing.assert_allclose(np.asarray(noise.command_to_true(cal, "right", q_cmd)), np.asarray(Q), atol=1e-6)
    assert np.abs(np.asarray(q_cmd - Q)).max() > 0


def test_bad_input():
    with pytest.raises(ValueError, match="hand_eye_trans_std"):
        noise.CalibrationNoiseConfig(hand_eye_trans_std=-1.0)
    cal = noise.perfect_calibration()
    with pytest.raises(ValueError, match="arm"):
        noise.measured_joints(cal, "middle", Q)
    with pytest.raises(ValueError, match="q"):
        noise.measured_joints(cal, "left", jnp.zeros(5))
