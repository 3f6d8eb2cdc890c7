"""The CPU fast path: the compositor's hand-written backward against autodiff, and ellipse tile binning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry import SE3, Camera, look_at
from obact_jax.splat import Gaussians, project_gaussians, render, render_dense
from obact_jax.splat.project import ALPHA_THRESHOLD
from obact_jax.splat.rasterize import bin_tiles, ellipse_reaches


def _scene(n, seed, dtype=jnp.float32, opacity=(0.05, 0.99), size=(0.1, 1.0)):
    rng = np.random.default_rng(seed)
    g = Gaussians.from_points(rng.uniform(-0.6, 0.6, (n, 3)), rng.uniform(0, 1, (n, 3)),
                              scales=rng.uniform(0.02, 0.25, (n, 3)) * rng.uniform(*size, (n, 1)),
                              opacity=rng.uniform(*opacity, n), quats=rng.normal(size=(n, 4)), sh_degree=1,
                              features=rng.uniform(0, 1, (n, 2)))
    sh = np.array(g.sh)
    sh[:, 1:] = rng.normal(scale=0.3, size=sh[:, 1:].shape)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), g.replace(sh=jnp.asarray(sh)))


def _pose(eye=(0.3, -2.5, 0.6)):
    return look_at(jnp.array(eye), jnp.zeros(3)).inverse()


@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_custom_vjp_matches_autodiff_for_every_parameter(mode):
    """backend "jax" (hand-written backward) vs "jax_remat" (jax.grad through checkpoint): every Gaussian
    parameter, the SE(3) pose tangent, fx, fy, cx, cy; rgb, depth, alpha and features all in the loss, and
    chunks small enough that pixels terminate (T < 1e-4) mid-tile, so the early exit is exercised."""
    g = _scene(150, seed=1, opacity=(0.6, 0.99), size=(0.5, 1.0))
    w, h = 40, 32
    rng = np.random.default_rng(2)
    wr, wd, wa, wf = (jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((h, w, 3), (h, w), (h, w), (h, w, 2)))
    T = _pose()

    def loss(g, delta, intr, backend):
        cam = Camera(intr[0], intr[1], intr[2], intr[3], w, h)
        out = render(g, cam, T @ SE3.exp(delta), mode=mode, tile_capacity=256, chunk=8, backend=backend,
                     background=jnp.array([0.1, 0.2, 0.3]))
        return (jnp.sum(out.rgb * wr) + 0.3 * jnp.sum(out.depth * wd) + jnp.sum(out.alpha * wa)
                + jnp.sum(out.features * wf)), out

    intr = jnp.array([34.0, 36.0, w / 2 + 0.7, h / 2 - 0.4])
    d0 = jnp.zeros(6)
    grads = {}
    for backend in ("jax", "jax_remat"):
        (val, out), grads[backend] = jax.jit(jax.value_and_grad(
            lambda g, d, i: loss(g, d, i, backend), argnums=(0, 1, 2), has_aux=True))(g, d0, intr)
        grads[backend + "_val"] = val
    # pixels stop at T ~ 1e-4 (alpha 0.9999): the early exit and termination are exercised
    assert float(out.alpha.max()) > 0.9998 and float(jnp.mean(out.alpha > 0.99)) > 0.05
    assert int(out.num_overflow) == 0
    np.testing.assert_allclose(float(grads["jax_val"]), float(grads["jax_remat_val"]), rtol=1e-6)
    names = [f"g.{f}" for f in ("means", "log_scales", "quats", "opacity_logits", "sh", "features")] + ["pose", "intr"]
    new = jax.tree_util.tree_leaves(grads["jax"])
    ref = jax.tree_util.tree_leaves(grads["jax_remat"])
    assert len(new) == len(ref) == len(names)
    for name, a, b in zip(names, new, ref):
        a, b = np.asarray(a), np.asarray(b)
        scale = float(np.abs(b).max())
        assert scale > 0, name
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * scale, err_msg=name)


def test_ellipse_reaches_has_no_false_negatives():
    """Brute force over the pixel centres of a box: wherever some alpha would be >= 1/255, the test keeps
    the pair; and it rejects most boxes a square of the largest radius would have kept."""
    rng = np.random.default_rng(0)
    n = 4000
    mu = rng.uniform(-10, 26, (n, 2))
    ang = rng.uniform(0, np.pi, n)
    s = np.exp(rng.uniform(np.log(0.5), np.log(12), (n, 2)))
    R = np.stack([np.cos(ang), -np.sin(ang), np.sin(ang), np.cos(ang)], -1).reshape(n, 2, 2)
    cov = R @ (s[:, :, None] ** 2 * np.eye(2)) @ np.swapaxes(R, 1, 2)
    Q = np.linalg.inv(cov)
    conics = np.stack([Q[:, 0, 0], Q[:, 0, 1], Q[:, 1, 1]], -1)
    op = rng.uniform(0.01, 0.99, n)
    lo, hi = np.array([0.5, 0.5]), np.array([15.5, 15.5])
    got = np.asarray(ellipse_reaches(jnp.asarray(mu, jnp.float32), jnp.asarray(conics, jnp.float32),
                                     jnp.asarray(op, jnp.float32), jnp.asarray(lo, jnp.float32),
                                     jnp.asarray(hi, jnp.float32)))
    px, py = np.meshgrid(np.arange(16) + 0.5, np.arange(16) + 0.5)
    d = np.stack([px.ravel(), py.ravel()], -1)[None] - mu[:, None]  # (n, 256, 2)
    q = np.einsum("npi,nij,npj->np", d, Q, d)
    drawn = (op[:, None] * np.exp(-0.5 * q) >= ALPHA_THRESHOLD).any(1)
    assert drawn.sum() > 100 and not np.any(drawn & ~got)
    radius = np.ceil(np.sqrt(2 * np.log(np.maximum(255 * op, 1))) * s.max(1))
    square = np.all((mu + radius[:, None] > 0) & (mu - radius[:, None] < 16), axis=1)
    assert got.sum() < 0.8 * square.sum() and np.sum(got & ~drawn) < 0.1 * got.sum()


@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_ellipse_binning_drops_pairs_not_image(mode):
    """Fewer Gaussian-tile pairs than the square test, and no further from the dense reference."""
    g = _scene(800, seed=3)
    cam = Camera.from_fovy(55.0, 72, 56)  # partial edge tiles in both directions
    T = _pose((0.4, -2.2, 0.8))
    proj = project_gaussians(g, cam, T, sh_degree=1, antialiased=mode == "antialiased")
    pairs = {t: int(jnp.sum(bin_tiles(proj, cam.width, cam.height, 16, 800, 8, tile_test=t)[0] < 800))
             for t in ("square", "ellipse")}
    assert pairs["ellipse"] < 0.85 * pairs["square"], pairs
    dense = render_dense(g, cam, T, mode=mode)
    err = {}
    for t in ("square", "ellipse"):
        out = render(g, cam, T, mode=mode, tile_capacity=800, tile_test=t)
        assert int(out.num_overflow) == 0
        err[t] = max(float(jnp.abs(getattr(out, f) - getattr(dense, f)).max()) for f in ("rgb", "alpha", "features"))
    assert err["ellipse"] < 2e-5 and err["ellipse"] <= err["square"] + 1e-6, err


def test_ellipse_overflow_counts_its_own_pairs():
    g = _scene(800, seed=4)
    cam = Camera.from_fovy(55.0, 64, 48)
    T = _pose()
    proj = project_gaussians(g, cam, T, sh_degree=1)
    counts = np.asarray(jnp.sum(bin_tiles(proj, cam.width, cam.height, 16, 800, 8)[0] < 800, axis=1))
    cap = int(np.percentile(counts, 50))
    out = render(g, cam, T, tile_capacity=cap)
    assert int(out.num_overflow) == int(np.maximum(counts - cap, 0).sum()) > 0
