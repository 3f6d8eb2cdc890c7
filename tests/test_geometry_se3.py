"""SO3 / SE3 / Sim3 against scipy, finite differences, and the singular angles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from obact_jax.geometry import SE3, SO3, Sim3, look_at, pose_distance, rotation_angle

finite = st.floats(-3.0, 3.0, allow_nan=False, width=64)
vec3 = arrays(np.float64, (3,), elements=finite)
vec6 = arrays(np.float64, (6,), elements=finite)
SETTINGS = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _rotvec_in_ball(v):
    # keep angles below pi so log is the principal branch
    n = np.linalg.norm(v)
    return v if n < np.pi - 1e-3 else v / n * (np.pi - 1e-3) * 0.999


@SETTINGS
@given(vec3)
def test_so3_exp_matches_scipy(x64, w):
    r = SO3.exp(jnp.asarray(w))
    ref = Rotation.from_rotvec(w)
    np.testing.assert_allclose(r.as_matrix(), ref.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(r.apply(jnp.array([0.3, -0.2, 0.9])), ref.apply([0.3, -0.2, 0.9]), atol=1e-12)
    # scipy xyzw vs ours wxyz (same rotation up to sign)
    q = np.asarray(r.as_quaternion_xyzw())
    qs = ref.as_quat()
    assert min(np.abs(q - qs).max(), np.abs(q + qs).max()) < 1e-12


@SETTINGS
@given(vec3)
def test_so3_log_exp_round_trip(x64, w):
    w = _rotvec_in_ball(w)
    np.testing.assert_allclose(SO3.exp(jnp.asarray(w)).log(), w, atol=1e-9)


@SETTINGS
@given(vec3, vec3)
def test_so3_compose_inverse_matrix(x64, a, b):
    ra, rb = SO3.exp(jnp.asarray(a)), SO3.exp(jnp.asarray(b))
    ref = Rotation.from_rotvec(a) * Rotation.from_rotvec(b)
    np.testing.assert_allclose((ra @ rb).as_matrix(), ref.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(ra.inverse().as_matrix(), Rotation.from_rotvec(a).inv().as_matrix(), atol=1e-12)
    np.testing.assert_allclose(SO3.from_matrix(ra.as_matrix()).as_matrix(), ra.as_matrix(), atol=1e-10)


@SETTINGS
@given(vec6, vec6)
def test_se3_against_matrices(x64, a, b):
    ta, tb = SE3.exp(jnp.asarray(a)), SE3.exp(jnp.asarray(b))
    ma, mb = np.asarray(ta.as_matrix()), np.asarray(tb.as_matrix())
    np.testing.assert_allclose(ma[:3, :3], Rotation.from_rotvec(a[3:]).as_matrix(), atol=1e-12)
    np.testing.assert_allclose((ta @ tb).as_matrix(), ma @ mb, atol=1e-10)
    np.testing.assert_allclose(ta.inverse().as_matrix(), np.linalg.inv(ma), atol=1e-10)
    p = np.array([[0.1, 0.2, 0.3], [-1.0, 2.0, 0.5]])
    np.testing.assert_allclose(ta @ jnp.asarray(p), p @ ma[:3, :3].T + ma[:3, 3], atol=1e-10)
    np.testing.assert_allclose(SE3.from_matrix(ma).as_matrix(), ma, atol=1e-10)


@SETTINGS
@given(vec6)
def test_se3_log_exp_round_trip(x64, x):
    x = np.concatenate([x[:3], _rotvec_in_ball(x[3:])])
    np.testing.assert_allclose(SE3.exp(jnp.asarray(x)).log(), x, atol=1e-8)


def test_se3_adjoint_identity(x64):
    # T exp(x) T^-1 = exp(Ad_T x)
    rng = np.random.default_rng(0)
    for _ in range(10):
        t = SE3.exp(jnp.asarray(rng.normal(size=6)))
        x = jnp.asarray(rng.normal(size=6) * 0.3)
        lhs = (t @ SE3.exp(x) @ t.inverse()).as_matrix()
        rhs = SE3.exp(t.adjoint() @ x).as_matrix()
        np.testing.assert_allclose(lhs, rhs, atol=1e-10)


def test_batch_broadcasting():
    a = SE3.exp(jax.random.normal(jax.random.key(0), (4, 1, 6)))
    b = SE3.exp(jax.random.normal(jax.random.key(1), (1, 5, 6)))
    c = a @ b
    assert c.batch_shape == (4, 5)
    np.testing.assert_allclose(c.as_matrix(), a.as_matrix() @ b.as_matrix(), atol=1e-5)
    pts = jnp.ones((4, 5, 3))
    assert (a @ pts).shape == (4, 5, 3)
    assert jax.vmap(lambda t: t.log())(SE3.exp(jnp.zeros((3, 6)))).shape == (3, 6)


SINGULAR_ANGLES = [0.0, 1e-8, 1e-4, 0.5, np.pi - 1e-6, np.pi]


@pytest.mark.parametrize("theta", SINGULAR_ANGLES)
def test_values_and_gradients_finite_at_singular_angles(x64, theta):
    axis = np.array([0.3, -0.5, 0.8])
    axis /= np.linalg.norm(axis)
    w = jnp.asarray(axis * theta)
    x = jnp.concatenate([jnp.array([0.1, 0.2, -0.3]), w])
    fns = {
        "so3_exp": lambda w: SO3.exp(w).as_matrix().sum() + SO3.exp(w).wxyz.sum(),
        "so3_log": lambda w: jnp.sum(SO3.exp(w).log() ** 2),
        "se3_exp": lambda x: SE3.exp(x).as_matrix().sum(),
        "se3_log": lambda x: jnp.sum(SE3.exp(x).log() * jnp.arange(1.0, 7.0)),
        "angle": lambda w: rotation_angle(SO3.exp(w)),
    }
    for name, f in fns.items():
        arg = x if name.startswith("se3") else w
        val, g = jax.value_and_grad(f)(arg)
        assert np.isfinite(val), name
        assert np.all(np.isfinite(g)), (name, g)
    # values at the singular points are exact
    np.testing.assert_allclose(SO3.exp(w).as_matrix(), Rotation.from_rotvec(np.array(w)).as_matrix(), atol=1e-12)
    if theta < np.pi - 1e-3:
        np.testing.assert_allclose(SE3.exp(x).log(), x, atol=1e-9)
    else:  # at pi the axis sign is ambiguous: compare the rotation
        np.testing.assert_allclose(SE3.exp(SE3.exp(x).log()).as_matrix(), SE3.exp(x).as_matrix(), atol=1e-9)


def test_log_at_pi_from_quaternion(x64):
    # A quaternion with w exactly 0 (theta = pi) must log to an angle of pi with finite gradient.
    q = jnp.array([0.0, 0.0, 0.6, 0.8])
    np.testing.assert_allclose(np.linalg.norm(SO3(q).log()), np.pi, atol=1e-12)
    g = jax.grad(lambda q: jnp.sum(SO3(q).log()))(q)
    assert np.all(np.isfinite(g))


def _fd_grad(f, x, eps=1e-6):
    x = np.asarray(x, np.float64)
    g = np.zeros_like(x)
    for i in range(x.size):
        d = np.zeros_like(x)
        d.flat[i] = eps
        g.flat[i] = (f(jnp.asarray(x + d)) - f(jnp.asarray(x - d))) / (2 * eps)
    return g


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradients_match_finite_differences(x64, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=6) * 0.8
    p = jnp.asarray(rng.normal(size=(4, 3)))
    target = SE3.exp(jnp.asarray(rng.normal(size=6)))
    fns = [
        lambda x: jnp.sum((SE3.exp(x) @ p) ** 2),
        lambda x: jnp.sum(SE3.exp(x).log() * jnp.arange(1.0, 7.0)),
        lambda x: jnp.sum((target.inverse() @ SE3.exp(x)).log() ** 2),
        lambda x: jnp.sum(SO3.exp(x[3:]).wxyz * jnp.array([1.0, 2.0, 3.0, 4.0])),
        lambda x: jnp.sum(SE3.from_matrix(SE3.exp(x).as_matrix()).wxyz_xyz * jnp.arange(7.0)),
    ]
    for f in fns:
        np.testing.assert_allclose(jax.grad(f)(jnp.asarray(x)), _fd_grad(f, x), rtol=1e-5, atol=1e-6)


def test_from_matrix_orthonormalises(x64):
    rng = np.random.default_rng(3)
    r = Rotation.random(random_state=4).as_matrix()
    noisy = r + 1e-3 * rng.normal(size=(3, 3))
    out = np.asarray(SO3.from_matrix(noisy).as_matrix())
    np.testing.assert_allclose(out @ out.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(out, r, atol=5e-3)
    # all Shepperd branches: 180 deg about each axis and about a diagonal
    for rv in ([np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [0.0, 0.0, 0.0], [2.0, 2.0, 0.5]):
        m = Rotation.from_rotvec(rv).as_matrix()
        np.testing.assert_allclose(SO3.from_matrix(m).as_matrix(), m, atol=1e-12)


def test_normalize_and_identity():
    r = SO3(jnp.array([2.0, 0.0, 0.0, 0.0])).normalize()
    np.testing.assert_allclose(r.wxyz, [1, 0, 0, 0])
    np.testing.assert_allclose(SE3.identity((2,)).as_matrix(), np.broadcast_to(np.eye(4), (2, 4, 4)))
    assert SO3.from_quaternion_wxyz(jnp.array([0.0, 3.0, 0.0, 0.0]), normalize=True).as_matrix()[0, 0] == pytest.approx(1.0)


def test_sim3_operations(x64):
    rng = np.random.default_rng(5)
    s = Sim3.from_scale_rotation_translation(1.7, SO3.exp(jnp.asarray(rng.normal(size=3))), rng.normal(size=3))
    s2 = Sim3.from_scale_rotation_translation(0.4, SO3.exp(jnp.asarray(rng.normal(size=3))), rng.normal(size=3))
    p = jnp.asarray(rng.normal(size=(6, 3)))
    m = np.asarray(s.as_matrix())
    np.testing.assert_allclose(s @ p, np.asarray(p) @ m[:3, :3].T + m[:3, 3], atol=1e-12)
    np.testing.assert_allclose((s @ s2).as_matrix(), m @ np.asarray(s2.as_matrix()), atol=1e-12)
    np.testing.assert_allclose(s.inverse() @ (s @ p), p, atol=1e-12)
    pose = SE3.exp(jnp.asarray(rng.normal(size=6)))
    mapped = s.transform_pose(pose)
    np.testing.assert_allclose(mapped.translation(), s @ pose.translation(), atol=1e-12)
    np.testing.assert_allclose(mapped.rotation().as_matrix(), m[:3, :3] / 1.7 @ np.asarray(pose.as_matrix())[:3, :3],
                               atol=1e-12)


def test_pose_distance(x64):
    a = SE3.from_translation(jnp.array([0.0, 0.0, 0.0]))
    b = SE3.from_rotation_translation(SO3.exp(jnp.array([0.0, 0.0, 0.5])), jnp.array([0.3, 0.4, 0.0]))
    np.testing.assert_allclose(pose_distance(a, b, rot_weight=2.0), 0.5 + 2.0 * 0.5, atol=1e-12)
    assert float(pose_distance(b, b)) == 0.0
    g = jax.grad(lambda x: pose_distance(a, SE3.exp(x)))(jnp.zeros(6))
    assert np.all(np.isfinite(g))


def test_look_at_opencv_convention(x64):
    eye, target = jnp.array([0.5, -0.2, 0.6]), jnp.array([0.0, 0.1, 0.05])
    t = look_at(eye, target, up=jnp.array([0.0, 0.0, 1.0]))
    r = np.asarray(t.rotation().as_matrix())
    fwd = np.asarray(target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(r[:, 2], fwd, atol=1e-12)  # z forward
    assert r[2, 1] < 0  # image y (down) has a negative world-z component
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    # the target projects to the optical axis
    p_cam = np.asarray(t.inverse() @ target)
    np.testing.assert_allclose(p_cam[:2], 0.0, atol=1e-12)
    # straight down: degenerate up vector still gives a valid rotation
    t2 = look_at(jnp.array([0.0, 0.0, 1.0]), jnp.zeros(3))
    r2 = np.asarray(t2.rotation().as_matrix())
    np.testing.assert_allclose(r2 @ r2.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(r2[:, 2], [0, 0, -1], atol=1e-12)
