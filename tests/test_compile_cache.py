"""The persistent compilation cache the ``obact`` command turns on."""

import os

import jax
import jax.numpy as jnp
import pytest

from obact_jax import compile_cache


@pytest.fixture
def restore_cache_config():
    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes")
    old = {k: getattr(jax.config, k) for k in keys}
    yield
    for k, v in old.items():
        jax.config.update(k, v)


def test_enable_points_jax_at_the_directory_and_fills_it(tmp_path, restore_cache_config):
    path = compile_cache.enable(str(tmp_path / "xla"), min_compile_seconds=0.0)
    assert path == str(tmp_path / "xla") and os.path.isdir(path)
    assert jax.config.jax_compilation_cache_dir == path
    jax.block_until_ready(jax.jit(lambda x: jnp.sin(x) * 3.25 + 0.125)(jnp.arange(7.0)))
    assert os.listdir(path), "a compiled program was not written to the cache"


def test_environment_chooses_the_directory_or_switches_it_off(tmp_path, monkeypatch, restore_cache_config):
    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv(compile_cache.ENV, "off")
    assert compile_cache.enable() is None and jax.config.jax_compilation_cache_dir == before
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "c"))
    assert compile_cache.enable() == str(tmp_path / "c")
    monkeypatch.delenv(compile_cache.ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.default_dir() == str(tmp_path / "xdg" / "obact_jax" / "xla")
    with pytest.raises(ValueError, match="min_compile_seconds"):
        compile_cache.enable(str(tmp_path / "d"), min_compile_seconds=-1)
