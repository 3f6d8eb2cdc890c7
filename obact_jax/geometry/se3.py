"""Lie groups SO(3), SE(3) and Sim(3) as frozen pytree dataclasses.

Conventions (DESIGN.md section 4):
- quaternions are wxyz;
- ``T_a_b`` maps points in frame b to frame a, ``p_a = T_a_b @ p_b``;
- the SE(3) tangent is ordered (translation, rotation): ``(..., 6) = (v, omega)``;
- batch axes lead and broadcast, as in numpy.

Every ``exp``/``log`` swaps a safe value in *before* a division or sqrt near the
singular points (theta -> 0, theta -> pi) so neither the value nor the gradient of
the unused branch can be NaN.
"""

from __future__ import annotations

import dataclasses
from typing import Union

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite, check_shape, check_unit_quaternion

Array = jax.Array

# Below this squared angle the Taylor branches are used.  1e-6 rad^2 keeps the
# float32 truncation error of every series below 1e-9.
_SMALL_ANGLE_SQ = 1e-6


def _pytree_dataclass(cls):
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def skew(v: Array) -> Array:
    """Cross-product matrix. v: (..., 3) -> (..., 3, 3) with skew(a) @ b = a x b."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def _quat_multiply(q: Array, r: Array) -> Array:
    w0, x0, y0, z0 = jnp.moveaxis(q, -1, 0)
    w1, x1, y1, z1 = jnp.moveaxis(r, -1, 0)
    return jnp.stack(
        [
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        ],
        axis=-1,
    )


def _matrix_to_quat(m: Array) -> Array:
    """Rotation matrix (..., 3, 3) -> unit quaternion wxyz (..., 4), Shepperd's method.

    All four candidate formulas are evaluated with a safe denominator and the one
    with the largest pivot is selected, so gradients stay finite.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    pivots = jnp.stack([trace, m00, m11, m22], axis=-1)
    choice = jnp.argmax(pivots, axis=-1)

    def safe_half_inv_sqrt(x):
        s = jnp.sqrt(jnp.maximum(x, 1e-12))
        return s, 0.5 / s  # (2|q_k|, 1 / (4 |q_k|))

    s0, i0 = safe_half_inv_sqrt(1.0 + trace)
    q0 = jnp.stack([0.5 * s0, (m21 - m12) * i0, (m02 - m20) * i0, (m10 - m01) * i0], -1)
    s1, i1 = safe_half_inv_sqrt(1.0 + m00 - m11 - m22)
    q1 = jnp.stack([(m21 - m12) * i1, 0.5 * s1, (m01 + m10) * i1, (m02 + m20) * i1], -1)
    s2, i2 = safe_half_inv_sqrt(1.0 - m00 + m11 - m22)
    q2 = jnp.stack([(m02 - m20) * i2, (m01 + m10) * i2, 0.5 * s2, (m12 + m21) * i2], -1)
    s3, i3 = safe_half_inv_sqrt(1.0 - m00 - m11 + m22)
    q3 = jnp.stack([(m10 - m01) * i3, (m02 + m20) * i3, (m12 + m21) * i3, 0.5 * s3], -1)
    cands = jnp.stack([q0, q1, q2, q3], axis=-2)
    q = jnp.take_along_axis(cands, choice[..., None, None], axis=-2)[..., 0, :]
    # Canonical sign: w >= 0.
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def _polar_orthonormalize(m: Array, iterations: int = 8) -> Array:
    """Orthogonal polar factor of m (..., 3, 3) by Newton's iteration X <- (X + X^-T) / 2.

    Quadratic convergence: from a matrix within 1e-3 of a rotation two steps reach float64
    precision; 8 steps cover matrices far from orthonormal. Exact rotations are fixed points.
    """
    x = m
    for _ in range(iterations):
        x = 0.5 * (x + jnp.swapaxes(jnp.linalg.inv(x), -1, -2))
    return x


def project_to_rotation(m: Array) -> Array:
    """Nearest rotation matrix (Frobenius) to m: (..., 3, 3), via SVD with det fix."""
    u, _, vt = jnp.linalg.svd(m)
    d = jnp.sign(jnp.linalg.det(u @ vt))
    d = jnp.where(d == 0, 1.0, d)
    fix = jnp.concatenate([jnp.ones_like(d)[..., None].repeat(2, -1), d[..., None]], -1)
    return (u * fix[..., None, :]) @ vt


