"""Vision stand-ins on the CPU: SIFT matching throughput and the descriptor pyramid (JAX) vs its NumPy/SciPy twin.

Rows:
  sift_pair            detect both images + match (the Matcher call), 320x240
  sift_cached_demo     detect one image + match against cached demo features (candidate scoring)
  sift_detect          SIFT detection + descriptors of one image
  sift_cached_demo_500 as sift_cached_demo with a 500-keypoint budget
  pyramid_numpy        descriptor_pyramid_reference (SciPy gaussian_filter1d), one image
  pyramid_jax_fwd      jitted descriptor_pyramid, one image
  pyramid_jax_fwd_b8   jitted, a batch of 8 images (time per call; per-image = /8)
  pyramid_jax_fwd_bwd  jitted value_and_grad of masked cosine similarity w.r.t. the image, one image
Run: python benchmarks/bench_vision.py [--repeats N]
"""

from __future__ import annotations

import argparse
import os
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import Bench, time_fn  # noqa: E402

from obact_jax.vision import (  # noqa: E402
    PyramidConfig,
    SiftMatcher,
    cosine_similarity,
    descriptor_pyramid,
    descriptor_pyramid_reference,
)

H, W = 240, 320


def textured(seed):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.random((H // 4, W // 4, 3)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    for _ in range(60):
        c = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        cv2.circle(img, c, int(rng.integers(3, 18)), tuple(float(x) for x in rng.random(3)), -1)
    return np.clip(img, 0, 1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    cfg = PyramidConfig()
    bench = Bench("vision", config={"height": H, "width": W, "pyramid": repr(cfg), "sift": repr(SiftMatcher())})

    a = textured(0)
    hmat = np.array([[1.03, 0.04, 5.0], [-0.03, 0.98, -4.0], [2e-5, -1e-5, 1.0]])
    b = cv2.warpPerspective(a, hmat, (W, H))
    matcher = SiftMatcher()
    n_matches = matcher(a, b).size
    bench.add("sift_pair", time_fn(matcher, (a, b), repeats=args.repeats), size=f"{W}x{H}", matches=n_matches)
    fa = matcher.detect(a)
    cached = lambda img: matcher.match_features(fa, matcher.detect(img))
    bench.add("sift_cached_demo", time_fn(cached, (b,), repeats=args.repeats), size=f"{W}x{H}",
              keypoints=len(fa))
    bench.add("sift_detect", time_fn(matcher.detect, (b,), repeats=args.repeats), size=f"{W}x{H}")
    small = SiftMatcher(max_features=500)
    fa_small = small.detect(a)
    cached_small = lambda img: small.match_features(fa_small, small.detect(img))
    bench.add("sift_cached_demo_500", time_fn(cached_small, (b,), repeats=args.repeats), size=f"{W}x{H}",
              keypoints=len(fa_small), matches=small(a, b).size)

    img = jnp.asarray(b)
    demo_feat = descriptor_pyramid(jnp.asarray(a), cfg)
    mask = jnp.zeros((H, W), jnp.float32).at[40:200, 60:260].set(1.0)
    fwd = jax.jit(lambda x: descriptor_pyramid(x, cfg))
    batch = jnp.stack([img] * 8)

    @jax.jit
    def fwd_bwd(x):
        f = lambda y: cosine_similarity(descriptor_pyramid(y * mask[..., None], cfg), demo_feat, mask, mask)
        return jax.value_and_grad(f)(x)

    # the twin agrees (checked here too so the timing compares the same computation)
    err = float(np.max(np.abs(np.asarray(fwd(img)) - descriptor_pyramid_reference(np.asarray(img), cfg))))
    bench.add("pyramid_numpy", time_fn(descriptor_pyramid_reference, (np.asarray(img), cfg), repeats=args.repeats),
              batch=1)
    bench.add("pyramid_jax_fwd", time_fn(fwd, (img,), repeats=args.repeats), batch=1)
    bench.add("pyramid_jax_fwd_b8", time_fn(fwd, (batch,), repeats=args.repeats), batch=8)
    bench.add("pyramid_jax_fwd_bwd", time_fn(fwd_bwd, (img,), repeats=args.repeats), batch=1)
    bench.ratio("pyramid_numpy", "pyramid_jax_fwd", label="jax fwd speed-up over numpy/scipy")
    bench.ratio("pyramid_jax_fwd_bwd", "pyramid_jax_fwd", label="fwd+bwd cost / fwd cost")
    bench.ratio("sift_pair", "sift_cached_demo", label="cached demo speed-up")
    rows = {r["variant"]: r["median_s"] for r in bench.rows}
    summary = {
        "sift_pairs_per_s": 1.0 / rows["sift_pair"],
        "sift_cached_pairs_per_s": 1.0 / rows["sift_cached_demo"],
        "sift_cached_pairs_per_s_500_features": 1.0 / rows["sift_cached_demo_500"],
        "sift_detect_ms": 1e3 * rows["sift_detect"],
        "pyramid_jax_fwd_ms_per_image": 1e3 * rows["pyramid_jax_fwd"],
        "pyramid_jax_fwd_b8_ms_per_image": 1e3 * rows["pyramid_jax_fwd_b8"] / 8,
        "pyramid_jax_fwd_bwd_ms_per_image": 1e3 * rows["pyramid_jax_fwd_bwd"],
        "pyramid_numpy_ms_per_image": 1e3 * rows["pyramid_numpy"],
        "numpy_over_jax_fwd": rows["pyramid_numpy"] / rows["pyramid_jax_fwd"],
        "numpy_over_jax_fwd_b8_per_image": rows["pyramid_numpy"] / (rows["pyramid_jax_fwd_b8"] / 8),
        "max_abs_diff_jax_vs_numpy": err,
    }
    # the shared CPU is noisy: ratios of the fastest repeats are a useful second opinion
    mins = {r["variant"]: r["min_s"] for r in bench.rows}
    summary["numpy_over_jax_fwd_min"] = mins["pyramid_numpy"] / mins["pyramid_jax_fwd"]
    summary["fwd_bwd_over_fwd_min"] = mins["pyramid_jax_fwd_bwd"] / mins["pyramid_jax_fwd"]
    bench.finish(extra={"summary": summary})
    for k, v in summary.items():
        print(f"{k}: {v:.4g}")


if __name__ == "__main__":
    main()
