"""File I/O shared by the packages: atomic writes (an interrupted run leaves whole files only, DESIGN.md
section 4) and reading an ``.npz`` whole, with one error for a truncated or corrupt file."""

from __future__ import annotations

import os
import tempfile
from typing import Callable

import numpy as np


def _umask() -> int:
    """The process's umask, read without changing it where Linux says it (os.umask both sets and returns,
    which for a moment would loosen it for every thread)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable) -> None:
    """Call ``write(binary_file)`` on a temp file next to ``path``, fsync, then rename it into place."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=os.path.basename(path), dir=folder)
    try:
        # mkstemp makes the file 0600; give it the mode a plain open() would, so results written
        # atomically are readable like any other file
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    atomic_write(path, lambda f: f.write(data))


def load_npz(path: str | os.PathLike, what: str) -> dict[str, np.ndarray]:
    """Read every array of the ``.npz`` at ``path`` (no pickles) -> {key: np.ndarray}.

    A missing file raises FileNotFoundError; a truncated or corrupt one (BadZipFile, EOFError, CRC errors)
    raises ValueError naming ``what`` (e.g. "checkpoint") and the path.
    """
    path = os.fspath(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except FileNotFoundError:
        raise
    except Exception as e:  # BadZipFile, EOFError, CRC errors: a truncated or corrupt file
        raise ValueError(f"{what} {path!r} is truncated or corrupt ({type(e).__name__}: {e})") from e
