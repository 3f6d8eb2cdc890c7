"""Demonstration episodes, normalisation statistics and action-chunk sampling for ACT.

An :class:`Episode` holds one demonstration as numpy arrays:
``images (T, n_cam, H, W, 3) uint8``, ``proprio (T, S) float32``, ``action (T, A)
float32`` and, for the robot-frame ablation, ``camera_pose (T, 9) float32``.

A training sample starts at a frame t: the observation of frame t and the chunk
``action[t : t + K]``, padded past the episode end with ``is_pad = True`` (as ACT's
``EpisodicDataset``).  A **frame filter** ``episode -> (T,) bool`` chooses which
frames may start a sample (the paper drops frames where the actor's gripper is not
visible in the observer camera); the action chunk after a kept frame still comes from
the full, unfiltered trajectory, so chunks stay contiguous in time.

Files: ACT's HDF5 layout (``/observations/images/<cam>`` (T, H, W, 3) uint8,
``/observations/qpos`` (T, S), ``/action`` (T, A), root attribute ``sim``; plus our
optional ``/observations/camera_pose``) through h5py, an optional dependency
(``pip install obact_jax[hdf5]``), and a plain ``.npz`` form with keys ``images``,
``proprio``, ``action``, ``camera_names`` [, ``camera_pose``].  Writes are atomic.
"""

from __future__ import annotations

import dataclasses
import io
import os
from typing import Callable, Iterator, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax._io import atomic_write, atomic_write_bytes, load_npz

MIN_STD = 1e-2  # ACT clips the normalisation std at 1e-2


@dataclasses.dataclass(frozen=True)
class Episode:
    images: np.ndarray  # (T, n_cam, H, W, 3) uint8
    proprio: np.ndarray  # (T, S) float32
    action: np.ndarray  # (T, A) float32
    camera_pose: np.ndarray | None = None  # (T, 9) float32, robot-frame ablation only
    camera_names: tuple[str, ...] = ("cam",)

    def __post_init__(self):
        img = np.asarray(self.images)
        if img.ndim != 5 or img.shape[-1] != 3:
            raise ValueError(f"images must have shape (T, n_cam, H, W, 3), got {img.shape}")
        if img.dtype != np.uint8:
            raise ValueError(f"images must be uint8, got {img.dtype}")
        t = img.shape[0]
        if t < 1:
            raise ValueError("an episode needs at least one frame")
        prop = np.asarray(self.proprio, np.float32)
        act = np.asarray(self.action, np.float32)
        if prop.ndim != 2 or prop.shape[0] != t:
            raise ValueError(f"proprio must have shape ({t}, S), got {prop.shape}")
        if act.ndim != 2 or act.shape[0] != t:
            raise ValueError(f"action must have shape ({t}, A), got {act.shape}")
        for name, a in (("proprio", prop), ("action", act)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} has non-finite values")
        names = tuple(str(n) for n in self.camera_names)
        if len(names) != img.shape[1]:
            raise ValueError(f"camera_names has {len(names)} names for {img.shape[1]} cameras")
        object.__setattr__(self, "proprio", prop)
        object.__setattr__(self, "action", act)
        object.__setattr__(self, "camera_names", names)
        if self.camera_pose is not None:
            cp = np.asarray(self.camera_pose, np.float32)
            if cp.shape != (t, 9):
                raise ValueError(f"camera_pose must have shape ({t}, 9), got {cp.shape}")
            object.__setattr__(self, "camera_pose", cp)

    def __len__(self) -> int:
        return int(self.images.shape[0])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NormStats:
    """Per-dimension normalisation: x_norm = (x - mean) / std. Arrays (S,) / (A,) float32."""

    proprio_mean: jax.Array
    proprio_std: jax.Array
    action_mean: jax.Array
    action_std: jax.Array

    def to_dict(self) -> dict:
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @staticmethod
    def from_dict(d: dict) -> "NormStats":
        names = [f.name for f in dataclasses.fields(NormStats)]
        missing = [n for n in names if n not in d]
        if missing:
            raise ValueError(f"NormStats.from_dict: missing {missing}")
        return NormStats(**{n: jnp.asarray(d[n], jnp.float32) for n in names})


def compute_norm_stats(episodes: Sequence[Episode], min_std: float = MIN_STD) -> NormStats:
    """Mean and std over every frame of every episode, std clipped below at ``min_std``."""
    if not episodes:
        raise ValueError("episodes must not be empty")
    prop = np.concatenate([e.proprio for e in episodes]).astype(np.float64)
    act = np.concatenate([e.action for e in episodes]).astype(np.float64)
    return NormStats(
        jnp.asarray(prop.mean(0), jnp.float32), jnp.asarray(np.maximum(prop.std(0), min_std), jnp.float32),
        jnp.asarray(act.mean(0), jnp.float32), jnp.asarray(np.maximum(act.std(0), min_std), jnp.float32),
    )


