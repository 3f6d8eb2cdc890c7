"""Tile rasteriser vs the dense reference: forward and forward+backward, one view and a batch of views.

    .venv/bin/python benchmarks/bench_raster.py                 # CPU defaults
    JAX_PLATFORMS=cuda python benchmarks/bench_raster.py --batches 1 16 64 --out-dir $OUT

Scenes: N random Gaussians in a 2 m cube seen from 3.5 m (anisotropic, random rotations, opacity
0.5), sizes shrinking like N^(-1/3) so the image coverage is similar for every N.  The tile capacity
is set per configuration to the largest per-tile count (rounded up to 256), so nothing overflows and
both renderers compute the same image (checked: max |rgb difference| is recorded).
forward+backward = gradient of a weighted rgb sum w.r.t. every Gaussian parameter and the pose tangent.
The scaling suite also times the sort binning (``binning="sort"``: exact per-tile ranges, no capacity) as
sort_fwd / sort_fwd_bwd, with sort/capacity ratios (``--no-sort`` leaves it out).
Dense configurations whose Gaussian-pixel pair count exceeds a budget are skipped with the reason
recorded (they take minutes and several GB on the 2-core CPU).

Suite "pick_mug" (``--suites pick_mug``): the active-vision loop's three render workloads on a real
Pick Mug scene (``benchmarks/data/pick_mug_scene.npz``: 4000 fitted Gaussians, 112x84, tile capacity
1024), the earlier CPU path ("old": backend "jax_remat", tile_test "square", chunk 128) beside the
current default ("new", capacity binning) and the sort binning ("sort", ``binning="sort"``), with old/new
and sort/new ratios (> 1: sort is slower):
  fit_step: forward+backward over the fit's 3 views (lax.map), gradient w.r.t. every Gaussian parameter
    of an rgb + depth loss (the fit's loss terms apart, the render work of one ``splat.fit`` step);
  cand24: forward renders of 24 candidate poses (one batched call, poses mapped);
  pose_grad: forward+backward of one view w.r.t. an SE(3) tangent (one refinement step's render).
Checks: max |rgb - dense| for old and new, and the relative gradient difference new vs old.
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
from obact_jax.splat.rasterize import bin_tiles  # noqa: E402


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
    sort_settings = RenderConfig(binning="sort")

    def tile_img(g, T):
        return render(g, cam, T, config=settings)

    def sort_img(g, T):
        return render(g, cam, T, config=sort_settings)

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

    return make(tile_img), make(dense_img), delta0, make(sort_img)


PICK_MUG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "pick_mug_scene.npz")
OLD_CPU_PATH = dict(backend="jax_remat", tile_test="square", chunk=128)


def load_pick_mug(path: str = PICK_MUG):
    """The committed Pick Mug scene: (Gaussians, candidate Camera, (24,) candidate T_cam_world,
    fit-view Cameras as (3, 4) intrinsics, (3,) fit-view T_cam_world)."""
    z = np.load(path)
    g = Gaussians(*(jnp.asarray(z[k]) for k in ("means", "log_scales", "quats", "opacity_logits", "sh", "features")))
    w, h = (int(v) for v in z["image_size"])
    fx, fy, cx, cy = (jnp.float32(v) for v in z["intrinsics"])
    return (g, Camera(fx, fy, cx, cy, w, h), SE3(jnp.asarray(z["T_cam_world_candidates"])),
            jnp.asarray(z["fit_view_intrinsics"]), SE3(jnp.asarray(z["T_cam_world_fit_views"])))


def pick_mug_suite(bench: Bench, repeats: int) -> dict:
    g, cam, cands, fit_intr, fit_poses = load_pick_mug()
    h, w = cam.height, cam.width
    rng = np.random.default_rng(1)
    wr = jnp.asarray(rng.normal(size=(3, h, w, 3)), jnp.float32)
    wd = jnp.asarray(rng.normal(size=(3, h, w)), jnp.float32)
    configs = {"old": RenderConfig(tile_capacity=1024, **OLD_CPU_PATH), "new": RenderConfig(tile_capacity=1024),
               "sort": RenderConfig(binning="sort")}
    fns = {}
    for name, rc in configs.items():
        def fit_loss(g, rc=rc):
            def view(args):
                intr, T, a, b = args
                out = render(g, Camera(intr[0], intr[1], intr[2], intr[3], w, h), T, config=rc)
                return jnp.sum(out.rgb * a) + 0.5 * jnp.sum(out.depth * b)
            return jnp.sum(jax.lax.map(view, (fit_intr, fit_poses, wr, wd)))

        def pose_loss(d, rc=rc):
            out = render(g, cam, cands[0] @ SE3.exp(d), config=rc)
            return jnp.sum(out.rgb * wr[0]) + 0.5 * jnp.sum(out.depth * wd[0])

        fns[name] = dict(fit_step=jax.jit(jax.grad(fit_loss)),
                         cand24=jax.jit(lambda T, rc=rc: render(g, cam, T, config=rc).rgb),
                         pose_grad=jax.jit(jax.grad(pose_loss)))
    args = dict(fit_step=(g,), cand24=(cands,), pose_grad=(jnp.zeros(6, jnp.float32),))
    # old and new alternate, so a shared machine's load falls on both alike
    for work in ("fit_step", "cand24", "pose_grad"):
        for name in ("old", "new", "sort"):
            bench.add(f"{work}_{name}", time_fn(fns[name][work], args[work], repeats=repeats), suite="pick_mug",
                      n=int(g.means.shape[0]), size=f"{w}x{h}")
        bench.ratio(f"{work}_old", f"{work}_new", label=f"{work} old/new", suite="pick_mug")
        bench.ratio(f"{work}_sort", f"{work}_new", label=f"{work} sort/new (capacity)", suite="pick_mug")
    dense = render_dense(g, cam, cands[:4]).rgb
    checks = {f"max_abs_rgb_vs_dense_{k}": float(jnp.abs(fns[k]["cand24"](cands)[:4] - dense).max()) for k in fns}
    for work in ("fit_step", "pose_grad"):
        new, old, srt = (jax.tree_util.tree_leaves(fns[k][work](*args[work])) for k in ("new", "old", "sort"))
        checks[f"{work}_grad_rel_diff"] = max(float(jnp.abs(a - b).max() / jnp.abs(b).max()) for a, b in zip(new, old))
        checks[f"{work}_grad_rel_diff_sort"] = max(float(jnp.abs(a - b).max() / jnp.abs(b).max())
                                                   for a, b in zip(srt, new))
    proj = [project_gaussians(g, cam, cands[i], sh_degree=g.sh_degree) for i in range(4)]
    for test in ("square", "ellipse"):
        checks[f"pairs_per_view_{test}"] = float(np.mean([int(jnp.sum(bin_tiles(
            p, w, h, 16, 4000, 8, tile_test=test)[0] < g.means.shape[0])) for p in proj]))
    return checks


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--suites", nargs="+", choices=["scaling", "pick_mug"], default=["scaling", "pick_mug"])
    ap.add_argument("--ns", type=int, nargs="+", default=[1000, 10000, 50000])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dense-fwd-pairs", type=float, default=1.0e9,
                    help="skip dense forward above this many Gaussian-pixel pairs (N*H*W*views)")
    ap.add_argument("--dense-bwd-pairs", type=float, default=3.0e8)
    ap.add_argument("--no-sort", dest="sort", action="store_false",
                    help="scaling suite: leave out the sort binning (binning='sort') rows")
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
    if "pick_mug" in args.suites:
        checks.append({"suite": "pick_mug", **pick_mug_suite(bench, args.repeats)})
        print(bench.table(), flush=True)
    for n in (args.ns if "scaling" in args.suites else []):
        g = make_scene(n)
        for size in args.sizes:
            cam = Camera.from_fovy(50.0, size, size)
            for batch in args.batches:
                try:
                    poses = make_poses(batch)
                    cap = required_capacity(g, cam, poses)
                    (t_fwd, t_bwd), (d_fwd, d_bwd), delta0, (s_fwd, s_bwd) = build_fns(g, cam, poses, cap,
                                                                                       dense_chunk=1024)
                    pairs = float(n) * size * size * batch
                    params = dict(n=n, size=size, batch=batch)
                    reps = args.repeats if pairs < 2e8 or platform != "cpu" else max(2, args.repeats // 2)
                    t0 = time.perf_counter()
                    bench.add("tile_fwd", time_fn(t_fwd, (g, poses), repeats=reps), capacity=cap, **params)
                    rgb_t, ovf = t_fwd(g, poses)
                    overflow = int(jnp.sum(ovf))
                    sort_err = None
                    bench.add("tile_fwd_bwd", time_fn(t_bwd, (g, delta0), repeats=reps), capacity=cap, **params)
                    if args.sort:  # the sort binning beside the capacity one, same scene and poses
                        bench.add("sort_fwd", time_fn(s_fwd, (g, poses), repeats=reps), **params)
                        bench.add("sort_fwd_bwd", time_fn(s_bwd, (g, delta0), repeats=reps), **params)
                        bench.ratio("sort_fwd", "tile_fwd", label="fwd sort/capacity", **params)
                        bench.ratio("sort_fwd_bwd", "tile_fwd_bwd", label="fwd+bwd sort/capacity", **params)
                        sort_err = float(jnp.abs(s_fwd(g, poses)[0] - rgb_t).max())
                    dense_ok = pairs <= args.dense_fwd_pairs
                    if dense_ok:
                        dreps = 1 if pairs > 1e8 and platform == "cpu" else reps
                        bench.add("dense_fwd", time_fn(d_fwd, (g, poses), repeats=dreps), **params)
                        err = float(jnp.abs(rgb_t - d_fwd(g, poses)[0]).max())
                        checks.append(dict(**params, capacity=cap, overflow=overflow, max_abs_rgb_diff=err,
                                           max_abs_rgb_sort_vs_capacity=sort_err))
                        bench.ratio("dense_fwd", "tile_fwd", label="fwd speed-up", **params)
                    else:
                        bench.skip("dense_fwd", f"{pairs:.2g} Gaussian-pixel pairs > budget {args.dense_fwd_pairs:.2g} "
                                   f"(minutes on this {platform})", **params)
                        checks.append(dict(**params, capacity=cap, overflow=overflow, max_abs_rgb_diff=None,
                                           max_abs_rgb_sort_vs_capacity=sort_err))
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
