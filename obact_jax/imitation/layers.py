"""Network layers as pure functions over parameter pytrees (plain nested dicts).

Each layer has an ``*_init(rng, ...) -> params`` and an apply function taking
``params`` first.  ``rng`` is a :class:`ParamRNG`: :func:`pooled_init` runs a builder
twice, once to count the random numbers it needs and once to fill them from *one*
uniform and *one* normal draw of a ``jax.random`` key, so a model of hundreds of
leaves costs two RNG calls instead of hundreds (each a separate XLA kernel to compile
on the CPU).  Initialisations follow PyTorch's defaults (what ACT/DETR train
from): Linear weight and bias ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)); LayerNorm
(1, 0); attention in-projection Xavier-uniform with zero bias, as
``torch.nn.MultiheadAttention``; DETR re-initialises every transformer matrix with
Xavier-uniform, which :func:`attention_init` and the transformer blocks do too.

Weights are stored as ``(in, out)`` (x @ w), not PyTorch's ``(out, in)``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

Array = jax.Array


# --------------------------------------------------------------------------- init randomness
class ParamRNG:
    """Source of initialisation randomness; see :func:`pooled_init`.

    In counting mode (``key=None``) the draw methods return None and only tally sizes.
    """

    def __init__(self, key: Array | None = None, n_uniform: int = 0, n_normal: int = 0):
        self.counting = key is None
        self.n_uniform = self.n_normal = 0
        if not self.counting:
            ku, kn = jax.random.split(key)
            self._u = jax.random.uniform(ku, (max(n_uniform, 1),), jnp.float32, -1.0, 1.0)
            self._n = jax.random.normal(kn, (max(n_normal, 1),), jnp.float32)

    def uniform(self, shape: tuple[int, ...], limit: float) -> Array | None:
        """U(-limit, limit) of ``shape`` float32."""
        size = int(math.prod(shape))
        start, self.n_uniform = self.n_uniform, self.n_uniform + size
        if self.counting:
            return None
        return limit * self._u[start:start + size].reshape(shape)

    def normal(self, shape: tuple[int, ...], std: float = 1.0) -> Array | None:
        """N(0, std^2) of ``shape`` float32."""
        size = int(math.prod(shape))
        start, self.n_normal = self.n_normal, self.n_normal + size
        if self.counting:
            return None
        return std * self._n[start:start + size].reshape(shape)


def pooled_init(build, key: Array):
    """``build(rng: ParamRNG) -> params``, filled from one uniform and one normal draw of ``key``."""
    counter = ParamRNG(None)
    build(counter)
    return build(ParamRNG(key, counter.n_uniform, counter.n_normal))


# --------------------------------------------------------------------------- dense
def dense_init(rng: ParamRNG, d_in: int, d_out: int, xavier: bool = False) -> dict:
    """{'w': (d_in, d_out), 'b': (d_out,)} float32."""
    if xavier:
        return {"w": rng.uniform((d_in, d_out), math.sqrt(6.0 / (d_in + d_out))),
                "b": jnp.zeros((d_out,), jnp.float32)}
    lim = 1.0 / math.sqrt(d_in)
    return {"w": rng.uniform((d_in, d_out), lim), "b": rng.uniform((d_out,), lim)}


def dense(p: dict, x: Array) -> Array:
    """x: (..., d_in) -> (..., d_out)."""
    return x @ p["w"] + p["b"]


# --------------------------------------------------------------------------- layernorm
def layernorm_init(d: int) -> dict:
    return {"scale": jnp.ones((d,), jnp.float32), "bias": jnp.zeros((d,), jnp.float32)}


def layernorm(p: dict, x: Array, eps: float = 1e-5) -> Array:
    """x: (..., d) normalised over the last axis (PyTorch's eps 1e-5)."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]


# --------------------------------------------------------------------------- dropout
def dropout(key: Array | None, x: Array, rate: float, train: bool) -> Array:
    """Inverted dropout. Identity when ``train`` is False or rate == 0 (key may be None)."""
    if not train or rate <= 0.0:
        return x
    if key is None:
        raise ValueError("dropout: key must be given when train=True and rate > 0")
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros_like(x))


class KeyStream:
    """Hands out fresh keys from one key; ``None`` in, ``None`` out (eval mode).

    Used at trace time only (a Python object, never inside a pytree), so each
    dropout site gets a distinct key without threading split calls by hand.
    """

    def __init__(self, key: Array | None):
        self._key = key

    def __call__(self) -> Array | None:
        if self._key is None:
            return None
        self._key, sub = jax.random.split(self._key)
        return sub


# --------------------------------------------------------------------------- attention
def attention_init(rng: ParamRNG, d_model: int) -> dict:
    """Multi-head attention params: q, k, v, out projections, each (d_model, d_model)."""
    return {name: dense_init(rng, d_model, d_model, xavier=True) for name in ("q", "k", "v", "out")}


