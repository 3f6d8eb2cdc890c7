"""ACT: train-step throughput, policy latency, temporal-ensembling cost, parameter counts.

    .venv/bin/python benchmarks/bench_act.py                       # CPU: tiny config
    JAX_PLATFORMS=cuda python benchmarks/bench_act.py --preset gpu --out-dir $OUT   # ACT default config

Rows:
  train_step   one jitted AdamW step (CVAE forward + backward + optimiser), batch B.
  policy       one jitted policy call (z = 0, no dropout) for one observation (batch 1).
  policy_b8    the same for a batch of 8 observations.
  ensemble     one temporal-ensembling update over the (K, K, A) buffer (jitted).
Parameter counts come from ``jax.eval_shape`` (nothing is allocated), per part.
Ratios (of medians): train step / policy call, policy batch 8 / batch 1, policy call / ensemble update.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from harness import Bench, time_fn  # noqa: E402

from obact_jax.imitation import act as A  # noqa: E402
from obact_jax.imitation import train as T  # noqa: E402
from obact_jax.imitation.dataset import NormStats  # noqa: E402


def param_breakdown(cfg: A.ACTConfig) -> dict:
    shapes = jax.eval_shape(lambda k: A.act_init(k, cfg), jax.random.PRNGKey(0))
    count = lambda t: int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(t)))
    out = {k: count(v) for k, v in shapes.items()}
    out["total"] = count(shapes)
    return out


def batch_for(cfg: A.ACTConfig, b: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    batch = {
        "images": jnp.asarray(rng.integers(0, 256, (b, cfg.num_cameras, cfg.image_height, cfg.image_width, 3),
                                           dtype=np.uint8)),
        "proprio": jnp.asarray(rng.normal(size=(b, cfg.state_dim)), jnp.float32),
        "actions": jnp.asarray(rng.normal(size=(b, cfg.chunk_size, cfg.action_dim)), jnp.float32),
        "is_pad": jnp.asarray(np.arange(cfg.chunk_size)[None] >= rng.integers(cfg.chunk_size // 2, cfg.chunk_size + 1,
                                                                              (b, 1))),
    }
    return jax.device_put(batch)


def bench_config(bench: Bench, name: str, cfg: A.ACTConfig, tcfg: T.TrainConfig, repeats: int) -> None:
    hw = f"{cfg.image_height}x{cfg.image_width}"
    params_common = dict(config=name, image=hw, batch=tcfg.batch_size)
    state = T.init_train_state(jax.random.PRNGKey(0), cfg, tcfg)
    step = T.make_train_step(cfg, tcfg)
    batch = batch_for(cfg, tcfg.batch_size)
    r = time_fn(step, (state, batch), repeats=repeats, warmup=2)
    bench.add("train_step", r, **params_common, steps_per_s=round(1.0 / r.median_s, 2))
    assert step._cache_size() == 1, "train step recompiled"
    stats = NormStats(jnp.zeros(cfg.state_dim), jnp.ones(cfg.state_dim), jnp.zeros(cfg.action_dim),
                      jnp.ones(cfg.action_dim))
    for b, variant in ((1, "policy"), (8, "policy_b8")):
        obs = batch_for(cfg, b, seed=1)
        f = lambda images, proprio: A._policy_chunk_jit(state.params, cfg, stats, images, proprio, None)
        r = time_fn(f, (obs["images"], obs["proprio"]), repeats=repeats, warmup=2)
        bench.add(variant, r, config=name, image=hw, batch=b)
    ens = jax.jit(A.temporal_ensemble)
    es = A.ensemble_init(cfg.chunk_size, cfg.action_dim)
    chunk = jnp.ones((cfg.chunk_size, cfg.action_dim))
    bench.add("ensemble", time_fn(ens, (es, chunk), repeats=max(repeats, 50), warmup=2), config=name,
              image=hw, batch=1)
    bench.ratio("train_step", "policy", label="train step / policy call", config=name, image=hw)
    bench.ratio("policy_b8", "policy", label="policy batch 8 / batch 1", config=name, image=hw)
    bench.ratio("policy", "ensemble", label="policy call / ensemble update", config=name, image=hw)


def torchvision_check() -> dict:
    """Cross-check the ResNet-18 port against torchvision (if installed): random torchvision
    weights -> .npz -> load_resnet18_npz -> same layer4 features on the same image."""
    try:
        import tempfile

        import torch
        import torchvision
    except ImportError as e:
        return {"skipped": f"torchvision not available ({e})"}
    from obact_jax.imitation import backbone as bb

    torch.manual_seed(0)
    net = torchvision.models.resnet18(weights=None).eval()
    with torch.no_grad():  # non-trivial batch-norm statistics
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.0)
                m.bias.uniform_(-0.1, 0.1)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "r18.npz")
        np.savez(path, **{k: v.numpy() for k, v in net.state_dict().items()})
        params = bb.load_resnet18_npz(path)
    img = np.random.default_rng(0).uniform(0, 1, (2, 96, 128, 3)).astype(np.float32)
    mean, std = np.array(bb.IMAGENET_MEAN, np.float32), np.array(bb.IMAGENET_STD, np.float32)
    x = torch.from_numpy(((img - mean) / std).transpose(0, 3, 1, 2).copy())
    body = torch.nn.Sequential(*list(net.children())[:-2])  # up to layer4
    with torch.no_grad():
        ref = body(x).numpy().transpose(0, 2, 3, 1)
    with jax.default_matmul_precision("highest"):
        out = np.asarray(jax.jit(bb.resnet18_apply)(params, jnp.asarray(img)))
    return {"shape": list(out.shape), "max_abs_diff": float(np.abs(out - ref).max()),
            "max_abs_ref": float(np.abs(ref).max()), "torchvision": torchvision.__version__}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=["cpu", "gpu"], default="cpu")
    ap.add_argument("--sizes", nargs="*", default=None, help="HxW image sizes for the gpu preset")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--out-dir", default=None)
    ap.add_argument("--torchvision-check", action="store_true", help="compare the ResNet-18 port to torchvision")
    args = ap.parse_args()

    default = A.ACTConfig()
    counts = param_breakdown(default)
    bench = Bench("act" if args.preset == "cpu" else "act_gpu", out_dir=args.out_dir,
                  config={"preset": args.preset, "default_config": default.to_dict(),
                          "default_param_count": counts})
    if args.preset == "cpu":
        cfg = A.tiny_config()
        bench_config(bench, "tiny", cfg, T.TrainConfig(batch_size=16), args.repeats or 20)
        extra = {"tiny_param_count": param_breakdown(cfg)}
    else:
        sizes = args.sizes or ["240x320", "480x640"]
        extra = {}
        for s in sizes:
            h, w = (int(v) for v in s.split("x"))
            cfg = dataclasses.replace(default, image_height=h, image_width=w)
            try:
                bench_config(bench, "act_default", cfg, T.TrainConfig(batch_size=8), args.repeats or 20)
            except Exception as e:  # keep the other sizes' numbers (e.g. out of memory)
                bench.skip("act_default", f"{type(e).__name__}: {e}"[:500], image=s)
    if args.torchvision_check:
        try:
            extra["torchvision_resnet18_check"] = torchvision_check()
        except Exception as e:
            extra["torchvision_resnet18_check"] = {"error": f"{type(e).__name__}: {e}"[:500]}
        print("torchvision ResNet-18 check:", extra["torchvision_resnet18_check"])
    print("default ACT config parameters:", {k: f"{v / 1e6:.2f}M" for k, v in counts.items()})
    bench.finish(extra)


if __name__ == "__main__":
    main()
