"""ACT (Action Chunking with Transformers, Zhao et al. 2023) in pure JAX.

The model is a conditional VAE:

* **CVAE encoder** (training only): a transformer encoder over
  ``[CLS, proprio, a_1 .. a_K]`` with a fixed 1D sine position table and a key
  padding mask on the padded chunk entries; the CLS output gives ``(mu, logvar)``
  of a ``latent_dim`` Gaussian; ``z = mu + exp(logvar / 2) * eps``.  At inference
  (no actions given) ``z = 0``, the prior mean.  KL is taken against N(0, I).
* **Observation encoder**: backbone feature maps of each camera, a 1x1 projection
  to ``hidden_dim`` and DETR's 2D sine position embedding; the tokens
  ``[latent, proprio, (camera pose), image tokens ...]`` go through a transformer
  encoder; the extra (non-image) tokens get learned position embeddings.
* **Decoder** over ``chunk_size`` learned queries (target starts at zero, the
  queries are its position embedding, as DETR), cross-attending to the encoder
  memory; a linear action head.

Layers are **post-norm** (``normalize_before=False``, ACT's default), ReLU
feed-forward, dropout on attention weights and residual branches; ``pre_norm=True``
gives the pre-norm variant (then the encoder has a final LayerNorm, as DETR).

Deliberate difference from ACT: ACT's decoder returns every layer's output and
``DETRVAE`` keeps ``hs[0]``, the *first* layer, so six of seven decoder layers never
reach the loss.  Here the **last** layer's (final-normed) output feeds the head.
Also, the L1 term is averaged over the *valid* chunk entries only (ACT divides by
all entries, padded ones included), and ACT's unused ``is_pad`` head is omitted.

All arrays are float32.  Images enter as ``(B, n_cam, H, W, 3)`` floats in [0, 1]
(uint8 is converted); one backbone is shared by all cameras (ACT uses
``backbones[0]``) and their tokens are concatenated.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._validate import check_finite, check_shape
from obact_jax.imitation import backbone as bb
from obact_jax.imitation.layers import (
    KeyStream,
    attention,
    attention_init,
    dense,
    dense_init,
    dropout,
    layernorm,
    layernorm_init,
    pooled_init,
    sine_position_embedding_2d,
    sinusoid_table,
)

Array = jax.Array

CAMERA_POSE_DIM = 9  # translation (3) + 6D rotation (6): see frames.py


@dataclasses.dataclass(frozen=True)
class ACTConfig:
    """Static configuration (hashable: pass as a static argument).

    Defaults are ACT's (``imitate_episodes.py`` / ``detr/main.py``): hidden 512,
    feed-forward 3200, 8 heads, 4 encoder and 7 decoder layers, 4 CVAE encoder
    layers, latent 32, dropout 0.1, chunk 100, KL weight 10, ResNet-18.

    action_frame: "camera" (the paper, eq. 6: proprio and actions are expressed in
        the observer camera frame) or "robot" (Table II ablation: actor-base-frame
        proprio/actions with the camera pose ``T_A_C`` as an extra input token of
        ``CAMERA_POSE_DIM`` numbers).
    """

    state_dim: int = 10
    action_dim: int = 10
    chunk_size: int = 100
    hidden_dim: int = 512
    ff_dim: int = 3200
    num_heads: int = 8
    enc_layers: int = 4
    dec_layers: int = 7
    cvae_enc_layers: int = 4
    latent_dim: int = 32
    dropout: float = 0.1
    kl_weight: float = 10.0
    pre_norm: bool = False
    use_cvae: bool = True
    backbone: str = "resnet18"
    small_channels: tuple[int, ...] = (32, 64, 128)
    num_cameras: int = 1
    image_height: int = 480
    image_width: int = 640
    action_frame: str = "camera"

    def __post_init__(self):
        for name in ("state_dim", "action_dim", "chunk_size", "hidden_dim", "ff_dim", "num_heads",
                     "enc_layers", "dec_layers", "latent_dim", "num_cameras", "image_height", "image_width"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ACTConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.hidden_dim % self.num_heads or self.hidden_dim % 2:
            raise ValueError(f"ACTConfig.hidden_dim ({self.hidden_dim}) must be even and divisible by num_heads ({self.num_heads})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ACTConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.backbone not in ("resnet18", "small_cnn"):
            raise ValueError(f"ACTConfig.backbone must be 'resnet18' or 'small_cnn', got {self.backbone!r}")
        if self.action_frame not in ("camera", "robot"):
            raise ValueError(f"ACTConfig.action_frame must be 'camera' or 'robot', got {self.action_frame!r}")
        if self.use_cvae and self.cvae_enc_layers < 1:
            raise ValueError("ACTConfig.cvae_enc_layers must be >= 1 when use_cvae")
        object.__setattr__(self, "small_channels", tuple(int(c) for c in self.small_channels))

    @property
    def camera_pose_input(self) -> bool:
        return self.action_frame == "robot"

    @property
    def num_extra_tokens(self) -> int:
        """Non-image encoder tokens: latent, proprio (, camera pose)."""
        return 3 if self.camera_pose_input else 2

    @property
    def feature_hw(self) -> tuple[int, int]:
        s = bb.backbone_stride(self.backbone, self.small_channels)
        return -(-self.image_height // s), -(-self.image_width // s)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["small_channels"] = list(self.small_channels)
        return d

    @staticmethod
    def from_dict(d: dict) -> "ACTConfig":
        known = {f.name for f in dataclasses.fields(ACTConfig)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"ACTConfig.from_dict: unknown field(s) {sorted(unknown)}")
        return ACTConfig(**d)


def tiny_config(**overrides) -> ACTConfig:
    """A CPU-sized config for tests and quick runs (small CNN, 64x64 images)."""
    base = dict(hidden_dim=32, ff_dim=64, num_heads=2, enc_layers=1, dec_layers=2, cvae_enc_layers=1,
                latent_dim=8, chunk_size=8, dropout=0.0, kl_weight=10.0, backbone="small_cnn",
                small_channels=(16, 32, 32), image_height=64, image_width=64, state_dim=2, action_dim=2)
    base.update(overrides)
    return ACTConfig(**base)


class ACTOutput(NamedTuple):
    actions: Array  # (B, K, action_dim) normalised action chunk
    mu: Array  # (B, latent_dim) posterior mean (zeros at inference)
    logvar: Array  # (B, latent_dim) posterior log-variance (zeros at inference)


# --------------------------------------------------------------------------- transformer blocks
def _encoder_layer_init(rng, d, ff):
    return {
        "self_attn": attention_init(rng, d),
        "ff1": dense_init(rng, d, ff, xavier=True),
        "ff2": dense_init(rng, ff, d, xavier=True),
        "norm1": layernorm_init(d),
        "norm2": layernorm_init(d),
    }


def _decoder_layer_init(rng, d, ff):
    return {
        "self_attn": attention_init(rng, d),
        "cross_attn": attention_init(rng, d),
        "ff1": dense_init(rng, d, ff, xavier=True),
        "ff2": dense_init(rng, ff, d, xavier=True),
        "norm1": layernorm_init(d),
        "norm2": layernorm_init(d),
        "norm3": layernorm_init(d),
    }


def _ff(p, x, rate, keys, train):
    h = jax.nn.relu(dense(p["ff1"], x))
    return dense(p["ff2"], dropout(keys(), h, rate, train))


def encoder_layer(p, src, pos, pad_mask, cfg: ACTConfig, keys: KeyStream, train: bool):
    """src, pos: (B, L, D); pad_mask: (B, L) bool (True = padded) or None -> (B, L, D)."""
    r, h = cfg.dropout, cfg.num_heads
    attn = lambda x: attention(p["self_attn"], x + pos, x + pos, x, h, pad_mask,
                               dropout_rate=r, key=keys(), train=train)
    if cfg.pre_norm:
        src = src + dropout(keys(), attn(layernorm(p["norm1"], src)), r, train)
        return src + dropout(keys(), _ff(p, layernorm(p["norm2"], src), r, keys, train), r, train)
    src = layernorm(p["norm1"], src + dropout(keys(), attn(src), r, train))
    return layernorm(p["norm2"], src + dropout(keys(), _ff(p, src, r, keys, train), r, train))


def decoder_layer(p, tgt, memory, pos, query_pos, cfg: ACTConfig, keys: KeyStream, train: bool):
    """tgt, query_pos: (B, K, D); memory, pos: (B, L, D) -> (B, K, D)."""
    r, h = cfg.dropout, cfg.num_heads
    self_attn = lambda x: attention(p["self_attn"], x + query_pos, x + query_pos, x, h,
                                    dropout_rate=r, key=keys(), train=train)
    cross_attn = lambda x: attention(p["cross_attn"], x + query_pos, memory + pos, memory, h,
                                     dropout_rate=r, key=keys(), train=train)
    if cfg.pre_norm:
        tgt = tgt + dropout(keys(), self_attn(layernorm(p["norm1"], tgt)), r, train)
        tgt = tgt + dropout(keys(), cross_attn(layernorm(p["norm2"], tgt)), r, train)
        return tgt + dropout(keys(), _ff(p, layernorm(p["norm3"], tgt), r, keys, train), r, train)
    tgt = layernorm(p["norm1"], tgt + dropout(keys(), self_attn(tgt), r, train))
    tgt = layernorm(p["norm2"], tgt + dropout(keys(), cross_attn(tgt), r, train))
    return layernorm(p["norm3"], tgt + dropout(keys(), _ff(p, tgt, r, keys, train), r, train))


def transformer_encoder(layers: dict, src, pos, pad_mask, cfg, keys, train, final_norm=None):
    for i in range(len(layers)):
        src = encoder_layer(layers[str(i)], src, pos, pad_mask, cfg, keys, train)
    return src if final_norm is None else layernorm(final_norm, src)


# --------------------------------------------------------------------------- init
def act_init(key: Array, cfg: ACTConfig) -> dict:
    """Random parameters from a ``jax.random`` key: a nested dict of float32 arrays.

    Jitted (``cfg`` static) and drawn from two pooled RNG calls (see
    :func:`~obact_jax.imitation.layers.pooled_init`): op-by-op initialisation of a few
    hundred leaves would compile a kernel per leaf shape on the CPU.
    """
    return _act_init_jit(key, cfg)


def _build_act(rng, cfg: ACTConfig) -> dict:
    d, ff = cfg.hidden_dim, cfg.ff_dim
    c_feat = bb.backbone_channels(cfg.backbone, cfg.small_channels)
    p = {
        "backbone": bb.backbone_init(rng, cfg.backbone, cfg.small_channels),
        "input_proj": dense_init(rng, c_feat, d),  # the 1x1 conv
        "proprio_proj": dense_init(rng, cfg.state_dim, d),
        "latent_out_proj": dense_init(rng, cfg.latent_dim, d),
        "query_embed": rng.normal((cfg.chunk_size, d)),  # nn.Embedding: N(0, 1)
        "additional_pos_embed": rng.normal((cfg.num_extra_tokens, d)),
        "encoder": {str(i): _encoder_layer_init(rng, d, ff) for i in range(cfg.enc_layers)},
        "decoder": {str(i): _decoder_layer_init(rng, d, ff) for i in range(cfg.dec_layers)},
        "decoder_norm": layernorm_init(d),
        "action_head": dense_init(rng, d, cfg.action_dim),
    }
    if cfg.pre_norm:
        p["encoder_norm"] = layernorm_init(d)
    if cfg.camera_pose_input:
        p["camera_pose_proj"] = dense_init(rng, CAMERA_POSE_DIM, d)
    if cfg.use_cvae:
        p["cvae"] = {
            "cls_embed": rng.normal((1, d)),
            "action_proj": dense_init(rng, cfg.action_dim, d),
            "proprio_proj": dense_init(rng, cfg.state_dim, d),
            "encoder": {str(i): _encoder_layer_init(rng, d, ff) for i in range(cfg.cvae_enc_layers)},
            "latent_proj": dense_init(rng, d, 2 * cfg.latent_dim),
        }
        if cfg.pre_norm:
            p["cvae"]["encoder_norm"] = layernorm_init(d)
    return p


_act_init_jit = jax.jit(lambda key, cfg: pooled_init(lambda rng: _build_act(rng, cfg), key), static_argnums=1)


def param_count(cfg: ACTConfig) -> int:
    """Number of scalars in ``act_init(key, cfg)``, computed abstractly (no allocation)."""
    shapes = jax.eval_shape(lambda k: act_init(k, cfg), jax.random.PRNGKey(0))
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(shapes)))


def backbone_labels(params: dict) -> dict:
    """Optimiser labels with the params' structure: 'frozen' (batch-norm), 'backbone', 'head'."""
    frozen = bb.frozen_mask(params["backbone"])
    labels = {k: jax.tree_util.tree_map(lambda _: "head", v) for k, v in params.items() if k != "backbone"}
    labels["backbone"] = jax.tree_util.tree_map(lambda f: "frozen" if f else "backbone", frozen)
    return labels


