"""How far open-loop task executions on MJX land from C MuJoCo's, against how far C MuJoCo lands from itself.

    .venv/bin/python benchmarks/mjx_equality.py [--seeds 8] [--first-seed 0] [--tasks all] [--occluders] [--out-dir D]

Each job is a task's scripted-oracle trajectory on a seeded scene (``TaskConfig(occluders=...,
distractors=...)``), the open-loop execution trajectory transfer runs.  Four runs of the same jobs:
``mujoco`` (C MuJoCo, the records' physics), ``mujoco_variant`` (C MuJoCo on the MJX variant's model: the
colliders and the line search's cap differ, ``sim.mjx_model``; MJX's contact caps are MJX's alone), ``mujoco_f32`` (C MuJoCo from the initial state rounded to
float32: the trajectory's own sensitivity to a float32-sized change) and ``mjx``.  Per task: success
agreement with ``mujoco``, the task object's final position difference and the largest over every body
that is not the robot's (the tool, the coin, the nail, drawers, occluders; mm, median and max over episodes),
progress difference (max) and MJX's fallbacks.  The tolerance of ``tests/test_sim_mjx.py`` is read from this record.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from harness import RESULTS_DIR, machine_info, provenance, write_json_atomic  # noqa: E402

from obact_jax.sim.mjx_model import build_mjx_model  # noqa: E402
from obact_jax.sim.tasks import TASKS, TaskConfig  # noqa: E402
from obact_jax.sim.tasks.rollout import ExecutionJob, execute_many, execute_many_mjx  # noqa: E402


def _jobs(task, ts, tc, seeds, f32=False):
    out = []
    for s in seeds:
        st = task.randomise(s, tc)
        d = task.reset(ts, st)
        if f32:
            d.qpos[:] = d.qpos.astype(np.float32)
            mujoco.mj_forward(ts.model, d)
        out.append(ExecutionJob(task, ts, st, task.oracle(ts, st), d))
    return out


def _on_variant(task, ts, jobs):
    """C MuJoCo on the MJX variant's model (same ids), left as ``execute`` leaves an MjData (the C model's
    derived quantities from the start of the last physics step, as ``rollout_mjx`` does) and scored on the
    C model."""
    mv = build_mjx_model(ts.scene).model
    n_sub = ts.scene.config.n_substeps
    out = []
    for j in jobs:
        plan = task.plan_execution(ts, j.state, j.traj, j.data)
        dv = mujoco.MjData(mv)
        mujoco.mj_setState(mv, dv, _full(ts.model, j.data), mujoco.mjtState.mjSTATE_FULLPHYSICS)
        dv.ctrl[:], dv.eq_active[:], dv.qacc_warmstart[:] = j.data.ctrl, j.data.eq_active, j.data.qacc_warmstart
        for i in range(plan.num_steps):
            dv.eq_active[:] = plan.eq_active[i]
            dv.ctrl[:] = plan.ctrl[i]
            nstep = n_sub - 1 if i == plan.num_steps - 1 else n_sub  # the last physics step apart: pre below
            if nstep:
                mujoco.mj_step(mv, dv, nstep=nstep)
        pre = _full(mv, dv)
        mujoco.mj_step(mv, dv)
        d = j.data
        d.ctrl[:], d.eq_active[:] = dv.ctrl, dv.eq_active
        mujoco.mj_setState(ts.model, d, pre, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_forward(ts.model, d)
        mujoco.mj_setState(ts.model, d, _full(mv, dv), mujoco.mjtState.mjSTATE_FULLPHYSICS)
        d.qacc_warmstart[:] = dv.qacc_warmstart
        out.append((task.finish_execution(ts, plan, d), d))
    return out


def _full(m, d):
    s = np.zeros(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(m, d, s, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    return s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--tasks", default="all")
    ap.add_argument("--occluders", action="store_true", help="occluders and distractors in the scenes")
    ap.add_argument("--out-dir", default=RESULTS_DIR)
    ap.add_argument("--name", default="mjx_equality")
    args = ap.parse_args()
    names = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    if args.seeds < 1 or not names or any(n not in TASKS for n in names):
        raise SystemExit(f"--seeds must be >= 1 and --tasks 'all' or names from {sorted(TASKS)}")
    tc = TaskConfig(occluders=args.occluders, distractors=args.occluders)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    report = {"benchmark": args.name, "provenance": provenance(), "machine": machine_info(), "seeds": seeds,
              "occluders": args.occluders, "tasks": {}}
    for name in names:
        task = TASKS[name]()
        ts = task.build(tc)
        t0 = time.perf_counter()
        runs = {"mujoco": execute_many(_jobs(task, ts, tc, seeds))}
        t_c = time.perf_counter() - t0
        runs.update(mujoco_variant=_on_variant(task, ts, _jobs(task, ts, tc, seeds)),
                    mujoco_f32=execute_many(_jobs(task, ts, tc, seeds, f32=True)))
        t1 = time.perf_counter()
        mj = execute_many_mjx(_jobs(task, ts, tc, seeds))
        t_mjx = time.perf_counter() - t1  # its first call: the compilation of this scene's runner included
        runs["mjx"] = [(e.result, e.data) for e in mj]
        ref = runs["mujoco"]
        pos = lambda d: task.object_pose(ts, d)[:3, 3]  # noqa: E731
        m = ts.model
        robot = [b for b in range(1, m.nbody) if m.body(b).name.startswith(("left/", "right/"))]
        others = np.array([b for b in range(1, m.nbody) if b not in robot])
        row = {"successes_mujoco": int(sum(r.success for r, _ in ref)), "wall_s": round(time.perf_counter() - t0, 1),
               "mujoco_s": round(t_c, 2), "mjx_first_call_s": round(t_mjx, 1),
               "mjx_fallbacks": [e.fallback for e in mj if e.fallback is not None]}
        for k in ("mujoco_variant", "mujoco_f32", "mjx"):
            dp = [1e3 * float(np.linalg.norm(pos(a[1]) - pos(b[1]))) for a, b in zip(ref, runs[k])]
            db = [1e3 * float(np.linalg.norm(a[1].xpos[others] - b[1].xpos[others], axis=1).max())
                  for a, b in zip(ref, runs[k])]
            row[k] = {"success_agree": int(sum(a[0].success == b[0].success for a, b in zip(ref, runs[k]))),
                      "bodies_pos_mm_median": round(float(np.median(db)), 3), "bodies_pos_mm_max": round(max(db), 3),
                      "stable_agree": int(sum(a[0].stable == b[0].stable for a, b in zip(ref, runs[k]))),
                      "object_pos_mm_median": round(float(np.median(dp)), 3), "object_pos_mm_max": round(max(dp), 3),
                      "object_pos_mm": [round(x, 3) for x in dp],
                      "progress_max_diff": round(max(abs(a[0].progress - b[0].progress) for a, b in zip(ref, runs[k])), 4)}
        report["tasks"][name] = row
        print(name, {k: (v if not isinstance(v, dict) else {kk: vv for kk, vv in v.items() if kk != "object_pos_mm"})
                     for k, v in row.items()}, flush=True)
        report["load_avg_at_end"] = list(os.getloadavg())
        write_json_atomic(os.path.join(args.out_dir, f"{args.name}.json"), report)  # after every task


if __name__ == "__main__":
    main()
