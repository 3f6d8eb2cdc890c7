"""``obact train``: a behaviour-cloning policy from an ``obact collect`` dataset directory.

Reads the dataset directory of the BC contract (``DIR/dataset.json`` with ``format`` "obact-bc-v1" and the
policy image ``width`` / ``height`` and ``policy_hz``, plus ``DIR/episode_*.npz`` in
:func:`~obact_jax.imitation.dataset.save_episode_npz` form), splits the episodes into train and validation
sets (seeded, by episode), converts them to the policy's frame (:func:`~obact_jax.imitation.frames.episode_in_frame`),
trains a preset (:mod:`~obact_jax.imitation.presets`) with :func:`~obact_jax.imitation.train.train_act`
(the batch split over every local device) and writes, atomically::

    CKPT/best.npz (+ best.json)   best-validation parameters, ACTConfig, NormStats, and in its metadata the
                                  preset, frame, dataset info and step (imitation.checkpoint format)
    CKPT/last.npz (+ last.json)   the final parameters, same metadata
    CKPT/train.json               TrainRecord (below)
    CKPT/curves.png               train / validation L1 against step

:func:`load_dataset_dir` is the one place here that knows the dataset layout.
"""

from __future__ import annotations

import dataclasses
import glob
import io
import json
import math
import os
import time
from typing import Any, Sequence

import jax

from obact_jax._io import atomic_write_bytes
from obact_jax.imitation import presets
from obact_jax.imitation.act import act_init, param_count
from obact_jax.imitation.dataset import ChunkDataset, Episode, load_episode_npz, split_episodes
from obact_jax.imitation.frames import FRAMES, episode_in_frame
from obact_jax.imitation.train import data_mesh, train_act

DATASET_FORMAT = "obact-bc-v1"
RECORD_FORMAT = "obact-bc-train-v1"
EPISODE_GLOB = "episode_*.npz"


class TrainInputError(ValueError):
    """A bad input to :func:`train_bc`; ``argument`` names the parameter (``data``, ``batch_size``, ...)."""

    def __init__(self, argument: str, message: str):
        super().__init__(message)
        self.argument = argument


# --------------------------------------------------------------------------- the dataset directory
@dataclasses.dataclass(frozen=True, eq=False)
class BCDataset:
    """A loaded dataset directory: ``info`` is dataset.json as written; ``episodes[i]`` came from ``files[i]``."""

    root: str
    info: dict
    episodes: tuple[Episode, ...]
    files: tuple[str, ...]  # episode file names, relative to root, sorted

    @property
    def image_hw(self) -> tuple[int, int]:
        return int(self.info["height"]), int(self.info["width"])

    @property
    def policy_hz(self) -> float:
        return float(self.info["policy_hz"])

    @property
    def n_frames(self) -> int:
        return int(sum(len(e) for e in self.episodes))


def load_dataset_dir(path: str | os.PathLike) -> BCDataset:
    """Read an ``obact collect`` dataset directory -> BCDataset.

    Every episode must hold images (T, 1, height, width, 3) uint8 of dataset.json's size, proprio and action
    (T, D) with one D for all, and camera_pose (T, 9) in all or none.  Raises TrainInputError('data', ...)
    naming the path on a missing directory or dataset.json, a wrong format, no episode files, or an episode
    that disagrees with dataset.json; ValueError from the episode reader names a corrupt file.
    """
    root = os.fspath(path)
    if not os.path.isdir(root):
        raise TrainInputError("data", f"dataset directory {root!r} does not exist")
    info_path = os.path.join(root, "dataset.json")
    if not os.path.isfile(info_path):
        raise TrainInputError("data", f"{root!r} has no dataset.json (not an obact collect dataset)")
    try:
        with open(info_path, encoding="utf-8") as f:
            info = json.load(f)
    except (OSError, ValueError) as e:
        raise TrainInputError("data", f"cannot read {info_path!r}: {e}") from e
    if not isinstance(info, dict) or info.get("format") != DATASET_FORMAT:
        got = info.get("format") if isinstance(info, dict) else type(info).__name__
        raise TrainInputError("data", f"{info_path!r} has format {got!r}, expected {DATASET_FORMAT!r}")
    missing = [k for k in ("width", "height", "policy_hz") if k not in info]
    if missing:
        raise TrainInputError("data", f"{info_path!r} lacks {missing}")
    files = sorted(os.path.basename(p) for p in glob.glob(os.path.join(root, EPISODE_GLOB)))
    if not files:
        raise TrainInputError("data", f"dataset {root!r} has no {EPISODE_GLOB} files (no successful demonstrations)")
    h, w = int(info["height"]), int(info["width"])
    episodes = []
    for name in files:
        ep = load_episode_npz(os.path.join(root, name))
        if ep.images.shape[1:] != (1, h, w, 3):
            raise TrainInputError("data", f"{name} in {root!r} has images {ep.images.shape}, dataset.json says "
                                          f"(T, 1, {h}, {w}, 3)")
        e0 = episodes[0] if episodes else ep
        if ep.proprio.shape[1] != e0.proprio.shape[1] or ep.action.shape[1] != e0.action.shape[1] \
                or (ep.camera_pose is None) != (e0.camera_pose is None):
            raise TrainInputError("data", f"{name} in {root!r} differs from {files[0]} in proprio/action "
                                          f"dims or camera_pose")
        episodes.append(ep)
    return BCDataset(root, info, tuple(episodes), tuple(files))


