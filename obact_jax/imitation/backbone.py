"""Image backbones for ACT: ResNet-18 with frozen batch norm, or a small CNN.

Images are NHWC float in [0, 1]; the ResNet normalises them with the ImageNet
mean/std internally (as ACT's policy does before its torchvision backbone).
Convolutions use ``lax.conv_general_dilated`` with HWIO kernels.

ResNet-18 parameters mirror torchvision's ``state_dict`` names, nested by the dots:
``conv1.weight`` -> ``params['conv1']['weight']``, ``layer2.0.downsample.1.running_var``
-> ``params['layer2']['0']['downsample']['1']['running_var']``.  Conv kernels are
stored HWIO (torchvision: OIHW).  Batch-norm entries (``weight``, ``bias``,
``running_mean``, ``running_var``) are *frozen* as in DETR/ACT's
``FrozenBatchNorm2d``: the forward pass applies them as a fixed affine map through
``stop_gradient``, and :func:`frozen_mask` marks them for a zero-update optimiser
label.  :func:`load_resnet18_npz` reads a local ``.npz`` holding a converted
torchvision state dict (``{k: v.numpy() for k, v in model.state_dict().items()}``).
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax.imitation._tree import unflatten_params
from obact_jax.imitation.layers import ParamRNG, pooled_init

Array = jax.Array

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_BN_EPS = 1e-5  # DETR's FrozenBatchNorm2d
_BN_KEYS = ("weight", "bias", "running_mean", "running_var")
RESNET18_STAGES = ((64, 1), (128, 2), (256, 2), (512, 2))  # (channels, first stride); 2 blocks each


# --------------------------------------------------------------------------- primitives
def conv2d(x: Array, w: Array, stride: int = 1, padding: int = 0) -> Array:
    """x: (B, H, W, Cin), w: (kh, kw, Cin, Cout) -> (B, H', W', Cout)."""
    return jax.lax.conv_general_dilated(
        x, w, (stride, stride), ((padding, padding), (padding, padding)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )


def frozen_batchnorm(p: dict, x: Array) -> Array:
    """Batch norm with fixed statistics: x * s + (b - mean * s), s = weight / sqrt(var + eps)."""
    p = jax.lax.stop_gradient(p)
    scale = p["weight"] * jax.lax.rsqrt(p["running_var"] + _BN_EPS)
    return x * scale + (p["bias"] - p["running_mean"] * scale)


def max_pool_3x3_s2(x: Array) -> Array:
    """3x3 max pool, stride 2, padding 1 (torchvision's stem). x: (B, H, W, C)."""
    return jax.lax.reduce_window(
        x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), ((0, 0), (1, 1), (1, 1), (0, 0))
    )


def _kaiming_conv(rng: ParamRNG, kh, kw, cin, cout):
    # torchvision's ResNet init: kaiming normal, fan_out, relu gain.
    return rng.normal((kh, kw, cin, cout), math.sqrt(2.0 / (cout * kh * kw)))


def _bn_init(c: int) -> dict:
    return {
        "weight": jnp.ones((c,), jnp.float32),
        "bias": jnp.zeros((c,), jnp.float32),
        "running_mean": jnp.zeros((c,), jnp.float32),
        "running_var": jnp.ones((c,), jnp.float32),
    }


# --------------------------------------------------------------------------- ResNet-18
def resnet18_init(rng: ParamRNG) -> dict:
    """Random ResNet-18 parameters (torchvision names, HWIO kernels), no fc layer."""
    p: dict = {"conv1": {"weight": _kaiming_conv(rng, 7, 7, 3, 64)}, "bn1": _bn_init(64)}
    cin = 64
    for li, (c, stride) in enumerate(RESNET18_STAGES, start=1):
        layer = {}
        for bi in range(2):
            s = stride if bi == 0 else 1
            blk = {
                "conv1": {"weight": _kaiming_conv(rng, 3, 3, cin, c)},
                "bn1": _bn_init(c),
                "conv2": {"weight": _kaiming_conv(rng, 3, 3, c, c)},
                "bn2": _bn_init(c),
            }
            if s != 1 or cin != c:
                blk["downsample"] = {"0": {"weight": _kaiming_conv(rng, 1, 1, cin, c)}, "1": _bn_init(c)}
            layer[str(bi)] = blk
            cin = c
        p[f"layer{li}"] = layer
    return p


def _basic_block(p: dict, x: Array, stride: int) -> Array:
    out = jax.nn.relu(frozen_batchnorm(p["bn1"], conv2d(x, p["conv1"]["weight"], stride, 1)))
    out = frozen_batchnorm(p["bn2"], conv2d(out, p["conv2"]["weight"], 1, 1))
    if "downsample" in p:
        x = frozen_batchnorm(p["downsample"]["1"], conv2d(x, p["downsample"]["0"]["weight"], stride, 0))
    return jax.nn.relu(out + x)


