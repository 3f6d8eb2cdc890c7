"""Host-side pose maths in NumPy (float64, (..., 4, 4) homogeneous matrices), and the one bridge to ``SE3``.

The method's JAX code works on :class:`~obact_jax.geometry.se3.SE3`; scene set-up, records and MuJoCo
state are NumPy 4x4 matrices.  This module is the only place the two worlds meet (``to_se3`` /
``to_matrix``), so a convention (wxyz order, ``T_a_b`` maps b -> a) is stated once.  Nothing here is
jittable; it is for the host.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from obact_jax.geometry.se3 import SE3

__all__ = ["rot_x", "rot_y", "rot_z", "pose", "inv", "mat_to_quat", "quat_to_mat", "pose_to_wxyz_xyz",
           "wxyz_xyz_to_pose", "to_se3", "to_matrix", "slerp", "look_at_np", "pose_error"]


def rot_x(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose(R: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) pose from a (3, 3) rotation (default identity) and a (3,) translation."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid (..., 4, 4) poses (transpose of the rotation, no general matrix inverse)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, t)
    out[..., 3, 3] = 1.0
    return out


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 4) unit quaternion wxyz with w >= 0 (Shepperd's method: the
    largest of the four diagonal combinations is the divisor, so no branch divides by a small number)."""
    R = np.asarray(R, np.float64)
    m = R.reshape(-1, 3, 3)
    r = lambda i, j: m[:, i, j]  # noqa: E731
    tr = r(0, 0) + r(1, 1) + r(2, 2)
    k = np.argmax(np.stack([tr, r(0, 0), r(1, 1), r(2, 2)], -1), -1)
    # the four candidate quaternions, each (N, 4) before scaling by 1/s; the row chosen per matrix is the
    # one whose divisor s is largest
    diag = np.stack([1.0 + tr, 1.0 + r(0, 0) - r(1, 1) - r(2, 2), 1.0 - r(0, 0) + r(1, 1) - r(2, 2),
                     1.0 - r(0, 0) - r(1, 1) + r(2, 2)], -1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(diag, k[:, None], -1)[:, 0], 1e-300))
    wx, wy, wz = r(2, 1) - r(1, 2), r(0, 2) - r(2, 0), r(1, 0) - r(0, 1)
    xy, xz, yz = r(0, 1) + r(1, 0), r(0, 2) + r(2, 0), r(1, 2) + r(2, 1)
    cand = np.stack([np.stack([0.25 * s * s, wx, wy, wz], -1), np.stack([wx, 0.25 * s * s, xy, xz], -1),
                     np.stack([wy, xy, 0.25 * s * s, yz], -1), np.stack([wz, xz, yz, 0.25 * s * s], -1)], 1)
    q = cand[np.arange(len(m)), k] / s[:, None]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q.reshape(*R.shape[:-2], 4)


def quat_to_mat(q) -> np.ndarray:
    """(..., 4) quaternion wxyz (normalised here) -> (..., 3, 3) rotation."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1)
    return R.reshape(*q.shape[:-1], 3, 3)


def pose_to_wxyz_xyz(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 7) [qw, qx, qy, qz, x, y, z] (the SE3 layout)."""
    T = np.asarray(T, np.float64)
    return np.concatenate([mat_to_quat(T[..., :3, :3]), T[..., :3, 3]], -1)


def wxyz_xyz_to_pose(v: np.ndarray) -> np.ndarray:
    """(..., 7) [qw, qx, qy, qz, x, y, z] -> (..., 4, 4)."""
    v = np.asarray(v, np.float64)
    out = np.zeros((*v.shape[:-1], 4, 4))
    out[..., :3, :3] = quat_to_mat(v[..., :4])
    out[..., :3, 3] = v[..., 4:]
    out[..., 3, 3] = 1.0
    return out


def to_se3(T: np.ndarray, dtype=jnp.float32) -> SE3:
    """(..., 4, 4) NumPy pose(s) -> SE3 with the same batch shape (float32 unless ``dtype``)."""
    return SE3(jnp.asarray(pose_to_wxyz_xyz(T), dtype))


def to_matrix(T: SE3) -> np.ndarray:
    """SE3 of batch shape (...) -> (..., 4, 4) float64 NumPy."""
    return wxyz_xyz_to_pose(np.asarray(T.wxyz_xyz, np.float64))


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation of two (4,) wxyz quaternions along the shorter arc, s in [0, 1]."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    d = float(np.dot(q0, q1))
    if d < 0.0:  # shortest arc
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(min(1.0, d))
    return (math.sin((1 - s) * th) * q0 + math.sin(s * th) * q1) / math.sin(th)


def look_at_np(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) OpenCV camera pose (z forward, x right, y down) looking from ``eye`` to ``target``; the
    NumPy twin of :func:`obact_jax.geometry.look_at` (tests check they agree) for host-side set-up."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return pose(np.stack([x, y, z], axis=1), eye)


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) between two (..., 4, 4) NumPy poses; the max over a batch.
    For records and acceptance checks."""
    T_a, T_b = np.asarray(T_a, float).reshape(-1, 4, 4), np.asarray(T_b, float).reshape(-1, 4, 4)
    dt = np.linalg.norm(T_a[:, :3, 3] - T_b[:, :3, 3], axis=-1)
    R = np.einsum("nji,njk->nik", T_a[:, :3, :3], T_b[:, :3, :3])
    # atan2(sin, cos) keeps precision near identity (arccos of the trace does not)
    cos = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    sin = 0.5 * np.linalg.norm(w, axis=-1)
    return float(dt.max()), float(np.degrees(np.arctan2(sin, cos)).max())
