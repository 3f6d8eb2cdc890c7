"""Training loop for ACT: AdamW (separate backbone learning rate), global-norm clipping,
one jitted train step, seeded data order, periodic validation, best-validation checkpoint.

**Data parallel.** :func:`train_act` shards every batch over the local devices along its leading axis
(a one-axis ``jax.sharding.Mesh`` named ``"data"``, :func:`data_mesh`); parameters, optimiser state and
the PRNG key are replicated, and the jitted step's gradient mean becomes a cross-device reduction that
XLA inserts itself.  The batch size must be divisible by the device count; on one device the mesh
has one entry and nothing is split.  The loop does not read a metric back per step: metrics stay on the
device until the next evaluation, and at most ``MAX_IN_FLIGHT`` steps are queued ahead of the device.
The evaluation step compiles in a thread beside the first train step.

The optimiser is ``chain(clip_by_global_norm(c), multi_transform({...}))`` with three
labels from :func:`obact_jax.imitation.act.backbone_labels`: ``head`` (everything
outside the backbone, AdamW at ``lr``), ``backbone`` (AdamW at ``lr_backbone``) and
``frozen`` (the frozen batch-norm entries: zero update).  ACT's defaults: lr 1e-5,
backbone lr 1e-5, weight decay 1e-4, batch 8 (ACT does not clip; LeRobot clips at 10).
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import functools
import math
import os
import time
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax import optim
from obact_jax.imitation.act import ACTConfig, act_apply, act_init, act_loss, backbone_labels
from obact_jax.imitation.checkpoint import save_checkpoint
from obact_jax.imitation.dataset import ChunkDataset

DATA_AXIS = "data"
MAX_IN_FLIGHT = 2  # train steps dispatched ahead of the device before the loop waits for the oldest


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


# --------------------------------------------------------------------------- data parallel
def data_mesh(devices: Sequence[jax.Device] | None = None) -> jax.sharding.Mesh:
    """A one-axis mesh (axis ``"data"``) over ``devices`` (default: ``jax.local_devices()``)."""
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices must not be empty")
    return jax.sharding.Mesh(np.asarray(devices, dtype=object), (DATA_AXIS,))


def batch_sharding(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    """Leading (batch) axis split over the mesh's ``"data"`` axis; the other axes whole."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(DATA_AXIS))