def _constant(values: tuple, batch_shape: tuple[int, ...], dtype) -> Array:
    """``values`` as a (*batch_shape, len(values)) array: the unit from NumPy (a transfer; eagerly, zeros and a
    scatter compiled two programs per shape on a cold run), broadcast only when batched."""
    unit = jnp.asarray(np.asarray(values, np.dtype(dtype)))
    return unit if not tuple(batch_shape) else jnp.broadcast_to(unit, (*batch_shape, len(values)))


@_pytree_dataclass
class SO3:
    """A rotation. ``wxyz: (..., 4)`` unit quaternion, w first."""

    wxyz: Array

    # -- constructors -------------------------------------------------------------
    @staticmethod
    def identity(batch_shape: tuple[int, ...] = (), dtype=jnp.float32) -> "SO3":
        return SO3(_constant((1.0, 0.0, 0.0, 0.0), batch_shape, dtype))

    @staticmethod
    def from_quaternion_wxyz(wxyz: Array, *, normalize: bool = False) -> "SO3":
        """Validated constructor. wxyz: (..., 4), finite; must be unit-norm (within 1e-3)
        unless ``normalize`` is True, in which case it is normalised."""
        check_shape("wxyz", wxyz, (..., 4))
        check_finite("wxyz", wxyz)
        if normalize:
            return SO3(jnp.asarray(wxyz)).normalize()
        check_unit_quaternion("wxyz", wxyz)
        return SO3(jnp.asarray(wxyz))

    @staticmethod
    def from_quaternion_xyzw(xyzw: Array, *, normalize: bool = False) -> "SO3":
        """As :meth:`from_quaternion_wxyz` for scalar-last quaternions (scipy's order)."""
        check_shape("xyzw", xyzw, (..., 4))
        return SO3.from_quaternion_wxyz(jnp.roll(jnp.asarray(xyzw), 1, axis=-1), normalize=normalize)

    @staticmethod
    def from_matrix(matrix: Array) -> "SO3":
        """matrix: (..., 3, 3) with positive determinant; orthonormalised to the nearest
        rotation by Newton's polar iteration (differentiable, unlike an SVD whose gradient
        is NaN at the repeated singular values of an exact rotation)."""
        return SO3(_matrix_to_quat(_polar_orthonormalize(jnp.asarray(matrix))))

    @staticmethod
    def exp(omega: Array) -> "SO3":
        """Axis-angle omega: (..., 3) radians -> rotation."""
        omega = jnp.asarray(omega)
        theta_sq = jnp.sum(omega**2, axis=-1)
        small = theta_sq < _SMALL_ANGLE_SQ
        safe_sq = jnp.where(small, 1.0, theta_sq)
        theta = jnp.sqrt(safe_sq)
        half = 0.5 * theta
        real = jnp.where(small, 1.0 - theta_sq / 8.0 + theta_sq**2 / 384.0, jnp.cos(half))
        # sin(theta/2)/theta
        coef = jnp.where(small, 0.5 - theta_sq / 48.0 + theta_sq**2 / 3840.0, jnp.sin(half) / theta)
        return SO3(jnp.concatenate([real[..., None], coef[..., None] * omega], axis=-1))

    @staticmethod
    def from_rpy_radians(roll: Array, pitch: Array, yaw: Array) -> "SO3":
        """Intrinsic z-y'-x'' (R = Rz(yaw) Ry(pitch) Rx(roll))."""
        roll, pitch, yaw = map(jnp.asarray, (roll, pitch, yaw))
        z = jnp.zeros_like(roll)
        rx = SO3.exp(jnp.stack([roll, z, z], -1))
        ry = SO3.exp(jnp.stack([z, pitch, z], -1))
        rz = SO3.exp(jnp.stack([z, z, yaw], -1))
        return rz @ ry @ rx

    # -- operations ---------------------------------------------------------------
    def log(self) -> Array:
        """Rotation -> axis-angle (..., 3), angle in [0, pi]."""
        q = self.wxyz
        # Shortest-path representative: w >= 0 gives theta in [0, pi].
        q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)
        w, v = q[..., 0], q[..., 1:]
        v_sq = jnp.sum(v**2, axis=-1)
        small = v_sq < _SMALL_ANGLE_SQ * 0.25
        safe_v_sq = jnp.where(small, 1.0, v_sq)
        v_norm = jnp.sqrt(safe_v_sq)
        safe_w = jnp.where(small, w, 1.0)
        # theta/|v| = 2 atan2(|v|, w)/|v|; Taylor near |v| = 0: 2/w (1 - v^2/(3 w^2)).
        coef = jnp.where(
            small,
            2.0 / safe_w - 2.0 * v_sq / (3.0 * safe_w**3),
            2.0 * jnp.arctan2(v_norm, w) / v_norm,
        )
        return coef[..., None] * v

    def as_matrix(self) -> Array:
        """(..., 3, 3)."""
        q = self.wxyz
        w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
        return jnp.stack(
            [
                jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
            ],
            axis=-2,
        )

    def as_quaternion_xyzw(self) -> Array:
        return jnp.roll(self.wxyz, -1, axis=-1)

    def inverse(self) -> "SO3":
        return SO3(self.wxyz * jnp.array([1.0, -1.0, -1.0, -1.0], self.wxyz.dtype))

    def normalize(self) -> "SO3":
        n = jnp.linalg.norm(self.wxyz, axis=-1, keepdims=True)
        return SO3(self.wxyz / jnp.where(n == 0, 1.0, n))

    def apply(self, points: Array) -> Array:
        """points: (..., 3) -> (..., 3). Broadcasts batch axes."""
        points = jnp.asarray(points)
        w = self.wxyz[..., :1]
        u = self.wxyz[..., 1:]
        t = 2.0 * jnp.cross(u, points)
        return points + w * t + jnp.cross(u, t)

    def multiply(self, other: "SO3") -> "SO3":
        return SO3(_quat_multiply(self.wxyz, other.wxyz))

    def adjoint(self) -> Array:
        return self.as_matrix()

    def __matmul__(self, other: Union["SO3", Array]):
        if isinstance(other, SO3):
            return self.multiply(other)
        return self.apply(other)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.wxyz.shape[:-1]

    def __getitem__(self, idx) -> "SO3":
        return SO3(self.wxyz[idx])


