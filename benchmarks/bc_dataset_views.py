"""A BC policy's closed loop at its own dataset's views: the diagnostic that separates a policy that cannot do
the task from test views it was not trained for.

Each episode is a fresh scene drawn as ``obact collect`` draws its demonstrations (``collect.task_config``, the
observer placed directly at a view of the dataset's distribution: ``collect._view_of``, AV around v*_demo,
static at the fixed camera), with seeds disjoint from the dataset's (``--seed``, default 1; the datasets use
0), on the evaluation's robot population (robot i mod K), then ``bc_loop.run_policy`` as ``obact eval``
runs it.  Compare its success with the grid's BC cells of the same policy: far above them, the test views are
the limit; as low, the policy is.

    .venv/bin/python benchmarks/bc_dataset_views.py --policy results/bc_policies/pick_mug_av --episodes 20

``--views-from DIR`` (AV policies): instead, the test views of a view cache's AV entries of the policy's task
(each scene as its key builds it, occluders and distractors included, reset; the observer placed directly at
the entry's reported test camera pose, the actor at home).  Paired with the grid's BC episodes of the same
seeds, it tells whether the closed loop fails at those views or at the state the active-vision loop leaves.

Writes results/bc_dataset_views_<task>_<camera>.json (per episode: success, failure, progress, IK share,
actor) and prints the success with its Wilson interval.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from harness import RESULTS_DIR, provenance, write_json_atomic  # noqa: E402

from obact_jax import robot  # noqa: E402
from obact_jax.evaluate.bc import load_policy  # noqa: E402
from obact_jax.evaluate.bc_loop import PolicyJob, run_policy  # noqa: E402
from obact_jax.evaluate.stats import wilson_interval  # noqa: E402
from obact_jax.imitation import collect  # noqa: E402
from obact_jax.sim.tasks import get_task  # noqa: E402
from stored_scenes import StoredScenes  # noqa: E402


def _at_cached_views(policy, task, scenes: StoredScenes, cache_dir: str, limit: int) -> list[dict]:
    """The closed loop at the test views of the AV entries in ``cache_dir`` (one per scene), at most ``limit``."""
    import glob

    from obact_jax._io import load_npz
    from obact_jax.evaluate.plan_cache import _unpack

    rows, seen = [], set()
    for path in sorted(glob.glob(os.path.join(cache_dir, task.name, "*.npz"))):
        arrays = load_npz(path, "view cache entry")
        key, entry = _unpack(path, arrays)
        if key["camera_mode"] != "av" or entry.view.get("test_view") != "av" or (key["scene"], key["seed"]) in seen:
            continue
        try:
            ctx, scene = scenes.scene(key)
        except ValueError:
            continue
        seen.add((key["scene"], key["seed"]))
        ts = scene.ts
        observer = entry.roles["observer"]
        actor = "left" if observer == "right" else "right"
        # the pose the robot reported for its test camera (kept in slim entries too), reached by its believed IK
        T_cam = np.asarray(arrays["test_T_world_cam_reported"], np.float64)
        q_cmd, ok, _, _ = robot.camera_ik(ctx.calib, observer, T_cam[None], seed=0)
        occ, dis = bool(ts.config.occluders), bool(ts.config.distractors)
        row = {"seed": int(key["seed"]), "occlusion": occ, "distractors": dis, "observer": observer, "actor": actor,
               "ik_view_ok": bool(ok[0])}
        if ok[0]:
            task.place_arm(ts, scene.data, observer, robot.true_joints(ctx.calib, observer, q_cmd[0]))
            (res,) = run_policy([PolicyJob(task, ts, scene.data, scene.tools.renderer, ctx.calib, actor, observer)],
                                policy)
            row.update(success=bool(res.success), progress=float(res.progress), max_progress=float(res.max_progress),
                       ik_ok=float(res.ik_ok), timeout=bool(res.timeout))
        rows.append(row)
        print(row, flush=True)
        if len(rows) >= limit:
            break
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True, help="an obact train --out folder")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1, help="scene seeds (collect.demo_seed); the datasets use 0")
    ap.add_argument("--views-from", default=None, help="a view cache: run at its AV entries' test views")
    ap.add_argument("--name", default=None)
    args = ap.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    policy = load_policy(args.policy)
    task, mode = get_task(policy.task), policy.camera_mode
    ts = task.build(collect.task_config(mode))
    scenes = StoredScenes()
    contexts = scenes.contexts
    tools = [c.tools(ts) for c in contexts]
    rows = []
    if args.views_from:
        if mode != "av":
            raise SystemExit("--views-from needs an AV policy")
        rows = _at_cached_views(policy, task, scenes, args.views_from, args.episodes)
    for i in range(0 if args.views_from else args.episodes):
        ctx, tl = contexts[i % len(contexts)], tools[i % len(contexts)]
        for attempt in range(collect.MAX_TRIES):
            seed = collect.demo_seed(args.seed, task.name, mode, i, attempt)
            state = task.randomise(seed, ts.config)
            T_world_cam, view = collect._view_of(task, state, mode, seed)
            q_cmd, ok, _, _ = robot.camera_ik(ctx.calib, state.observer, np.asarray(T_world_cam)[None], seed=0)
            if bool(ok[0]):
                break
        else:
            rows.append({"episode": i, "skipped": "no reachable view in MAX_TRIES seeds"})
            continue
        data = task.reset(ts, state)
        task.place_arm(ts, data, state.observer, robot.true_joints(ctx.calib, state.observer, q_cmd[0]))
        t0 = time.perf_counter()
        (res,) = run_policy([PolicyJob(task, ts, data, tl.renderer, ctx.calib, state.actor, state.observer)], policy)
        rows.append({"episode": i, "seed": int(seed), "robot": i % len(contexts), "actor": state.actor,
                     "success": bool(res.success), "progress": float(res.progress),
                     "max_progress": float(res.max_progress),
                     "ik_ok": float(res.ik_ok),
                     "timeout": bool(res.timeout), "wall_s": time.perf_counter() - t0})
        print(rows[-1], flush=True)
    scenes.close()
    ran = [r for r in rows if "success" in r]
    k = sum(r["success"] for r in ran)
    lo, hi = wilson_interval(k, len(ran))
    name = args.name or f"bc_{'cached' if args.views_from else 'dataset'}_views_{task.name}_{mode}"
    out = {"provenance": provenance(), "policy": os.path.abspath(args.policy), "task": task.name, "camera": mode,
           "seed": args.seed, "views_from": args.views_from, "episodes": rows, "success": k, "ran": len(ran),
           "wilson95": [lo, hi]}
    path = os.path.join(RESULTS_DIR, f"{name}.json")
    write_json_atomic(path, out)
    where = "the cache's test views" if args.views_from else "its dataset's views"
    print(f"{task.name}/{mode} at {where}: {k}/{len(ran)} [{100 * lo:.0f}-{100 * hi:.0f} %]; wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
