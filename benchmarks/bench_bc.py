"""Behaviour cloning (issue 22): train steps/s of the ``obact train`` presets, compile time apart.

    .venv/bin/python benchmarks/bench_bc.py                                   # CPU: the small preset, 96x128
    python benchmarks/bench_bc.py --out-dir $OUT                              # GPU: small and default side by side
    python benchmarks/bench_bc.py --presets default --images 240x320 --batch 8

Sections (``--sections``, a comma list; each is one function ``section_<name>(bench, args)`` registered in
``SECTIONS``, so closed-loop rollout timing can join as its own section):

  train   for each preset and image size (H x W), the data-parallel train step exactly as ``obact train``
          builds it (``imitation.train.make_train_step`` over a mesh of every local device):
            train_step   one step on a device-resident batch, waited for (latency; compile_s is the first call)
            train_loop   LOOP steps as train_act runs them: host batch from a ChunkDataset of random frames,
                         sharded ``device_put``, step, no wait in between; timed per LOOP steps, reported
                         per step, so host batching overlaps the device
          steps_per_s = 1 / median per-step time.  Ratio: train_loop / train_step per step.
  rollout the closed loop (``evaluate.bc_loop.run_policy``) on Pick Mug scenes with a policy of the preset
          (random weights: the cost, not the content) at batch 1 / 8 / 32 (``--rollout-batches``):
            policy_call  one batched policy call (``BCPolicy.chunks``), waited for: the policy's latency
            rollout      ``--rollout-steps`` policy steps of the whole batch: render, proprio, policy,
                         ensembling, IK, physics (``stride`` control steps each), per policy step
          env_steps_per_s = batch x stride / median per-step time (50 Hz control steps of all episodes).
          Ratio: rollout / policy_call per batch (the share the policy is of the loop).

Defaults: the small preset on CPU; small and default on a GPU at 96x128 (the contract's policy image),
240x320 (bench_act's reference size) and 480x640.  Which device ran each row is in ``machine``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from harness import Bench, Timing, time_fn  # noqa: E402

from obact_jax.imitation import presets  # noqa: E402
from obact_jax.imitation import train as T  # noqa: E402
from obact_jax.imitation.act import param_count  # noqa: E402
from obact_jax.imitation.dataset import ChunkDataset, Episode  # noqa: E402

POLICY_HZ = 10.0  # the contract's default policy rate: chunk 20


def random_dataset(cfg, n_episodes: int = 4, length: int = 60, seed: int = 0) -> ChunkDataset:
    """Random frames of the config's image size and random actions: the cost, not the content."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n_episodes):
        images = rng.integers(0, 256, (length, 1, cfg.image_height, cfg.image_width, 3), dtype=np.uint8)
        vec = lambda: rng.normal(size=(length, cfg.state_dim)).astype(np.float32)  # noqa: E731
        cp = rng.normal(size=(length, 9)).astype(np.float32) if cfg.camera_pose_input else None
        eps.append(Episode(images, vec(), vec(), cp))
    return ChunkDataset(eps, cfg.chunk_size)


class _Stepper:
    """Holds the train state between timed calls (the step donates its input state)."""

    def __init__(self, cfg, tcfg, mesh):
        self.step = T.make_train_step(cfg, tcfg, mesh)
        self.state = jax.device_put(T.init_train_state(jax.random.PRNGKey(0), cfg, tcfg), T.replicated(mesh))
        self.mesh = mesh

    def one(self, batch):
        self.state, m = self.step(self.state, batch)
        return m["loss"]

    def loop(self, batches, n):
        for _ in range(n):
            self.state, m = self.step(self.state, T.shard_batch(next(batches), self.mesh))
        return m["loss"]