# --------------------------------------------------------------------------- forward
def cvae_encode(p: dict, cfg: ACTConfig, proprio: Array, actions: Array, is_pad: Array,
                keys: KeyStream, train: bool) -> tuple[Array, Array]:
    """proprio (B, S), actions (B, K, A), is_pad (B, K) bool -> mu, logvar (B, latent)."""
    b = proprio.shape[0]
    cls = jnp.broadcast_to(p["cls_embed"][None], (b, 1, cfg.hidden_dim))
    tokens = jnp.concatenate([cls, dense(p["proprio_proj"], proprio)[:, None], dense(p["action_proj"], actions)], 1)
    pos = sinusoid_table(tokens.shape[1], cfg.hidden_dim)[None]
    mask = jnp.concatenate([jnp.zeros((b, 2), bool), is_pad], axis=1)
    out = transformer_encoder(p["encoder"], tokens, pos, mask, cfg, keys, train, p.get("encoder_norm"))
    stats = dense(p["latent_proj"], out[:, 0])
    return stats[:, : cfg.latent_dim], stats[:, cfg.latent_dim:]


def image_tokens(p: dict, cfg: ACTConfig, images: Array) -> tuple[Array, Array]:
    """images (B, n_cam, H, W, 3) in [0, 1] -> tokens, pos (B, n_cam * h * w, D)."""
    b, n, hgt, wid, _ = images.shape
    feats = bb.backbone_apply(p["backbone"], images.reshape(b * n, hgt, wid, 3), cfg.backbone)
    _, fh, fw, c = feats.shape
    tok = dense(p["input_proj"], feats).reshape(b, n * fh * fw, cfg.hidden_dim)
    pos = sine_position_embedding_2d(fh, fw, cfg.hidden_dim).reshape(1, fh * fw, cfg.hidden_dim)
    pos = jnp.broadcast_to(jnp.tile(pos, (1, n, 1)), tok.shape)  # same grid embedding for every camera, as ACT
    return tok, pos


