"""The Pallas compositor (backend "pallas", kernels/raster_pallas.py): its kernels run in Pallas' interpreter
on the CPU against the pure-JAX sort path and the dense reference; their Triton lowering is built for
CUDA here by jax.export; on a GPU the compiled kernels are checked against the pure-JAX path."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry import SE3, Camera, look_at
from obact_jax.splat import Gaussians, RenderConfig, render, render_dense
from obact_jax.splat.composite import get_sort_backend

ON_GPU = jax.default_backend() == "gpu"


def _scene(n, seed, opacity=(0.5, 0.99), size=(0.05, 0.3)):
    rng = np.random.default_rng(seed)
    return Gaussians.from_points(rng.uniform(-0.8, 0.8, (n, 3)), rng.uniform(0, 1, (n, 3)),
                                 scales=np.exp(rng.uniform(*np.log(size), (n, 3))), opacity=rng.uniform(*opacity, n),
                                 quats=rng.normal(size=(n, 4)), features=rng.uniform(0, 1, (n, 2)))


def _pose(eye=(0.4, -3.0, 0.8)):
    return look_at(jnp.array(eye), jnp.zeros(3)).inverse()


def _loss(cam_wh, seed=1):
    w, h = cam_wh
    rng = np.random.default_rng(seed)
    wr, wd, wa, wf = (jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((h, w, 3), (h, w), (h, w), (h, w, 2)))

    def loss(g, delta, intr, T, cfg):
        out = render(g, Camera(intr[0], intr[1], intr[2], intr[3], w, h), T @ SE3.exp(delta), config=cfg)
        return (jnp.sum(out.rgb * wr) + 0.3 * jnp.sum(out.depth * wd) + jnp.sum(out.alpha * wa)
                + jnp.sum(out.features * wf))

    return loss


def test_pallas_forward_matches_dense_and_jax_sort_path():
    """Two windows, pixels that terminate, partial edge tiles."""
    g = _scene(300, seed=0)
    cam = Camera.from_fovy(55.0, 40, 24)
    T = _pose()
    dense = render_dense(g, cam, T, background=jnp.array([0.2, 0.3, 0.4]))
    assert float(jnp.mean(dense.alpha > 0.9998)) > 0.05
    out = render(g, cam, T, backend="pallas", pair_budget=256, background=jnp.array([0.2, 0.3, 0.4]))
    assert int(out.num_overflow) == 0
    for f in ("rgb", "alpha", "features"):
        np.testing.assert_allclose(np.asarray(getattr(out, f)), np.asarray(getattr(dense, f)), atol=2e-5, err_msg=f)
    np.testing.assert_allclose(np.asarray(out.depth), np.asarray(dense.depth), atol=1e-4)


def test_pallas_gradients_match_jax_sort_path():
    """Every Gaussian parameter, the SE(3) pose tangent and fx, fy, cx, cy: the kernel backward (interpreted)
    against the pure-JAX per-window backward, same binning (two windows)."""
    g = _scene(200, seed=2)
    w, h = 40, 24
    loss = _loss((w, h))
    intr = jnp.array([30.0, 32.0, w / 2 + 0.6, h / 2 - 0.3])
    T = _pose()
    grads = {}
    for name, cfg in (("jax", RenderConfig(binning="sort", chunk=32, pair_budget=256)),
                      ("pallas", RenderConfig(backend="pallas", pair_budget=256))):
        grads[name] = jax.jit(jax.grad(lambda g, d, i: loss(g, d, i, T, cfg), argnums=(0, 1, 2)))(
            g, jnp.zeros(6), intr)
    for a, b in zip(jax.tree_util.tree_leaves(grads["pallas"]), jax.tree_util.tree_leaves(grads["jax"])):
        a, b = np.asarray(a), np.asarray(b)
        assert float(np.abs(b).max()) > 0
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(np.abs(b).max()))


def test_pallas_kernels_lower_to_triton_for_cuda(monkeypatch):
    """Both kernels, plain and vmapped (a batch of views is one launch with a grid axis more), lower to a
    Triton custom call for CUDA on this machine (the PTX is compiled on the GPU at load)."""
    monkeypatch.setenv("OBACT_PALLAS_INTERPRET", "0")
    backend = get_sort_backend("pallas")
    nt, c, p, f, slots = 6, 6, 256, 12, 200 + 32
    z = lambda *s, dt=jnp.float32: jnp.zeros(s, dt)  # noqa: E731
    ints = (z(nt, dt=jnp.int32),) * 3
    fwd_args = (z(f, slots), *ints, z(nt, c, p), z(nt, p), z(nt, p, dt=jnp.int32))
    bwd_args = (z(f, slots), *ints, z(nt, p, dt=jnp.int32), z(nt, c, p), z(nt, p), z(nt, p), z(nt, p))
    kw = dict(n_tx=3, tile_size=16, chunk=32)
    checks = [jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
    for fn, args in ((backend.forward, fwd_args), (backend.backward, bwd_args)):
        for batched in (False, True):
            call = (lambda *a, fn=fn: fn(*a, **kw))
            if batched:
                call, args = jax.vmap(call), tuple(jnp.stack([a, a]) for a in args)
            text = jax.export.export(jax.jit(call), platforms=["cuda"], disabled_checks=checks)(*args).mlir_module()
            assert text.count("__gpu$xla.gpu.triton") == 1, (fn.__name__, batched)


def test_pallas_rejects_settings_it_cannot_run():
    with pytest.raises(ValueError, match="binning"):
        RenderConfig(backend="pallas", binning="capacity").resolved()
    assert RenderConfig(backend="pallas").resolved().binning == "sort"
    g = _scene(20, seed=3)
    with pytest.raises(ValueError, match="tile_size"):
        render(g, Camera.from_fovy(55.0, 24, 24), _pose(), backend="pallas", tile_size=12)


@pytest.mark.skipif(not ON_GPU, reason="needs a GPU: the compiled Triton kernels")
def test_pallas_on_gpu_matches_jax_sort_path():
    assert os.environ.get("OBACT_PALLAS_INTERPRET", "") != "1"
    g = _scene(3000, seed=4, size=(0.01, 0.06))
    w, h = 96, 64
    T = _pose()
    poses = SE3(jnp.stack([T.wxyz_xyz, _pose((-1.2, -2.5, 0.6)).wxyz_xyz]))
    cam = Camera.from_fovy(55.0, w, h)
    a = render(g, cam, poses, backend="pallas", pose_batching="vmap")
    b = render(g, cam, poses, binning="sort", pose_batching="vmap")
    np.testing.assert_allclose(np.asarray(a.rgb), np.asarray(b.rgb), atol=1e-5)
    loss = _loss((w, h))
    intr = jnp.array([cam.fx, cam.fy, cam.cx, cam.cy])
    ga, gb = (jax.jit(jax.grad(lambda g, d: loss(g, d, intr, T, cfg), argnums=(0, 1)))(g, jnp.zeros(6))
              for cfg in (RenderConfig(backend="pallas"), RenderConfig(binning="sort", chunk=32)))
    for x, y in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=1e-4 * float(jnp.abs(y).max()))