def attention(
    p: dict,
    q_in: Array,
    k_in: Array,
    v_in: Array,
    num_heads: int,
    key_padding_mask: Array | None = None,
    *,
    dropout_rate: float = 0.0,
    key: Array | None = None,
    train: bool = False,
) -> Array:
    """Scaled dot-product multi-head attention.

    q_in: (B, Lq, D); k_in, v_in: (B, Lk, D); key_padding_mask: (B, Lk) bool, True =
    padded (ignored), as PyTorch's ``key_padding_mask``.  Dropout acts on the
    attention weights (as ``nn.MultiheadAttention``).  Returns (B, Lq, D).
    A query whose keys are all padded gets zero attention output, not NaN.
    """
    b, lq, d = q_in.shape
    lk = k_in.shape[1]
    if d % num_heads:
        raise ValueError(f"attention: d_model {d} not divisible by num_heads {num_heads}")
    hd = d // num_heads
    q = dense(p["q"], q_in).reshape(b, lq, num_heads, hd)
    k = dense(p["k"], k_in).reshape(b, lk, num_heads, hd)
    v = dense(p["v"], v_in).reshape(b, lk, num_heads, hd)
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(hd)
    if key_padding_mask is not None:
        keep = ~key_padding_mask[:, None, None, :]
        logits = jnp.where(keep, logits, jnp.finfo(logits.dtype).min)
    weights = jax.nn.softmax(logits, axis=-1)
    if key_padding_mask is not None:
        weights = jnp.where(keep, weights, 0.0)  # all-padded rows -> zeros, not uniform
    weights = dropout(key, weights, dropout_rate, train)
    out = jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(b, lq, d)
    return dense(p["out"], out)


def attention_reference(p, q_in, k_in, v_in, num_heads, key_padding_mask=None):
    """Slow loop-over-heads-and-batch reference of :func:`attention` (no dropout), for tests."""
    b, lq, d = q_in.shape
    hd = d // num_heads
    q = dense(p["q"], q_in)
    k = dense(p["k"], k_in)
    v = dense(p["v"], v_in)
    rows = []
    for bi in range(b):
        heads = []
        for h in range(num_heads):
            sl = slice(h * hd, (h + 1) * hd)
            s = q[bi, :, sl] @ k[bi, :, sl].T / math.sqrt(hd)
            if key_padding_mask is not None:
                s = jnp.where(key_padding_mask[bi][None, :], -jnp.inf, s)
            w = jnp.exp(s - jnp.max(s, axis=-1, keepdims=True))
            w = w / jnp.sum(w, axis=-1, keepdims=True)
            heads.append(w @ v[bi, :, sl])
        rows.append(jnp.concatenate(heads, axis=-1))
    return dense(p["out"], jnp.stack(rows))


# --------------------------------------------------------------------------- position tables
def sinusoid_table(n_position: int, d: int) -> Array:
    """Fixed 1D sine table (n_position, d): even dims sin, odd dims cos (ACT's CVAE encoder)."""
    pos = jnp.arange(n_position, dtype=jnp.float32)[:, None]
    j = jnp.arange(d)
    angle = pos / jnp.power(10000.0, 2.0 * (j // 2) / d)
    return jnp.where(j % 2 == 0, jnp.sin(angle), jnp.cos(angle)).astype(jnp.float32)


def sine_position_embedding_2d(h: int, w: int, d: int, temperature: float = 10000.0, normalize: bool = True) -> Array:
    """DETR's 2D sine embedding for an (h, w) feature map -> (h, w, d) float32.

    The first d/2 channels encode the row (y), the last d/2 the column (x); inside
    each half sin/cos alternate.  ``normalize`` scales coordinates to (0, 2 pi] as
    ACT does (``PositionEmbeddingSine(normalize=True)``).
    """
    if d % 2:
        raise ValueError(f"sine_position_embedding_2d: d must be even, got {d}")
    npf = d // 2
    y = jnp.arange(1, h + 1, dtype=jnp.float32)[:, None] * jnp.ones((1, w), jnp.float32)
    x = jnp.arange(1, w + 1, dtype=jnp.float32)[None, :] * jnp.ones((h, 1), jnp.float32)
    if normalize:
        eps, scale = 1e-6, 2.0 * math.pi
        y = y / (h + eps) * scale
        x = x / (w + eps) * scale
    dim_t = temperature ** (2.0 * (jnp.arange(npf) // 2) / npf)
    py = y[..., None] / dim_t
    px = x[..., None] / dim_t
    even = (jnp.arange(npf) % 2) == 0
    py = jnp.where(even, jnp.sin(py), jnp.cos(py))
    px = jnp.where(even, jnp.sin(px), jnp.cos(px))
    return jnp.concatenate([py, px], axis=-1)
