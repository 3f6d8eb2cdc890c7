"""The sort binning (binning="sort"): exact per-tile ranges, windows, and its compositor's gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry import SE3, Camera, look_at
from obact_jax.splat import Gaussians, RenderConfig, project_gaussians, render, render_dense
from obact_jax.splat.binning import bin_tiles, num_windows, sort_bins, window_slots


def _scene(n, seed, opacity=(0.3, 0.99), size=(0.02, 0.2), dtype=jnp.float32):
    rng = np.random.default_rng(seed)
    g = Gaussians.from_points(rng.uniform(-0.7, 0.7, (n, 3)), rng.uniform(0, 1, (n, 3)),
                              scales=np.exp(rng.uniform(*np.log(size), (n, 3))), opacity=rng.uniform(*opacity, n),
                              quats=rng.normal(size=(n, 4)), sh_degree=1, features=rng.uniform(0, 1, (n, 2)))
    sh = np.array(g.sh)
    sh[:, 1:] = rng.normal(scale=0.3, size=sh[:, 1:].shape)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), g.replace(sh=jnp.asarray(sh)))


def _pose(eye=(0.4, -2.6, 0.8)):
    return look_at(jnp.array(eye), jnp.zeros(3)).inverse()


def _err(a, b):
    return {f: float(jnp.abs(getattr(a, f) - getattr(b, f)).max()) for f in ("rgb", "alpha", "depth", "features")}


def test_window_slots_hold_every_pair_in_tile_then_depth_order():
    """Against the capacity binning with room for everything: each tile's range lists exactly its Gaussians,
    front to back, for several pair budgets (one window and many); empty slots come after every range."""
    g = _scene(300, seed=0)
    cam = Camera.from_fovy(55.0, 72, 56)  # partial edge tiles
    # the projection and the reference binning each under one jit (op by op they compiled ~150 small programs)
    proj = jax.jit(lambda g, T: project_gaussians(g, cam, T, sh_degree=1))(g, _pose())
    for test in ("ellipse", "square"):
        ref, ovf = jax.jit(lambda p: bin_tiles(p, 72, 56, 16, 300, 8, tile_test=test))(proj)
        assert int(ovf) == 0
        ref = [[int(i) for i in row if i < 300] for row in np.asarray(ref)]
        bins = jax.jit(sort_bins, static_argnums=(1, 2, 3))(proj, 72, 56, 16)
        total_pairs = sum(len(r) for r in ref)
        for budget in (4096, 97):
            n_win = int(num_windows(bins, budget))
            assert (n_win == 1) == (budget == 4096) and n_win >= 1
            got = [[] for _ in ref]
            slots = jax.jit(window_slots, static_argnums=(2, 3, 4, 5, 6))
            for w in range(n_win):
                gids, start, count = (np.asarray(a) for a in slots(bins, w, budget, 72, 56, 16, test))
                assert np.all(gids[int(count.sum()):] == 300) and np.all(np.diff(start) == count[:-1])
                for t in range(len(ref)):
                    got[t] += gids[start[t]:start[t] + count[t]].tolist()
            assert got == ref, (test, budget)
        assert total_pairs > 2 * 97


@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_sort_binning_matches_dense_where_capacity_overflows(mode):
    """A crowded, opaque scene: a small capacity drops pairs; the sort binning drops none, in one window
    or in many, and equals the dense reference (pixels terminate, so the early exit acts)."""
    g = _scene(500, seed=1, opacity=(0.5, 0.99), size=(0.05, 0.25))
    cam = Camera.from_fovy(55.0, 64, 48)
    T = _pose()
    bg = jnp.array([0.2, 0.3, 0.4])
    dense = render_dense(g, cam, T, mode=mode, background=bg)
    assert float(jnp.mean(dense.alpha > 0.9998)) > 0.1  # terminated pixels (T stops at 1e-4)
    small = render(g, cam, T, mode=mode, background=bg, tile_capacity=32, binning="capacity")
    assert int(small.num_overflow) > 0 and max(_err(small, dense).values()) > 1e-2
    for budget in (None, 200):
        out = render(g, cam, T, mode=mode, background=bg, binning="sort", pair_budget=budget, chunk=8)
        assert int(out.num_overflow) == 0
        err = _err(out, dense)
        assert err["rgb"] < 2e-5 and err["alpha"] < 2e-5 and err["features"] < 2e-5 and err["depth"] < 1e-4, err


def test_sort_binning_vmapped_poses_and_accelerator_policy():
    g = _scene(200, seed=2)
    cam = Camera.from_fovy(55.0, 48, 40)
    poses = SE3(jnp.stack([_pose((0.4, -2.6, 0.8)).wxyz_xyz, _pose((-1.5, -2.0, 0.5)).wxyz_xyz]))
    ref = render_dense(g, cam, poses)
    for cfg in (RenderConfig(binning="sort", pose_batching="vmap"),
                RenderConfig(binning="sort", platform="accelerator", pair_budget=300)):
        out = render(g, cam, poses, config=cfg)
        assert out.rgb.shape == (2, 40, 48, 3) and int(jnp.sum(out.num_overflow)) == 0
        assert max(_err(out, ref).values()) < 1e-4


def test_sort_gradients_match_capacity_gradients():
    """Every Gaussian parameter, the pose tangent and the intrinsics, sort (several windows) vs the capacity
    path's hand-written backward, with pixels terminating mid-tile."""
    g = _scene(150, seed=3, opacity=(0.6, 0.99), size=(0.08, 0.25))
    w, h = 40, 32
    rng = np.random.default_rng(4)
    wr, wd, wa, wf = (jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((h, w, 3), (h, w), (h, w), (h, w, 2)))
    T = _pose()

    def loss(g, delta, intr, cfg):
        cam = Camera(intr[0], intr[1], intr[2], intr[3], w, h)
        out = render(g, cam, T @ SE3.exp(delta), config=cfg, background=jnp.array([0.1, 0.2, 0.3]))
        return (jnp.sum(out.rgb * wr) + 0.3 * jnp.sum(out.depth * wd) + jnp.sum(out.alpha * wa)
                + jnp.sum(out.features * wf)), out

    intr = jnp.array([34.0, 36.0, w / 2 + 0.7, h / 2 - 0.4])
    res = {}
    for name, cfg in (("capacity", RenderConfig(binning="capacity", tile_capacity=256, chunk=8)),
                      ("sort", RenderConfig(binning="sort", pair_budget=128, chunk=8))):
        (val, out), grads = jax.jit(jax.value_and_grad(lambda g, d, i: loss(g, d, i, cfg), argnums=(0, 1, 2),
                                                       has_aux=True))(g, jnp.zeros(6), intr)
        res[name] = (val, grads, out)
    assert float(res["sort"][2].alpha.max()) > 0.9998 and float(jnp.mean(res["sort"][2].alpha > 0.99)) > 0.05
    np.testing.assert_allclose(float(res["sort"][0]), float(res["capacity"][0]), rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(res["sort"][1]), jax.tree_util.tree_leaves(res["capacity"][1])):
        a, b = np.asarray(a), np.asarray(b)
        assert float(np.abs(b).max()) > 0
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(np.abs(b).max()))


