"""Pure-JAX optimisers: textbook updates, masks, schedules, SE(3) manifold descent."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax import optim
from obact_jax.geometry import SE3, SO3, rotation_angle


def test_adam_matches_textbook_on_quadratic(x64):
    # f(x) = 0.5 * sum(a * x^2): grad = a * x. Reference Adam written out by hand.
    a = jnp.array([1.0, 4.0, 0.25])
    x = jnp.array([1.0, -2.0, 3.0])
    lr, b1, b2, eps = 0.1, 0.9, 0.999, 1e-8
    opt = optim.adam(lr, b1, b2, eps)
    state = opt.init(x)
    xr, m, v = np.asarray(x), np.zeros(3), np.zeros(3)
    for t in range(1, 11):
        g = a * x
        upd, state = opt.update(g, state, x)
        x = optim.apply_updates(x, upd)
        gr = np.asarray(a) * xr
        m = b1 * m + (1 - b1) * gr
        v = b2 * v + (1 - b2) * gr**2
        mh, vh = m / (1 - b1**t), v / (1 - b2**t)
        xr = xr - lr * mh / (np.sqrt(vh) + eps)
        np.testing.assert_allclose(x, xr, rtol=1e-12, atol=1e-14)


def test_sgd_momentum_matches_textbook(x64):
    x = jnp.array([2.0, -1.0])
    opt = optim.sgd(0.1, momentum=0.9)
    state = opt.init(x)
    xr, buf = np.asarray(x), np.zeros(2)
    for _ in range(5):
        upd, state = opt.update(2 * x, state, x)
        x = optim.apply_updates(x, upd)
        buf = 0.9 * buf + 2 * xr
        xr = xr - 0.1 * buf
    np.testing.assert_allclose(x, xr, rtol=1e-12)


def test_adamw_decays_only_masked_leaves(x64):
    params = {"w": jnp.ones(3), "b": jnp.ones(2)}
    zero_grads = jax.tree_util.tree_map(jnp.zeros_like, params)
    opt = optim.adamw(0.1, weight_decay=0.5, mask={"w": True, "b": False})
    state = opt.init(params)
    upd, state = opt.update(zero_grads, state, params)
    new = optim.apply_updates(params, upd)
    np.testing.assert_allclose(new["w"], 1.0 - 0.1 * 0.5 * 1.0)  # decoupled: lr * wd * p
    np.testing.assert_allclose(new["b"], 1.0)
    # mask as a function of the params
    opt2 = optim.adamw(0.1, weight_decay=0.5, mask=lambda p: {"w": False, "b": True})
    upd2, _ = opt2.update(zero_grads, opt2.init(params), params)
    np.testing.assert_allclose(upd2["w"], 0.0)
    np.testing.assert_allclose(upd2["b"], -0.05)


def test_clip_by_global_norm():
    g = {"a": jnp.array([3.0, 0.0]), "b": jnp.array([4.0])}
    clip = optim.clip_by_global_norm(1.0)
    out, _ = clip.update(g, clip.init(g))
    np.testing.assert_allclose(float(optim.global_norm(out)), 1.0, rtol=1e-6)
    np.testing.assert_allclose(out["a"], [0.6, 0.0], rtol=1e-6)
    small = {"a": jnp.array([0.3, 0.0]), "b": jnp.array([0.4])}
    out2, _ = clip.update(small, clip.init(small))
    np.testing.assert_allclose(out2["b"], [0.4])


def test_schedules():
    w = optim.linear_warmup(1.0, 10)
    assert float(w(0)) == 0.0 and float(w(5)) == pytest.approx(0.5) and float(w(100)) == 1.0
    c = optim.cosine_decay(1.0, 100, final=0.1, warmup_steps=10)
    assert float(c(5)) == pytest.approx(0.5)
    assert float(c(10)) == pytest.approx(1.0)
    assert float(c(55)) == pytest.approx(0.55, abs=1e-6)
    assert float(c(100)) == pytest.approx(0.1) and float(c(1000)) == pytest.approx(0.1)
    # a schedule drives the step size
    opt = optim.sgd(w)
    x = jnp.array(1.0)
    st = opt.init(x)
    u0, st = opt.update(jnp.array(1.0), st)
    u1, st = opt.update(jnp.array(1.0), st)
    assert float(u0) == 0.0 and float(u1) == pytest.approx(-0.1)


def test_multi_transform_learning_rates():
    params = {"backbone": {"w": jnp.ones(2)}, "head": jnp.ones(3)}
    labels = {"backbone": {"w": "slow"}, "head": "fast"}
    opt = optim.multi_transform({"slow": optim.sgd(0.01), "fast": optim.sgd(1.0)}, labels)
    grads = jax.tree_util.tree_map(jnp.ones_like, params)
    upd, _ = jax.jit(opt.update)(grads, opt.init(params), params)
    np.testing.assert_allclose(upd["backbone"]["w"], -0.01)
    np.testing.assert_allclose(upd["head"], -1.0)
    with pytest.raises(ValueError, match="no transform"):
        optim.multi_transform({"slow": optim.sgd(0.1)}, labels).init(params)


def test_chain_of_clip_and_adamw_jits_once():
    params = {"w": jnp.ones((4, 4)), "b": jnp.zeros(4)}
    opt = optim.chain(optim.clip_by_global_norm(1.0), optim.adamw(1e-2, mask={"w": True, "b": False}))
    traces = []

    @jax.jit
    def step(p, s):
        traces.append(1)
        g = jax.grad(lambda q: jnp.sum((q["w"] @ jnp.ones(4) + q["b"] - 3.0) ** 2))(p)
        u, s = opt.update(g, s, p)
        return optim.apply_updates(p, u), s

    s = opt.init(params)
    for _ in range(5):
        params, s = step(params, s)
    assert len(traces) == 1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_se3_manifold_descent_converges(seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    target = SE3.from_rotation_translation(SO3.exp(jnp.asarray(axis * np.radians(60.0), jnp.float32)),
                                           jnp.asarray(direction * 0.3, jnp.float32))
    pts = jnp.asarray(rng.normal(size=(20, 3)).astype(np.float32) * 0.1)

    def loss(pose):
        return jnp.mean(jnp.sum((pose @ pts - target @ pts) ** 2, -1))

    opt = optim.se3_optimizer(optim.adam(0.02))
    pose = SE3.identity()
    state = opt.init(pose)

    @jax.jit
    def step(pose, state):
        val, g = optim.se3_tangent_grad(loss, pose)
        pose, state = opt.update(g, state, pose)
        return pose, state, val

    for _ in range(400):
        pose, state, _ = step(pose, state)
    err = pose.inverse() @ target
    assert float(jnp.linalg.norm(err.translation())) < 1e-3
    assert np.degrees(float(rotation_angle(err.rotation()))) < 0.1
    np.testing.assert_allclose(float(jnp.linalg.norm(pose.rotation().wxyz)), 1.0, atol=1e-6)


def test_se3_retract_stays_on_group():
    pose = SE3.identity()
    step = jnp.array([0.01, 0.0, 0.02, 0.3, 0.2, -0.1])
    for _ in range(1000):
        pose = optim.se3_retract(pose, step)
    np.testing.assert_allclose(float(jnp.linalg.norm(pose.rotation().wxyz)), 1.0, atol=1e-6)
    r = np.asarray(pose.rotation().as_matrix())
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