def section_train(bench: Bench, args) -> None:
    mesh = T.data_mesh()
    devices = [str(d) for d in mesh.devices.flat]
    T.check_batch_divisible(args.batch, mesh)
    for name in args.presets:
        for hw in args.images:
            h, w = (int(v) for v in hw.split("x"))
            cfg = presets.act_preset(name, (h, w), POLICY_HZ)
            tcfg = presets.train_preset(name, batch_size=args.batch)
            common = dict(preset=name, image=hw, batch=args.batch, devices=len(devices))
            try:
                ds = random_dataset(cfg)
                st = _Stepper(cfg, tcfg, mesh)
                batch = T.shard_batch(ds.get_batch(np.arange(args.batch)), mesh)
                r = time_fn(st.one, (batch,), repeats=args.repeats, warmup=2)
                bench.add("train_step", r, **common, steps_per_s=round(1.0 / r.median_s, 2),
                          params=param_count(cfg))
                batches = ds.batches(args.batch, seed=0)
                loop = time_fn(st.loop, (batches, args.loop), repeats=max(3, args.repeats // args.loop), warmup=1)
                per = [t / args.loop for t in loop.times_s]
                per_step = Timing(loop.compile_s, float(np.median(per)), min(per), max(per), len(per), per)
                bench.add("train_loop", per_step, **common, steps_per_s=round(1.0 / per_step.median_s, 2),
                          loop=args.loop)
                assert st.step._cache_size() == 1, "train step recompiled"
                bench.ratio("train_loop", "train_step", label="loop step / waited step", preset=name, image=hw)
            except Exception as e:  # keep the other sizes' numbers (e.g. out of memory)
                bench.skip(f"train[{name} {hw}]", f"{type(e).__name__}: {e}"[:500], **common)


def section_rollout(bench: Bench, args) -> None:
    import jax.numpy as jnp

    from obact_jax.evaluate.bc_loop import BCPolicy, PolicyJob, run_policy
    from obact_jax.imitation.act import act_init
    from obact_jax.imitation.dataset import NormStats
    from obact_jax.sim.render import SceneRenderer
    from obact_jax.sim.tasks import TaskConfig, get_task
    from obact_jax.evaluate.tt_context import run_calibration

    os.environ.setdefault("MUJOCO_GL", "egl")
    task = get_task("pick_mug")
    ts = task.build(TaskConfig())
    renderer = SceneRenderer(ts.scene)
    calib = run_calibration(0, robot=1)
    stride = int(round(50.0 / POLICY_HZ))
    for name in args.presets:
        for hw in args.images:
            h, w = (int(v) for v in hw.split("x"))
            cfg = presets.act_preset(name, (h, w), POLICY_HZ)
            stats = NormStats(jnp.zeros(10), jnp.full(10, 0.05), jnp.zeros(10), jnp.full(10, 0.02))
            policy = BCPolicy(act_init(jax.random.PRNGKey(0), cfg), cfg, stats, w, h, stride, "camera", 60.0)
            for b in args.rollout_batches:
                common = dict(preset=name, image=hw, batch=b, stride=stride)
                try:
                    imgs = np.zeros((b, h, w, 3), np.uint8)
                    prop = np.zeros((b, 10), np.float32)
                    call = time_fn(lambda: np.asarray(policy.chunks(imgs, prop, None)), repeats=args.repeats,
                                   warmup=2)
                    bench.add("policy_call", call, **common, calls_per_s=round(1.0 / call.median_s, 2))

                    def episodes():
                        out = []
                        for i in range(b):
                            st = task.randomise(100 + i, ts.config)
                            out.append(PolicyJob(task, ts, task.reset(ts, st), renderer, calib, st.actor, st.observer))
                        return out

                    times, first = [], None
                    for rep in range(3):
                        jobs = episodes()  # fresh physics: each repeat runs the same steps
                        t0 = time.perf_counter()
                        run_policy(jobs, policy, max_steps=args.rollout_steps)
                        dt = (time.perf_counter() - t0) / args.rollout_steps
                        if rep == 0:
                            first = dt * args.rollout_steps
                        else:
                            times.append(dt)
                    r = Timing(first, float(np.median(times)), min(times), max(times), len(times), times)
                    bench.add("rollout", r, **common, env_steps_per_s=round(b * stride / r.median_s, 1),
                              policy_steps_per_s=round(b / r.median_s, 2))
                    bench.ratio("rollout", "policy_call", label="loop step / policy call", preset=name, image=hw,
                                batch=b)
                except Exception as e:  # keep the other batches' numbers
                    bench.skip(f"rollout[{name} {hw} b{b}]", f"{type(e).__name__}: {e}"[:500], **common)
    renderer.close()


SECTIONS = {"train": section_train, "rollout": section_rollout}


def main() -> None:
    gpu = jax.default_backend() != "cpu"
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sections", default="train,rollout", help=f"comma list of {', '.join(SECTIONS)}")
    ap.add_argument("--presets", default="small,default" if gpu else "small",
                    help=f"comma list of {', '.join(presets.PRESETS)}")
    ap.add_argument("--images", default="96x128,240x320,480x640" if gpu else "96x128", help="comma list of HxW")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=30 if gpu else 10)
    ap.add_argument("--loop", type=int, default=10, help="steps per timed call of the train_loop row")
    ap.add_argument("--rollout-batches", default="1,8,32", help="comma list of closed-loop batch sizes")
    ap.add_argument("--rollout-steps", type=int, default=10, help="policy steps per timed rollout")
    ap.add_argument("--out-dir", default=None)
    args = ap.parse_args()
    args.sections = [s for s in args.sections.split(",") if s]
    args.presets = [p for p in args.presets.split(",") if p]
    args.images = [s for s in args.images.split(",") if s]
    args.rollout_batches = [int(b) for b in args.rollout_batches.split(",") if b]
    bad = [s for s in args.sections if s not in SECTIONS] + [p for p in args.presets if p not in presets.PRESETS]
    if bad or args.batch < 1 or args.repeats < 1 or args.loop < 1:
        raise SystemExit(f"unknown section/preset {bad} or --batch/--repeats/--loop < 1")
    bench = Bench("bc_gpu" if gpu else "bc", out_dir=args.out_dir,
                  config={"sections": args.sections, "presets": args.presets, "images": args.images,
                          "batch": args.batch, "repeats": args.repeats, "loop": args.loop, "policy_hz": POLICY_HZ,
                          "rollout_batches": args.rollout_batches, "rollout_steps": args.rollout_steps,
                          "cores": len(os.sched_getaffinity(0))})
    for s in args.sections:
        SECTIONS[s](bench, args)
    bench.finish()


if __name__ == "__main__":
    main()
