"""Append-only store of evaluation episodes: one JSON-lines file, one record a line.

Each record is written as a single ``os.write`` of one complete line to a file opened with ``O_APPEND``,
followed by ``fsync``, so an interrupted run leaves only whole lines, except that a crash (power loss, kill
mid-write) can leave a torn last line: readers detect it (no trailing newline / not valid JSON) and ignore it
with a warning, and the next append truncates it away first.  A malformed line anywhere else is real
corruption and raises.  One writer at a time per file; readers may run concurrently.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from typing import Any, Iterable, Mapping

from obact_jax._io import atomic_write_bytes  # noqa: F401 (re-exported)

# Fields every record carries; (method, camera, occlusion, task, episode) identifies it.
KEY_FIELDS: tuple[str, ...] = ("method", "camera", "occlusion", "task", "episode")
REQUIRED_FIELDS: tuple[str, ...] = KEY_FIELDS + ("seed", "success")

EpisodeKey = tuple  # (method: str, camera: str, occlusion: bool, task: str, episode: int)


def record_key(record: Mapping) -> EpisodeKey:
    """(method, camera, occlusion, task, episode) of a record."""
    return (record["method"], record["camera"], bool(record["occlusion"]), record["task"], int(record["episode"]))


def to_jsonable(x: Any) -> Any:
    """Plain JSON values from numpy/JAX scalars and arrays, tuples and dataclass-free containers.
    Non-finite floats become None (strict JSON has no NaN); dict keys become strings."""
    if isinstance(x, Mapping):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return x
    if isinstance(x, int):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if hasattr(x, "__array__") or hasattr(x, "item"):
        import numpy as np
        a = np.asarray(x)
        if a.ndim == 0:
            return to_jsonable(a.item())
        return to_jsonable(a.tolist())
    raise ValueError(f"record value of type {type(x).__name__} is not JSON-serialisable: {x!r}")


def validate_record(record: Mapping) -> None:
    """Raise ValueError unless ``record`` has the required fields with the right types."""
    if not isinstance(record, Mapping):
        raise ValueError(f"record must be a mapping, got {type(record).__name__}")
    missing = [f for f in REQUIRED_FIELDS if f not in record]
    if missing:
        raise ValueError(f"record is missing field(s) {missing}")
    for f in ("method", "camera", "task"):
        if not isinstance(record[f], str) or not record[f]:
            raise ValueError(f"record[{f!r}] must be a non-empty string, got {record[f]!r}")
    for f in ("occlusion", "success"):
        if not isinstance(record[f], bool):
            raise ValueError(f"record[{f!r}] must be a bool, got {record[f]!r}")
    for f in ("episode", "seed"):
        if isinstance(record[f], bool) or not isinstance(record[f], int) or record[f] < 0:
            raise ValueError(f"record[{f!r}] must be a non-negative int, got {record[f]!r}")


class EpisodeStore:
    """Append-only JSON-lines file of episode records at ``path`` (created with its folder on first append).

    >>> store = EpisodeStore("out/episodes.jsonl")
    >>> store.append({"method": "tt", "camera": "av", "occlusion": True, "task": "pick_mug",
    ...               "episode": 0, "seed": 123, "success": True, "pose_err_m": 0.004})
    >>> store.completed_keys()
    {('tt', 'av', True, 'pick_mug', 0)}
    """

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self._checked_tail = False

    # ---- reading ---------------------------------------------------------------------------------------
    def _read_lines(self) -> tuple[list[dict], int]:
        """Records and the byte length of the whole-line prefix of the file (torn tail excluded)."""
        try:
            with open(self.path, "rb") as f:
                data = f.read()
        except FileNotFoundError:
            return [], 0
        lines = data.split(b"\n")
        # After split, the last element is b"" iff the file ends with a newline; otherwise it is a torn line.
        tail = lines.pop()
        good_len = len(data) - len(tail)
        records = []
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{self.path}: line {i + 1} is not valid JSON ({e}); the store is corrupt") from e
            records.append(rec)
        if tail.strip():
            # A record is always written with its newline in one write, so a newline-less tail is a write
            # that never finished: ignore it rather than trusting a possibly truncated value.
            warnings.warn(f"{self.path}: ignoring a torn last line ({len(tail)} bytes) left by an interrupted write",
                          RuntimeWarning, stacklevel=3)
        return records, good_len

    def records(self, unique: bool = True) -> list[dict]:
        """All whole records in file order.  With ``unique``, only the first record of each
        ``record_key`` (a duplicate can only come from two writers racing on one cell)."""
        recs, _ = self._read_lines()
        if not unique:
            return recs
        seen, out = set(), []
        for r in recs:
            k = record_key(r)
            if k not in seen:
                seen.add(k)
                out.append(r)
        return out

    def completed_keys(self) -> set[EpisodeKey]:
        """Keys (method, camera, occlusion, task, episode) of every whole record, for resuming."""
        return {record_key(r) for r in self.records(unique=False)}

    def __len__(self) -> int:
        return len(self.records())

    # ---- writing ---------------------------------------------------------------------------------------
    def _repair_tail(self) -> None:
        """Cut a torn last line off before the first append, so new records never glue onto it."""
        if self._checked_tail:
            return
        if os.path.exists(self.path):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                _, good_len = self._read_lines()
            if os.path.getsize(self.path) != good_len:
                warnings.warn(f"{self.path}: truncating a torn last line before appending", RuntimeWarning,
                              stacklevel=3)
                with open(self.path, "r+b") as f:
                    f.truncate(good_len)
                    f.flush()
                    os.fsync(f.fileno())
        self._checked_tail = True

    def append(self, record: Mapping) -> None:
        """Validate ``record`` (see ``REQUIRED_FIELDS``), then write it as one line and fsync."""
        self.extend([record])

    def extend(self, records: Iterable[Mapping]) -> None:
        """Append several records; each is its own whole line, all fsynced once at the end."""
        lines = []
        for r in records:
            r = to_jsonable(r)
            validate_record(r)
            lines.append(json.dumps(r, sort_keys=True, allow_nan=False).encode() + b"\n")
        if not lines:
            return
        folder = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(folder, exist_ok=True)
        self._repair_tail()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            for line in lines:
                view = memoryview(line)
                while view:  # os.write may write less than asked on some filesystems
                    view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)


