"""The perceived planning world (``robot.world``): occupancy-map building from the six exploration captures
and one collision check, perceived vs simulator truth, on Pick Mug (occluded and not).

    .venv/bin/python benchmarks/bench_world.py [--seeds 3] [--checks 300] [--tasks pick_mug]

Per scene: explore once (perceived world; not timed here, ``bench_pipeline`` times it), then time
``PerceivedChecker.add_captures`` of all six views (map build: back-projection, table and self-filter,
voxelisation), the checker's construction, and ``in_collision`` on ``--checks`` configurations (the end
configuration with both arms' joints perturbed by N(0, 0.3 rad)) on the perceived checker and on
``sim.motion.CollisionChecker`` (truth); also the fraction of configurations on which the two agree and the
map's size.  Host-side NumPy + MuJoCo, one core.  Writes results/world.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from harness import Bench, time_fn  # noqa: E402

from obact_jax import robot  # noqa: E402
from obact_jax.active.explore import explore  # noqa: E402
from obact_jax.sim import aloha, noise  # noqa: E402
from obact_jax.sim.tasks import TaskConfig, get_task  # noqa: E402


def scene_rows(bench: Bench, name: str, seed: int, occluders: bool, checks: int, calib) -> None:
    task = get_task(name)
    ts = task.build(TaskConfig(occluders=occluders))
    state = task.randomise(seed, ts.config)
    data = task.reset(ts, state)
    params = dict(task=name, seed=seed, occluders=occluders)
    with robot.SceneTools.open(ts) as tools:
        ex = explore(task, ts, data, calib, aloha.wrist_camera(), renderer=tools.renderer, checker=tools.checker,
                     seed=seed)
        views = [v for v, ok in zip(ex.views, ex.reached) if ok]
        empty = robot.PerceivedChecker(ts.scene, calib)
        # every view self-filtered at the final configuration's readings (the bench times the work, not the
        # exploration's bookkeeping of each capture's joints)
        q_end = empty.planning_qpos(data)
        bench.add("map_build", time_fn(empty.add_captures, (views, [q_end] * len(views)), repeats=5),
                  **params, views=len(views))
        bench.add("checker_construct", time_fn(robot.PerceivedChecker, (ts.scene, calib, ex.occupancy), repeats=5),
                  **params)
        pc = robot.PerceivedChecker(ts.scene, calib, ex.occupancy)
        rng = np.random.default_rng(seed)
        qs = []
        for _ in range(checks):
            q = q_end.copy()
            for arm in aloha.ARMS:
                q[ts.scene.arm_qpos_adr[arm]] += rng.normal(0.0, 0.3, 6)
            qs.append(q)
        # the truth checker sees the physics' object poses; the perceived one ignores those entries
        q_truth = [np.where(np.isin(np.arange(len(q)), np.concatenate(list(ts.scene.arm_qpos_adr.values()))), q,
                            data.qpos) for q in qs]

        def run(checker, qq):
            return [checker.in_collision(q) for q in qq]

        tp = time_fn(run, (pc, qs), repeats=3)
        tt = time_fn(run, (tools.checker, q_truth), repeats=3)
        vp, vt = np.array(run(pc, qs)), np.array(run(tools.checker, q_truth))
        bench.add("check_perceived", _per_check(tp, checks), **params, collide_frac=float(vp.mean()),
                  occupied_voxels=int(ex.occupancy.occupied.sum()), map_points=int(len(ex.occupancy.points)))
        bench.add("check_truth", _per_check(tt, checks), **params, collide_frac=float(vt.mean()),
                  agree_frac=float(np.mean(vp == vt)))


def _per_check(t, n: int):
    from harness import Timing
    return Timing(t.compile_s / n, t.median_s / n, t.min_s / n, t.max_s / n, t.repeats, [x / n for x in t.times_s])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--checks", type=int, default=300)
    ap.add_argument("--tasks", default="pick_mug")
    args = ap.parse_args(argv)
    calib = noise.sample_calibration(jax.random.PRNGKey(0))
    bench = Bench("world", vars(args))
    t0 = time.perf_counter()
    for name in args.tasks.split(","):
        for occ in (False, True):
            for seed in range(args.seeds):
                scene_rows(bench, name, seed, occ, args.checks, calib)
    bench.finish({"wall_s": time.perf_counter() - t0})


if __name__ == "__main__":
    main()
