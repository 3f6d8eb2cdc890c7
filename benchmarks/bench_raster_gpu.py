"""Our rasteriser against gsplat 1.5.3 on one GPU: the same scenes, poses and work, side by side.

    benchmarks/raster_gpu.sh                        # on the GPU machine: both phases, then the table
    python benchmarks/bench_raster_gpu.py --phase gsplat --out-dir $OUT    # torch + gsplat only
    python benchmarks/bench_raster_gpu.py --phase ours --out-dir $OUT      # JAX only; reads gsplat's rows

Variants (ours): "capacity" (binning="capacity", capacity = the largest per-tile count rounded up to 256,
so nothing is dropped), "sort" (binning="sort", pure-JAX compositor), "pallas" (binning="sort", the
Triton kernels); gsplat: ``gsplat.rasterization`` (packed, classic, render_mode "RGB+ED": rgb and
expected depth, the 4 channels ours composites).  Scenes are ``bench_raster.make_scene`` (N random
anisotropic Gaussians, opacity 0.5) seen by ``bench_raster.make_poses`` (views on a 3.5 m ring),
fov 50 deg, colours = the SH DC term given to gsplat as RGB.  forward = rgb + depth of every view;
forward+backward = the gradient of a weighted rgb sum w.r.t. every Gaussian parameter and the view poses
(ours: SE(3) tangents; gsplat: the view matrices).  Compile (first call) apart, medians of
``--repeats`` timed calls.  The PSNR of our rgb against gsplat's shows it is the same work.

The two phases run in two processes (torch and JAX each take the GPU's memory their own way); gsplat's
phase runs first and leaves its rows in --out-dir and its images in --img-dir; each row is written when done (atomic JSON),
so a run cut by its time limit keeps what it did.  Rows come in priority order (the 50k x 64 x 128 goal
first) and stop at --budget-s.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

# (N, views, size) in the order they run: the goal first, then the rest of the grid
GRID = [(50000, 64, 128), (50000, 1, 128), (50000, 64, 256), (10000, 64, 128), (200000, 64, 128),
        (50000, 1, 256), (10000, 1, 128), (200000, 1, 128), (10000, 64, 256), (200000, 64, 256),
        (10000, 1, 256), (200000, 1, 256)]


def _key(n, views, size):
    return f"n{n}_v{views}_s{size}"


def write_json(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def scene_arrays(n, views, size):
    """NumPy arrays of the scene and cameras both libraries render: Gaussians, (V, 4, 4) world->camera
    matrices (OpenCV), (3, 3) intrinsics, (N, 3) RGB."""
    import jax
    import jax.numpy as jnp

    from bench_raster import make_poses, make_scene
    from obact_jax.geometry import Camera
    from obact_jax.splat import eval_sh

    with jax.default_device(jax.devices("cpu")[0]):
        g = make_scene(n)
        poses = make_poses(views)
        mats = np.asarray(poses.as_matrix()).reshape(views, 4, 4)
        cam = Camera.from_fovy(50.0, size, size)
        rgb = np.asarray(eval_sh(g.sh, jnp.zeros((n, 3)).at[:, 2].set(1.0), 0))
    K = np.array([[float(cam.fx), 0, float(cam.cx)], [0, float(cam.fy), float(cam.cy)], [0, 0, 1]], np.float32)
    return g, mats.astype(np.float32), K, rgb.astype(np.float32)


def median_time(fn, repeats, sync):
    t0 = time.perf_counter()
    fn()
    sync()
    compile_s = time.perf_counter() - t0
    fn()
    sync()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t)
    return compile_s, statistics.median(times)


def phase_gsplat(args, grid, out):
    import torch
    from gsplat import rasterization

    dev = torch.device("cuda")
    rows = []
    t_start = time.perf_counter()
    for n, views, size in grid:
        if time.perf_counter() - t_start > args.budget_s:
            rows.append(dict(key=_key(n, views, size), skipped="budget"))
            continue
        g, mats, K, rgb = scene_arrays(n, views, size)
        t = lambda a: torch.tensor(np.asarray(a), device=dev, dtype=torch.float32)  # noqa: E731
        means, quats, scales = t(g.means), t(g.quats), torch.exp(t(g.log_scales))
        opac = torch.sigmoid(t(g.opacity_logits))
        colors = t(rgb)
        viewmats, Ks = t(mats), t(K)[None].expand(views, 3, 3).contiguous()
        w = torch.randn(views, size, size, 3, device=dev, generator=torch.Generator(dev).manual_seed(1))

        def fwd(viewmats=viewmats, means=means, quats=quats, scales=scales, opac=opac, colors=colors):
            out, _, _ = rasterization(means, quats, scales, opac, colors, viewmats, Ks, size, size,
                                      render_mode="RGB+ED", packed=True)
            return out

        params = [p.clone().requires_grad_(True) for p in (means, quats, scales, opac, colors, viewmats)]

        def fwd_bwd():
            out = fwd(viewmats=params[5], means=params[0], quats=params[1], scales=params[2], opac=params[3],
                      colors=params[4])
            (out[..., :3] * w).sum().backward()
            return params[0].grad

        sync = torch.cuda.synchronize
        with torch.no_grad():
            c_f, m_f = median_time(fwd, args.repeats, sync)
            img = fwd()[..., :3].clamp(0, 1).cpu().numpy()
        c_b, m_b = median_time(fwd_bwd, args.repeats, sync)
        np.save(os.path.join(args.img_dir, f"gsplat_{_key(n, views, size)}.npy"), img.astype(np.float16))
        rows.append(dict(key=_key(n, views, size), n=n, views=views, size=size, fwd_ms=1e3 * m_f,
                         fwd_bwd_ms=1e3 * m_b, compile_fwd_s=c_f, compile_fwd_bwd_s=c_b))
        write_json(os.path.join(out, "raster_gpu_gsplat.json"),
                   dict(card=torch.cuda.get_device_name(), torch=torch.__version__, rows=rows))
        print(f"gsplat {_key(n, views, size)} fwd {1e3 * m_f:.2f} ms fwd+bwd {1e3 * m_b:.2f} ms", flush=True)


def phase_ours(args, grid, out):
    import jax
    import jax.numpy as jnp

    from bench_raster import make_poses, required_capacity
    from obact_jax.geometry import SE3, Camera
    from obact_jax.splat import RenderConfig, render

    dev = jax.devices()[0]
    gpath = os.path.join(out, "raster_gpu_gsplat.json")
    gs = {r["key"]: r for r in json.load(open(gpath))["rows"] if "fwd_ms" in r} if os.path.exists(gpath) else {}
    rows = []
    t_start = time.perf_counter()
    for n, views, size in grid:
        g, _, _, _ = scene_arrays(n, views, size)
        g = jax.device_put(g, dev)
        poses = make_poses(views)
        cam = Camera.from_fovy(50.0, size, size)
        key = _key(n, views, size)
        ref = os.path.join(args.img_dir, f"gsplat_{key}.npy")
        ref = np.load(ref).astype(np.float32).reshape(views, size, size, 3) if os.path.exists(ref) else None
        weights = jax.random.normal(jax.random.key(1), (*poses.batch_shape, size, size, 3))
        delta0 = jnp.zeros((*poses.batch_shape, 6))
        variants = {"pallas": RenderConfig(backend="pallas"), "sort": RenderConfig(binning="sort")}
        variants["capacity"] = RenderConfig(binning="capacity", tile_capacity=required_capacity(g, cam, poses))
        for name in args.variants:
            if time.perf_counter() - t_start > args.budget_s:
                rows.append(dict(key=key, variant=name, skipped="budget"))
                continue
            cfg = variants[name]
            row = dict(key=key, variant=name, n=n, views=views, size=size, card=dev.device_kind)
            try:
                fwd = jax.jit(lambda g, T, cfg=cfg: (lambda o: (o.rgb, o.depth))(render(g, cam, T, config=cfg)))
                grad = jax.jit(jax.grad(lambda g, d, cfg=cfg: jnp.sum(
                    render(g, cam, poses @ SE3.exp(d), config=cfg).rgb * weights), argnums=(0, 1)))
                sync = lambda: None  # noqa: E731  (each call below ends in block_until_ready)
                c_f, m_f = median_time(lambda: jax.block_until_ready(fwd(g, poses)), args.repeats, sync)
                c_b, m_b = median_time(lambda: jax.block_until_ready(grad(g, delta0)), args.repeats, sync)
                row.update(fwd_ms=1e3 * m_f, fwd_bwd_ms=1e3 * m_b, compile_fwd_s=c_f, compile_fwd_bwd_s=c_b)
                if ref is not None:
                    img = np.clip(np.asarray(fwd(g, poses)[0]), 0, 1).reshape(ref.shape)
                    mse = float(np.mean((img - ref) ** 2))
                    row["psnr_vs_gsplat_db"] = 10 * np.log10(1.0 / max(mse, 1e-12))
                if key in gs:
                    row["ratio_fwd_vs_gsplat"] = row["fwd_ms"] / gs[key]["fwd_ms"]
                    row["ratio_fwd_bwd_vs_gsplat"] = row["fwd_bwd_ms"] / gs[key]["fwd_bwd_ms"]
            except Exception as e:  # a variant that fails (lowering, memory) is recorded, the rest go on
                row["error"] = f"{type(e).__name__}: {str(e)[:400]}"
            rows.append(row)
            write_json(os.path.join(out, "raster_gpu.json"), dict(card=dev.device_kind, jax=jax.__version__,
                                                                 gsplat=list(gs.values()), rows=rows))
            print(json.dumps(row), flush=True)
    table(rows, gs)


def table(rows, gs):
    print("\n| N | views | size | variant | fwd ms | fwd+bwd ms | /gsplat fwd | /gsplat fwd+bwd | PSNR dB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "fwd_ms" not in r:
            print(f"| {r['key']} | | | {r.get('variant')} | {r.get('error', r.get('skipped'))} |")
            continue
        gk = gs.get(r["key"], {})
        fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        print(f"| {r['n']} | {r['views']} | {r['size']} | {r['variant']} | {r['fwd_ms']:.2f} | {r['fwd_bwd_ms']:.2f} "
              f"| {fmt(r.get('ratio_fwd_vs_gsplat'))} | {fmt(r.get('ratio_fwd_bwd_vs_gsplat'))} "
              f"| {fmt(r.get('psnr_vs_gsplat_db'))} |")
        if r["variant"] == "pallas" and gk:
            print(f"| {r['n']} | {r['views']} | {r['size']} | gsplat | {gk['fwd_ms']:.2f} | {gk['fwd_bwd_ms']:.2f} "
                  f"| 1 | 1 | |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--phase", choices=["gsplat", "ours"], required=True)
    ap.add_argument("--out-dir", default=os.environ.get("OUT", "."))
    ap.add_argument("--img-dir", default="/tmp/raster_gpu_images",
                    help="gsplat's images for the PSNR (kept out of --out-dir: few files come back from a device run)")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--budget-s", type=float, default=300.0, help="start no new row after this many seconds")
    ap.add_argument("--variants", nargs="+", default=["pallas", "sort", "capacity"],
                    choices=["pallas", "sort", "capacity"])
    ap.add_argument("--grid", nargs="+", default=None, help="rows as N:views:size (default: the full grid)")
    args = ap.parse_args()
    grid = [tuple(int(v) for v in s.split(":")) for s in args.grid] if args.grid else GRID
    os.makedirs(args.out_dir, exist_ok=True)
    os.makedirs(args.img_dir, exist_ok=True)
    (phase_gsplat if args.phase == "gsplat" else phase_ours)(args, grid, args.out_dir)


if __name__ == "__main__":
    main()