def test_fd_gradients_float64_sort_binning(x64):
    """Central differences in float64 through the sort binning (two windows): Gaussians, pose, fx, cx."""
    g = _scene(24, seed=5, dtype=jnp.float64, size=(0.08, 0.25))
    w, h = 32, 24
    T = SE3(_pose((0.3, -2.5, 0.6)).wxyz_xyz.astype(jnp.float64))
    rng = np.random.default_rng(6)
    wr, wd, wa, wf = (rng.normal(size=s) for s in ((h, w, 3), (h, w), (h, w), (h, w, 2)))
    cfg = RenderConfig(binning="sort", pair_budget=16, chunk=4, background=(0.1, 0.2, 0.3))

    def full(g, delta, intr):
        cam = Camera(intr[0], intr[1], intr[2], intr[3], w, h)
        out = render(g, cam, T @ SE3.exp(delta), config=cfg)
        return (jnp.sum(out.rgb * wr) + 0.3 * jnp.sum(out.depth * wd) + jnp.sum(out.alpha * wa)
                + jnp.sum(out.features * wf))

    intr = jnp.array([30.0, 33.0, w / 2 + 0.7, h / 2 - 0.4], jnp.float64)
    d0 = jnp.zeros(6, jnp.float64)
    # the projection and binning under one jit, and the differences below in NumPy (float64, the same
    # numbers): op by op they compiled ~150 small programs
    windows = jax.jit(lambda g, intr: num_windows(sort_bins(project_gaussians(g, Camera(*intr, w, h), T, sh_degree=1),
                                                            w, h, 16), 16))
    assert int(windows(g, intr)) >= 2
    f = jax.jit(full)
    grads = jax.jit(jax.grad(full, argnums=(0, 1, 2)))(g, d0, intr)
    checks = [(lambda x, k=k: f(g.replace(**{k: x}), d0, intr), getattr(g, k), getattr(grads[0], k))
              for k in ("means", "log_scales", "quats", "opacity_logits", "sh", "features")]
    checks += [(lambda x: f(g, x, intr), d0, grads[1]), (lambda x: f(g, d0, x), intr, grads[2])]
    for fn, x, gx in checks:
        v = rng.normal(size=np.shape(x))
        v = v / np.linalg.norm(v)
        x = np.asarray(x)
        fd = (float(fn(x + 1e-6 * v)) - float(fn(x - 1e-6 * v))) / 2e-6
        an = float(np.sum(np.asarray(gx) * v))
        assert np.isfinite(an) and abs(an) > 1e-6
        np.testing.assert_allclose(an, float(fd), rtol=2e-5, atol=2e-6 * (1 + abs(float(fd))))


def test_binning_setting_is_checked():
    with pytest.raises(ValueError, match="binning"):
        RenderConfig(binning="tiles")
    with pytest.raises(ValueError, match="pair_budget"):
        RenderConfig(pair_budget=0)
    with pytest.raises(ValueError, match="binning"):
        RenderConfig(binning="sort", backend="jax_remat").resolved()
    assert RenderConfig().resolved().binning == "capacity"
    assert RenderConfig(backend="jax", binning="sort").resolved().binning == "sort"
