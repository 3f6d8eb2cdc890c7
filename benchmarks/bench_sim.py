"""Simulator throughput: env-steps/s and physics steps/s (C MuJoCo via mujoco.rollout vs MJX), render fps
(exact and with the D405 sensor model), IK solves/s.

    .venv/bin/python benchmarks/bench_sim.py [--batches 16 64 256 1024] [--mjx-configs default pyramidal]
        [--legacy-batches 16 64] [--host-devices 2] [--stepping-only] [--skip-mjx] [--out-dir D] [--name sim]
        [--note TEXT]

One env-step is one 50 Hz control step (10 physics steps) of the full ALOHA scene (two arms, table, no
objects).  ``mujoco_rollout``: ``AlohaEnv(backend="mujoco")`` on all the process's cores (``--nthread``).
MJX rows, one per ``--mjx-configs`` entry (``sim.mjx_model.MjxConfig``): 'default' (MjxConfig(): the C
model's elliptic cone), 'pyramidal' (cone='pyramidal', a physics change), 'tight' (max_contact_points=8:
exact only while at most 8 contacts of a condim group touch; ``State.overflow`` says when not), 'fast'
(both).
``mjx_legacy`` (``--legacy-batches``) is the MJX setup before issue 26 (the C model as it is: 50 line-search
steps, MJX's dense elliptic Hessian, the table box, no caps), for before/after in one process.
``--host-devices N`` makes the CPU N XLA devices (XLA_FLAGS, before JAX starts): AlohaEnv splits the batch
over them, one core each (XLA runs one vmapped step on one core).  MJX compile time is reported apart
(``compile_s``); the step function's cache is checked to grow by one entry per batch size (committed
inputs, DESIGN.md section 6).  On the shared CPU the ratios are what counts; absolute numbers depend on load.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _early_args():
    # --host-devices must reach XLA before JAX starts
    if "--host-devices" in sys.argv:
        n = int(sys.argv[sys.argv.index("--host-devices") + 1])
        if n > 1:
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}").strip()


_early_args()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from harness import Bench, time_fn  # noqa: E402

from obact_jax.sim import aloha, ik  # noqa: E402
from obact_jax.sim import kinematics as K  # noqa: E402
from obact_jax.sim.batch import AlohaEnv, ResetConfig  # noqa: E402
from obact_jax.sim.mjx_model import MjxConfig  # noqa: E402

HOME_ACTION = np.concatenate([aloha.HOME_JOINTS, [1.0]] * 2)
N_SUB = aloha.N_SUBSTEPS
MJX_CONFIGS = {
    "default": MjxConfig(),
    "pyramidal": MjxConfig(cone="pyramidal"),
    "tight": MjxConfig(max_contact_points=8),
    "fast": MjxConfig(cone="pyramidal", max_contact_points=8),
    # before issue 26: the C model as it is (MJX's own solver paths, the table box, no caps)
    "legacy": MjxConfig(ls_iterations=50, plane_table=False, max_geom_pairs=None, max_contact_points=None,
                        fast_elliptic_hessian=False),
}


def _time_env(bench: Bench, variant: str, env, b: int, repeats: int, **params) -> float:
    rng = np.random.default_rng(0)
    action = HOME_ACTION + rng.normal(0, 0.05, (b, 14))
    s = env.reset(jax.random.key(0), ResetConfig(batch_size=b, joint_noise=0.05))
    if env.backend == "mjx":
        action = jnp.asarray(action, jnp.float32)
    t = time_fn(env.step, (s, action), repeats=repeats, min_time_s=1.0, max_repeats=200)
    extra = {}
    if env.backend == "mjx":
        out = env.step(s, action)
        extra = dict(cache_size=env._mjx_step._cache_size(), valid=float(np.mean(np.asarray(out.valid))))
    rate = b / t.median_s
    bench.add(variant, t, batch=b, env_steps_per_s=round(rate, 1), physics_steps_per_s=round(N_SUB * rate),
              **extra, **params)
    print(f"{variant} batch {b}: {rate:.0f} env-steps/s ({N_SUB * rate:.0f} physics steps/s), compile "
          f"{t.compile_s:.1f} s", flush=True)
    return rate


def bench_stepping(bench: Bench, scene, batches, configs, legacy_batches, nthread, repeats, save=None) -> dict:
    """Rows per batch: mujoco_rollout, then each MJX configuration; ``save(summary)`` after every batch (a run
    cut short keeps what it finished)."""
    summary = {}
    devs = jax.local_devices()
    cpu = AlohaEnv(scene, backend="mujoco", nthread=nthread)
    envs = {name: AlohaEnv(scene, backend="mjx", mjx_config=MJX_CONFIGS[name]) for name in configs}
    for b in batches:
        summary[f"mujoco_rollout/{b}"] = _time_env(bench, "mujoco_rollout", cpu, b, repeats, nthread=cpu._nthread)
        for name, env in envs.items():
            v = f"mjx_{name}"
            summary[f"{v}/{b}"] = _time_env(bench, v, env, b, max(3, repeats // 3), devices=len(devs))
            bench.ratio("mujoco_rollout", v, label=f"MJX ({name}) speed over mujoco.rollout", batch=b)
        if save is not None:
            save(summary)
    if legacy_batches and len(devs) > 1 and devs[0].platform == "cpu":  # its dense Hessian needs LAPACK
        bench.skip("mjx_legacy", "MJX's dense elliptic Hessian factors with LAPACK, which deadlocks on several "
                   "CPU devices: run it with --host-devices 1", batches=list(legacy_batches))
    elif legacy_batches:
        legacy = AlohaEnv(scene, backend="mjx", mjx_config=MJX_CONFIGS["legacy"])
        for b in legacy_batches:
            summary[f"mjx_legacy/{b}"] = _time_env(bench, "mjx_legacy", legacy, b, 3, devices=len(devs))
            for name in configs:
                if b in batches:
                    bench.ratio("mjx_legacy", f"mjx_{name}", label=f"MJX ({name}) speed-up over the legacy setup", batch=b)
            if save is not None:
                save(summary)
    cpu.close()
    return summary


def bench_render(bench: Bench, scene) -> dict:
    """Render rates, and the cost of the D405 sensor model (``sim.sensor``) on a full capture beside it."""
    from obact_jax.sim.render import SceneRenderer
    from obact_jax.sim.sensor import SensorNoiseConfig

    summary = {}
    with SceneRenderer(scene) as r, SceneRenderer(scene, sensor=SensorNoiseConfig.d405()) as rn:
        q = scene.home_qpos()
        for w, h in ((128, 128), (320, 240)):
            rgb = lambda: r.render(q, "left/wrist", width=w, height=h, depth=False, seg=False)
            full = lambda: r.render(q, "left/wrist", width=w, height=h)
            noisy = lambda: rn.render(q, "left/wrist", width=w, height=h)
            t1 = time_fn(rgb, repeats=20, min_time_s=1.0)
            t2 = time_fn(full, repeats=20, min_time_s=1.0)
            t3 = time_fn(noisy, repeats=20, min_time_s=1.0)
            bench.add("render_rgb", t1, size=f"{w}x{h}", fps=round(1 / t1.median_s, 1))
            bench.add("render_rgb_depth_seg", t2, size=f"{w}x{h}", fps=round(1 / t2.median_s, 1))
            bench.add("render_rgb_depth_seg_d405", t3, size=f"{w}x{h}", fps=round(1 / t3.median_s, 1))
            bench.ratio("render_rgb_depth_seg_d405", "render_rgb_depth_seg", label="cost of the D405 sensor model",
                        size=f"{w}x{h}")
            summary[f"rgb/{w}x{h}"] = 1 / t1.median_s
            summary[f"rgb_depth_seg/{w}x{h}"] = 1 / t2.median_s
            summary[f"rgb_depth_seg_d405/{w}x{h}"] = 1 / t3.median_s
    return summary


def bench_ik(bench: Bench, n: int = 1000) -> dict:
    params = K.arm_params("left")
    lim = aloha.JOINT_LIMITS
    q = np.random.default_rng(0).uniform(0.9 * lim[:, 0], 0.9 * lim[:, 1], (n, 6))
    targets = K.fk_ee(jnp.asarray(q, jnp.float32), params)
    key = jax.random.key(0)
    f = lambda: ik.solve_ik(key, targets, params)
    t = time_fn(f, repeats=3, min_time_s=1.0, max_repeats=20)
    res = f()
    rate = n / t.median_s
    bench.add("ik_dls", t, targets=n, seeds=ik.IKConfig().n_seeds, iters=ik.IKConfig().n_iters,
              solves_per_s=round(rate), success=float(np.mean(np.asarray(res.feasible))))
    return {"ik_solves_per_s": rate, "ik_success": float(np.mean(np.asarray(res.feasible)))}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--batches", type=int, nargs="+", default=[16, 64, 256, 1024])
    p.add_argument("--mjx-configs", nargs="+", default=["default"], choices=[k for k in MJX_CONFIGS if k != "legacy"])
    p.add_argument("--legacy-batches", type=int, nargs="*", default=[])
    p.add_argument("--host-devices", type=int, default=1, help="XLA CPU devices (read before JAX starts)")
    p.add_argument("--nthread", type=int, default=None, help="mujoco.rollout threads (default: all cores)")
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--skip-mjx", action="store_true")
    p.add_argument("--stepping-only", action="store_true", help="no render and IK rows (e.g. a GPU host without GL)")
    p.add_argument("--jax-cache", default=None, help="a persistent compilation cache folder (a rerun skips compiles)")
    p.add_argument("--out-dir", default=None)
    p.add_argument("--name", default="sim")
    p.add_argument("--note", default="", help="kept in the record's config (e.g. what else ran on the machine)")
    args = p.parse_args()
    if args.jax_cache:
        from obact_jax import compilation

        compilation.enable_cache(args.jax_cache)
    scene = aloha.build_scene()
    configs = [] if args.skip_mjx else args.mjx_configs
    bench = Bench(args.name, out_dir=args.out_dir, config={
        "batches": args.batches, "mjx_configs": {k: repr(MJX_CONFIGS[k]) for k in configs},
        "legacy_batches": args.legacy_batches, "scene": "full ALOHA (table, no objects)", "substeps": N_SUB,
        "timestep": scene.config.timestep, "host_devices": args.host_devices, "cores": len(os.sched_getaffinity(0)),
        "load_avg_at_start": os.getloadavg(), "note": args.note})
    summary = {}
    if not args.stepping_only:
        summary.update(bench_render(bench, scene))
        summary.update(bench_ik(bench))
    done = dict(summary)

    def save(part):
        bench.write(extra={"summary": {**done, **part}, "load_avg_at_end": os.getloadavg(), "partial": True})

    summary.update(bench_stepping(bench, scene, args.batches, configs, [] if args.skip_mjx else args.legacy_batches,
                                  args.nthread, args.repeats, save))
    bench.finish(extra={"summary": summary, "load_avg_at_end": os.getloadavg(), "partial": False})


if __name__ == "__main__":
    main()
