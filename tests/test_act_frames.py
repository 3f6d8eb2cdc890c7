"""Eq. (6) camera-frame actions, the robot-frame ablation and the pose-action layout."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry.se3 import SE3, SO3
from obact_jax.imitation import frames as F
from obact_jax.imitation.transfer import camera_in_actor_base, trajectory_from_camera, trajectory_to_camera


def _random_se3(rng, shape=()):
    tangent = np.concatenate([rng.normal(0, 0.5, (*shape, 3)), rng.normal(0, 1.2, (*shape, 3))], -1)
    return SE3.exp(jnp.asarray(tangent))


def _chain(x64_rng):
    rng = x64_rng
    return dict(T_O_EO=_random_se3(rng), T_EO_C=_random_se3(rng), T_O_A=_random_se3(rng))


def test_eq6_matches_matrix_chain_and_round_trips(x64):
    rng = np.random.default_rng(0)
    ch = _chain(rng)
    T_A_EA = _random_se3(rng, (17,))
    T_C_EA = trajectory_to_camera(T_A_EA, **ch)
    m = {k: np.asarray(v.as_matrix()) for k, v in ch.items()}
    ref = np.linalg.inv(m["T_EO_C"]) @ np.linalg.inv(m["T_O_EO"]) @ m["T_O_A"] @ np.asarray(T_A_EA.as_matrix())
    np.testing.assert_allclose(T_C_EA.as_matrix(), ref, atol=1e-12)
    back = trajectory_from_camera(T_C_EA, **ch)
    np.testing.assert_allclose(back.as_matrix(), T_A_EA.as_matrix(), atol=1e-12)
    T_A_C = camera_in_actor_base(ch["T_O_EO"], ch["T_EO_C"], ch["T_O_A"])
    np.testing.assert_allclose((T_A_C.inverse() @ T_A_EA).as_matrix(), ref, atol=1e-12)


def test_6d_rotation_round_trip_and_projection(x64):
    rng = np.random.default_rng(1)
    r = SO3.exp(jnp.asarray(rng.normal(0, 1.5, (50, 3))))
    back = F.rotation_from_6d(F.rotation_to_6d(r))
    np.testing.assert_allclose(back.as_matrix(), r.as_matrix(), atol=1e-12)
    noisy = F.rotation_to_6d(r) + 0.1 * rng.normal(size=(50, 6))
    m = np.asarray(F.rotation_from_6d(jnp.asarray(noisy)).as_matrix())
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-10)
    # Gram-Schmidt keeps the first column's direction
    a = noisy[:, :3] / np.linalg.norm(noisy[:, :3], axis=-1, keepdims=True)
    np.testing.assert_allclose(m[:, :, 0], a, atol=1e-10)


def test_pose_action_layout(x64):
    rng = np.random.default_rng(2)
    T = _random_se3(rng, (4,))
    g = jnp.asarray(rng.uniform(0, 1, 4))
    v = F.pose_action(T, g)
    assert v.shape == (4, F.POSE_ACTION_DIM)
    np.testing.assert_allclose(v[:, :3], T.translation())
    np.testing.assert_allclose(v[:, 3:6], T.rotation().as_matrix()[:, :, 0], atol=1e-14)
    np.testing.assert_allclose(v[:, 6:9], T.rotation().as_matrix()[:, :, 1], atol=1e-14)
    np.testing.assert_allclose(v[:, 9], g)
    T2, g2 = F.split_pose_action(v)
    np.testing.assert_allclose(T2.as_matrix(), T.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g2, g)


def test_frame_modes_encode_decode(x64):
    rng = np.random.default_rng(3)
    ch = _chain(rng)
    T_A_C = camera_in_actor_base(ch["T_O_EO"], ch["T_EO_C"], ch["T_O_A"])
    T_A_EA = _random_se3(rng, (9,))
    grip = jnp.asarray(rng.uniform(0, 1, 9))
    vec, cam = F.encode_poses("camera", T_A_EA, grip, T_A_C)
    assert cam is None
    np.testing.assert_allclose(vec, F.pose_action(trajectory_to_camera(T_A_EA, **ch), grip), atol=1e-12)
    T_back, g_back = F.decode_actions("camera", vec, T_A_C)
    np.testing.assert_allclose(T_back.as_matrix(), T_A_EA.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g_back, grip)
    vec_r, cam_r = F.encode_poses("robot", T_A_EA, grip, T_A_C)
    np.testing.assert_allclose(vec_r, F.pose_action(T_A_EA, grip))
    assert cam_r.shape == (9, F.POSE_DIM)
    np.testing.assert_allclose(cam_r[5], F.pose_to_vector(T_A_C))
    T_r, _ = F.decode_actions("robot", vec_r, T_A_C)
    np.testing.assert_allclose(T_r.as_matrix(), T_A_EA.as_matrix(), atol=1e-12)
    # Camera-frame vectors are invariant to moving the whole scene with the camera
    # (the ambidextrous property): same relative pose -> same policy input.
    shift = _random_se3(rng)
    vec_s, _ = F.encode_poses("camera", shift @ T_A_EA, grip, shift @ T_A_C)
    np.testing.assert_allclose(vec_s, vec, atol=1e-12)
    with pytest.raises(ValueError, match="frame"):
        F.encode_poses("world", T_A_EA, grip, T_A_C)


def test_float32_round_trip_is_tight():
    rng = np.random.default_rng(4)
    ch = {k: SE3(v.wxyz_xyz.astype(jnp.float32)) for k, v in _chain(rng).items()}
    T_A_EA = SE3(_random_se3(rng, (32,)).wxyz_xyz.astype(jnp.float32))
    back = jax.jit(lambda t: trajectory_from_camera(trajectory_to_camera(t, **ch), **ch))(T_A_EA)
    np.testing.assert_allclose(back.as_matrix(), T_A_EA.as_matrix(), atol=2e-6)