class ChunkDataset:
    """Samples (observation at t, action chunk t..t+K-1, padding mask), normalised.

    episodes: list of Episode with equal camera count, image size and dims;
    chunk_size: K; stats: NormStats (default: computed from these episodes);
    frame_filter: optional ``episode -> (T,) bool`` of frames allowed to start a sample.
    """

    def __init__(self, episodes: Sequence[Episode], chunk_size: int, stats: NormStats | None = None,
                 frame_filter: Callable[[Episode], np.ndarray] | None = None):
        if not episodes:
            raise ValueError("episodes must not be empty")
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        e0 = episodes[0]
        for i, e in enumerate(episodes):
            if e.images.shape[1:] != e0.images.shape[1:] or e.proprio.shape[1] != e0.proprio.shape[1] \
                    or e.action.shape[1] != e0.action.shape[1] or (e.camera_pose is None) != (e0.camera_pose is None):
                raise ValueError(f"episodes[{i}] differs from episodes[0] in image size, dims or camera_pose")
        self.chunk_size = int(chunk_size)
        self.stats = stats if stats is not None else compute_norm_stats(episodes)
        self.images = np.concatenate([e.images for e in episodes])
        self.proprio = np.concatenate([e.proprio for e in episodes])
        self.action = np.concatenate([e.action for e in episodes])
        self.camera_pose = None if e0.camera_pose is None else np.concatenate([e.camera_pose for e in episodes])
        lengths = np.array([len(e) for e in episodes])
        self.starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self.ends = self.starts + lengths
        frames, eps = [], []
        for i, e in enumerate(episodes):
            keep = np.ones(len(e), bool) if frame_filter is None else np.asarray(frame_filter(e), bool)
            if keep.shape != (len(e),):
                raise ValueError(f"frame_filter returned shape {keep.shape} for an episode of {len(e)} frames")
            idx = np.nonzero(keep)[0]
            frames.append(self.starts[i] + idx)
            eps.append(np.full(idx.shape, i))
        self.sample_frame = np.concatenate(frames)  # global frame index of each sample
        self.sample_episode = np.concatenate(eps)
        if self.sample_frame.size == 0:
            raise ValueError("frame_filter removed every frame")
        st = self.stats.to_dict()
        self._pm, self._ps = st["proprio_mean"], st["proprio_std"]
        self._am, self._as = st["action_mean"], st["action_std"]

    def __len__(self) -> int:
        return int(self.sample_frame.size)

    def get_batch(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        """indices: (B,) sample indices -> {'images' (B, n_cam, H, W, 3) uint8, 'proprio' (B, S),
        'actions' (B, K, A) normalised, 'is_pad' (B, K) bool [, 'camera_pose' (B, 9)]}."""
        indices = np.asarray(indices)
        f = self.sample_frame[indices]
        end = self.ends[self.sample_episode[indices]]
        t = f[:, None] + np.arange(self.chunk_size)[None]
        is_pad = t >= end[:, None]
        t = np.minimum(t, end[:, None] - 1)
        actions = (self.action[t] - self._am) / self._as
        actions = np.where(is_pad[..., None], 0.0, actions).astype(np.float32)
        out = {
            "images": self.images[f],
            "proprio": ((self.proprio[f] - self._pm) / self._ps).astype(np.float32),
            "actions": actions,
            "is_pad": is_pad,
        }
        if self.camera_pose is not None:
            out["camera_pose"] = self.camera_pose[f]
        return out

    def epoch_order(self, seed: int, epoch: int) -> np.ndarray:
        """A permutation of the samples that depends only on (seed, epoch)."""
        return np.random.default_rng([seed, epoch]).permutation(len(self))

    def batches(self, batch_size: int, seed: int, start: int = 0) -> Iterator[dict[str, np.ndarray]]:
        """Endless seeded stream of full batches (the last partial batch of an epoch is dropped,
        so every batch has one shape and the train step compiles once), from the stream's batch ``start``
        on (0-based; a resumed run continues where it stopped without reading the batches before)."""
        if batch_size > len(self):
            raise ValueError(f"batch_size {batch_size} exceeds the {len(self)} samples")
        if not (isinstance(start, (int, np.integer)) and start >= 0):
            raise ValueError(f"start must be an int >= 0, got {start!r}")
        per_epoch = len(self) // batch_size
        epoch, i0 = divmod(int(start), per_epoch)
        while True:
            order = self.epoch_order(seed, epoch)
            for i in range(i0, per_epoch):
                yield self.get_batch(order[i * batch_size:(i + 1) * batch_size])
            epoch, i0 = epoch + 1, 0


def split_episodes(episodes: Sequence[Episode], val_fraction: float, seed: int) -> tuple[list, list]:
    """Seeded split by episode (as ACT: 80/20 by default there)."""
    n = len(episodes)
    order = np.random.default_rng(seed).permutation(n)
    n_val = max(1, int(round(val_fraction * n))) if n > 1 and val_fraction > 0 else 0
    val = [episodes[i] for i in order[:n_val]]
    train = [episodes[i] for i in order[n_val:]]
    return train, val


# --------------------------------------------------------------------------- .npz files
def save_episode_npz(path: str | os.PathLike, episode: Episode) -> None:
    arrays = {"images": episode.images, "proprio": episode.proprio, "action": episode.action,
              "camera_names": np.array(episode.camera_names)}
    if episode.camera_pose is not None:
        arrays["camera_pose"] = episode.camera_pose
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_episode_npz(path: str | os.PathLike) -> Episode:
    d = load_npz(path, "episode file")
    for k in ("images", "proprio", "action"):
        if k not in d:
            raise ValueError(f"episode file {os.fspath(path)!r} lacks {k!r}")
    names = tuple(d["camera_names"].tolist()) if "camera_names" in d else tuple(
        f"cam{i}" for i in range(d["images"].shape[1]))
    return Episode(d["images"], d["proprio"], d["action"], d.get("camera_pose"), names)


# --------------------------------------------------------------------------- ACT HDF5 files
def _h5py():
    try:
        import h5py
    except ImportError as e:
        raise ImportError("reading/writing ACT HDF5 episodes needs h5py: pip install 'obact_jax[hdf5]'") from e
    return h5py


def save_episode_hdf5(path: str | os.PathLike, episode: Episode, sim: bool = True) -> None:
    """Write one episode in ACT's layout (``episode_<i>.hdf5``), atomically."""
    h5py = _h5py()

    def write(f):
        with h5py.File(f, "w") as root:
            root.attrs["sim"] = sim
            obs = root.create_group("observations")
            imgs = obs.create_group("images")
            for c, name in enumerate(episode.camera_names):
                imgs.create_dataset(name, data=episode.images[:, c], chunks=(1, *episode.images.shape[2:]))
            obs.create_dataset("qpos", data=episode.proprio)
            if episode.camera_pose is not None:
                obs.create_dataset("camera_pose", data=episode.camera_pose)
            root.create_dataset("action", data=episode.action)

    atomic_write(path, write)


def load_episode_hdf5(path: str | os.PathLike, camera_names: Sequence[str] | None = None) -> Episode:
    """Read an ACT HDF5 episode; ``camera_names`` picks/orders cameras (default: all, sorted)."""
    h5py = _h5py()
    try:
        with h5py.File(path, "r") as root:
            imgs = root["observations/images"]
            names = tuple(sorted(imgs.keys())) if camera_names is None else tuple(camera_names)
            missing = [n for n in names if n not in imgs]
            if missing:
                raise ValueError(f"{os.fspath(path)!r} has no camera(s) {missing}; it has {sorted(imgs.keys())}")
            images = np.stack([np.asarray(imgs[n]) for n in names], axis=1)
            qpos = np.asarray(root["observations/qpos"])
            action = np.asarray(root["action"])
            cp = np.asarray(root["observations/camera_pose"]) if "camera_pose" in root["observations"] else None
    except (OSError, KeyError) as e:
        raise ValueError(f"cannot read ACT episode {os.fspath(path)!r}: {e}") from e
    return Episode(images, qpos, action, cp, names)


# --------------------------------------------------------------------------- toy data
def moving_square_episodes(n_episodes: int, length: int, size: int = 64, square: int = 8,
                           seed: int = 0) -> list[Episode]:
    """Toy episodes: a white square circling the image centre; the action is its centre
    (x, y) / size.  The future path is a function of the current image alone (constant
    angular speed, one sense of rotation), so a policy can fit it from vision; proprio is zero.

    Returns episodes with images (length, 1, size, size, 3) uint8, proprio (length, 2)
    zeros, action (length, 2) in [0, 1].
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_episodes):
        phase, radius = rng.uniform(0, 2 * np.pi), rng.uniform(0.15 * size, 0.34 * size)
        ang = phase + 0.15 * np.arange(length)
        cx, cy = size / 2 + radius * np.cos(ang), size / 2 + radius * np.sin(ang)
        imgs = np.zeros((length, 1, size, size, 3), np.uint8)
        for i in range(length):
            x0, y0 = int(round(cx[i] - square / 2)), int(round(cy[i] - square / 2))
            imgs[i, 0, max(y0, 0):max(y0 + square, 0), max(x0, 0):max(x0 + square, 0)] = 255
        action = (np.stack([cx, cy], -1) / size).astype(np.float32)
        out.append(Episode(imgs, np.zeros((length, 2), np.float32), action))
    return out
