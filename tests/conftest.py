"""Shared pytest fixtures and the run's XLA compilation cache."""

import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402
import pytest  # noqa: E402

from obact_jax import compilation  # noqa: E402

_CACHE_CREATED: str | None = None


def pytest_configure(config):
    # The suite is mostly XLA compilation and many tests (in both xdist workers, which inherit this
    # process's environment) compile the same programs: one persistent cache for the run saves about 8 %
    # of the suite's time.  Every program is kept, the small eager ones too (as the ``obact`` command does).
    # Set OBACT_TEST_JAX_CACHE to keep a cache across runs; otherwise a temporary one is made here and removed
    # at the end.
    global _CACHE_CREATED
    if "OBACT_TEST_JAX_CACHE" not in os.environ:
        _CACHE_CREATED = tempfile.mkdtemp(prefix="obact-jax-cache-")
        os.environ["OBACT_TEST_JAX_CACHE"] = _CACHE_CREATED
    compilation.enable_cache(os.environ["OBACT_TEST_JAX_CACHE"])
    # ``obact`` commands called in-process (cli.main) and their subprocesses point JAX at $OBACT_JAX_CACHE,
    # else at the user's ~/.cache: the same run cache, unless the caller named another
    os.environ.setdefault(compilation.CACHE_ENV, os.environ["OBACT_TEST_JAX_CACHE"])


def pytest_unconfigure(config):
    if _CACHE_CREATED is not None:
        shutil.rmtree(_CACHE_CREATED, ignore_errors=True)


@pytest.fixture
def x64():
    """Run a test in float64 without leaking the setting into other tests."""
    with jax.enable_x64(True):
        yield


@pytest.fixture
def interrupted_during_step(monkeypatch):
    """``with interrupted_during_step(k): train(...)``: the training's batch stream raises KeyboardInterrupt
    when step k asks for its batch (the machine goes down there), so steps 1..k-1 ran; outside the ``with``
    the stream is whole again."""
    import contextlib

    from obact_jax.imitation import dataset as D

    batches = D.ChunkDataset.batches

    @contextlib.contextmanager
    def cut(step: int):
        def dying(self, batch_size, seed, start=0):
            for i, b in enumerate(batches(self, batch_size, seed, start)):
                if start + i == step - 1:
                    raise KeyboardInterrupt
                yield b

        monkeypatch.setattr(D.ChunkDataset, "batches", dying)
        try:
            with pytest.raises(KeyboardInterrupt):
                yield
        finally:
            monkeypatch.setattr(D.ChunkDataset, "batches", batches)

    return cut
