"""ACT model blocks: attention, position embeddings, CVAE, KL, masks, decoder output, backbone."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.imitation import act as A
from obact_jax.imitation import backbone as bb
from obact_jax.imitation.layers import (
    KeyStream,
    attention,
    attention_init,
    attention_reference,
    pooled_init,
    sine_position_embedding_2d,
    sinusoid_table,
)

CFG = A.tiny_config(num_cameras=2)
B = 3
# One jitted forward shared by the tests (op-by-op execution compiles a kernel per op on the CPU).
_apply = jax.jit(A.act_apply, static_argnums=1, static_argnames="train")


def _inputs(cfg=CFG, seed=0):
    rng = np.random.default_rng(seed)
    images = jnp.asarray(rng.uniform(0, 1, (B, cfg.num_cameras, cfg.image_height, cfg.image_width, 3)), jnp.float32)
    proprio = jnp.asarray(rng.normal(size=(B, cfg.state_dim)), jnp.float32)
    actions = jnp.asarray(rng.normal(size=(B, cfg.chunk_size, cfg.action_dim)), jnp.float32)
    is_pad = jnp.asarray(np.arange(cfg.chunk_size)[None] >= np.array([cfg.chunk_size, 5, 2])[:, None])
    return images, proprio, actions, is_pad


@pytest.fixture(scope="module")
def params():
    return A.act_init(jax.random.PRNGKey(0), CFG)


# --------------------------------------------------------------------------- layers
def test_attention_matches_reference_and_ignores_padded_keys():
    key = jax.random.PRNGKey(1)
    p = pooled_init(lambda r: attention_init(r, 16), key)
    q = jax.random.normal(jax.random.PRNGKey(2), (2, 5, 16))
    kv = jax.random.normal(jax.random.PRNGKey(3), (2, 7, 16))
    mask = jnp.array([[False] * 7, [False] * 4 + [True] * 3])
    out = attention(p, q, kv, kv, 4, mask)
    ref = attention_reference(p, q, kv, kv, 4, mask)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    kv2 = kv.at[1, 4:].set(100.0)  # change only the padded keys/values
    np.testing.assert_allclose(attention(p, q, kv2, kv2, 4, mask), out, rtol=1e-6, atol=1e-6)
    kv3 = kv.at[1, 0].set(3.0)  # a valid key does matter
    assert not np.allclose(attention(p, q, kv3, kv3, 4, mask)[1], out[1], atol=1e-4)
    # fully padded rows give zeros, not NaN
    full = jnp.ones((2, 7), bool)
    o = attention(p, q, kv, kv, 4, full)
    assert np.all(np.isfinite(o))


def test_sine_position_embeddings_follow_detr_formula():
    h, w, d = 3, 5, 8
    pe = np.asarray(sine_position_embedding_2d(h, w, d))
    assert pe.shape == (h, w, d)
    npf, scale = d // 2, 2 * math.pi
    i, j = 1, 3
    y = (i + 1) / (h + 1e-6) * scale
    x = (j + 1) / (w + 1e-6) * scale
    for c in range(npf):
        dim_t = 10000 ** (2 * (c // 2) / npf)
        f = np.sin if c % 2 == 0 else np.cos
        assert pe[i, j, c] == pytest.approx(f(y / dim_t), abs=1e-5)
        assert pe[i, j, npf + c] == pytest.approx(f(x / dim_t), abs=1e-5)
    tab = np.asarray(sinusoid_table(4, 6))
    assert tab[2, 2] == pytest.approx(math.sin(2 / 10000 ** (2 / 6)), abs=1e-6)
    assert tab[2, 3] == pytest.approx(math.cos(2 / 10000 ** (2 / 6)), abs=1e-6)


def test_keystream_distinct_keys_and_none():
    ks = KeyStream(jax.random.PRNGKey(0))
    a, b = ks(), ks()
    assert not np.array_equal(jax.random.key_data(a), jax.random.key_data(b))
    assert KeyStream(None)() is None


# --------------------------------------------------------------------------- shapes and masks
def test_block_shapes(params):
    images, proprio, actions, is_pad = _inputs()
    mu, logvar = A.cvae_encode(params["cvae"], CFG, proprio, actions, is_pad, KeyStream(None), False)
    assert mu.shape == logvar.shape == (B, CFG.latent_dim)
    tok, pos = A.image_tokens(params, CFG, images)
    fh, fw = CFG.feature_hw
    assert (fh, fw) == (8, 8)
    assert tok.shape == pos.shape == (B, CFG.num_cameras * fh * fw, CFG.hidden_dim)
    out = _apply(params, CFG, images, proprio, actions, is_pad)
    assert out.actions.shape == (B, CFG.chunk_size, CFG.action_dim)
    assert out.mu.shape == (B, CFG.latent_dim)
    assert all(np.all(np.isfinite(x)) for x in out)
    inf = _apply(params, CFG, images, proprio)
    assert inf.actions.shape == (B, CFG.chunk_size, CFG.action_dim)
    np.testing.assert_array_equal(inf.mu, 0.0)


def test_cvae_ignores_padded_actions(params):
    images, proprio, actions, is_pad = _inputs()
    enc = lambda a: A.cvae_encode(params["cvae"], CFG, proprio, a, is_pad, KeyStream(None), False)
    mu, lv = enc(actions)
    changed = jnp.where(is_pad[..., None], 50.0, actions)
    mu2, lv2 = enc(changed)
    np.testing.assert_allclose(mu2, mu, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(lv2, lv, rtol=1e-5, atol=1e-5)
    mu3, _ = enc(actions.at[2, 0].add(1.0))  # row 2 has 2 valid entries
    assert not np.allclose(mu3[2], mu[2], atol=1e-4)
    np.testing.assert_allclose(mu3[:2], mu[:2], rtol=1e-5, atol=1e-6)


def test_kl_is_zero_when_posterior_equals_prior(params):
    assert float(A.kl_divergence(jnp.zeros((4, 8)), jnp.zeros((4, 8)))) == 0.0
    rng = np.random.default_rng(0)
    mu, lv = rng.normal(size=(4, 8)), rng.normal(size=(4, 8))
    ref = np.mean(np.sum(0.5 * (np.exp(lv) + mu**2 - 1 - lv), axis=1))
    assert float(A.kl_divergence(jnp.asarray(mu), jnp.asarray(lv))) == pytest.approx(ref, rel=1e-5)
    # In the model: a latent projection of zeros gives mu = logvar = 0, so KL = 0 exactly.
    images, proprio, actions, is_pad = _inputs()
    out = _apply(_zero_latent(params), CFG, images, proprio, actions, is_pad)
    np.testing.assert_array_equal(out.mu, 0.0)
    np.testing.assert_array_equal(out.logvar, 0.0)
    assert float(A.kl_divergence(out.mu, out.logvar)) == 0.0
    out = _apply(params, CFG, images, proprio, actions, is_pad)
    assert float(A.kl_divergence(out.mu, out.logvar)) > 0.0


def _zero_latent(params):
    p = dict(params)
    p["cvae"] = dict(params["cvae"])
    p["cvae"]["latent_proj"] = jax.tree_util.tree_map(jnp.zeros_like, params["cvae"]["latent_proj"])
    return p


def test_inference_uses_prior_mean(params):
    images, proprio, actions, is_pad = _inputs()
    p = _zero_latent(params)
    with_post = _apply(p, CFG, images, proprio, actions, is_pad).actions  # mu = 0 here
    prior = _apply(p, CFG, images, proprio).actions
    np.testing.assert_allclose(prior, with_post, rtol=1e-5, atol=1e-5)
    other = _apply(params, CFG, images, proprio, actions, is_pad).actions  # mu != 0
    assert not np.allclose(other, prior, atol=1e-4)


def test_masked_l1_normalises_by_valid_count():
    pred = jnp.zeros((2, 3, 2))
    tgt = jnp.array([[[1.0, 1.0], [2.0, 2.0], [9.0, 9.0]], [[3.0, 3.0], [9.0, 9.0], [9.0, 9.0]]])
    pad = jnp.array([[False, False, True], [False, True, True]])
    # valid entries: 1,1,2,2,3,3 -> mean 2
    assert float(A.masked_l1(pred, tgt, pad)) == pytest.approx(2.0)


def test_output_comes_from_last_decoder_layer(params):
    images, proprio, _, _ = _inputs()
    base = _apply(params, CFG, images, proprio).actions
    last = str(CFG.dec_layers - 1)
    p = dict(params)
    p["decoder"] = dict(params["decoder"])
    p["decoder"][last] = jax.tree_util.tree_map(lambda x: x * 1.5, params["decoder"][last])
    # ACT's hs[0] would make this change invisible.
    assert not np.allclose(_apply(p, CFG, images, proprio).actions, base, atol=1e-4)


def test_dropout_train_vs_eval():
    cfg = A.tiny_config(dropout=0.3)
    lp = pooled_init(lambda r: A._encoder_layer_init(r, cfg.hidden_dim, cfg.ff_dim), jax.random.PRNGKey(0))
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 5, cfg.hidden_dim))
    pos = jnp.zeros_like(x)

    @jax.jit
    def f(key, t_key):
        train = A.encoder_layer(lp, x, pos, None, cfg, KeyStream(key), True)
        return train, A.encoder_layer(lp, x, pos, None, cfg, KeyStream(t_key), False)

    t1, e1 = f(jax.random.PRNGKey(0), jax.random.PRNGKey(5))
    t2, e2 = f(jax.random.PRNGKey(1), jax.random.PRNGKey(6))
    np.testing.assert_array_equal(e1, e2)  # eval ignores the key
    assert not np.allclose(t1, t2, atol=1e-4)
    np.testing.assert_array_equal(t1, f(jax.random.PRNGKey(0), jax.random.PRNGKey(7))[0])
    assert not np.allclose(t1, e1, atol=1e-4)
    from obact_jax.imitation.layers import dropout
    y = dropout(jax.random.PRNGKey(0), jnp.ones((10000,)), 0.25, True)
    vals = np.unique(np.asarray(y))
    np.testing.assert_allclose(vals, [0.0, 1.0 / 0.75], rtol=1e-6)
    assert abs(float(jnp.mean(y == 0)) - 0.25) < 0.02
    assert dropout(None, y, 0.25, False) is y
    with pytest.raises(ValueError, match="key"):
        dropout(None, y, 0.25, True)


def test_robot_frame_switch_adds_camera_pose_token():
    cfg = A.tiny_config(action_frame="robot")
    p = A.act_init(jax.random.PRNGKey(0), cfg)
    assert p["camera_pose_proj"]["w"].shape == (A.CAMERA_POSE_DIM, cfg.hidden_dim)
    assert p["additional_pos_embed"].shape == (3, cfg.hidden_dim)
    images, proprio, _, _ = _inputs(cfg)
    cam = jnp.ones((B, A.CAMERA_POSE_DIM))
    o1 = _apply(p, cfg, images, proprio, camera_pose=cam).actions
    o2 = _apply(p, cfg, images, proprio, camera_pose=2 * cam).actions
    assert not np.allclose(o1, o2, atol=1e-5)
    with pytest.raises(ValueError, match="camera_pose"):
        _apply(p, cfg, images, proprio)


def test_pre_norm_variant_and_config_validation():
    cfg = A.tiny_config(pre_norm=True)
    p = A.act_init(jax.random.PRNGKey(0), cfg)
    assert "encoder_norm" in p and "encoder_norm" in p["cvae"]
    images, proprio, actions, is_pad = _inputs(cfg)
    out = _apply(p, cfg, images, proprio, actions, is_pad)
    assert np.all(np.isfinite(out.actions))
    with pytest.raises(ValueError, match="num_heads"):
        A.ACTConfig(hidden_dim=30, num_heads=4)
    with pytest.raises(ValueError, match="action_frame"):
        A.ACTConfig(action_frame="world")
    with pytest.raises(ValueError, match="backbone"):
        A.ACTConfig(backbone="vit")
    assert A.ACTConfig.from_dict(CFG.to_dict()) == CFG


def test_param_count_default_config():
    cfg = A.ACTConfig()
    n = A.param_count(cfg)
    assert 75e6 < n < 90e6, n  # ACT reports ~80M
    d, f = cfg.hidden_dim, cfg.ff_dim
    dec_layer = 2 * (4 * d * d + 4 * d) + d * f + f + f * d + d + 3 * 2 * d
    assert n - A.param_count(dataclasses.replace(cfg, dec_layers=6)) == dec_layer
    resnet = sum(int(np.prod(s)) for s in bb.resnet18_torch_shapes().values())
    assert resnet == 11_176_512 + 9600  # torchvision resnet18 minus fc (11,689,512 - 513,000), + BN running stats


# --------------------------------------------------------------------------- backbone
def _conv_ref(x, w, stride, pad):
    """x (C, H, W), w (O, C, kh, kw) torch layout, float64 loops over the kernel."""
    c, h, wd = x.shape
    o, _, kh, kw = w.shape
    xp = np.pad(x, ((0, 0), (pad, pad), (pad, pad)))
    ho, wo = (h + 2 * pad - kh) // stride + 1, (wd + 2 * pad - kw) // stride + 1
    out = np.zeros((o, ho, wo))
    for i in range(kh):
        for j in range(kw):
            patch = xp[:, i:i + stride * ho:stride, j:j + stride * wo:stride]
            out += np.einsum("oc,chw->ohw", w[:, :, i, j], patch)
    return out


def _bn_ref(x, sd, name):
    s = sd[f"{name}.weight"] / np.sqrt(sd[f"{name}.running_var"] + 1e-5)
    return x * s[:, None, None] + (sd[f"{name}.bias"] - sd[f"{name}.running_mean"] * s)[:, None, None]


def _resnet_ref(sd, img):
    x = (img - np.array(bb.IMAGENET_MEAN)) / np.array(bb.IMAGENET_STD)
    x = x.transpose(2, 0, 1)
    x = np.maximum(_bn_ref(_conv_ref(x, sd["conv1.weight"], 2, 3), sd, "bn1"), 0)
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    ho, wo = (x.shape[1] - 1) // 2 + 1, (x.shape[2] - 1) // 2 + 1
    x = np.max([xp[:, i:i + 2 * ho:2, j:j + 2 * wo:2] for i in range(3) for j in range(3)], axis=0)
    for li, (_, stride) in enumerate(bb.RESNET18_STAGES, start=1):
        for bi in range(2):
            pre = f"layer{li}.{bi}"
            s = stride if bi == 0 else 1
            out = np.maximum(_bn_ref(_conv_ref(x, sd[f"{pre}.conv1.weight"], s, 1), sd, f"{pre}.bn1"), 0)
            out = _bn_ref(_conv_ref(out, sd[f"{pre}.conv2.weight"], 1, 1), sd, f"{pre}.bn2")
            if f"{pre}.downsample.0.weight" in sd:
                x = _bn_ref(_conv_ref(x, sd[f"{pre}.downsample.0.weight"], s, 0), sd, f"{pre}.downsample.1")
            x = np.maximum(out + x, 0)
    return x.transpose(1, 2, 0)


@pytest.fixture(scope="module")
def torch_like_npz(tmp_path_factory):
    rng = np.random.default_rng(0)
    sd = {}
    shapes = bb.resnet18_torch_shapes()
    for k, shp in shapes.items():
        is_bn = k.rsplit(".", 1)[0] + ".running_var" in shapes
        if k.endswith("running_var"):
            sd[k] = rng.uniform(0.5, 1.5, shp)
        elif k.endswith("running_mean") or k.endswith("bias"):
            sd[k] = rng.normal(0, 0.1, shp)
        elif is_bn and k.endswith("weight"):
            sd[k] = rng.uniform(0.5, 1.0, shp)
        else:
            sd[k] = rng.normal(0, math.sqrt(2.0 / np.prod(shp[1:])), shp)
    sd = {k: v.astype(np.float32) for k, v in sd.items()}
    extra = {"fc.weight": np.zeros((1000, 512), np.float32), "fc.bias": np.zeros(1000, np.float32),
             "bn1.num_batches_tracked": np.array(0)}
    path = tmp_path_factory.mktemp("rn") / "resnet18.npz"
    np.savez(path, **sd, **extra)
    return path, sd


def test_resnet18_loader_and_forward_match_reference(torch_like_npz):
    path, sd = torch_like_npz
    p = bb.load_resnet18_npz(path)
    np.testing.assert_array_equal(p["layer2"]["0"]["downsample"]["0"]["weight"],
                                  sd["layer2.0.downsample.0.weight"].transpose(2, 3, 1, 0))
    img = np.random.default_rng(1).uniform(0, 1, (40, 56, 3))
    out = np.asarray(jax.jit(bb.resnet18_apply)(p, jnp.asarray(img[None], jnp.float32)))[0]
    ref = _resnet_ref({k: v.astype(np.float64) for k, v in sd.items()}, img)
    assert out.shape == ref.shape == (2, 2, 512)
    np.testing.assert_allclose(out, ref, rtol=2e-3, atol=2e-3 * np.abs(ref).max())
    # frozen batch norm: no gradient reaches the statistics/affine (but the input gets one)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(1, 3, 3, 64)), jnp.float32)
    g_p, g_x = jax.grad(lambda q, x: jnp.sum(bb.frozen_batchnorm(q, x) ** 2), argnums=(0, 1))(p["bn1"], x)
    assert all(float(jnp.abs(v).max()) == 0.0 for v in g_p.values())
    assert float(jnp.abs(g_x).max()) > 0.0
    mask = bb.frozen_mask(p)
    assert mask["layer3"]["0"]["downsample"]["1"]["running_var"] and not mask["layer3"]["0"]["downsample"]["0"]["weight"]


def test_resnet18_loader_errors(torch_like_npz, tmp_path):
    path, sd = torch_like_npz
    missing = dict(sd)
    del missing["layer4.1.bn2.running_var"]
    np.savez(tmp_path / "missing.npz", **missing)
    with pytest.raises(ValueError, match="layer4.1.bn2.running_var"):
        bb.load_resnet18_npz(tmp_path / "missing.npz")
    bad = dict(sd)
    bad["conv1.weight"] = np.zeros((64, 3, 3, 3), np.float32)
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ValueError, match="conv1.weight"):
        bb.load_resnet18_npz(tmp_path / "bad.npz")
    raw = open(path, "rb").read()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="cannot read"):
        bb.load_resnet18_npz(tmp_path / "trunc.npz")