def _se3_v_coefficients(theta_sq: Array):
    """A = (1 - cos t)/t^2, B = (t - sin t)/t^3 with safe small-angle Taylor series."""
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = jnp.where(small, 1.0, theta_sq)
    theta = jnp.sqrt(safe_sq)
    a = jnp.where(small, 0.5 - theta_sq / 24.0 + theta_sq**2 / 720.0, (1.0 - jnp.cos(theta)) / safe_sq)
    b = jnp.where(
        small, 1.0 / 6.0 - theta_sq / 120.0 + theta_sq**2 / 5040.0, (theta - jnp.sin(theta)) / (safe_sq * theta)
    )
    return a, b


@_pytree_dataclass
class SE3:
    """A rigid transform. ``wxyz_xyz: (..., 7)``: unit quaternion then translation."""

    wxyz_xyz: Array

    @staticmethod
    def identity(batch_shape: tuple[int, ...] = (), dtype=jnp.float32) -> "SE3":
        return SE3(_constant((1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), batch_shape, dtype))

    @staticmethod
    def from_rotation_translation(rotation: SO3, translation: Array) -> "SE3":
        """rotation: SO3 (...,), translation: (..., 3). Batch shapes broadcast."""
        translation = jnp.asarray(translation)
        shape = jnp.broadcast_shapes(rotation.batch_shape, translation.shape[:-1])
        q = jnp.broadcast_to(rotation.wxyz, (*shape, 4))
        t = jnp.broadcast_to(translation, (*shape, 3)).astype(q.dtype)
        return SE3(jnp.concatenate([q, t], axis=-1))

    @staticmethod
    def from_translation(translation: Array) -> "SE3":
        translation = jnp.asarray(translation)
        return SE3.from_rotation_translation(SO3.identity(translation.shape[:-1], translation.dtype), translation)

    @staticmethod
    def from_rotation(rotation: SO3) -> "SE3":
        return SE3.from_rotation_translation(rotation, jnp.zeros((*rotation.batch_shape, 3), rotation.wxyz.dtype))

    @staticmethod
    def from_matrix(matrix: Array) -> "SE3":
        """matrix: (..., 4, 4) (or (..., 3, 4)); the rotation block is orthonormalised."""
        matrix = jnp.asarray(matrix)
        return SE3.from_rotation_translation(SO3.from_matrix(matrix[..., :3, :3]), matrix[..., :3, 3])

    @staticmethod
    def exp(tangent: Array) -> "SE3":
        """tangent: (..., 6) = (v, omega) -> transform."""
        tangent = jnp.asarray(tangent)
        v, omega = tangent[..., :3], tangent[..., 3:]
        rot = SO3.exp(omega)
        a, b = _se3_v_coefficients(jnp.sum(omega**2, axis=-1))
        wxv = jnp.cross(omega, v)
        t = v + a[..., None] * wxv + b[..., None] * jnp.cross(omega, wxv)
        return SE3.from_rotation_translation(rot, t)

    def rotation(self) -> SO3:
        return SO3(self.wxyz_xyz[..., :4])

    def translation(self) -> Array:
        return self.wxyz_xyz[..., 4:]

    def log(self) -> Array:
        """Transform -> tangent (..., 6) = (v, omega)."""
        omega = self.rotation().log()
        t = self.translation()
        theta_sq = jnp.sum(omega**2, axis=-1)
        small = theta_sq < _SMALL_ANGLE_SQ
        safe_sq = jnp.where(small, 1.0, theta_sq)
        theta = jnp.sqrt(safe_sq)
        half = 0.5 * theta
        # V^-1 = I - 1/2 W + c W^2, c = (1 - (t/2) cot(t/2)) / t^2; at t -> pi cot -> 0, finite.
        c = jnp.where(
            small,
            1.0 / 12.0 + theta_sq / 720.0 + theta_sq**2 / 30240.0,
            (1.0 - half * jnp.cos(half) / jnp.sin(jnp.where(small, 1.0, half))) / safe_sq,
        )
        wxt = jnp.cross(omega, t)
        v = t - 0.5 * wxt + c[..., None] * jnp.cross(omega, wxt)
        return jnp.concatenate([v, omega], axis=-1)

    def as_matrix(self) -> Array:
        """(..., 4, 4) homogeneous matrix."""
        r = self.rotation().as_matrix()
        t = self.translation()
        top = jnp.concatenate([r, t[..., None]], axis=-1)
        bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], r.dtype), (*top.shape[:-2], 1, 4))
        return jnp.concatenate([top, bottom], axis=-2)

    def inverse(self) -> "SE3":
        r_inv = self.rotation().inverse()
        return SE3.from_rotation_translation(r_inv, -r_inv.apply(self.translation()))

    def normalize(self) -> "SE3":
        return SE3.from_rotation_translation(self.rotation().normalize(), self.translation())

    def apply(self, points: Array) -> Array:
        """points: (..., 3) -> (..., 3)."""
        return self.rotation().apply(points) + self.translation()

    def multiply(self, other: "SE3") -> "SE3":
        r = self.rotation()
        return SE3.from_rotation_translation(r @ other.rotation(), r.apply(other.translation()) + self.translation())

    def adjoint(self) -> Array:
        """(..., 6, 6) adjoint for the (v, omega) tangent: [[R, [t]x R], [0, R]]."""
        r = self.rotation().as_matrix()
        tr = skew(self.translation()) @ r
        zeros = jnp.zeros_like(r)
        return jnp.concatenate(
            [jnp.concatenate([r, tr], axis=-1), jnp.concatenate([zeros, r], axis=-1)], axis=-2
        )

    def __matmul__(self, other: Union["SE3", Array]):
        if isinstance(other, SE3):
            return self.multiply(other)
        return self.apply(other)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.wxyz_xyz.shape[:-1]

    def __getitem__(self, idx) -> "SE3":
        return SE3(self.wxyz_xyz[idx])


