"""Training loop for ACT: AdamW (separate backbone learning rate), global-norm clipping,
one jitted train step, seeded data order, periodic validation, best-validation checkpoint.

The optimiser is ``chain(clip_by_global_norm(c), multi_transform({...}))`` with three
labels from :func:`obact_jax.imitation.act.backbone_labels`: ``head`` (everything
outside the backbone, AdamW at ``lr``), ``backbone`` (AdamW at ``lr_backbone``) and
``frozen`` (the frozen batch-norm entries: zero update).  ACT's defaults: lr 1e-5,
backbone lr 1e-5, weight decay 1e-4, batch 8 (ACT does not clip; LeRobot clips at 10).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax import optim
from obact_jax.imitation.act import ACTConfig, act_apply, act_init, act_loss, backbone_labels
from obact_jax.imitation.checkpoint import save_checkpoint
from obact_jax.imitation.dataset import ChunkDataset


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    lr: float = 1e-5
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    clip_norm: float = 10.0
    warmup_steps: int = 0
    batch_size: int = 8
    num_steps: int = 2000
    eval_every: int = 500
    seed: int = 0

    def __post_init__(self):
        for name in ("batch_size", "num_steps", "eval_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "lr_backbone", "clip_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)}")


class TrainState(NamedTuple):
    params: Any
    opt_state: Any
    key: jax.Array  # PRNG key for dropout / reparameterisation
    step: jax.Array  # () int32


def set_to_zero() -> optim.GradientTransformation:
    """A transform whose update is all zeros (frozen parameters)."""
    return optim.GradientTransformation(
        lambda params: optim.EmptyState(),
        lambda updates, state, params=None: (jax.tree_util.tree_map(jnp.zeros_like, updates), state),
    )


def make_optimizer(tcfg: TrainConfig) -> optim.GradientTransformation:
    def sched(lr):
        return optim.linear_warmup(lr, tcfg.warmup_steps) if tcfg.warmup_steps else lr

    return optim.chain(
        optim.clip_by_global_norm(tcfg.clip_norm),
        optim.multi_transform(
            {
                "head": optim.adamw(sched(tcfg.lr), weight_decay=tcfg.weight_decay),
                "backbone": optim.adamw(sched(tcfg.lr_backbone), weight_decay=tcfg.weight_decay),
                "frozen": set_to_zero(),
            },
            backbone_labels,
        ),
    )


def init_train_state(key: jax.Array, cfg: ACTConfig, tcfg: TrainConfig, params=None) -> TrainState:
    """Fresh parameters (unless given) and optimiser state, built in one jitted call
    (op-by-op initialisation of a few hundred leaves is much slower on the CPU)."""
    return _init_state_fn(cfg, dataclasses.replace(tcfg, num_steps=1, eval_every=1, batch_size=1, seed=0),
                          params is None)(key, params)


@functools.lru_cache(maxsize=8)
def _init_state_fn(cfg: ACTConfig, tcfg: TrainConfig, fresh: bool):
    opt = make_optimizer(tcfg)

    def init(key, params):
        k_init, k_run = jax.random.split(key)
        if fresh:
            params = act_init(k_init, cfg)
        return TrainState(params, opt.init(params), k_run, jnp.zeros((), jnp.int32))

    return jax.jit(init)


def make_train_step(cfg: ACTConfig, tcfg: TrainConfig):
    """Returns a jitted ``step(state, batch) -> (state, metrics)``; it compiles once per batch shape.

    The function is cached per (model config, optimiser settings), so repeated
    :func:`train_act` calls with the same settings reuse the compiled step.
    """
    return _train_step(cfg, dataclasses.replace(tcfg, num_steps=1, eval_every=1, batch_size=1, seed=0))


@functools.lru_cache(maxsize=8)
def _train_step(cfg: ACTConfig, tcfg: TrainConfig):
    opt = make_optimizer(tcfg)

    def step(state: TrainState, batch: dict):
        key, sub = jax.random.split(state.key)
        (_, metrics), grads = jax.value_and_grad(act_loss, has_aux=True)(state.params, cfg, batch, sub, True)
        metrics["grad_norm"] = optim.global_norm(grads)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        params = optim.apply_updates(state.params, updates)
        return TrainState(params, opt_state, key, state.step + 1), metrics

    return jax.jit(step)


@functools.lru_cache(maxsize=8)
def make_eval_step(cfg: ACTConfig):
    """Jitted ``(params, batch, weight (B,)) -> sums`` for an exact weighted validation loss.

    Uses the posterior mean and no dropout (deterministic).  Returns
    {'l1_sum', 'count', 'kl_sum', 'n'} so batches of any padding combine exactly.
    """

    def ev(params, batch, weight):
        out = act_apply(params, cfg, batch["images"], batch["proprio"], batch["actions"], batch["is_pad"],
                        batch.get("camera_pose"), train=False)
        valid = (~batch["is_pad"]).astype(jnp.float32) * weight[:, None]
        err = jnp.sum(jnp.abs(out.actions - batch["actions"]), axis=-1)
        kl = -0.5 * jnp.sum(1.0 + out.logvar - jnp.square(out.mu) - jnp.exp(out.logvar), axis=-1)
        return {"l1_sum": jnp.sum(err * valid), "count": jnp.sum(valid) * cfg.action_dim,
                "kl_sum": jnp.sum(kl * weight), "n": jnp.sum(weight)}

    return jax.jit(ev)


def evaluate(eval_step, params, cfg: ACTConfig, ds: ChunkDataset, batch_size: int) -> dict:
    """Loss over every sample of ``ds`` (the last batch is padded with weight-0 repeats)."""
    n = len(ds)
    tot = {"l1_sum": 0.0, "count": 0.0, "kl_sum": 0.0, "n": 0.0}
    for i in range(math.ceil(n / batch_size)):
        idx = np.arange(i * batch_size, (i + 1) * batch_size)
        weight = (idx < n).astype(np.float32)
        out = eval_step(params, ds.get_batch(np.minimum(idx, n - 1)), weight)
        for k in tot:
            tot[k] += float(out[k])
    l1 = tot["l1_sum"] / max(tot["count"], 1.0)
    kl = tot["kl_sum"] / max(tot["n"], 1.0) if cfg.use_cvae else 0.0
    return {"l1": l1, "kl": kl, "loss": l1 + cfg.kl_weight * kl}


class TrainResult(NamedTuple):
    params: Any  # final parameters
    best_params: Any  # parameters with the lowest validation (or training) loss
    best_loss: float
    history: list  # [{'step', 'train_loss', 'train_l1', 'train_kl', 'val_loss'?}]


def train_act(cfg: ACTConfig, tcfg: TrainConfig, train_ds: ChunkDataset, val_ds: ChunkDataset | None = None,
          out_dir: str | os.PathLike | None = None, params=None, progress: bool = True) -> TrainResult:
    """Train ACT; every ``eval_every`` steps (and at the end) validate and keep the best.

    With ``out_dir``, ``best.npz`` (+ ``best.json``) is rewritten whenever validation
    improves and ``last.npz`` is written at the end, each with the training set's
    normalisation statistics.  Without ``val_ds`` the mean training loss since the last
    evaluation selects the best.
    """
    if train_ds.chunk_size != cfg.chunk_size:
        raise ValueError(f"train_ds.chunk_size {train_ds.chunk_size} != cfg.chunk_size {cfg.chunk_size}")
    from tqdm.auto import tqdm

    state = init_train_state(jax.random.PRNGKey(tcfg.seed), cfg, tcfg, params)
    step_fn = make_train_step(cfg, tcfg)
    eval_fn = make_eval_step(cfg) if val_ds is not None else None
    batches = train_ds.batches(tcfg.batch_size, tcfg.seed)
    best_loss, best_params, history, window = math.inf, state.params, [], []
    bar = tqdm(range(1, tcfg.num_steps + 1), disable=not progress, desc="ACT train", dynamic_ncols=True)
    for it in bar:
        state, m = step_fn(state, next(batches))
        window.append(m)
        if it % tcfg.eval_every == 0 or it == tcfg.num_steps:
            mean = {k: float(np.mean([float(w[k]) for w in window])) for k in ("loss", "l1", "kl")}
            window = []
            rec = {"step": it, "train_loss": mean["loss"], "train_l1": mean["l1"], "train_kl": mean["kl"]}
            score = mean["loss"]
            if eval_fn is not None:
                v = evaluate(eval_fn, state.params, cfg, val_ds, tcfg.batch_size)
                rec.update(val_loss=v["loss"], val_l1=v["l1"], val_kl=v["kl"])
                score = v["loss"]
            history.append(rec)
            if score < best_loss:
                best_loss, best_params = score, state.params
                if out_dir is not None:
                    save_checkpoint(os.path.join(out_dir, "best.npz"), best_params, cfg, train_ds.stats,
                                    {"step": it, "loss": score, "train_config": dataclasses.asdict(tcfg)})
            bar.set_postfix(loss=f"{rec['train_loss']:.4f}", **({"val": f"{rec['val_loss']:.4f}"} if "val_loss" in rec else {}))
    if out_dir is not None:
        save_checkpoint(os.path.join(out_dir, "last.npz"), state.params, cfg, train_ds.stats,
                        {"step": tcfg.num_steps, "history": history, "train_config": dataclasses.asdict(tcfg)})
    return TrainResult(state.params, best_params, best_loss, history)
