"""Checkpoints: parameters as a flat ``.npz`` plus a JSON config, written atomically.

Layout of ``<name>.npz``: one array per parameter leaf under its key path joined by
``/`` (``params/encoder/0/self_attn/q/w``), optional normalisation statistics under
``stats/<field>``, and ``__meta__``: the UTF-8 bytes of a JSON document
``{"format": 1, "config": ACTConfig.to_dict(), "extra": {...}}``.  The same JSON is
also written next to it as ``<name>.json`` for people; loading trusts the copy inside
the ``.npz`` so the pair can never disagree.  Both are written to a temporary file in
the same folder and moved into place with ``os.replace``, so an interrupted write
leaves the previous checkpoint whole.
"""

from __future__ import annotations

import io
import json
import os

import jax
import numpy as np

from obact_jax._io import atomic_write_bytes, load_npz
from obact_jax.imitation._tree import unflatten_params
from obact_jax.imitation.act import ACTConfig, act_init
from obact_jax.imitation.dataset import NormStats

FORMAT = 1


def flatten_params(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dict of arrays -> {'a/b/c': np.ndarray}. Keys must be strings without '/'."""
    out = {}
    for k, v in tree.items():
        if not isinstance(k, str) or "/" in k:
            raise ValueError(f"flatten_params: key {k!r} must be a string without '/'")
        name = f"{prefix}/{k}" if prefix else k
        if isinstance(v, dict):
            out.update(flatten_params(v, name))
        else:
            out[name] = np.asarray(v)
    return out


def save_checkpoint(path: str | os.PathLike, params: dict, config: ACTConfig, stats=None,
                    extra: dict | None = None) -> None:
    """Write ``path`` (.npz) and its ``.json`` twin atomically.

    params: ACT parameter tree; stats: optional NormStats; extra: JSON-serialisable
    metadata (e.g. step, validation loss).
    """
    path = os.fspath(path)
    if not path.endswith(".npz"):
        raise ValueError(f"path must end with .npz, got {path!r}")
    meta = {"format": FORMAT, "config": config.to_dict(), "extra": extra or {}}
    meta_json = json.dumps(meta, indent=2, sort_keys=True)
    arrays = {f"params/{k}": v for k, v in flatten_params(jax.device_get(params)).items()}
    if stats is not None:
        arrays.update({f"stats/{k}": np.asarray(v) for k, v in stats.to_dict().items()})
    arrays["__meta__"] = np.frombuffer(meta_json.encode("utf-8"), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
    atomic_write_bytes(path[:-4] + ".json", meta_json.encode("utf-8"))


def _read_npz_with_meta(path: str, what: str) -> tuple[dict, dict]:
    """The arrays of the ``.npz`` at ``path`` and its ``__meta__`` JSON (popped from the arrays); ValueError
    naming ``what`` and the path when the file is corrupt or the metadata is missing or unreadable."""
    data = load_npz(path, what)
    if "__meta__" not in data:
        raise ValueError(f"{what} {path!r} has no __meta__ entry (not written by obact_jax.imitation.checkpoint)")
    try:
        meta = json.loads(data.pop("__meta__").tobytes().decode("utf-8"))
    except ValueError as e:
        raise ValueError(f"{what} {path!r} has unreadable metadata: {e}") from e
    if not isinstance(meta, dict):
        raise ValueError(f"{what} {path!r} has unreadable metadata: not a JSON object")
    return data, meta


def load_checkpoint(path: str | os.PathLike):
    """Read a checkpoint -> (params, config, stats or None, extra).

    Raises ValueError with the path when the file is truncated/corrupt, lacks its
    metadata, or its parameters do not match the structure and shapes that the stored
    config implies.
    """
    path = os.fspath(path)
    data, meta = _read_npz_with_meta(path, "checkpoint")
    try:
        config = ACTConfig.from_dict(meta["config"])
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"checkpoint {path!r} has unreadable metadata: {e}") from e
    if meta.get("format") != FORMAT:
        raise ValueError(f"checkpoint {path!r} has format {meta.get('format')}, expected {FORMAT}")
    flat = {k[len("params/"):]: v for k, v in data.items() if k.startswith("params/")}
    abstract = jax.eval_shape(lambda k: act_init(k, config), jax.random.PRNGKey(0))
    shapes = {"/".join(p.key for p in kp): tuple(leaf.shape)
              for kp, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    want = set(shapes)
    missing = sorted(set(want) - set(flat))
    unexpected = sorted(set(flat) - set(want))
    if missing or unexpected:
        raise ValueError(f"checkpoint {path!r} does not match its config: missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]}")
    for k, shp in shapes.items():
        if tuple(flat[k].shape) != shp:
            raise ValueError(f"checkpoint {path!r}: parameter {k!r} has shape {flat[k].shape}, expected {shp}")
    params = jax.tree_util.tree_map(jax.numpy.asarray, unflatten_params(flat))
    stat_items = {k[len("stats/"):]: v for k, v in data.items() if k.startswith("stats/")}
    stats = NormStats.from_dict(stat_items) if stat_items else None
    return params, config, stats, meta.get("extra", {})


# --------------------------------------------------------------------------- resumable train state
def save_train_state(path: str | os.PathLike, state, meta: dict) -> None:
    """Write a training run's whole state (any pytree of arrays: parameters, optimiser state, PRNG key,
    step) and its JSON ``meta`` to ``path`` (.npz) atomically, so an interrupted run can continue
    (:func:`load_train_state`).  Leaves are stored in ``jax.tree_util`` order; the tree's structure is not
    stored: the loader rebuilds it from a freshly initialised state of the same config."""
    path = os.fspath(path)
    if not path.endswith(".npz"):
        raise ValueError(f"path must end with .npz, got {path!r}")
    leaves = jax.tree_util.tree_leaves(jax.device_get(state))
    arrays = {f"leaf/{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["__meta__"] = np.frombuffer(json.dumps({"format": FORMAT, **meta}).encode("utf-8"), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_train_state(path: str | os.PathLike, like):
    """Read :func:`save_train_state`'s file -> (state with ``like``'s structure, meta).

    like: a state of the run's config (e.g. just initialised); its leaves' shapes and dtypes must match the
    file's.  Raises ValueError naming the path when the file is truncated, of another format, or of
    another structure."""
    path = os.fspath(path)
    data, meta = _read_npz_with_meta(path, "train state")
    if meta.pop("format", None) != FORMAT:
        raise ValueError(f"train state {path!r} is not of format {FORMAT}")
    want, treedef = jax.tree_util.tree_flatten(like)
    if len(data) != len(want):
        raise ValueError(f"train state {path!r} has {len(data)} arrays, this run's state has {len(want)}")
    leaves = []
    for i, w in enumerate(want):
        got = data.get(f"leaf/{i}")
        if got is None or got.shape != np.shape(w) or got.dtype != np.asarray(w).dtype:
            raise ValueError(f"train state {path!r}: array {i} is "
                             f"{None if got is None else (got.shape, str(got.dtype))}, this run's state has "
                             f"{(np.shape(w), str(np.asarray(w).dtype))}")
        leaves.append(got)
    return jax.tree_util.tree_unflatten(treedef, leaves), meta