@_pytree_dataclass
class Sim3:
    """A similarity ``p -> s R p + t``. ``wxyz_xyz_s: (..., 8)``: quaternion, translation, scale."""

    wxyz_xyz_s: Array

    @staticmethod
    def identity(batch_shape: tuple[int, ...] = (), dtype=jnp.float32) -> "Sim3":
        return Sim3(_constant((1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), batch_shape, dtype))

    @staticmethod
    def from_scale_rotation_translation(scale: Array, rotation: SO3, translation: Array) -> "Sim3":
        """scale: (...,) > 0, rotation: SO3 (...,), translation: (..., 3)."""
        scale = jnp.asarray(scale, rotation.wxyz.dtype)
        translation = jnp.asarray(translation, rotation.wxyz.dtype)
        shape = jnp.broadcast_shapes(rotation.batch_shape, translation.shape[:-1], scale.shape)
        return Sim3(
            jnp.concatenate(
                [
                    jnp.broadcast_to(rotation.wxyz, (*shape, 4)),
                    jnp.broadcast_to(translation, (*shape, 3)),
                    jnp.broadcast_to(scale, shape)[..., None],
                ],
                axis=-1,
            )
        )

    def rotation(self) -> SO3:
        return SO3(self.wxyz_xyz_s[..., :4])

    def translation(self) -> Array:
        return self.wxyz_xyz_s[..., 4:7]

    def scale(self) -> Array:
        return self.wxyz_xyz_s[..., 7]

    def apply(self, points: Array) -> Array:
        """points: (..., 3) -> (..., 3)."""
        return self.scale()[..., None] * self.rotation().apply(points) + self.translation()

    def multiply(self, other: "Sim3") -> "Sim3":
        r = self.rotation()
        s = self.scale()
        return Sim3.from_scale_rotation_translation(
            s * other.scale(), r @ other.rotation(), s[..., None] * r.apply(other.translation()) + self.translation()
        )

    def inverse(self) -> "Sim3":
        r_inv = self.rotation().inverse()
        s_inv = 1.0 / self.scale()
        return Sim3.from_scale_rotation_translation(s_inv, r_inv, -s_inv[..., None] * r_inv.apply(self.translation()))

    def as_matrix(self) -> Array:
        """(..., 4, 4) with top-left block s R."""
        r = self.rotation().as_matrix() * self.scale()[..., None, None]
        top = jnp.concatenate([r, self.translation()[..., None]], axis=-1)
        bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], r.dtype), (*top.shape[:-2], 1, 4))
        return jnp.concatenate([top, bottom], axis=-2)

    def transform_pose(self, pose: SE3) -> SE3:
        """Map a pose (camera in frame b) through this similarity (b -> a): the rotation
        is composed, the position is mapped as a point; scale does not enter the rotation."""
        r = self.rotation()
        return SE3.from_rotation_translation(r @ pose.rotation(), self.apply(pose.translation()))

    def __matmul__(self, other: Union["Sim3", Array]):
        if isinstance(other, Sim3):
            return self.multiply(other)
        return self.apply(other)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.wxyz_xyz_s.shape[:-1]


