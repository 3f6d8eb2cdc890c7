"""Finite-difference gradient checks of the tile renderer in float64 (central differences)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry import SE3, Camera, look_at
from obact_jax.splat import Gaussians, render, render_dense


def _scene(dtype, n=24, seed=0):
    rng = np.random.default_rng(seed)
    means = rng.uniform(-0.6, 0.6, (n, 3))
    log_scales = np.log(rng.uniform(0.08, 0.25, (n, 3)))
    quats = rng.normal(size=(n, 4))
    logits = rng.uniform(-1.0, 2.0, n)
    sh = rng.normal(scale=0.4, size=(n, 16, 3))
    feats = rng.uniform(0.0, 1.0, (n, 2))
    return Gaussians(*(jnp.asarray(a, dtype) for a in (means, log_scales, quats, logits, sh, feats)))


def _camera(dtype, w=32, h=24):
    f = 30.0
    return Camera(jnp.asarray(f, dtype), jnp.asarray(f * 1.1, dtype), jnp.asarray(w / 2 + 0.7, dtype),
                  jnp.asarray(h / 2 - 0.4, dtype), w, h)


def _pose(dtype):
    T_world_cam = look_at(jnp.array([0.3, -2.5, 0.6]), jnp.array([0.0, 0.0, 0.0]))
    return SE3(T_world_cam.inverse().wxyz_xyz.astype(dtype))


def _loss_fn(cam_shape, n_feat, mode, seed=1):
    h, w = cam_shape
    rng = np.random.default_rng(seed)
    wr, wd, wa, wf = (rng.normal(size=s) for s in ((h, w, 3), (h, w), (h, w), (h, w, n_feat)))

    def loss(g, cam, T):
        out = render(g, cam, T, sh_degree=3, mode=mode, tile_capacity=64, chunk=16, background=jnp.array([0.1, 0.2, 0.3]))
        assert int(out.num_overflow) == 0 if not isinstance(out.num_overflow, jax.core.Tracer) else True
        return (jnp.sum(out.rgb * wr) + 0.3 * jnp.sum(out.depth * wd) + jnp.sum(out.alpha * wa)
                + jnp.sum(out.features * wf))

    return loss


def _fd_check(f, x, g, rng, eps=1e-6, n_dirs=2):
    """Directional derivative <g, v> vs central difference of f along v."""
    for _ in range(n_dirs):
        v = rng.normal(size=np.shape(x))
        v = jnp.asarray(v / np.linalg.norm(v), x.dtype)
        fd = (f(x + eps * v) - f(x - eps * v)) / (2 * eps)
        an = jnp.sum(g * v)
        assert np.isfinite(float(an))
        np.testing.assert_allclose(float(an), float(fd), rtol=2e-5, atol=2e-6 * (1 + abs(float(fd))))


@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_fd_gradients_float64(x64, mode):
    dtype = jnp.float64
    g = _scene(dtype)
    cam = _camera(dtype)
    T = _pose(dtype)
    loss = _loss_fn((cam.height, cam.width), g.features.shape[1], mode)
    out = render(g, cam, T, sh_degree=3, mode=mode, tile_capacity=64)
    assert int(out.num_overflow) == 0 and int(out.num_visible) > 10
    assert float(out.alpha.max()) > 0.5  # the scene covers the image

    def full(g, delta, fx):
        c = Camera(fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
        return loss(g, c, T @ SE3.exp(delta))

    full_j = jax.jit(full)
    delta0 = jnp.zeros(6, dtype)
    gg, gd, gfx = jax.jit(jax.grad(full, argnums=(0, 1, 2)))(g, delta0, cam.fx)
    rng = np.random.default_rng(3)
    for field in ("means", "log_scales", "quats", "opacity_logits", "sh", "features"):
        x = getattr(g, field)
        _fd_check(lambda xx: full_j(g.replace(**{field: xx}), delta0, cam.fx), x, getattr(gg, field), rng)
    _fd_check(lambda d: full_j(g, d, cam.fx), delta0, gd, rng, n_dirs=3)
    _fd_check(lambda fx: full_j(g, delta0, fx), cam.fx, gfx, rng, n_dirs=1)
    # Every tangent component individually (translation and rotation).
    for i in range(6):
        e = jnp.zeros(6, dtype).at[i].set(1e-6)
        fd = (full_j(g, e, cam.fx) - full_j(g, -e, cam.fx)) / 2e-6
        np.testing.assert_allclose(float(gd[i]), float(fd), rtol=2e-5, atol=1e-6)


@pytest.mark.slow  # ~20 s of compiles; the float64 FD checks above cover the same gradients
def test_tile_gradients_match_dense_float32():
    g = _scene(jnp.float32, n=60, seed=5)
    cam = _camera(jnp.float32, 48, 40)
    T = _pose(jnp.float32)
    rng = np.random.default_rng(0)
    wr = jnp.asarray(rng.normal(size=(40, 48, 3)), jnp.float32)

    def loss(renderer, g, delta):
        kw = {"tile_capacity": 128, "chunk": 32} if renderer is render else {}
        return jnp.sum(renderer(g, cam, T @ SE3.exp(delta), **kw).rgb * wr)

    d0 = jnp.zeros(6)
    gt = jax.jit(jax.grad(lambda g, d: loss(render, g, d), argnums=(0, 1)))(g, d0)
    gr = jax.jit(jax.grad(lambda g, d: loss(render_dense, g, d), argnums=(0, 1)))(g, d0)
    for a, b in zip(jax.tree_util.tree_leaves(gt), jax.tree_util.tree_leaves(gr)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-3 * float(jnp.abs(b).max()) + 1e-6)
