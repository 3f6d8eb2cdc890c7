"""Vision stand-ins on the CPU: SIFT matching throughput and the descriptor pyramid (JAX) vs its NumPy/SciPy twin.

Rows:
  sift_pair_plain      plain SIFT (affine_tilts=()): detect both images + match, 320x240
  sift_pair            the default matcher (half-ASIFT on image a, its detection memoised as in use): a Matcher call
  sift_affine_detect   the default's affine detection of image a, memo cleared each call (once per demonstration)
  sift_cached_demo     detect one image + match against cached (affine) demo features (candidate scoring)
  sift_cached_demo_plain  as sift_cached_demo, plain SIFT features
  sift_detect          SIFT detection + descriptors of one image
  sift_cached_demo_500 as sift_cached_demo_plain with a 500-keypoint budget
Summary ``tilt_matches``: correct matches (true homography, < 2 px) of a textured plane against its image after
the camera turns by 0-75 deg about the plane's vertical axis, plain SIFT vs the default matcher.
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

from obact_jax.vision import matching as _matching  # noqa: E402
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


def turned_plane(deg, f=300.0):
    """Homography (OpenCV pixels) from a fronto-parallel plane at depth 1 to its image after the camera turns by
    ``deg`` about the plane's vertical axis through the image centre."""
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    t = np.radians(deg)
    R = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    c = np.array([0.0, 0.0, 1.0])
    Hm = K @ (R + np.outer(c - R @ c, [0.0, 0.0, 1.0])) @ np.linalg.inv(K)
    return Hm / Hm[2, 2]


def tilt_matches(matchers, degrees):
    """deg -> {name: correct matches} on textured(5) against its turned image (inside the warped frame)."""
    a = textured(5)
    out = {}
    for deg in degrees:
        Hm = turned_plane(deg)
        b = cv2.warpPerspective(a, Hm, (W, H), flags=cv2.INTER_LINEAR)
        inside = cv2.warpPerspective(np.ones((H, W), np.float32), Hm, (W, H), flags=cv2.INTER_NEAREST) > 0.5
        row = {}
        for name, m in matchers.items():
            mt = m(a, b, None, inside)
            p = np.c_[np.asarray(mt.uv_a) - 0.5, np.ones(mt.size)] @ Hm.T
            err = np.linalg.norm(p[:, :2] / p[:, 2:] + 0.5 - np.asarray(mt.uv_b), axis=1)
            row[name] = int(np.sum(err < 2.0))
            row[name + "_matches"] = int(mt.size)
        out[str(deg)] = row
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    cfg = PyramidConfig()
    bench = Bench("vision", config={"height": H, "width": W, "pyramid": repr(cfg), "sift": repr(SiftMatcher())})

    a = textured(0)
    hmat = np.array([[1.03, 0.04, 5.0], [-0.03, 0.98, -4.0], [2e-5, -1e-5, 1.0]])
    b = cv2.warpPerspective(a, hmat, (W, H))
    plain, matcher = SiftMatcher(affine_tilts=()), SiftMatcher()
    bench.add("sift_pair_plain", time_fn(plain, (a, b), repeats=args.repeats), size=f"{W}x{H}",
              matches=plain(a, b).size)
    bench.add("sift_pair", time_fn(matcher, (a, b), repeats=args.repeats), size=f"{W}x{H}", matches=matcher(a, b).size)

    def affine_detect(img):
        _matching._AFFINE_CACHE.clear()
        return matcher.detect(img, affine=True)

    bench.add("sift_affine_detect", time_fn(affine_detect, (a,), repeats=args.repeats), size=f"{W}x{H}",
              copies=len(_matching.affine_views(matcher.affine_tilts)), keypoints=len(affine_detect(a)))
    fa = matcher.detect(a, affine=True)
    cached = lambda img: matcher.match_features(fa, matcher.detect(img))
    bench.add("sift_cached_demo", time_fn(cached, (b,), repeats=args.repeats), size=f"{W}x{H}",
              keypoints=len(fa))
    fa_plain = plain.detect(a)
    cached_plain = lambda img: plain.match_features(fa_plain, plain.detect(img))
    bench.add("sift_cached_demo_plain", time_fn(cached_plain, (b,), repeats=args.repeats), size=f"{W}x{H}",
              keypoints=len(fa_plain))
    bench.add("sift_detect", time_fn(matcher.detect, (b,), repeats=args.repeats), size=f"{W}x{H}")
    small = SiftMatcher(max_features=500, affine_tilts=())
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
    bench.ratio("sift_cached_demo", "sift_cached_demo_plain", label="affine / plain cost, cached demo")
    rows = {r["variant"]: r["median_s"] for r in bench.rows}
    summary = {
        "tilt_matches": tilt_matches({"plain": plain, "affine": matcher}, (0, 30, 45, 60, 70, 75)),
        "affine_detect_ms": 1e3 * rows["sift_affine_detect"],
        "sift_cached_pairs_per_s_plain": 1.0 / rows["sift_cached_demo_plain"],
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
        print(f"{k}: {v}" if isinstance(v, dict) else f"{k}: {v:.4g}")


if __name__ == "__main__":
    main()
