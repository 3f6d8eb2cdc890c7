"""Tile renderer vs the dense reference, overflow accounting, vmap, edge cases, input validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry import SE3, Camera, look_at
from obact_jax.geometry import SO3
from obact_jax.splat import (
    Gaussians, Render, RenderConfig, available_backends, composite_tiles_jax, project_gaussians, quat_to_rotmat,
    register_backend, render, render_dense,
)
from obact_jax.splat.config import CPU_CHUNK, PAIR_BUDGET


def random_scene(n, seed=0, sh_degree=1, n_feat=2, scale_range=(0.01, 0.08)):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (n, 3))
    cols = rng.uniform(0, 1, (n, 3))
    sc = np.exp(rng.uniform(*np.log(scale_range), (n, 3)))
    g = Gaussians.from_points(pts, cols, scales=sc, opacity=rng.uniform(0.05, 0.95, n),
                              quats=rng.normal(size=(n, 4)), sh_degree=sh_degree,
                              features=rng.uniform(0, 1, (n, n_feat)))
    sh = np.array(g.sh)
    sh[:, 1:] = rng.normal(scale=0.3, size=sh[:, 1:].shape)
    return g.replace(sh=jnp.asarray(sh, jnp.float32))


def view(eye=(0.4, -3.0, 0.8)):
    return look_at(jnp.array(eye), jnp.zeros(3)).inverse()


def _max_err(a: Render, b: Render):
    return {f: float(jnp.max(jnp.abs(getattr(a, f) - getattr(b, f)), initial=0.0))
            for f in ("rgb", "depth", "alpha", "features")}


@pytest.mark.parametrize("size,mode", [((64, 64), "classic"), ((128, 96), "antialiased")])
def test_tile_matches_dense(size, mode):
    g = random_scene(1000, seed=size[0])
    cam = Camera.from_fovy(55.0, *size)
    T = view()
    bg = jnp.array([0.2, 0.3, 0.4])
    a = render(g, cam, T, mode=mode, tile_capacity=1024, background=bg)
    b = render_dense(g, cam, T, mode=mode, background=bg)
    assert int(a.num_overflow) == 0
    assert a.rgb.shape == (size[1], size[0], 3) and a.features.shape == (size[1], size[0], 2)
    assert 0.1 < float(a.alpha.mean()) < 0.99  # a non-trivial image
    err = _max_err(a, b)
    assert err["rgb"] < 1e-4 and err["alpha"] < 1e-4 and err["features"] < 1e-4, err
    assert err["depth"] < 1e-4 * 4.0, err  # metres, depth ~3 m: relative 1e-4 of the float32 depth
    if mode == "classic":
        # The accelerator layout (tiles vectorised, early exit as a select, long chunks) agrees too.
        c = render(g, cam, T, mode=mode, tile_capacity=1024, background=bg, tile_batch=4, chunk=256)
        err = _max_err(c, b)
        assert err["rgb"] < 1e-4 and err["alpha"] < 1e-4 and err["features"] < 1e-4, err


def _overflow_reference(g, cam, T, capacity, ts=16):
    p = project_gaussians(g, cam, T, sh_degree=g.sh_degree)
    mu, r, valid = np.asarray(p.means2d), np.asarray(p.radii), np.asarray(p.valid)
    total = 0
    for ty in range(-(-cam.height // ts)):
        for tx in range(-(-cam.width // ts)):
            x0, y0 = tx * ts, ty * ts
            hit = valid & (mu[:, 0] + r > x0) & (mu[:, 0] - r < x0 + ts) & (mu[:, 1] + r > y0) & (mu[:, 1] - r < y0 + ts)
            total += max(0, int(hit.sum()) - capacity)
    return total


def test_overflow_is_reported_and_counted():
    g = random_scene(1000, seed=1)
    cam = Camera.from_fovy(55.0, 64, 64)
    T = view()
    small = render(g, cam, T, tile_capacity=32, tile_test="square")  # the square test: the reference's count
    expected = _overflow_reference(g, cam, T, 32)
    assert expected > 0
    assert int(small.num_overflow) == expected
    assert 0 < int(render(g, cam, T, tile_capacity=32).num_overflow) < expected  # the ellipse test bins fewer
    big = render(g, cam, T, tile_capacity=1024)
    assert int(big.num_overflow) == _overflow_reference(g, cam, T, 1024) == 0
    # Dropping Gaussians changes the image: overflow is never silent.
    assert float(jnp.abs(small.rgb - big.rgb).max()) > 1e-2


def test_vmap_over_poses_matches_single_views():
    g = random_scene(300, seed=2)
    cam = Camera.from_fovy(55.0, 48, 32)
    eyes = jnp.array([[0.4, -3.0, 0.8], [2.5, -1.5, 0.5], [-2.0, -2.0, 1.5], [0.0, -2.5, -1.0]])
    poses = look_at(eyes, jnp.zeros(3)).inverse()
    batched = render(g, cam, poses, tile_capacity=256)  # leading pose axes are batched inside
    vm = jax.vmap(lambda T: render(g, cam, T, tile_capacity=256))(poses)  # the caller's vmap
    np.testing.assert_allclose(np.asarray(vm.rgb), np.asarray(batched.rgb), atol=1e-5)
    assert batched.rgb.shape == (4, 32, 48, 3) and batched.num_overflow.shape == (4,)
    for i in range(4):
        single = render(g, cam, poses[i], tile_capacity=256)
        np.testing.assert_allclose(np.asarray(batched.rgb[i]), np.asarray(single.rgb), atol=1e-5)
        np.testing.assert_allclose(np.asarray(batched.depth[i]), np.asarray(single.depth), atol=1e-4)
    assert float(jnp.abs(batched.rgb[0] - batched.rgb[1]).max()) > 0.05  # the views differ


def test_sh_view_dependence_and_degree_selection():
    g = random_scene(200, seed=3, sh_degree=3)
    cam = Camera.from_fovy(55.0, 32, 32)
    T = view()
    full = render(g, cam, T, tile_capacity=256)
    deg0 = render(g, cam, T, sh_degree=0, tile_capacity=256)
    g0 = g.replace(sh=g.sh[:, :1])
    np.testing.assert_allclose(np.asarray(deg0.rgb), np.asarray(render(g0, cam, T, tile_capacity=256).rgb), atol=1e-6)
    assert float(jnp.abs(full.rgb - deg0.rgb).max()) > 1e-2


def test_backend_switch_uses_registered_compositor():
    calls = []

    def counting(*args, **kwargs):
        calls.append(kwargs["tile_size"])
        return composite_tiles_jax(*args, **kwargs)

    register_backend("counting_test", counting)
    assert "counting_test" in available_backends() and "jax" in available_backends()
    g = random_scene(100, seed=4)
    cam = Camera.from_fovy(55.0, 32, 32)
    a = render(g, cam, view(), backend="counting_test", tile_capacity=128)
    b = render(g, cam, view(), tile_capacity=128)
    assert calls == [16]
    np.testing.assert_array_equal(np.asarray(a.rgb), np.asarray(b.rgb))
    with pytest.raises(ValueError, match="backend"):
        render(g, cam, view(), backend="nope")


def test_backward_memory_does_not_scale_with_n_h_w():
    n, w, h = 2000, 128, 128
    g = random_scene(n, seed=5)
    cam = Camera.from_fovy(55.0, w, h)
    T = view()

    def loss(g, delta):
        return jnp.sum(render(g, cam, T @ SE3.exp(delta), tile_capacity=256).rgb)

    compiled = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(g, jnp.zeros(6)).compile()
    mem = compiled.memory_analysis()
    if mem is None:
        pytest.skip("no memory analysis on this backend")
    dense_bytes = n * w * h * 4
    assert mem.temp_size_in_bytes < dense_bytes / 10, (mem.temp_size_in_bytes, dense_bytes)


# ----------------------------------------------------------------------------- edge cases
def _edge_loss(g, cam, T, delta):
    out = render(g, cam, T @ SE3.exp(delta), tile_capacity=64)
    return jnp.sum(out.rgb) + jnp.sum(out.depth) + jnp.sum(out.alpha) + jnp.sum(out.features)


# One jitted gradient shared by the edge-case tests (same shapes compile once).
_edge_grad = jax.jit(jax.grad(_edge_loss, argnums=(0, 3)))


def _grads_finite(g, cam, T):
    gg, gd = _edge_grad(g, cam, T, jnp.zeros(6))
    leaves = jax.tree_util.tree_leaves(gg) + [gd]
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    return gg, gd


def _finite(out: Render):
    return all(bool(jnp.all(jnp.isfinite(getattr(out, f)))) for f in ("rgb", "depth", "depth_sum", "alpha", "features"))


def test_all_behind_camera_renders_background_with_zero_gradients():
    g = random_scene(50, seed=6)
    cam = Camera.from_fovy(55.0, 32, 32)
    T = look_at(jnp.array([0.0, -3.0, 0.0]), jnp.array([0.0, -6.0, 0.0])).inverse()  # looking away
    bg = jnp.array([0.1, 0.5, 0.9])
    out = render(g, cam, T, background=bg, tile_capacity=64)
    assert _finite(out) and int(out.num_visible) == 0
    np.testing.assert_allclose(np.asarray(out.rgb), np.broadcast_to(bg, (32, 32, 3)), atol=0)
    assert float(jnp.abs(out.alpha).max()) == 0.0 and float(jnp.abs(out.depth).max()) == 0.0
    gg, gd = _grads_finite(g, cam, T)
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree_util.tree_leaves(gg)) and float(jnp.abs(gd).max()) == 0


def test_zero_opacity_and_empty_scene():
    cam = Camera.from_fovy(55.0, 32, 32)
    T = view()
    g = random_scene(50, seed=7)
    g = g.replace(opacity_logits=jnp.full((50,), -40.0))  # sigmoid ~ 4e-18
    out = render(g, cam, T, tile_capacity=64)
    assert _finite(out) and float(out.alpha.max()) == 0.0
    gg, gd = _grads_finite(g, cam, T)
    assert float(jnp.abs(gd).max()) == 0.0
    empty = Gaussians.empty(sh_degree=1, num_features=2)
    out = render(empty, cam, T, background=jnp.ones(3), tile_capacity=64)
    assert _finite(out) and out.features.shape == (32, 32, 2)
    np.testing.assert_array_equal(np.asarray(out.rgb), 1.0)
    _, gd = _grads_finite(empty, cam, T)
    assert float(jnp.abs(gd).max()) == 0.0


def test_border_straddling_degenerate_and_full_cover_match_dense():
    cam = Camera.from_fovy(60.0, 48, 32)
    T = SE3.identity()
    # Camera at the origin looking along +z. Three Gaussians straddle the left, top and bottom-right
    # borders; one is a needle (scale 1e-8 along two axes); one huge Gaussian covers the whole image.
    means = jnp.array([[-0.55, 0.0, 1.5], [0.1, -0.45, 1.5], [0.8, 0.5, 1.8], [0.0, 0.1, 1.2], [0.0, 0.0, 4.0]])
    log_scales = jnp.log(jnp.array([[0.1, 0.1, 0.1], [0.15, 0.05, 0.1], [0.2, 0.2, 0.2],
                                    [0.3, 1e-8, 1e-8], [5.0, 5.0, 5.0]]))
    quats = jnp.array([[1.0, 0, 0, 0], [0.9, 0.1, 0.3, 0], [1, 0, 0, 0], [0.7, 0.0, 0.2, 0.7], [1, 0, 0, 0]])
    g = Gaussians.create(means, log_scales, quats, jnp.array([2.0, 1.0, 3.0, 4.0, 5.0]),
                         jnp.array([[0.5, 0.0, -0.5]] * 5) + jnp.arange(5.0)[:, None] * 0.2)
    for mode in ("classic", "antialiased"):
        a = render(g, cam, T, mode=mode, tile_capacity=8, chunk=2)
        b = render_dense(g, cam, T, mode=mode)
        assert _finite(a) and int(a.num_overflow) == 0
        err = _max_err(a, b)
        assert max(err.values()) < 1e-4, err
        assert float(a.alpha.min()) > 0.5  # the big Gaussian covers every pixel
    _grads_finite(g, cam, T)


# ----------------------------------------------------------------------------- validation
def test_invalid_inputs_raise_value_error():
    g = random_scene(20, seed=8)
    cam = Camera.from_fovy(55.0, 32, 32)
    T = view()
    with pytest.raises(ValueError, match="means"):
        render(g.replace(means=g.means.at[3, 1].set(jnp.nan)), cam, T)
    with pytest.raises(ValueError, match="means"):
        render(g.replace(means=g.means[:, :2]), cam, T)
    with pytest.raises(ValueError, match="log_scales"):
        render(g.replace(log_scales=g.log_scales[:5]), cam, T)
    with pytest.raises(ValueError, match="sh"):
        render(g.replace(sh=jnp.zeros((20, 5, 3))), cam, T)
    with pytest.raises(ValueError, match="image size"):
        render(g, Camera(cam.fx, cam.fy, cam.cx, cam.cy, 0, 32), T)
    with pytest.raises(ValueError, match="fx"):
        render(g, Camera(jnp.float32(-1.0), cam.fy, cam.cx, cam.cy, 32, 32), T)
    with pytest.raises(ValueError, match="T_cam_world"):
        render(g, cam, SE3(T.wxyz_xyz.at[4].set(jnp.inf)))
    with pytest.raises(ValueError, match="T_cam_world"):
        render(g, cam, T.wxyz_xyz)
    with pytest.raises(ValueError, match="background"):
        render(g, cam, T, background=jnp.zeros(4))
    with pytest.raises(ValueError, match="sh_degree"):
        render(g, cam, T, sh_degree=3)
    with pytest.raises(ValueError, match="mode"):
        render(g, cam, T, mode="fancy")
    with pytest.raises(ValueError, match="tile_capacity"):
        render(g, cam, T, tile_capacity=0)
    with pytest.raises(ValueError, match="scales"):
        Gaussians.from_points(np.zeros((3, 3)), np.zeros((3, 3)), scales=0.0)
    with pytest.raises(ValueError, match="opacity"):
        Gaussians.from_points(np.zeros((3, 3)), np.zeros((3, 3)), opacity=1.0)
    # Inside jit nothing raises on values (NaN flows through, shapes are still checked).
    out = jax.jit(lambda m: render(g.replace(means=m), cam, T, tile_capacity=64).rgb)(g.means)
    assert out.shape == (32, 32, 3)


def test_render_config_and_keyword_overrides_are_the_same_render():
    g = random_scene(300, seed=9)
    cam = Camera.from_fovy(55.0, 48, 32)
    T = view()
    cfg = RenderConfig(tile_capacity=256, mode="antialiased", background=(0.2, 0.3, 0.4))
    a = render(g, cam, T, config=cfg)
    b = render(g, cam, T, tile_capacity=256, mode="antialiased", background=jnp.array([0.2, 0.3, 0.4]))
    np.testing.assert_array_equal(np.asarray(a.rgb), np.asarray(b.rgb))
    # an override wins over the config's value; the rest of the config stays
    c = render(g, cam, T, config=cfg, mode="classic")
    d = render(g, cam, T, tile_capacity=256, background=jnp.array([0.2, 0.3, 0.4]))
    np.testing.assert_array_equal(np.asarray(c.rgb), np.asarray(d.rgb))
    assert float(jnp.abs(a.rgb - c.rgb).max()) > 1e-3  # the mode did change
    np.testing.assert_array_equal(np.asarray(render_dense(g, cam, T, config=cfg).rgb),
                                  np.asarray(render_dense(g, cam, T, mode="antialiased",
                                                          background=jnp.array([0.2, 0.3, 0.4])).rgb))
    with pytest.raises(TypeError, match="tile_capcity"):
        render(g, cam, T, tile_capcity=256)
    with pytest.raises(ValueError, match="config"):
        render(g, cam, T, config={"tile_capacity": 256})


def test_render_config_validates_and_resolves_the_platform_policy():
    norm = RenderConfig(tile_capacity=np.int64(64), near=0, background=np.zeros(3))  # normalised: plain, hashable
    assert type(norm.tile_capacity) is int and type(norm.near) is float and norm.background == (0.0, 0.0, 0.0)
    assert type(norm.background) is tuple and {norm: 1}[RenderConfig(tile_capacity=64, near=0.0)] == 1
    for kw, field in [(dict(tile_capacity=0), "tile_capacity"), (dict(tile_capacity=2.0), "tile_capacity"),
                      (dict(tile_size=0), "tile_size"), (dict(mode="fancy"), "mode"), (dict(near=-0.1), "near"),
                      (dict(near=1.0, far=0.5), "far"), (dict(eps2d=-1.0), "eps2d"),
                      (dict(background=(1.0, 0.0)), "background"), (dict(background=(0, 0, np.nan)), "background"),
                      (dict(backend=3), "backend"), (dict(tile_batch=0), "tile_batch"), (dict(chunk=-2), "chunk"),
                      (dict(pose_batching="pmap"), "pose_batching"), (dict(platform="tpu"), "platform"),
                      (dict(tile_test="circle"), "tile_test")]:
        with pytest.raises(ValueError, match=f"RenderConfig.{field}"):
            RenderConfig(**kw)
    cpu = RenderConfig(platform="cpu").resolved()
    assert (cpu.tile_batch, cpu.chunk, cpu.pose_batching) == (1, CPU_CHUNK, "map")
    acc = RenderConfig(tile_capacity=1024, platform="accelerator").resolved()
    assert (acc.tile_batch, acc.chunk, acc.pose_batching) == (PAIR_BUDGET // (1024 * 256), 512, "vmap")
    kept = RenderConfig(tile_batch=3, chunk=7, pose_batching="vmap", platform="cpu").resolved()
    assert (kept.tile_batch, kept.chunk, kept.pose_batching) == (3, 7, "vmap")
    auto = RenderConfig().resolved()
    assert auto.platform == ("cpu" if jax.default_backend() == "cpu" else "accelerator")
    assert auto.resolved() == auto


def test_accelerator_policy_renders_the_same_image():
    g = random_scene(400, seed=10)
    cam = Camera.from_fovy(55.0, 48, 32)
    poses = look_at(jnp.array([[0.4, -3.0, 0.8], [2.5, -1.5, 0.5]]), jnp.zeros(3)).inverse()
    a = render(g, cam, poses, tile_capacity=256, platform="cpu")
    b = render(g, cam, poses, tile_capacity=256, platform="accelerator")  # tiles and poses vectorised
    np.testing.assert_allclose(np.asarray(a.rgb), np.asarray(b.rgb), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(a.num_overflow), np.asarray(b.num_overflow))


def test_quat_to_rotmat_is_so3_as_matrix_with_a_finite_gradient_at_zero():
    q = jax.random.normal(jax.random.PRNGKey(0), (64, 4))
    unit = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(quat_to_rotmat(3.0 * q)), np.asarray(SO3(unit).as_matrix()), atol=1e-6)
    zero = jnp.zeros((1, 4))
    np.testing.assert_array_equal(np.asarray(quat_to_rotmat(zero)[0]), np.eye(3))
    grad = jax.grad(lambda q: jnp.sum(quat_to_rotmat(q) * jnp.arange(9.0).reshape(3, 3)))(zero)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_from_points_colour_roundtrip():
    pts = np.array([[0.0, 0.0, 2.0]])
    g = Gaussians.from_points(pts, np.array([[0.9, 0.2, 0.4]]), scales=0.3, opacity=0.999 - 1e-6)
    cam = Camera.create(20.0, 20.0, 8.5, 8.5, 16, 16)  # principal point on the centre of pixel (8, 8)
    out = render(g, cam, SE3.identity(), tile_capacity=8)
    # Centre pixel: alpha clamps at 0.99, colour = 0.99 * c.
    c = np.asarray(out.rgb[8, 8])
    np.testing.assert_allclose(c, 0.99 * np.array([0.9, 0.2, 0.4]), atol=2e-3)
    np.testing.assert_allclose(float(out.depth[8, 8]), 2.0, atol=1e-4)