# --------------------------------------------------------------------------- the record
@dataclasses.dataclass(frozen=True)
class TrainRecord:
    """CKPT/train.json: what was trained on what, how it went and how fast.

    history: one entry per evaluation, {'step', 'train_loss', 'train_l1', 'train_kl'[, 'val_loss', 'val_l1',
    'val_kl', 'val_l1_z0']} (normalised units: L1 of the normalised action chunk; val_l1 with the CVAE
    posterior's z, val_l1_z0 as the policy acts, z = 0); best_step / best_loss: the evaluation whose
    parameters are best.npz (val_l1_z0, or training loss without a validation set);
    steps_per_s: train steps 2..N per second of train time (compile and evaluation apart).
    """

    format: str
    data: str  # the dataset directory, absolute
    dataset: dict  # its dataset.json
    train_episodes: tuple[str, ...]
    val_episodes: tuple[str, ...]
    train_samples: int
    val_samples: int
    config_name: str
    frame: str
    act_config: dict  # ACTConfig.to_dict()
    train_config: dict  # dataclasses.asdict(TrainConfig)
    val_fraction: float
    param_count: int
    history: tuple[dict, ...]
    best_step: int
    best_loss: float
    steps_per_s: float
    first_step_s: float  # trace + compile + the first step
    train_s: float
    eval_s: float
    wall_s: float
    devices: tuple[str, ...]
    backend: str
    backbone_weights: str | None = None
    code: str | None = None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("train_episodes", "val_episodes", "history", "devices"):
            d[k] = list(d[k])
        return d

    @staticmethod
    def from_dict(d: dict) -> "TrainRecord":
        names = {f.name for f in dataclasses.fields(TrainRecord)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"TrainRecord.from_dict: unknown field(s) {sorted(unknown)}")
        if d.get("format") != RECORD_FORMAT:
            raise ValueError(f"TrainRecord.from_dict: format {d.get('format')!r}, expected {RECORD_FORMAT!r}")
        d = dict(d)
        for k in ("train_episodes", "val_episodes", "history", "devices"):
            d[k] = tuple(d[k])
        return TrainRecord(**d)


def read_train_record(ckpt_dir: str | os.PathLike) -> TrainRecord:
    """CKPT/train.json -> TrainRecord."""
    with open(os.path.join(os.fspath(ckpt_dir), "train.json"), encoding="utf-8") as f:
        return TrainRecord.from_dict(json.load(f))


def _json_safe(x: Any) -> Any:
    """NaN / inf floats -> None, recursively (strict JSON)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


# --------------------------------------------------------------------------- curves
def plot_curves(history: Sequence[dict], path: str | os.PathLike, title: str = "") -> None:
    """Train and validation L1 (normalised) against step, as a PNG written atomically."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    steps = [h["step"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(steps, [h["train_l1"] for h in history], "o-", label="train L1 (since last eval)")
    if any("val_l1" in h for h in history):
        ax.plot([h["step"] for h in history if "val_l1" in h], [h["val_l1"] for h in history if "val_l1" in h],
                "s-", label="validation L1 (posterior z)")
    if any("val_l1_z0" in h for h in history):
        ax.plot([h["step"] for h in history if "val_l1_z0" in h],
                [h["val_l1_z0"] for h in history if "val_l1_z0" in h], "^-", label="validation L1 (acting, z = 0)")
    ax.set_xlabel("step")
    ax.set_ylabel("L1, normalised actions")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