def act_apply(
    params: dict,
    cfg: ACTConfig,
    images: Array,
    proprio: Array,
    actions: Array | None = None,
    is_pad: Array | None = None,
    camera_pose: Array | None = None,
    *,
    key: Array | None = None,
    train: bool = False,
) -> ACTOutput:
    """Forward pass (jit-friendly; ``cfg`` and ``train`` static).

    images: (B, n_cam, H, W, 3) float in [0, 1]; proprio: (B, state_dim) normalised;
    actions: (B, K, action_dim) normalised target chunk, or None at inference (z = 0);
    is_pad: (B, K) bool, True on padded entries (default: none padded);
    camera_pose: (B, CAMERA_POSE_DIM), required iff ``cfg.action_frame == 'robot'``;
    key: PRNG key for dropout and the reparameterisation (needed when ``train``).
    With actions and ``train=False`` the posterior mean is used (deterministic validation).
    """
    if images.dtype == jnp.uint8:
        images = images.astype(jnp.float32) / 255.0
    b = proprio.shape[0]
    keys = KeyStream(key if train else None)
    z_key = keys()
    if cfg.use_cvae and actions is not None:
        if is_pad is None:
            is_pad = jnp.zeros(actions.shape[:2], bool)
        mu, logvar = cvae_encode(params["cvae"], cfg, proprio, actions, is_pad, keys, train)
        if train:
            z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(z_key, mu.shape, mu.dtype)
        else:
            z = mu
    else:
        mu = logvar = z = jnp.zeros((b, cfg.latent_dim), jnp.float32)

    extra = [dense(params["latent_out_proj"], z), dense(params["proprio_proj"], proprio)]
    if cfg.camera_pose_input:
        if camera_pose is None:
            raise ValueError("act_apply: camera_pose is required when action_frame == 'robot'")
        extra.append(dense(params["camera_pose_proj"], camera_pose))
    extra = jnp.stack(extra, axis=1)  # (B, n_extra, D)
    tok, pos = image_tokens(params, cfg, images)
    src = jnp.concatenate([extra, tok], axis=1)
    pos = jnp.concatenate([jnp.broadcast_to(params["additional_pos_embed"][None], extra.shape), pos], axis=1)
    memory = transformer_encoder(params["encoder"], src, pos, None, cfg, keys, train, params.get("encoder_norm"))

    query_pos = jnp.broadcast_to(params["query_embed"][None], (b, cfg.chunk_size, cfg.hidden_dim))
    tgt = jnp.zeros_like(query_pos)
    for i in range(cfg.dec_layers):
        tgt = decoder_layer(params["decoder"][str(i)], tgt, memory, pos, query_pos, cfg, keys, train)
    hs = layernorm(params["decoder_norm"], tgt)  # the LAST layer's output (ACT keeps the first)
    return ACTOutput(dense(params["action_head"], hs), mu, logvar)