def resnet18_apply(p: dict, images: Array) -> Array:
    """images: (B, H, W, 3) float in [0, 1] -> layer4 features (B, ceil(H/32), ceil(W/32), 512)."""
    mean = jnp.asarray(IMAGENET_MEAN, images.dtype)
    std = jnp.asarray(IMAGENET_STD, images.dtype)
    x = (images - mean) / std
    x = jax.nn.relu(frozen_batchnorm(p["bn1"], conv2d(x, p["conv1"]["weight"], 2, 3)))
    x = max_pool_3x3_s2(x)
    for li, (_, stride) in enumerate(RESNET18_STAGES, start=1):
        for bi in range(2):
            x = _basic_block(p[f"layer{li}"][str(bi)], x, stride if bi == 0 else 1)
    return x


def resnet18_torch_shapes() -> dict[str, tuple[int, ...]]:
    """torchvision ResNet-18 state-dict keys (no fc, no num_batches_tracked) -> torch shapes (OIHW)."""
    shapes = jax.eval_shape(lambda k: pooled_init(resnet18_init, k), jax.random.PRNGKey(0))
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]:
        name = ".".join(k.key for k in path)
        shp = tuple(leaf.shape)
        out[name] = (shp[3], shp[2], shp[0], shp[1]) if len(shp) == 4 else shp
    return out


def load_resnet18_npz(path: str | os.PathLike) -> dict:
    """Load ResNet-18 weights from a local ``.npz`` of a torchvision state dict.

    Keys follow torchvision (``conv1.weight`` (64, 3, 7, 7), ``layer1.0.bn1.running_var`` ...);
    ``fc.*`` and ``*.num_batches_tracked`` are ignored.  Conv kernels are converted
    OIHW -> HWIO.  Raises ValueError naming the key on a missing key or wrong shape,
    and on an unreadable file.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, OSError: all mean "not a whole .npz"
        raise ValueError(f"load_resnet18_npz: cannot read {os.fspath(path)!r}: {e}") from e
    want = resnet18_torch_shapes()
    flat = {}
    for name, shape in want.items():
        if name not in data:
            raise ValueError(f"load_resnet18_npz: key {name!r} missing from {os.fspath(path)!r}")
        arr = data[name]
        if tuple(arr.shape) != shape:
            raise ValueError(f"load_resnet18_npz: key {name!r} has shape {arr.shape}, expected {shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"load_resnet18_npz: key {name!r} has non-finite values")
        if arr.ndim == 4:
            arr = arr.transpose(2, 3, 1, 0)  # OIHW -> HWIO
        flat[name] = jnp.asarray(arr, jnp.float32)
    return unflatten_params(flat, sep=".")


# --------------------------------------------------------------------------- small CNN
def small_cnn_init(rng: ParamRNG, channels: tuple[int, ...]) -> dict:
    """3x3 stride-2 conv + ReLU per entry of ``channels`` (fast CPU runs)."""
    p = {}
    cin = 3
    for i, c in enumerate(channels):
        p[str(i)] = {"weight": _kaiming_conv(rng, 3, 3, cin, c), "bias": jnp.zeros((c,), jnp.float32)}
        cin = c
    return p


def small_cnn_apply(p: dict, images: Array) -> Array:
    """images: (B, H, W, 3) in [0, 1] -> (B, H / 2^n, W / 2^n, channels[-1])."""
    x = images - 0.5
    for i in range(len(p)):
        x = jax.nn.relu(conv2d(x, p[str(i)]["weight"], 2, 1) + p[str(i)]["bias"])
    return x


# --------------------------------------------------------------------------- dispatch
def backbone_init(rng: ParamRNG, kind: str, small_channels: tuple[int, ...] = (32, 64, 128)) -> dict:
    if kind == "resnet18":
        return resnet18_init(rng)
    if kind == "small_cnn":
        return small_cnn_init(rng, small_channels)
    raise ValueError(f"backbone kind must be 'resnet18' or 'small_cnn', got {kind!r}")


def backbone_apply(p: dict, images: Array, kind: str) -> Array:
    """images (B, H, W, 3) in [0, 1] -> feature map (B, h, w, C)."""
    if kind == "resnet18":
        return resnet18_apply(p, images)
    if kind == "small_cnn":
        return small_cnn_apply(p, images)
    raise ValueError(f"backbone kind must be 'resnet18' or 'small_cnn', got {kind!r}")


def backbone_channels(kind: str, small_channels: tuple[int, ...] = (32, 64, 128)) -> int:
    return 512 if kind == "resnet18" else small_channels[-1]


def backbone_stride(kind: str, small_channels: tuple[int, ...] = (32, 64, 128)) -> int:
    return 32 if kind == "resnet18" else 2 ** len(small_channels)


def frozen_mask(backbone_params: dict) -> dict:
    """Same structure as the params: True on the leaves of frozen batch-norm dicts
    (any dict holding ``running_mean``), False elsewhere."""

    def walk(node, frozen):
        if isinstance(node, dict):
            f = frozen or "running_mean" in node
            return {k: walk(v, f) for k, v in node.items()}
        return frozen

    return walk(backbone_params, False)
