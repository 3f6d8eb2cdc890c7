"""A persistent XLA compilation cache in the user's cache directory.

Most of a cold ``obact demo`` (and of every first run of a script) is XLA compiling; JAX can keep the
compiled programs on disk, so a second run reuses the first one's.  Every program is kept, however quickly it compiled: a
second ``obact demo`` compiled 571 small eager programs below the old 0.2 s threshold, 17 s of its 58 s wall
(48 s with all kept; 2026-12-17).  The ``obact`` command and the test suite turn it on; a library user calls
``enable_cache()`` once at the top of a script.  ``OBACT_JAX_CACHE`` names another directory, or ``off``.

(LLVM optimisation level 1 for the CPU code was tried as a faster-compiling setting and dropped: on an idle
machine it compiled the loop's largest programs no faster, ``benchmarks/bench_compile.py``.)
"""

from __future__ import annotations

import os

CACHE_ENV = "OBACT_JAX_CACHE"


def default_cache_dir() -> str:
    """``$XDG_CACHE_HOME/obact_jax/xla`` (``~/.cache/obact_jax/xla`` when XDG_CACHE_HOME is unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "obact_jax", "xla")


def enable_cache(path: str | None = None, *, min_compile_seconds: float = 0.0) -> str | None:
    """Point JAX's persistent compilation cache at ``path`` (default: ``$OBACT_JAX_CACHE``, else
    ``default_cache_dir()``) and cache every program that took at least ``min_compile_seconds`` to compile.
    Returns the directory, or None when ``OBACT_JAX_CACHE=off`` (nothing changed).  JAX opens its cache on
    the first compile: call this before."""
    import jax

    path = path if path is not None else os.environ.get(CACHE_ENV) or default_cache_dir()
    if path.lower() == "off":
        return None
    if not min_compile_seconds >= 0:
        raise ValueError(f"min_compile_seconds must be >= 0, got {min_compile_seconds!r}")
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
