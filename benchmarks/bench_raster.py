"""Tile rasteriser vs the dense reference: forward and forward+backward, one view and a batch of views.

    .venv/bin/python benchmarks/bench_raster.py                 # CPU defaults
    JAX_PLATFORMS=cuda python benchmarks/bench_raster.py --batches 1 16 64 --out-dir $OUT

Scenes: N random Gaussians in a 2 m cube seen from 3.5 m (anisotropic, random rotations, opacity
0.5), sizes shrinking like N^(-1/3) so the image coverage is similar for every N.  The tile capacity
is set per configuration to the largest per-tile count (rounded up to 256), so nothing overflows and
both renderers compute the same image (checked: max |rgb difference| is recorded).
forward+backward = gradient of a weighted rgb sum w.r.t. every Gaussian parameter and the pose tangent.
Dense configurations whose Gaussian-pixel pair count exceeds a budget are skipped with the reason
recorded (they take minutes and several GB on the 2-core CPU).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from harness import Bench, machine_info, time_fn, write_json  # noqa: E402

from obact_jax.geometry import SE3, Camera, look_at  # noqa: E402
from obact_jax.splat import Gaussians, RenderConfig, project_gaussians, render, render_dense  # noqa: E402


def make_scene(n: int, seed: int = 0) -> Gaussians:
    rng = np.random.default_rng(seed)
    size = (50000.0 / n) ** (1.0 / 3.0)
    scales = np.exp(rng.uniform(np.log(0.005), np.log(0.02), (n, 3))) * size
    g = Gaussians.from_points(
        rng.uniform(-1, 1, (n, 3)).astype(np.float32), rng.uniform(0, 1, (n, 3)).astype(np.float32),
        scales=scales.astype(np.float32), opacity=0.5, quats=rng.normal(size=(n, 4)).astype(np.float32),
    )
    return g


def make_poses(batch: int) -> SE3:
    ang = np.linspace(0, 2 * np.pi, batch, endpoint=False) if batch > 1 else np.zeros(1)
    eyes = np.stack([3.5 * np.sin(ang), -3.5 * np.cos(ang), 0.4 * np.cos(3 * ang)], -1)
    poses = look_at(jnp.asarray(eyes, jnp.float32), jnp.zeros(3)).inverse()
    return poses if batch > 1 else poses[0]


def required_capacity(g: Gaussians, cam: Camera, poses: SE3, ts: int = 16) -> int:
    """Largest per-tile overlap count over the views, rounded up to a multiple of 256.

    Tile (ty, tx) count = sum_i [y-overlap(ty, i)] [x-overlap(tx, i)]: one matrix product per view.
    """
    flat = SE3(poses.wxyz_xyz.reshape(-1, 7))
    x0 = np.arange(0, cam.width, ts, dtype=np.float32)[:, None]
    y0 = np.arange(0, cam.height, ts, dtype=np.float32)[:, None]
    best = 1
    for i in range(flat.batch_shape[0]):
        p = project_gaussians(g, cam, flat[i], sh_degree=0)
        mu, r, v = np.asarray(p.means2d), np.asarray(p.radii), np.asarray(p.valid)
        ox = ((mu[:, 0] + r > x0) & (mu[:, 0] - r < x0 + ts) & v).astype(np.float32)  # (n_tx, N)
        oy = ((mu[:, 1] + r > y0) & (mu[:, 1] - r < y0 + ts)).astype(np.float32)  # (n_ty, N)
        best = max(best, int(np.max(oy @ ox.T)))
    return int(256 * math.ceil(best / 256))


def build_fns(g, cam, poses, capacity, dense_chunk):
    h, w = cam.height, cam.width
    weights = jnp.asarray(np.random.default_rng(1).normal(size=(h, w, 3)), jnp.float32)
    delta0 = jnp.zeros((*poses.batch_shape, 6), jnp.float32)

    settings = RenderConfig(tile_capacity=capacity)

    def tile_img(g, T):
        return render(g, cam, T, config=settings)

    def dense_img(g, T):
        return render_dense(g, cam, T, pixel_chunk=dense_chunk)

    def make(renderer):
        def fwd(g, T):
            out = renderer(g, T)
            return out.rgb, out.num_overflow

        fwd = jax.jit(fwd)

        def loss(g, d):
            T = poses @ SE3.exp(d)
            return jnp.sum(renderer(g, T).rgb * weights)

        bwd = jax.jit(jax.grad(loss, argnums=(0, 1)))
        return fwd, bwd

    return make(tile_img), make(dense_img), delta0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ns", type=int, nargs="+", default=[1000, 10000, 50000])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dense-fwd-pairs", type=float, default=1.0e9,
                    help="skip dense forward above this many Gaussian-pixel pairs (N*H*W*views)")
    ap.add_argument("--dense-bwd-pairs", type=float, default=3.0e8)
    ap.add_argument("--out-dir", default=None)
    ap.add_argument("--name", default="raster")
    args = ap.parse_args()

    platform = jax.default_backend()
    # the render policy actually used (tile batch, chunk, pose batching) beside the JAX platform
    policy = RenderConfig().resolved()
    bench = Bench(args.name, config=vars(args) | {"platform": platform, "render_policy": dict(
        platform=policy.platform, tile_batch_at_k512=policy.tile_batch, chunk=policy.chunk,
        pose_batching=policy.pose_batching)}, out_dir=args.out_dir)
    checks = []
    for n in args.ns:
        g = make_scene(n)
        for size in args.sizes:
            cam = Camera.from_fovy(50.0, size, size)
            for batch in args.batches:
                try:
                    poses = make_poses(batch)
                    cap = required_capacity(g, cam, poses)
                    (t_fwd, t_bwd), (d_fwd, d_bwd), delta0 = build_fns(g, cam, poses, cap, dense_chunk=1024)
                    pairs = float(n) * size * size * batch
                    params = dict(n=n, size=size, batch=batch)
                    reps = args.repeats if pairs < 2e8 or platform != "cpu" else max(2, args.repeats // 2)
                    t0 = time.perf_counter()
                    bench.add("tile_fwd", time_fn(t_fwd, (g, poses), repeats=reps), capacity=cap, **params)
                    rgb_t, ovf = t_fwd(g, poses)
                    overflow = int(jnp.sum(ovf))
                    bench.add("tile_fwd_bwd", time_fn(t_bwd, (g, delta0), repeats=reps), capacity=cap, **params)
                    dense_ok = pairs <= args.dense_fwd_pairs
                    if dense_ok:
                        dreps = 1 if pairs > 1e8 and platform == "cpu" else reps
                        bench.add("dense_fwd", time_fn(d_fwd, (g, poses), repeats=dreps), **params)
                        err = float(jnp.abs(rgb_t - d_fwd(g, poses)[0]).max())
                        checks.append(dict(**params, capacity=cap, overflow=overflow, max_abs_rgb_diff=err))
                        bench.ratio("dense_fwd", "tile_fwd", label="fwd speed-up", **params)
                    else:
                        bench.skip("dense_fwd", f"{pairs:.2g} Gaussian-pixel pairs > budget {args.dense_fwd_pairs:.2g} "
                                   f"(minutes on this {platform})", **params)
                        checks.append(dict(**params, capacity=cap, overflow=overflow, max_abs_rgb_diff=None))
                    if pairs <= args.dense_bwd_pairs:
                        dreps = 1 if pairs > 1e8 and platform == "cpu" else reps
                        bench.add("dense_fwd_bwd", time_fn(d_bwd, (g, delta0), repeats=dreps), **params)
                        bench.ratio("dense_fwd_bwd", "tile_fwd_bwd", label="fwd+bwd speed-up", **params)
                    else:
                        bench.skip("dense_fwd_bwd", f"{pairs:.2g} Gaussian-pixel pairs > budget "
                                   f"{args.dense_bwd_pairs:.2g} (minutes on this {platform})", **params)
                except Exception as e:  # e.g. out of device memory: record it and go on
                    bench.skip("config", f"failed: {type(e).__name__}: {str(e)[:300]}", n=n, size=size, batch=batch)
                    print(f"n={n} size={size} batch={batch} failed: {type(e).__name__}", flush=True)
                    t0 = time.perf_counter()
                # Partial results survive an interrupted run (e.g. a device time limit).
                write_json(os.path.join(bench.out_dir, f"{bench.name}.partial.json"),
                           {"benchmark": bench.name, "machine": machine_info(), "config": bench.config,
                            "rows": bench.rows, "ratios": bench.ratios, "skipped": bench.skipped,
                            "checks": checks})
                print(f"[{time.strftime('%H:%M:%S')}] n={n} size={size} batch={batch} "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)
    bench.finish(extra={"checks": checks})


if __name__ == "__main__":
    main()
