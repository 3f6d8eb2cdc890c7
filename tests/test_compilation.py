"""The persistent XLA compilation cache the ``obact`` command and the suite use."""

import os
import subprocess
import sys

import jax
import pytest

from obact_jax import compilation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def restore_cache_config():
    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes")
    old = {k: getattr(jax.config, k) for k in keys}
    yield
    for k, v in old.items():
        jax.config.update(k, v)


def test_enable_cache_points_jax_at_the_directory_and_fills_it(tmp_path):
    # in a fresh process: JAX opens its cache once, so this process (the suite's cache) cannot show it
    code = ("import os, sys, jax, jax.numpy as jnp; from obact_jax import compilation; "
            "path = compilation.enable_cache(sys.argv[1], min_compile_seconds=0.0); "
            "assert path == sys.argv[1] and jax.config.jax_compilation_cache_dir == path; "
            "jax.block_until_ready(jax.jit(lambda x: jnp.sin(x) * 3.25 + 0.125)(jnp.arange(7.0))); "
            "print(len(os.listdir(path)))")
    env = dict(os.environ, PYTHONPATH=ROOT)
    env.pop(compilation.CACHE_ENV, None)
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "xla")], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.split()[-1]) > 0, "a compiled program was not written to the cache"


def test_environment_chooses_the_cache_or_switches_it_off(tmp_path, monkeypatch, restore_cache_config):
    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv(compilation.CACHE_ENV, "off")
    assert compilation.enable_cache() is None and jax.config.jax_compilation_cache_dir == before
    monkeypatch.setenv(compilation.CACHE_ENV, str(tmp_path / "c"))
    assert compilation.enable_cache() == str(tmp_path / "c")
    monkeypatch.delenv(compilation.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compilation.default_cache_dir() == str(tmp_path / "xdg" / "obact_jax" / "xla")
    with pytest.raises(ValueError, match="min_compile_seconds"):
        compilation.enable_cache(str(tmp_path / "d"), min_compile_seconds=-1)


def test_the_command_turns_the_cache_on_before_its_work(monkeypatch):
    import obact_jax.cli as cli

    calls = []
    monkeypatch.setattr(compilation, "enable_cache", lambda *a, **k: calls.append((a, k)))
    with pytest.raises(SystemExit):  # a bad option: main stops after the cache is on, before any work
        cli.main(["eval", "--method", "tt", "--episodes", "0"])
    assert calls == [((), {})]


def test_compile_profile_names_each_program_its_compiles_and_the_asking_line():
    """benchmarks/profile_compiles.py's listener: a new program is one compile of its name, charged to the
    test line that called it; a second call with the same shapes compiles nothing; another shape does."""
    import jax.numpy as jnp

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
    from profile_compiles import CompileProfile

    def profiled_program_xyz(x):
        return jnp.sin(x) * 3.0 + jnp.cumsum(x)

    f = jax.jit(profiled_program_xyz)
    prof = CompileProfile()
    prof.install()
    try:
        f(jnp.ones(7)), f(jnp.ones(7)), f(jnp.ones(9))
    finally:
        prof.uninstall()
    rep = prof.report(1.0)
    row = next(p for p in rep["programs"] if p["name"] == "jit(profiled_program_xyz)")
    assert row["compiles"] == 2 and row["compile_s"] + row["cache_load_s"] > 0
    assert list(row["callers_s"]) == [f"tests/test_compilation.py:{_line_of('f(jnp.ones(7)), f(jnp.ones(7))')}"]
    assert rep["totals"]["total_s"] >= row["total_s"]


def _line_of(text: str) -> int:
    with open(__file__) as fh:
        return next(i for i, line in enumerate(fh, 1) if text in line and "_line_of" not in line)