# --------------------------------------------------------------------------- training
def train_bc(data: str | os.PathLike, out: str | os.PathLike, config_name: str = "small", frame: str = "camera",
             steps: int | None = None, batch_size: int | None = None, seed: int = 0, val_fraction: float = 0.1,
             progress: bool = True, backbone_weights: str | os.PathLike | None = None, code: str | None = None,
             devices=None, dataset: BCDataset | None = None) -> TrainRecord:
    """Train preset ``config_name`` on the dataset directory ``data``; write ``out``/{best.npz, last.npz,
    train.json, curves.png}.

    steps / batch_size: override the preset's (None: keep it; with steps, validation runs every
    min(preset's eval_every, steps // 5) steps); seed: split, initialisation and batch order;
    val_fraction: share of episodes held out (at least one when there are two or more and it is > 0);
    backbone_weights: a torchvision ResNet-18 ``.npz`` (:func:`~obact_jax.imitation.backbone.load_resnet18_npz`)
    for the default preset; devices: what the batch is split over (default every local device);
    dataset: an already loaded ``data`` (skips reading it again).  Returns the TrainRecord written to
    train.json.  Raises TrainInputError naming the bad argument.
    """
    t_start = time.perf_counter()
    if config_name not in presets.PRESETS:
        raise TrainInputError("config_name", f"config must be one of {presets.PRESETS}, got {config_name!r}")
    if frame not in FRAMES:
        raise TrainInputError("frame", f"frame must be one of {FRAMES}, got {frame!r}")
    if steps is not None and int(steps) < 1:
        raise TrainInputError("steps", f"steps must be >= 1, got {steps}")
    if batch_size is not None and int(batch_size) < 1:
        raise TrainInputError("batch_size", f"batch size must be >= 1, got {batch_size}")
    if not 0.0 <= float(val_fraction) < 1.0:
        raise TrainInputError("val_fraction", f"validation fraction must be in [0, 1), got {val_fraction}")
    if backbone_weights is not None and config_name != "default":
        raise TrainInputError("backbone_weights", f"ResNet-18 weights need config 'default'; config "
                                                  f"{config_name!r} has the small CNN backbone")
    out = os.fspath(out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise TrainInputError("out", f"output {out!r} exists and is not a directory")
    ds = dataset if dataset is not None else load_dataset_dir(data)
    if frame == "robot" and ds.episodes[0].camera_pose is None:
        raise TrainInputError("frame", f"frame 'robot' needs camera_pose in the episodes; {ds.root!r} has none")

    overrides = {"seed": int(seed)}
    if steps is not None:
        overrides["num_steps"] = int(steps)
        # a short run still validates about five times (a curve, and a best step to choose)
        overrides["eval_every"] = min(presets.train_preset(config_name).eval_every, max(1, int(steps) // 5))
    if batch_size is not None:
        overrides["batch_size"] = int(batch_size)
    tcfg = presets.train_preset(config_name, **overrides)
    mesh = data_mesh(devices)
    n_dev = mesh.devices.size
    if tcfg.batch_size % n_dev:
        raise TrainInputError("batch_size", f"batch size {tcfg.batch_size} must be divisible by the number of "
                                            f"local devices ({n_dev}: {[str(d) for d in mesh.devices.flat]})")

    order = list(range(len(ds.episodes)))
    tr_idx, va_idx = split_episodes(order, float(val_fraction), int(seed))
    episodes = [episode_in_frame(e, frame) for e in ds.episodes]
    ep0 = episodes[0]
    cfg = presets.act_preset(config_name, ds.image_hw, ds.policy_hz, frame, state_dim=ep0.proprio.shape[1],
                             action_dim=ep0.action.shape[1])
    train_ds = ChunkDataset([episodes[i] for i in tr_idx], cfg.chunk_size)
    val_ds = ChunkDataset([episodes[i] for i in va_idx], cfg.chunk_size, stats=train_ds.stats) if va_idx else None
    if tcfg.batch_size > len(train_ds):
        raise TrainInputError("batch_size", f"batch size {tcfg.batch_size} exceeds the {len(train_ds)} training "
                                            f"samples of {len(tr_idx)} episode(s)")

    params = None
    if backbone_weights is not None:
        from obact_jax.imitation.backbone import load_resnet18_npz

        try:
            backbone = load_resnet18_npz(backbone_weights)
        except ValueError as e:
            raise TrainInputError("backbone_weights", str(e)) from e
        params = act_init(jax.random.split(jax.random.PRNGKey(tcfg.seed))[0], cfg)
        params = {**params, "backbone": backbone}

    info_extra = {"preset": config_name, "frame": frame, "dataset_dir": os.path.abspath(ds.root),
                  "dataset": ds.info}
    res = train_act(cfg, tcfg, train_ds, val_ds, out_dir=out, params=params, progress=progress,
                    devices=list(mesh.devices.flat), checkpoint_extra=info_extra)
    record = TrainRecord(
        format=RECORD_FORMAT, data=os.path.abspath(ds.root), dataset=ds.info,
        train_episodes=tuple(ds.files[i] for i in tr_idx), val_episodes=tuple(ds.files[i] for i in va_idx),
        train_samples=len(train_ds), val_samples=len(val_ds) if val_ds is not None else 0,
        config_name=config_name, frame=frame, act_config=cfg.to_dict(), train_config=dataclasses.asdict(tcfg),
        val_fraction=float(val_fraction), param_count=param_count(cfg), history=tuple(res.history),
        best_step=int(res.best_step), best_loss=float(res.best_loss), steps_per_s=float(res.timing.steps_per_s),
        first_step_s=float(res.timing.first_step_s), train_s=float(res.timing.train_s),
        eval_s=float(res.timing.eval_s), wall_s=time.perf_counter() - t_start, devices=tuple(res.timing.devices),
        backend=jax.default_backend(),
        backbone_weights=None if backbone_weights is None else os.path.abspath(os.fspath(backbone_weights)),
        code=code)
    plot_curves(res.history, os.path.join(out, "curves.png"),
                title=f"{config_name} / {frame} frame, {len(tr_idx)} train + {len(va_idx)} val episodes")
    atomic_write_bytes(os.path.join(out, "train.json"),
                       json.dumps(_json_safe(record.to_dict()), indent=2).encode("utf-8"))
    return record
