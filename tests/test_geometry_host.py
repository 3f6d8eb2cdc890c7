"""geometry.host: the NumPy pose helpers against scipy and MuJoCo, and the bridge to SE3."""

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from obact_jax.geometry import SE3, host, look_at


@pytest.fixture
def rotations():
    R = Rotation.random(64, random_state=0).as_matrix()
    # the branches of Shepperd's method: identity, and turns of pi about each axis
    extra = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])])
    return np.concatenate([R, extra])


def test_mat_to_quat_matches_mujoco_up_to_sign(rotations):
    q = host.mat_to_quat(rotations)
    assert q.shape == (len(rotations), 4)
    assert np.all(q[:, 0] >= 0.0)
    for R, qi in zip(rotations, q):
        ref = np.zeros(4)
        mujoco.mju_mat2Quat(ref, R.reshape(9))
        assert min(np.abs(qi - ref).max(), np.abs(qi + ref).max()) < 1e-12


def test_quat_round_trip(rotations):
    np.testing.assert_allclose(host.quat_to_mat(host.mat_to_quat(rotations)), rotations, atol=1e-12)


def test_inverse_and_se3_bridge():
    rng = np.random.default_rng(1)
    T = np.stack([host.pose(Rotation.random(random_state=i).as_matrix(), rng.normal(size=3)) for i in range(5)])
    np.testing.assert_allclose(host.inv(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    se3 = host.to_se3(T)
    assert isinstance(se3, SE3) and se3.batch_shape == (5,)
    np.testing.assert_allclose(host.to_matrix(se3), T, atol=1e-5)
    np.testing.assert_allclose(host.wxyz_xyz_to_pose(host.pose_to_wxyz_xyz(T)), T, atol=1e-12)


def test_look_at_np_matches_jax_look_at():
    eye, target = np.array([0.4, -0.1, 0.3]), np.array([0.0, 0.05, 0.02])
    np.testing.assert_allclose(host.look_at_np(eye, target), np.asarray(look_at(eye, target).as_matrix()), atol=1e-5)


def test_pose_error_and_rotations():
    T = host.pose(host.rot_z(0.3) @ host.rot_y(0.2) @ host.rot_x(-0.1), (0.1, 0.0, 0.0))
    dt, dr = host.pose_error(T, host.pose(host.rot_z(0.3) @ host.rot_y(0.2) @ host.rot_x(-0.1)))
    assert dt == pytest.approx(0.1) and dr == pytest.approx(0.0, abs=1e-6)
    dt, dr = host.pose_error(host.pose(host.rot_y(np.radians(30.0))), np.eye(4))
    assert dt == 0.0 and dr == pytest.approx(30.0)
    q0, q1 = host.mat_to_quat(np.eye(3)), host.mat_to_quat(host.rot_z(1.0))
    np.testing.assert_allclose(host.quat_to_mat(host.slerp(q0, q1, 0.5)), host.rot_z(0.5), atol=1e-12)
