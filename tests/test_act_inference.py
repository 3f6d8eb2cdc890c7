"""ACT inference: temporal ensembling, plain chunk execution, the jitted policy step."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.imitation import act as A
from obact_jax.imitation.dataset import NormStats


def _act_temporal_agg_reference(chunks, k=0.01):
    """ACT's imitate_episodes.py temporal_agg, literally: a (T, T + K, A) table of every
    prediction, 'populated' rows found by non-zero entries, weights exp(-k i) oldest first."""
    t_max, kk, a = chunks.shape
    all_time = np.zeros((t_max, t_max + kk, a))
    out = []
    for t in range(t_max):
        all_time[t, t:t + kk] = chunks[t]
        cur = all_time[:, t]
        cur = cur[np.all(cur != 0, axis=1)]
        w = np.exp(-k * np.arange(len(cur)))
        w = w / w.sum()
        out.append((cur * w[:, None]).sum(0))
    return np.stack(out)


def test_temporal_ensemble_hand_computed():
    chunks = jnp.array([[[1.0], [2.0], [3.0]], [[10.0], [20.0], [30.0]], [[100.0], [200.0], [300.0]],
                        [[1000.0], [2000.0], [3000.0]]])
    state = A.ensemble_init(3, 1)
    got = []
    for c in chunks:
        a, state = A.temporal_ensemble(state, c)
        got.append(float(a[0]))
    e1, e2 = math.exp(-0.01), math.exp(-0.02)
    want = [
        1.0,
        (2.0 + 10.0 * e1) / (1 + e1),  # oldest (chunk 0) gets weight 1
        (3.0 + 20.0 * e1 + 100.0 * e2) / (1 + e1 + e2),
        (30.0 + 200.0 * e1 + 1000.0 * e2) / (1 + e1 + e2),  # chunk 0 has run out
    ]
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_temporal_ensemble_matches_act_reference_under_jit_scan():
    rng = np.random.default_rng(0)
    t_max, kk, a = 23, 6, 3
    chunks = rng.uniform(0.5, 2.0, (t_max, kk, a)) * rng.choice([-1, 1], (t_max, kk, a))
    ref = _act_temporal_agg_reference(chunks, k=0.05)

    @jax.jit
    def run(chunks):
        def body(s, c):
            act, s = A.temporal_ensemble(s, c, k=0.05)
            return s, act

        return jax.lax.scan(body, A.ensemble_init(kk, a), chunks)[1]

    np.testing.assert_allclose(np.asarray(run(jnp.asarray(chunks, jnp.float32))), ref, rtol=1e-5, atol=1e-5)


def test_chunk_execution_switches_every_horizon():
    chunks = jnp.arange(5 * 4 * 1, dtype=jnp.float32).reshape(5, 4, 1)
    state = A.chunk_init(4, 1)
    got, queries = [], []
    for t in range(7):
        queries.append(bool(A.chunk_needs_query(state, 3)))
        a, state = A.chunk_execute(state, chunks[t], 3) if t < 5 else A.chunk_execute(state, state.chunk, 3)
        got.append(float(a[0]))
    # queried at t=0 (chunk 0 -> 0,1,2) and t=3 (chunk 3 -> 12,13,14), t=6 (state.chunk reused -> 12)
    assert queries == [True, False, False, True, False, False, True]
    assert got == [0.0, 1.0, 2.0, 12.0, 13.0, 14.0, 12.0]


def test_policy_step_unnormalises_validates_and_compiles_once():
    cfg = A.tiny_config()
    params = A.act_init(jax.random.PRNGKey(0), cfg)
    stats = NormStats(jnp.array([1.0, -1.0]), jnp.array([2.0, 0.5]), jnp.array([0.3, 0.7]), jnp.array([3.0, 4.0]))
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 1, 64, 64, 3), dtype=np.uint8)
    proprio = rng.normal(size=(2, 2)).astype(np.float32)
    before = A._policy_chunk_jit._cache_size()
    got = A.policy_step(params, cfg, stats, images, proprio)
    # Reference: the same network with identity statistics on pre-normalised proprio,
    # unnormalised by hand (same shapes and pytree structure: no second compile).
    ident = NormStats(jnp.zeros(2), jnp.ones(2), jnp.zeros(2), jnp.ones(2))
    norm_p = ((proprio - np.array([1.0, -1.0])) / np.array([2.0, 0.5])).astype(np.float32)
    ref = A.policy_step(params, cfg, ident, images, norm_p)
    np.testing.assert_allclose(got, ref * stats.action_std + stats.action_mean, rtol=1e-4, atol=1e-4)
    assert not np.allclose(got, ref, atol=1e-3)
    A.policy_step(params, cfg, stats, images, proprio + 1.0)
    assert A._policy_chunk_jit._cache_size() == before + 1
    with pytest.raises(ValueError, match="images"):
        A.policy_step(params, cfg, stats, images[:, :, :32], proprio)
    with pytest.raises(ValueError, match="proprio"):
        A.policy_step(params, cfg, stats, images, proprio[:, :1])
    with pytest.raises(ValueError, match="proprio"):
        A.policy_step(params, cfg, stats, images, proprio * np.nan)