# --------------------------------------------------------------------------- loss
def kl_divergence(mu: Array, logvar: Array) -> Array:
    """KL(N(mu, exp(logvar)) || N(0, I)), summed over latent dims, averaged over batch. (B, L) -> ()."""
    kl = -0.5 * (1.0 + logvar - jnp.square(mu) - jnp.exp(logvar))
    return jnp.mean(jnp.sum(kl, axis=-1))


def masked_l1(pred: Array, target: Array, is_pad: Array) -> Array:
    """Mean |pred - target| over non-padded entries. pred, target (B, K, A); is_pad (B, K) -> ()."""
    valid = (~is_pad).astype(pred.dtype)[..., None]
    total = jnp.sum(jnp.abs(pred - target) * valid)
    count = jnp.sum(valid) * pred.shape[-1]
    return total / jnp.maximum(count, 1.0)


def act_loss(params: dict, cfg: ACTConfig, batch: dict, key: Array | None, train: bool):
    """batch: {'images' (B, n_cam, H, W, 3), 'proprio' (B, S), 'actions' (B, K, A), 'is_pad' (B, K)
    [, 'camera_pose' (B, 9)]} -> (loss (), metrics {'l1', 'kl', 'loss'})."""
    out = act_apply(params, cfg, batch["images"], batch["proprio"], batch["actions"], batch["is_pad"],
                    batch.get("camera_pose"), key=key, train=train)
    l1 = masked_l1(out.actions, batch["actions"], batch["is_pad"])
    kl = kl_divergence(out.mu, out.logvar) if cfg.use_cvae else jnp.zeros((), jnp.float32)
    loss = l1 + cfg.kl_weight * kl
    return loss, {"loss": loss, "l1": l1, "kl": kl}


