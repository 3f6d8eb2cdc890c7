"""Soft-mask utilities: IoU, centroid, image-plane shift and re-centring, pooling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.vision import disk_mask, mask_area_fraction, mask_centroid, pool_mask, recentre, shift_image, soft_iou

H, W = 48, 64


def rect(r0, r1, c0, c1):
    m = np.zeros((H, W), np.float32)
    m[r0:r1, c0:c1] = 1.0
    return m


def test_soft_iou_known_values():
    a, b = rect(0, 10, 0, 10), rect(5, 15, 0, 10)  # overlap 50, union 150
    assert float(soft_iou(a, b)) == pytest.approx(50 / 150, rel=1e-5)
    assert float(soft_iou(a, a)) == pytest.approx(1.0, abs=1e-6)
    assert float(soft_iou(a, rect(20, 30, 20, 30))) == 0.0
    z = np.zeros((H, W), np.float32)
    assert float(soft_iou(z, z)) == 0.0
    # soft values: half-strength copy of a
    assert float(soft_iou(a, 0.5 * a)) == pytest.approx(0.5 * 100 / 100, rel=1e-5)
    # batched + bool
    both = soft_iou(np.stack([a, a]), np.stack([b, a]) > 0.5)
    np.testing.assert_allclose(np.asarray(both), [50 / 150, 1.0], rtol=1e-5)


def test_soft_iou_gradient_finite_on_empty(x64):
    z = jnp.zeros((H, W))
    g = jax.grad(lambda m: soft_iou(m, z))(z)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_centroid_matches_reference():
    m = disk_mask(H, W, (20.3, 17.8), 6.0)
    c = mask_centroid(m)
    assert bool(c.valid)
    np.testing.assert_allclose(np.asarray(c.uv), [20.3, 17.8], atol=0.02)
    rng = np.random.default_rng(0)
    r = rng.random((H, W)).astype(np.float32)
    rows, cols = np.mgrid[0:H, 0:W]
    ref = [np.sum(r * (cols + 0.5)) / r.sum(), np.sum(r * (rows + 0.5)) / r.sum()]
    np.testing.assert_allclose(np.asarray(mask_centroid(r).uv), ref, rtol=1e-5)


def test_centroid_of_empty_mask_is_flagged():
    c = mask_centroid(np.zeros((H, W), np.float32))
    assert not bool(c.valid)
    np.testing.assert_allclose(np.asarray(c.uv), [W / 2, H / 2])


def test_integer_shift_equals_roll_with_zero_fill():
    img = np.random.default_rng(1).random((H, W, 3)).astype(np.float32)
    out = np.asarray(shift_image(img, jnp.array([3.0, -2.0])))
    ref = np.zeros_like(img)
    ref[0:H - 2, 3:W] = img[2:H, 0:W - 3]
    np.testing.assert_allclose(out, ref, atol=1e-6)


def test_subpixel_shift_is_exact_on_a_linear_ramp():
    cols = np.arange(W, dtype=np.float32)
    ramp = np.broadcast_to(2.0 * cols + 1.0, (H, W)).copy()
    out = np.asarray(shift_image(ramp, jnp.array([0.25, 0.0])))
    # interior: out(c) = ramp(c - 0.25)
    np.testing.assert_allclose(out[:, 2:-2], np.broadcast_to(2.0 * (cols[2:-2] - 0.25) + 1.0, (H, W - 4)), rtol=1e-6)


def test_shift_gradient_matches_finite_differences(x64):
    img = jnp.asarray(disk_mask(H, W, (30, 20), 8.0, softness=2.0), jnp.float64)
    target = jnp.asarray(disk_mask(H, W, (33, 22), 8.0, softness=2.0), jnp.float64)

    def loss(s):
        return jnp.sum((shift_image(img, s) - target) ** 2)

    s = jnp.array([1.3, 0.7])
    g = jax.grad(loss)(s)
    h = 1e-6
    num = [(loss(s + h * e) - loss(s - h * e)) / (2 * h) for e in jnp.eye(2)]
    np.testing.assert_allclose(np.asarray(g), np.asarray(num), rtol=1e-5)


def test_recentre_moves_centroid_to_target():
    m = disk_mask(H, W, (15.0, 12.0), 5.0)
    img = np.repeat(m[..., None], 3, -1) * np.array([0.2, 0.5, 0.9], np.float32)
    out = recentre(img, m)
    assert bool(out.valid)
    np.testing.assert_allclose(np.asarray(out.shift), [W / 2 - 15.0, H / 2 - 12.0], atol=0.05)
    np.testing.assert_allclose(np.asarray(mask_centroid(out.mask).uv), [W / 2, H / 2], atol=0.05)
    np.testing.assert_allclose(np.asarray(mask_centroid(out.image[..., 2]).uv), [W / 2, H / 2], atol=0.05)
    t = recentre(img, m, target_uv=jnp.array([40.0, 30.0]))
    np.testing.assert_allclose(np.asarray(mask_centroid(t.mask).uv), [40.0, 30.0], atol=0.05)


def test_recentre_makes_loss_invariant_to_in_plane_offset():
    a = disk_mask(H, W, (20.0, 20.0), 6.0)
    b = disk_mask(H, W, (35.0, 28.0), 6.0)
    ra, rb = recentre(np.repeat(a[..., None], 3, -1), a), recentre(np.repeat(b[..., None], 3, -1), b)
    assert float(soft_iou(a, b)) < 0.05
    # identical after re-centring (soft IoU of a soft mask with itself is below 1, so compare to that)
    assert float(soft_iou(ra.mask, rb.mask)) == pytest.approx(float(soft_iou(a, a)), abs=2e-3)
    assert float(jnp.max(jnp.abs(ra.mask - rb.mask))) < 2e-3


def test_recentre_empty_mask_is_identity_and_flagged():
    img = np.random.default_rng(2).random((H, W, 3)).astype(np.float32)
    out = recentre(img, np.zeros((H, W), np.float32))
    assert not bool(out.valid)
    np.testing.assert_allclose(np.asarray(out.image), img, atol=1e-6)
    assert bool(jnp.all(jnp.isfinite(out.shift)))


def test_recentre_gradient_is_finite_and_stop_gradient_option(x64):
    m0 = jnp.asarray(disk_mask(H, W, (25, 20), 6.0, softness=1.5), jnp.float64)
    img = jnp.repeat(m0[..., None], 3, -1)

    def f(scale, stop):
        r = recentre(img * scale, m0 * scale, stop_gradient_shift=stop)
        return jnp.sum(r.image) + jnp.sum(r.shift)

    for stop in (False, True):
        g = jax.grad(f)(1.0, stop)
        assert np.isfinite(float(g))


def test_pool_and_area():
    m = np.random.default_rng(3).random((H, W)).astype(np.float32)
    p = np.asarray(pool_mask(m, (H // 4, W // 8)))
    np.testing.assert_allclose(p, m.reshape(H // 4, 4, W // 8, 8).mean((1, 3)), rtol=1e-6)
    assert float(mask_area_fraction(rect(0, H // 2, 0, W))) == pytest.approx(0.5)


def test_bad_inputs_raise_naming_argument():
    m = rect(0, 10, 0, 10)
    with pytest.raises(ValueError, match="mask_a"):
        soft_iou(np.zeros(5), m)
    with pytest.raises(ValueError, match="mask_b"):
        soft_iou(m, np.full((H, W), np.nan, np.float32))
    with pytest.raises(ValueError, match="mask"):
        mask_centroid(np.zeros((H, W), np.int32))
    with pytest.raises(ValueError, match="shift_uv"):
        shift_image(m, jnp.zeros(3))
    with pytest.raises(ValueError, match="image"):
        recentre(np.zeros((H, W + 1, 3)), m)
    with pytest.raises(ValueError, match="pooled"):
        pool_mask(m, (5, 7))
    with pytest.raises(ValueError, match="radius"):
        disk_mask(H, W, (1, 1), 0.0)