def replicated(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    """Every device holds the whole array (parameters, optimiser state, keys, metrics)."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def check_batch_divisible(batch_size: int, mesh: jax.sharding.Mesh) -> None:
    """Raise ValueError unless ``batch_size`` splits evenly over the mesh's devices."""
    n = mesh.devices.size
    if batch_size % n:
        raise ValueError(f"batch_size must be divisible by the number of devices ({n}: "
                         f"{[str(d) for d in mesh.devices.flat]}), got {batch_size}")


def shard_batch(batch: dict, mesh: jax.sharding.Mesh | None) -> dict:
    """Host batch {name: (B, ...)} -> device arrays, split along B over ``mesh`` (asynchronous copy)."""
    if mesh is None:
        return jax.device_put(batch)
    return jax.device_put(batch, batch_sharding(mesh))


def make_train_step(cfg: ACTConfig, tcfg: TrainConfig, mesh: jax.sharding.Mesh | None = None):
    """Returns a jitted ``step(state, batch) -> (state, metrics)``; it compiles once per batch shape.

    batch: {'images' (B, n_cam, H, W, 3), 'proprio' (B, S), 'actions' (B, K, A), 'is_pad' (B, K)
    [, 'camera_pose' (B, 9)]}; metrics: {'loss', 'l1', 'kl', 'grad_norm'} scalars.
    With ``mesh``, the step takes the batch split along B over the mesh (:func:`shard_batch`) and the
    state replicated (``jax.device_put(state, replicated(mesh))``), and returns both replicated.
    The function is cached per (model config, optimiser settings, mesh), so repeated
    :func:`train_act` calls with the same settings reuse the compiled step.
    """
    return _train_step(cfg, dataclasses.replace(tcfg, num_steps=1, eval_every=1, batch_size=1, seed=0), mesh)


@functools.lru_cache(maxsize=8)
def _train_step(cfg: ACTConfig, tcfg: TrainConfig, mesh: jax.sharding.Mesh | None):
    opt = make_optimizer(tcfg)

    def step(state: TrainState, batch: dict):
        key, sub = jax.random.split(state.key)
        (_, metrics), grads = jax.value_and_grad(act_loss, has_aux=True)(state.params, cfg, batch, sub, True)
        metrics["grad_norm"] = optim.global_norm(grads)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        params = optim.apply_updates(state.params, updates)
        return TrainState(params, opt_state, key, state.step + 1), metrics

    if mesh is None:
        return jax.jit(step)
    rep, data = replicated(mesh), batch_sharding(mesh)
    return jax.jit(step, in_shardings=(rep, data), out_shardings=(rep, rep), donate_argnums=0)


@functools.lru_cache(maxsize=8)
def make_eval_step(cfg: ACTConfig, mesh: jax.sharding.Mesh | None = None):
    """Jitted ``(params, batch, weight (B,)) -> sums`` for an exact weighted validation loss.

    Uses the posterior mean and no dropout (deterministic), and also the policy as it acts (no target
    actions: z = 0, the prior's mean), whose L1 is what selects the best step: the posterior sees the
    target chunk, so its L1 can fall while the acting policy's does not (seen on Pick Mug, 2026-12-17).
    Returns {'l1_sum', 'l1_z0_sum', 'count', 'kl_sum', 'n'} so batches of any padding combine exactly.
    With ``mesh``, batch and weight are split along B as in :func:`make_train_step`, params replicated.
    """

    def ev(params, batch, weight):
        out = act_apply(params, cfg, batch["images"], batch["proprio"], batch["actions"], batch["is_pad"],
                        batch.get("camera_pose"), train=False)
        valid = (~batch["is_pad"]).astype(jnp.float32) * weight[:, None]
        err = jnp.sum(jnp.abs(out.actions - batch["actions"]), axis=-1)
        kl = -0.5 * jnp.sum(1.0 + out.logvar - jnp.square(out.mu) - jnp.exp(out.logvar), axis=-1)
        if cfg.use_cvae:  # the acting policy: no target chunk, z = 0
            acting = act_apply(params, cfg, batch["images"], batch["proprio"],
                               camera_pose=batch.get("camera_pose"), train=False)
            err_z0 = jnp.sum(jnp.abs(acting.actions - batch["actions"]), axis=-1)
        else:  # without a CVAE the two passes are the same
            err_z0 = err
        return {"l1_sum": jnp.sum(err * valid), "l1_z0_sum": jnp.sum(err_z0 * valid),
                "count": jnp.sum(valid) * cfg.action_dim, "kl_sum": jnp.sum(kl * weight), "n": jnp.sum(weight)}

    if mesh is None:
        return jax.jit(ev)
    rep, data = replicated(mesh), batch_sharding(mesh)
    return jax.jit(ev, in_shardings=(rep, data, data), out_shardings=rep)


def evaluate(eval_step, params, cfg: ACTConfig, ds: ChunkDataset, batch_size: int,
             mesh: jax.sharding.Mesh | None = None) -> dict:
    """Loss over every sample of ``ds`` (the last batch is padded with weight-0 repeats).

    The per-batch sums stay on the device and are read back once at the end.  Returns
    {'l1', 'kl', 'loss', 'l1_z0'} floats (``l1_z0``: the acting policy's, z = 0; see
    :func:`make_eval_step`).  ``mesh``: the one ``eval_step`` was made for.
    """
    n = len(ds)
    sums = []
    for i in range(math.ceil(n / batch_size)):
        idx = np.arange(i * batch_size, (i + 1) * batch_size)
        weight = (idx < n).astype(np.float32)
        batch = shard_batch({**ds.get_batch(np.minimum(idx, n - 1)), "weight": weight}, mesh)
        weight = batch.pop("weight")
        sums.append(eval_step(params, batch, weight))
    tot = {k: float(np.sum([np.float64(s[k]) for s in jax.device_get(sums)])) for k in sums[0]}
    l1 = tot["l1_sum"] / max(tot["count"], 1.0)
    kl = tot["kl_sum"] / max(tot["n"], 1.0) if cfg.use_cvae else 0.0
    return {"l1": l1, "kl": kl, "loss": l1 + cfg.kl_weight * kl, "l1_z0": tot["l1_z0_sum"] / max(tot["count"], 1.0)}


class TrainTiming(NamedTuple):
    """Wall-clock split of a :func:`train_act` run (seconds)."""

    first_step_s: float  # the first train step: trace + compile + one step, waited for
    train_s: float  # steps 2..N, evaluation and checkpoint writing excluded
    eval_s: float  # validation passes and checkpoint writes (the eval step compiles beside the first train step)
    steps_per_s: float  # (N - 1) / train_s; nan when N == 1
    devices: tuple  # str of each device the batch was split over


class TrainResult(NamedTuple):
    params: Any  # final parameters (host copies: numpy arrays)
    best_params: Any  # parameters with the lowest validation L1 of the acting policy (or training loss); host copies
    best_loss: float  # that score: val_l1_z0, or train_loss without a validation set
    history: list  # [{'step', 'train_loss', 'train_l1', 'train_kl'[, 'val_loss', 'val_l1', 'val_kl', 'val_l1_z0']}]
    best_step: int = 0  # the step of best_params (an entry of history)
    timing: TrainTiming | None = None


def train_act(cfg: ACTConfig, tcfg: TrainConfig, train_ds: ChunkDataset, val_ds: ChunkDataset | None = None,
              out_dir: str | os.PathLike | None = None, params=None, progress: bool = True,
              devices: Sequence[jax.Device] | None = None, checkpoint_extra: dict | None = None) -> TrainResult:
    """Train ACT; every ``eval_every`` steps (and at the end) validate and keep the best.

    Each batch (``tcfg.batch_size`` samples, divisible by the device count) is split over ``devices``
    (default: every local device); see the module docstring.  With ``out_dir``, ``best.npz``
    (+ ``best.json``) is rewritten whenever validation improves (the acting policy's L1, z = 0: see
    :func:`make_eval_step`) and ``last.npz`` is written at the end,
    each with the training set's normalisation statistics and ``checkpoint_extra`` (JSON-serialisable)
    in its metadata.  Without ``val_ds`` the mean training loss since the last evaluation selects the
    best.  Returns a :class:`TrainResult` whose ``timing`` separates compile, train and eval time.
    """
    if train_ds.chunk_size != cfg.chunk_size:
        raise ValueError(f"train_ds.chunk_size {train_ds.chunk_size} != cfg.chunk_size {cfg.chunk_size}")
    from tqdm.auto import tqdm

    mesh = data_mesh(devices)
    check_batch_divisible(tcfg.batch_size, mesh)
    state = jax.device_put(init_train_state(jax.random.PRNGKey(tcfg.seed), cfg, tcfg, params), replicated(mesh))
    step_fn = make_train_step(cfg, tcfg, mesh)
    eval_fn = None
    if val_ds is not None:  # compile the eval step in a thread while the first train step compiles
        example = shard_batch({**val_ds.get_batch(np.zeros(tcfg.batch_size, int)),
                               "weight": np.ones(tcfg.batch_size, np.float32)}, mesh)
        weight = example.pop("weight")
        abstract = lambda t: jax.tree_util.tree_map(  # noqa: E731  shapes only: the step donates the state
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), t)
        lowered = make_eval_step(cfg, mesh).lower(abstract(state.params), abstract(example), abstract(weight))
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="eval-compile")
        eval_compiling = pool.submit(lowered.compile)
        pool.shutdown(wait=False)
    batches = train_ds.batches(tcfg.batch_size, tcfg.seed)
    extra = dict(checkpoint_extra or {})
    best_loss, best_params, best_step, history, window = math.inf, None, 0, [], []
    in_flight: collections.deque = collections.deque()
    first_step_s = train_s = eval_s = 0.0
    bar = tqdm(range(1, tcfg.num_steps + 1), disable=not progress, desc="ACT train", dynamic_ncols=True)
    t0 = time.perf_counter()
    for it in bar:
        state, m = step_fn(state, shard_batch(next(batches), mesh))
        window.append(m)
        if it == 1:  # the compile, timed apart
            jax.block_until_ready(m)
            first_step_s, t0 = time.perf_counter() - t0, time.perf_counter()
        in_flight.append(m["loss"])
        if len(in_flight) > MAX_IN_FLIGHT:  # bound the queue; the device still has work queued
            in_flight.popleft().block_until_ready()
        if it % tcfg.eval_every == 0 or it == tcfg.num_steps:
            got = jax.device_get(window)  # the only read-back of the train metrics
            train_s += time.perf_counter() - t0
            t_eval = time.perf_counter()
            mean = {k: float(np.mean([w[k] for w in got])) for k in ("loss", "l1", "kl")}
            window, in_flight = [], collections.deque()
            rec = {"step": it, "train_loss": mean["loss"], "train_l1": mean["l1"], "train_kl": mean["kl"]}
            score = mean["loss"]
            if val_ds is not None:
                if eval_fn is None:
                    eval_fn = eval_compiling.result()
                v = evaluate(eval_fn, state.params, cfg, val_ds, tcfg.batch_size, mesh)
                rec.update(val_loss=v["loss"], val_l1=v["l1"], val_kl=v["kl"], val_l1_z0=v["l1_z0"])
                score = v["l1_z0"]
            history.append(rec)
            if score < best_loss or best_params is None:
                best_loss, best_step = score, it
                best_params = jax.device_get(state.params)  # a host copy: the device buffers are donated
                if out_dir is not None:
                    save_checkpoint(os.path.join(out_dir, "best.npz"), best_params, cfg, train_ds.stats,
                                    {**extra, "step": it, "loss": score, "train_config": dataclasses.asdict(tcfg)})
            bar.set_postfix(loss=f"{rec['train_loss']:.4f}", **({"val": f"{rec['val_l1_z0']:.4f}"} if "val_l1_z0" in rec else {}))
            eval_s += time.perf_counter() - t_eval
            t0 = time.perf_counter()
    final = jax.device_get(state.params)
    if out_dir is not None:
        save_checkpoint(os.path.join(out_dir, "last.npz"), final, cfg, train_ds.stats,
                        {**extra, "step": tcfg.num_steps, "history": history,
                         "train_config": dataclasses.asdict(tcfg)})
    n_timed = tcfg.num_steps - 1
    timing = TrainTiming(first_step_s, train_s, eval_s, n_timed / train_s if n_timed and train_s > 0 else math.nan,
                         tuple(str(d) for d in mesh.devices.flat))
    return TrainResult(final, best_params, best_loss, history, best_step, timing)