def pose_distance(a: SE3, b: SE3, rot_weight: float = 1.0) -> Array:
    """Eq. (1)'s d_pose: ``||t_a - t_b|| + rot_weight * angle(R_a^T R_b)``.

    a, b: SE3 with broadcastable batch shapes -> (...,) in metres + weighted radians.
    The angle comes from a NaN-safe log, so the distance is differentiable everywhere
    except exactly at a == b for the translation norm (handled by a safe sqrt).
    """
    dt = a.translation() - b.translation()
    dt_sq = jnp.sum(dt**2, axis=-1)
    trans = jnp.where(dt_sq > 0, jnp.sqrt(jnp.where(dt_sq > 0, dt_sq, 1.0)), 0.0)
    return trans + rot_weight * rotation_angle(a.rotation().inverse() @ b.rotation())


def rotation_angle(r: SO3) -> Array:
    """Angle in [0, pi] of a rotation, (...,). Safe gradient at zero."""
    omega = r.log()
    sq = jnp.sum(omega**2, axis=-1)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def look_at(eye: Array, target: Array, up: Array = (0.0, 0.0, 1.0)) -> SE3:
    """Camera pose ``T_world_cam`` (OpenCV: z forward, x right, y down) looking from eye to target.

    eye, target: (..., 3); up: (..., 3), the world direction that appears *up* in the image.
    When the view direction is parallel to ``up`` a fallback up vector (world y) is used,
    so the result is always a valid rotation.
    """
    check_shape("eye", eye, (..., 3))
    check_shape("target", target, (..., 3))
    check_finite("eye", eye)
    check_finite("target", target)
    return _look_at(eye, target, up)


@jax.jit  # one program per shape; eagerly, ~20 operations each compiled on a cold run
def _look_at(eye, target, up) -> SE3:
    eye = jnp.asarray(eye, jnp.result_type(float))
    target = jnp.asarray(target, eye.dtype)
    up = jnp.broadcast_to(jnp.asarray(up, eye.dtype), jnp.broadcast_shapes(eye.shape, target.shape))
    z = target - eye
    z = z / jnp.maximum(jnp.linalg.norm(z, axis=-1, keepdims=True), 1e-12)
    # Right = forward x up; image y = forward x right points down (against `up`).
    x = jnp.cross(z, up)
    x_norm = jnp.linalg.norm(x, axis=-1, keepdims=True)
    alt_up = jnp.broadcast_to(jnp.array([0.0, 1.0, 0.0], eye.dtype), up.shape)
    x_alt = jnp.cross(z, alt_up)
    degenerate = x_norm < 1e-6
    x = jnp.where(degenerate, x_alt, x)
    x = x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
    y = jnp.cross(z, x)
    rot = jnp.stack([x, y, z], axis=-1)  # columns are the camera axes in world
    eye_b = jnp.broadcast_to(eye, rot.shape[:-1])
    return SE3.from_rotation_translation(SO3(_matrix_to_quat(rot)), eye_b)
