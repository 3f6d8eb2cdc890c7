"""How obact_jax asks XLA to compile: a persistent compilation cache and the CPU's optimisation level.

Most of a cold ``obact demo`` (and of every first run of a script) is XLA compiling (2026-12-17 profile,
2 cores: ~190 of 320 s).  Two settings cut it, and the ``obact`` command and the test suite use both:

- ``enable_cache()``: JAX keeps compiled programs on disk (the user's cache directory), so a second run
  reuses the first one's.  ``OBACT_JAX_CACHE`` names another directory, or ``off``.
- ``prefer_fast_compile()``: LLVM optimisation level 1 instead of 2 for the CPU's code.  Measured on the
  loop's two largest programs: the sparse-view fit compiles in 19 s instead of 29 s at the same run time,
  the IK in 8.4 s instead of 13.7 s (``benchmarks/bench_compile.py``).  It must run before JAX starts its
  backend (the first computation); later it changes nothing.  ``OBACT_XLA_OPT=default`` leaves XLA's level.

A library user calls both once at the top of a script.
"""

from __future__ import annotations

import os

CACHE_ENV = "OBACT_JAX_CACHE"
OPT_ENV = "OBACT_XLA_OPT"
FAST_COMPILE_FLAG = "--xla_backend_optimization_level=1"


def default_cache_dir() -> str:
    """``$XDG_CACHE_HOME/obact_jax/xla`` (``~/.cache/obact_jax/xla`` when XDG_CACHE_HOME is unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "obact_jax", "xla")


def enable_cache(path: str | None = None, *, min_compile_seconds: float = 0.2) -> str | None:
    """Point JAX's persistent compilation cache at ``path`` (default: ``$OBACT_JAX_CACHE``, else
    ``default_cache_dir()``) and cache every program that took at least ``min_compile_seconds`` to compile.
    Returns the directory, or None when ``OBACT_JAX_CACHE=off`` (nothing changed)."""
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


def prefer_fast_compile() -> bool:
    """Add ``FAST_COMPILE_FLAG`` to ``XLA_FLAGS`` unless the user set an optimisation level there or
    ``OBACT_XLA_OPT=default``.  Returns whether the flag is now in ``XLA_FLAGS``."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" in flags:
        return FAST_COMPILE_FLAG in flags.split()
    if os.environ.get(OPT_ENV, "").lower() == "default":
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + FAST_COMPILE_FLAG).strip()
    return True