# --------------------------------------------------------------------------- inference
def check_observation(cfg: ACTConfig, images, proprio, camera_pose=None) -> None:
    """Validate a batched observation at the public boundary (raises ValueError)."""
    check_shape("images", images, (None, cfg.num_cameras, cfg.image_height, cfg.image_width, 3))
    check_shape("proprio", proprio, (np.shape(images)[0], cfg.state_dim))
    check_finite("images", images)
    check_finite("proprio", proprio)
    if cfg.camera_pose_input:
        if camera_pose is None:
            raise ValueError("camera_pose is required when action_frame == 'robot'")
        check_shape("camera_pose", camera_pose, (np.shape(images)[0], CAMERA_POSE_DIM))
        check_finite("camera_pose", camera_pose)


def _policy_chunk(params, cfg, stats, images, proprio, camera_pose):
    p = (proprio - stats.proprio_mean) / stats.proprio_std
    out = act_apply(params, cfg, images, p, camera_pose=camera_pose, train=False)
    return out.actions * stats.action_std + stats.action_mean


_policy_chunk_jit = jax.jit(_policy_chunk, static_argnums=1)


def policy_step(params: dict, cfg: ACTConfig, stats, images, proprio, camera_pose=None) -> Array:
    """Predict an action chunk in physical units (jitted; z = 0, no dropout).

    images: (B, n_cam, H, W, 3) uint8 or float in [0, 1]; proprio: (B, state_dim) raw;
    stats: a NormStats (``proprio_mean/std`` (S,), ``action_mean/std`` (A,));
    camera_pose: (B, 9) when ``cfg.action_frame == 'robot'``.  Returns (B, K, action_dim).
    """
    check_observation(cfg, images, proprio, camera_pose)
    return _policy_chunk_jit(params, cfg, stats, jnp.asarray(images), jnp.asarray(proprio, jnp.float32),
                             None if camera_pose is None else jnp.asarray(camera_pose, jnp.float32))


