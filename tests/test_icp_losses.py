"""Colour-aware ICP (geometry.icp) and the photometric losses (splat.losses)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import convolve2d

from obact_jax.geometry import SE3
from obact_jax.geometry.icp import icp
from obact_jax.splat.losses import l1, psnr, ssim


def _textured_scene(rng, n):
    # a plane with a raised box: geometry fixes tilt and height, texture fixes in-plane sliding
    p = np.c_[rng.uniform(-0.2, 0.2, (n, 2)), np.zeros(n)]
    box = (np.abs(p[:, 0]) < 0.05) & (np.abs(p[:, 1]) < 0.05)
    p[box, 2] = 0.08
    c = np.stack([0.5 + 0.4 * np.sin(p[:, 0] * 40), 0.5 + 0.4 * np.cos(p[:, 1] * 30), 0.3 + 0.5 * box], -1)
    return p.astype(np.float32), c.astype(np.float32)


def test_colour_icp_recovers_a_small_displacement():
    rng = np.random.default_rng(0)
    dst, dc = _textured_scene(rng, 2000)
    src0, sc = _textured_scene(rng, 2000)  # a different sampling of the same surface
    T = SE3.exp(jnp.array([0.01, -0.008, 0.005, 0.03, -0.04, 0.05]))
    src = np.asarray(T.inverse() @ src0)
    r = icp(jnp.asarray(src), jnp.asarray(dst), src_colors=sc, dst_colors=dc, color_weight=0.05, max_distance=0.03,
            iterations=40)
    e = r.T_dst_src.inverse() @ T
    assert bool(r.valid) and float(r.inlier_fraction) > 0.95
    # limited by the ~9 mm spacing of two independent 2,000-point samplings
    assert float(jnp.linalg.norm(e.translation())) < 3e-3
    assert np.degrees(float(jnp.linalg.norm(e.rotation().log()))) < 0.3
    # geometry alone slides along the textured plane: colour is what fixes it
    r0 = icp(jnp.asarray(src), jnp.asarray(dst), max_distance=0.03, iterations=40)
    e0 = r0.T_dst_src.inverse() @ T
    assert float(jnp.linalg.norm(e0.translation())) > float(jnp.linalg.norm(e.translation()))


def test_icp_invalid_without_overlap_and_masks():
    rng = np.random.default_rng(1)
    dst, _ = _textured_scene(rng, 500)
    far = dst + np.array([5.0, 0.0, 0.0], np.float32)
    r = icp(jnp.asarray(far), jnp.asarray(dst), max_distance=0.02, iterations=5)
    assert not bool(r.valid)
    np.testing.assert_allclose(r.T_dst_src.as_matrix(), np.eye(4), atol=1e-6)
    with pytest.raises(ValueError, match="src_mask"):
        icp(jnp.asarray(dst), jnp.asarray(dst), src_mask=np.ones(3, bool))
    with pytest.raises(ValueError, match="src_colors"):
        icp(jnp.asarray(dst), jnp.asarray(dst), src_colors=np.zeros((500, 3)))


def _ssim_reference(a, b, size=11, sigma=1.5):
    x = np.arange(size) - (size - 1) / 2
    g = np.exp(-(x**2) / (2 * sigma**2))
    w2 = np.outer(g, g) / np.sum(g) ** 2
    c1, c2 = 0.01**2, 0.03**2
    maps = []
    for ch in range(a.shape[-1]):
        f = lambda z: convolve2d(z, w2, mode="valid")  # noqa: E731 (symmetric window: conv == corr)
        x_, y_ = a[..., ch], b[..., ch]
        mx, my = f(x_), f(y_)
        sxx, syy, sxy = f(x_ * x_) - mx**2, f(y_ * y_) - my**2, f(x_ * y_) - mx * my
        maps.append(((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2)))
    return float(np.mean(np.stack(maps, -1)))


def test_ssim_matches_reference_and_bounds(x64):
    rng = np.random.default_rng(2)
    a = rng.uniform(size=(24, 30, 3))
    b = np.clip(a + 0.1 * rng.normal(size=a.shape), 0, 1)
    np.testing.assert_allclose(float(ssim(jnp.asarray(a), jnp.asarray(b))), _ssim_reference(a, b), rtol=1e-10)
    assert float(ssim(jnp.asarray(a), jnp.asarray(a))) == pytest.approx(1.0)
    g = jax.grad(lambda x: ssim(x, jnp.asarray(b)))(jnp.asarray(a))
    assert np.all(np.isfinite(g))


def test_l1_psnr_masks():
    a = jnp.zeros((4, 4, 3))
    b = jnp.full((4, 4, 3), 0.1).at[0, 0].set(1.0)
    m = jnp.ones((4, 4)).at[0, 0].set(0.0)
    assert float(l1(a, b, m)) == pytest.approx(0.1)
    assert float(psnr(a, b, m)) == pytest.approx(20.0, abs=1e-4)
    assert float(psnr(a, a)) == pytest.approx(120.0)  # clamped at mse 1e-12, never inf
