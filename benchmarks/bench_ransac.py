"""procrustes_ransac: jitted JAX (all hypotheses vmapped) vs a NumPy loop of the same algorithm.

2,000 correspondences, 50 % outliers, 256 hypotheses of 4 points, 2 refits.
Run: python benchmarks/bench_ransac.py [--repeats N]
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import Bench, time_fn  # noqa: E402

from obact_jax.geometry import SE3, procrustes_ransac  # noqa: E402


def kabsch_np(src, dst, w):
    w = w / max(w.sum(), 1e-12)
    ms, md = (src * w[:, None]).sum(0), (dst * w[:, None]).sum(0)
    cov = ((dst - md) * w[:, None]).T @ (src - ms)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    r = u @ np.diag([1.0, 1.0, d]) @ vt
    return r, md - r @ ms


def ransac_np(rng, src, dst, num_hypotheses, sample_size, thr, refits):
    """The same algorithm as a loop: MSAC cost (squared residuals truncated at thr^2), refits kept if cheaper."""
    n = len(src)
    thr_sq = thr**2
    cost = lambda r, t: float(np.minimum(np.sum((src @ r.T + t - dst) ** 2, -1), thr_sq).sum())  # noqa: E731
    best, best_cost = None, np.inf
    for _ in range(num_hypotheses):
        ids = rng.choice(n, sample_size, replace=False)
        r, t = kabsch_np(src[ids], dst[ids], np.ones(sample_size))
        c = cost(r, t)
        if c < best_cost:
            best, best_cost = (r, t), c
    r, t = best
    for _ in range(refits):
        inl = np.sum((src @ r.T + t - dst) ** 2, -1) < thr_sq
        r2, t2 = kabsch_np(src, dst, inl.astype(float))
        c2 = cost(r2, t2)
        if c2 <= best_cost:
            r, t, best_cost = r2, t2, c2
    inl = np.sum((src @ r.T + t - dst) ** 2, -1) < thr_sq
    return r, t, inl


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--hypotheses", type=int, default=256)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n = args.n
    src = rng.normal(size=(n, 3)).astype(np.float32) * 0.1
    T = SE3.exp(jnp.array([0.05, -0.02, 0.03, 0.2, -0.1, 0.3]))
    dst = np.array(T @ src)
    out = rng.random(n) < 0.5
    dst[out] = rng.normal(size=(out.sum(), 3)) * 0.1
    thr = 0.005

    bench = Bench("ransac", config={"n": n, "hypotheses": args.hypotheses, "sample_size": 4, "outliers": 0.5})
    key = jax.random.key(0)
    src_j, dst_j = jnp.asarray(src), jnp.asarray(dst)

    def jax_call():
        return procrustes_ransac(key, src_j, dst_j, num_hypotheses=args.hypotheses, inlier_threshold=thr)

    r_jax = time_fn(jax_call, repeats=args.repeats)
    bench.add("jax_jit", r_jax, n=n)
    r_np = time_fn(lambda: ransac_np(np.random.default_rng(1), src, dst, args.hypotheses, 4, thr, 2),
                   repeats=max(3, args.repeats // 4))
    bench.add("numpy_loop", r_np, n=n)
    bench.ratio("numpy_loop", "jax_jit", n=n)
    Tj, inl, cnt, valid = jax_call()
    r, t, inl_np = ransac_np(np.random.default_rng(1), src, dst, args.hypotheses, 4, thr, 2)
    bench.finish(extra={"check": {"jax_inliers": int(cnt), "numpy_inliers": int(inl_np.sum()),
                                  "true_inliers": int((~out).sum()), "jax_valid": bool(valid)}})


if __name__ == "__main__":
    main()