class EnsembleState(NamedTuple):
    """Fixed-size temporal-ensembling buffer.

    After the call for step t, ``preds[a, j]`` is the prediction for step ``t + j`` made
    at step ``t - a`` (age 0 = the newest chunk) and ``valid`` marks the entries that
    exist; so ``preds[valid[:, 0], 0]`` are the predictions that were averaged for t.
    K rows suffice: a chunk older than K steps has no prediction left for the present.
    """

    preds: Array  # (K, K, A) float32
    valid: Array  # (K, K) bool


def ensemble_init(chunk_size: int, action_dim: int) -> EnsembleState:
    return EnsembleState(jnp.zeros((chunk_size, chunk_size, action_dim), jnp.float32),
                         jnp.zeros((chunk_size, chunk_size), bool))


def temporal_ensemble(state: EnsembleState, chunk: Array, k: float = 0.01) -> tuple[Array, EnsembleState]:
    """Push a new chunk (K, A) predicted at the current step; return the action for this step.

    As ACT's ``temporal_agg``: every stored prediction for the current step is averaged
    with weights ``exp(-k * i)``, ``i = 0`` for the OLDEST prediction (normalised).
    Then the buffer advances one step.  Pure; jit/vmap-friendly.  Returns ((A,), state).
    """
    kk = state.preds.shape[0]
    # Age every stored chunk by one step and drop its element for the previous step.
    preds = jnp.concatenate([state.preds[:, 1:], jnp.zeros_like(state.preds[:, :1])], axis=1)
    valid = jnp.concatenate([state.valid[:, 1:], jnp.zeros_like(state.valid[:, :1])], axis=1)
    preds = jnp.concatenate([chunk[None].astype(preds.dtype), preds[:-1]], axis=0)
    valid = jnp.concatenate([jnp.ones((1, kk), bool), valid[:-1]], axis=0)
    cur_valid = valid[:, 0]  # (K,) by age
    n = jnp.sum(cur_valid)
    age = jnp.arange(kk)
    order = (n - 1) - age  # oldest valid (largest age) -> 0
    w = jnp.where(cur_valid, jnp.exp(-k * order.astype(jnp.float32)), 0.0)
    action = jnp.sum(w[:, None] * preds[:, 0], axis=0) / jnp.sum(w)
    # The buffer returned is already positioned for the next call's shift.
    return action, EnsembleState(preds, valid)


class ChunkState(NamedTuple):
    chunk: Array  # (K, A) the chunk being executed
    index: Array  # () int32 steps executed from it


def chunk_init(chunk_size: int, action_dim: int) -> ChunkState:
    return ChunkState(jnp.zeros((chunk_size, action_dim), jnp.float32), jnp.asarray(chunk_size, jnp.int32))


def chunk_needs_query(state: ChunkState, horizon: int) -> Array:
    """True when the policy must be queried this step (the current chunk ran ``horizon`` steps)."""
    return state.index >= horizon


def chunk_execute(state: ChunkState, new_chunk: Array, horizon: int) -> tuple[Array, ChunkState]:
    """Plain chunking: execute ``horizon`` (<= K) actions of a chunk, then switch to ``new_chunk``.

    ``new_chunk`` (K, A) is used only when :func:`chunk_needs_query` is True (pass
    anything otherwise, e.g. the current chunk).  Returns ((A,), state).
    """
    switch = chunk_needs_query(state, horizon)
    chunk = jnp.where(switch, new_chunk.astype(state.chunk.dtype), state.chunk)
    idx = jnp.where(switch, 0, state.index)
    return chunk[idx], ChunkState(chunk, idx + 1)
