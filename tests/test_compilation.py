"""The XLA settings the ``obact`` command and the suite use: the persistent cache and the CPU's level."""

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


def test_prefer_fast_compile_adds_the_flag_once_and_respects_the_user(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    monkeypatch.delenv(compilation.OPT_ENV, raising=False)
    assert compilation.prefer_fast_compile() and compilation.prefer_fast_compile()
    assert os.environ["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2",
                                               compilation.FAST_COMPILE_FLAG]
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=3")
    assert not compilation.prefer_fast_compile() and os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=3"
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv(compilation.OPT_ENV, "default")
    assert not compilation.prefer_fast_compile() and os.environ["XLA_FLAGS"] == ""


def test_the_command_sets_both_before_jax_starts(tmp_path):
    # obact's entry imports nothing that starts JAX's backend, so the flag it adds still takes effect
    code = ("import os, obact_jax.cli; from jax._src import xla_bridge as xb; "
            "assert not xb.backends_are_initialized(); "
            "from obact_jax import compilation; compilation.prefer_fast_compile(); compilation.enable_cache(); "
            "import jax; print(os.environ['XLA_FLAGS'], jax.config.jax_compilation_cache_dir)")
    env = dict(os.environ, PYTHONPATH=ROOT, XDG_CACHE_HOME=str(tmp_path), XLA_FLAGS="")
    env.pop(compilation.CACHE_ENV, None)
    env.pop(compilation.OPT_ENV, None)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    flags, cache = out.stdout.split()
    assert flags == compilation.FAST_COMPILE_FLAG and cache == os.path.join(str(tmp_path), "obact_jax", "xla")
