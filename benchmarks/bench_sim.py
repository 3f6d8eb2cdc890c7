"""Simulator throughput: env-steps/s (CPU MuJoCo via mujoco.rollout vs MJX), render fps (exact and with the
D405 sensor model), IK solves/s.

    .venv/bin/python benchmarks/bench_sim.py [--batches 1 16 64 256] [--skip-mjx]

One env-step is one 50 Hz control step (10 physics steps) of the full ALOHA scene (two arms, table).
MJX compile time is reported apart (``compile_s``); the MJX step function's cache size is checked to stay
at one entry per batch size (committed inputs, DESIGN.md section 6).  On the shared CPU the ratios are
what counts; absolute numbers depend on load.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from harness import Bench, time_fn  # noqa: E402

from obact_jax.sim import aloha, ik  # noqa: E402
from obact_jax.sim import kinematics as K  # noqa: E402
from obact_jax.sim.batch import AlohaEnv, ResetConfig  # noqa: E402
from obact_jax.sim.render import SceneRenderer  # noqa: E402
from obact_jax.sim.sensor import SensorNoiseConfig  # noqa: E402

HOME_ACTION = np.concatenate([aloha.HOME_JOINTS, [1.0]] * 2)


def bench_stepping(bench: Bench, scene, batches, skip_mjx: bool) -> dict:
    summary = {}
    cpu = AlohaEnv(scene, backend="mujoco")
    mjx_env = None if skip_mjx else AlohaEnv(scene, backend="mjx")
    for b in batches:
        rng = np.random.default_rng(0)
        action = HOME_ACTION + rng.normal(0, 0.05, (b, 14))
        s = cpu.reset(jax.random.key(0), ResetConfig(batch_size=b, joint_noise=0.05))
        t = time_fn(cpu.step, (s, action), repeats=10, min_time_s=1.0, max_repeats=200)
        bench.add("mujoco_rollout", t, batch=b, env_steps_per_s=round(b / t.median_s))
        summary[f"mujoco_rollout/{b}"] = b / t.median_s
        if mjx_env is not None:
            sm = mjx_env.reset(jax.random.key(0), ResetConfig(batch_size=b, joint_noise=0.05))
            a = jax.device_put(jnp.asarray(action, jnp.float32))
            t = time_fn(mjx_env.step, (sm, a), repeats=3, min_time_s=1.0, max_repeats=50)
            bench.add("mjx_vmap", t, batch=b, env_steps_per_s=round(b / t.median_s),
                      cache_size=mjx_env._mjx_step._cache_size())
            summary[f"mjx_vmap/{b}"] = b / t.median_s
            bench.ratio("mjx_vmap", "mujoco_rollout", label="CPU MuJoCo speed-up over MJX", batch=b)
        print(f"batch {b} done", flush=True)
    cpu.close()
    return summary


def bench_render(bench: Bench, scene) -> dict:
    """Render rates, and the cost of the D405 sensor model (``sim.sensor``) on a full capture beside it."""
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
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    p.add_argument("--skip-mjx", action="store_true")
    args = p.parse_args()
    scene = aloha.build_scene()
    bench = Bench("sim", config={"batches": args.batches, "scene": "full ALOHA (table, no objects)",
                                 "substeps": scene.config.n_substeps, "timestep": scene.config.timestep})
    summary = {}
    summary.update(bench_render(bench, scene))
    summary.update(bench_ik(bench))
    summary.update(bench_stepping(bench, scene, args.batches, args.skip_mjx))
    bench.finish(extra={"summary": summary})


if __name__ == "__main__":
    main()
