"""Differentiable descriptor pyramid and cosine similarity."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.vision import (
    DescriptorPyramid,
    FeatureExtractor,
    PyramidConfig,
    cosine_similarity,
    cosine_similarity_map,
    descriptor_pyramid,
    descriptor_pyramid_reference,
)

H, W = 96, 128


def big_texture(seed, h=H + 64, w=W + 64):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.random((h // 6, w // 6, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(40):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(img, c, int(rng.integers(2, 10)), tuple(float(x) for x in rng.random(3)), -1)
    return np.clip(img, 0, 1).astype(np.float32)


@pytest.fixture(scope="module")
def tex():
    return big_texture(0)


def crop(tex, dx=0, dy=0):
    return tex[32 + dy:32 + dy + H, 32 + dx:32 + dx + W]


def test_protocol_and_shape(tex):
    phi = DescriptorPyramid()
    assert isinstance(phi, FeatureExtractor)
    f = phi(jnp.asarray(crop(tex)))
    assert f.shape == phi.output_shape(H, W) == (H // 4, W // 4, 33)
    assert f.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(f)))


@pytest.mark.parametrize("config", [
    PyramidConfig(),
    PyramidConfig(sigmas=(0.7, 3.0), num_orientations=4, stride=2, gradient_sigma=0.8, colour_weight=1.0),
    PyramidConfig(sigmas=(2.0,), num_orientations=6, stride=1, eps=0.05),
])
def test_matches_numpy_scipy_reference(tex, config):
    img = crop(tex, 3, 5)
    got = np.asarray(descriptor_pyramid(jnp.asarray(img), config))
    ref = descriptor_pyramid_reference(img, config)
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, atol=2e-5, rtol=1e-4)


def test_reference_matches_on_image_smaller_than_kernel():
    # reflection more than once at the border (kernel radius 12 > 8 pixels)
    img = np.random.default_rng(3).random((8, 12, 3)).astype(np.float32)
    cfg = PyramidConfig(sigmas=(4.0,), stride=4)
    np.testing.assert_allclose(np.asarray(descriptor_pyramid(jnp.asarray(img), cfg)),
                               descriptor_pyramid_reference(img, cfg), atol=2e-5)


def test_self_similarity_is_one(tex):
    f = descriptor_pyramid(jnp.asarray(crop(tex)))
    assert float(cosine_similarity(f, f)) == pytest.approx(1.0, abs=1e-5)
    mask = np.zeros((H, W), np.float32)
    mask[20:70, 30:90] = 1.0
    assert float(cosine_similarity(f, f, mask, mask)) == pytest.approx(1.0, abs=1e-5)


def test_similarity_decreases_with_shift(tex):
    f0 = descriptor_pyramid(jnp.asarray(crop(tex)))
    sims = [float(cosine_similarity(f0, descriptor_pyramid(jnp.asarray(crop(tex, d, d // 2))))) for d in
            (0, 1, 2, 4, 8)]
    assert sims[0] == pytest.approx(1.0, abs=1e-5)
    assert all(a > b for a, b in zip(sims, sims[1:])), sims
    # beyond the texture's correlation length the similarity is at chance level, as for unrelated images
    far = [float(cosine_similarity(f0, descriptor_pyramid(jnp.asarray(crop(tex, d, d // 2))))) for d in (16, 32)]
    unrelated = float(cosine_similarity(f0, descriptor_pyramid(jnp.asarray(crop(big_texture(9))))))
    assert max(abs(x) for x in far + [unrelated]) < 0.15, (far, unrelated)


def test_local_normalisation_gives_contrast_invariant_gradients(tex):
    cfg = PyramidConfig(colour_weight=0.0, eps=1e-3)
    img = crop(tex)
    f1 = descriptor_pyramid(jnp.asarray(img), cfg)
    f2 = descriptor_pyramid(jnp.asarray(0.5 * img + 0.25), cfg)
    assert float(cosine_similarity(f1, f2)) > 0.99
    f3 = descriptor_pyramid(jnp.asarray(crop(tex, 6, 0)), cfg)
    assert float(cosine_similarity(f1, f3)) < 0.9


def test_masked_similarity_ignores_background(tex):
    a = crop(tex)
    b = crop(big_texture(5)).copy()
    b[24:72, 32:96] = a[24:72, 32:96]  # same object, different surroundings
    mask = np.zeros((H, W), np.float32)
    mask[32:64, 40:88] = 1.0  # inside the shared region, away from its edges by > 3 sigma
    fa, fb = descriptor_pyramid(jnp.asarray(a)), descriptor_pyramid(jnp.asarray(b))
    assert float(cosine_similarity(fa, fb, mask, mask)) > 0.99
    assert float(cosine_similarity(fa, fb)) < 0.95
    # a mask at feature resolution works too; bool masks as well
    m_small = mask.reshape(H // 4, 4, W // 4, 4).mean((1, 3))
    assert float(cosine_similarity(fa, fb, m_small)) == pytest.approx(float(cosine_similarity(fa, fb, mask)),
                                                                      abs=1e-6)
    assert float(cosine_similarity(fa, fb, mask > 0.5)) == pytest.approx(float(cosine_similarity(fa, fb, mask)),
                                                                         abs=1e-6)


def test_non_overlapping_masked_objects_are_dissimilar(tex):
    img = crop(tex)
    ma = np.zeros((H, W), np.float32)
    ma[10:40, 10:40] = 1
    mb = np.zeros((H, W), np.float32)
    mb[50:90, 80:120] = 1
    fa = descriptor_pyramid(jnp.asarray(img * ma[..., None]))
    fb = descriptor_pyramid(jnp.asarray(img * mb[..., None]))
    assert float(cosine_similarity(fa, fb, ma, mb)) < 0.3
    empty = np.zeros((H, W), np.float32)
    assert float(cosine_similarity(fa, fb, empty, empty)) == 0.0


def test_cosine_map_values():
    a = jnp.array([[[1.0, 0.0], [1.0, 1.0]]])
    b = jnp.array([[[0.0, 2.0], [2.0, 2.0]]])
    np.testing.assert_allclose(np.asarray(cosine_similarity_map(a, b)), [[0.0, 1.0]], atol=1e-6)


def test_vmap_batch_matches_single(tex):
    imgs = jnp.stack([jnp.asarray(crop(tex, d, 0)) for d in (0, 3, 7)])
    batched = descriptor_pyramid(imgs)
    single = jnp.stack([descriptor_pyramid(i) for i in imgs])
    np.testing.assert_allclose(np.asarray(batched), np.asarray(single), atol=1e-6)
    vm = jax.vmap(descriptor_pyramid)(imgs)
    np.testing.assert_allclose(np.asarray(vm), np.asarray(single), atol=1e-6)


def test_gradient_finite_and_matches_finite_differences(tex, x64):
    cfg = PyramidConfig(sigmas=(1.0, 2.0), num_orientations=4, stride=4)
    demo = jnp.asarray(crop(tex), jnp.float64)
    fd = descriptor_pyramid(demo, cfg)
    img = jnp.asarray(crop(tex, 2, 1), jnp.float64)
    mask = jnp.asarray(np.pad(np.ones((H - 32, W - 32)), 16), jnp.float64)

    def loss(x):
        return cosine_similarity(descriptor_pyramid(x * mask[..., None], cfg), fd, mask, mask)

    g = jax.grad(loss)(img)
    assert g.shape == img.shape and g.dtype == jnp.float64
    assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.max(jnp.abs(g))) > 0
    direction = jnp.asarray(np.random.default_rng(0).normal(size=img.shape))
    h = 1e-5
    numeric = (loss(img + h * direction) - loss(img - h * direction)) / (2 * h)
    assert float(jnp.vdot(g, direction)) == pytest.approx(float(numeric), rel=1e-5, abs=1e-9)
    # gradient also finite at a flat (zero-gradient) image, where the normaliser is at its floor
    g0 = jax.grad(loss)(jnp.zeros_like(img))
    assert bool(jnp.all(jnp.isfinite(g0)))


def test_gradient_ascent_on_similarity_undoes_a_shift(tex):
    """The similarity is smooth enough in a shift parameter that gradient ascent recovers it."""
    from obact_jax.vision import shift_image

    demo = jnp.asarray(crop(tex))
    fd = descriptor_pyramid(demo)
    moved = jnp.asarray(crop(tex, -3, 2))  # content moved by (+3, -2) pixels

    def sim(s):
        return cosine_similarity(descriptor_pyramid(shift_image(moved, s)), fd)

    s = jnp.zeros(2)
    step = jax.jit(lambda s: s + 20.0 * jax.grad(sim)(s))
    s0 = float(sim(s))
    for _ in range(60):
        s = step(s)
    assert float(sim(s)) > s0
    np.testing.assert_allclose(np.asarray(s), [-3.0, 2.0], atol=0.5)


def test_bad_inputs_raise_naming_argument(tex):
    img = jnp.asarray(crop(tex))
    with pytest.raises(ValueError, match="image"):
        descriptor_pyramid(img[..., :2])
    with pytest.raises(ValueError, match="image"):
        descriptor_pyramid(img[:95])  # not a multiple of the stride
    with pytest.raises(ValueError, match="image"):
        descriptor_pyramid((img * 255).astype(jnp.uint8))
    with pytest.raises(ValueError, match="image"):
        descriptor_pyramid(img.at[0, 0, 0].set(jnp.nan))
    f = descriptor_pyramid(img)
    with pytest.raises(ValueError, match="feat_a"):
        cosine_similarity(f, f[:-1])
    with pytest.raises(ValueError, match="mask"):
        cosine_similarity(f, f, np.ones((H + 1, W)))
    with pytest.raises(ValueError, match="sigmas"):
        PyramidConfig(sigmas=(1.0, -2.0))
    with pytest.raises(ValueError, match="stride"):
        PyramidConfig(stride=0)
