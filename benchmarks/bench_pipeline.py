"""The active-vision loop (``active.pipeline.plan_view``) on this CPU: per-stage wall time against the
paper's Table III, candidate renders per second, and the loop's acceptance rates over seeded scenes.

    .venv/bin/python benchmarks/bench_pipeline.py [--task pick_mug] [--seeds 5] [--fast] [--no-occ-seeds 5]
        [--sensor-noise d405] [--demo-scene other|same] [--planner-world perceived|truth] [--actor-rule random|travel]

Per scene: the scene's robot records its demonstration in another scene of the task (``--demo-scene other``,
the default: ``record_tt_demo`` from seed DEMO_SEED + seed, the object elsewhere, no occluders), or at v*_demo
of the test scene itself (``same``: the records before 2026-12-17); the scene is reset and stages 1-8 run,
planned in ``--planner-world`` (PipelineConfig.planner_world).
The first scene of a process includes the JIT compiles: it is reported apart (``compile_s``), the
medians are over the rest.  Measured besides time, from the simulator's truth:
- occluded scenes: key-part visibility (segmentation: the fraction not hidden) at the reached view vs at
  the observer's best exploration view (by match score, what the static baseline uses): rate of
  "reached > best"; and the same by visible key-part pixels (how much of the part the image shows);
- unoccluded scenes: distance of the reached camera from v*_demo in the object frame (the nearer of
  the two mirror demo views): rate within 10 cm / 20 deg;
- roles: whether the observer is the arm whose exploration cameras are nearer to v*_demo;
- scenes are seeds whose v*_demo the observer can reach (the demonstration is captured there); the
  seeds passed over are listed (``skipped_seeds_demo_unreachable``);
- held-out PSNR at the actor's view nearest the observer (``active.heldout.heldout_metrics``, the arms'
  pixels left out): at its reported pose, and after test-time pose alignment with the Gaussians frozen (the
  plan's ``heldout_psnr``; not part of the timed stages); each also on the surface the fit's views saw
  (``heldout_psnrs``);
- the observer views' poses relative to the first, reported vs as fitted (``PipelineConfig.register_views``):
  rate of scenes where every fitted view is nearer the truth, and the median errors.
Every scene's record is kept in the JSON (``scenes``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from harness import RESULTS_DIR, Bench, Timing, write_json  # noqa: E402

from obact_jax.geometry import host
from obact_jax.active.heldout import heldout_window  # noqa: E402
from obact_jax.active.images import Window  # noqa: E402
from obact_jax.active.pipeline import PAPER_TABLE_III, STAGES, PipelineConfig, plan_view  # noqa: E402
from obact_jax import robot  # noqa: E402
from obact_jax.demo import CAPTURE  # noqa: E402
from obact_jax.evaluate.tt_demo import DEMO_SEED, record_tt_demo  # noqa: E402
from obact_jax.sim import aloha, motion, noise  # noqa: E402
from obact_jax.sim.render import SceneRenderer  # noqa: E402
from obact_jax.sim.sensor import sensor_preset  # noqa: E402
from obact_jax.sim.tasks import get_task  # noqa: E402
from obact_jax.evaluate.views import demo_view_error, fit_pose_errors, nearer_arm, observed_surface_mask  # noqa: E402
from obact_jax.sim.tasks.base import TaskConfig  # noqa: E402
from obact_jax.splat.fit import heldout_psnr, render_in_robot_frame  # noqa: E402


def run_scene(task, ts, seed: int, occluders: bool, config: PipelineConfig, renderer, checker,
              demo_renderer=None) -> dict:
    """One scene's plan.  ``demo_renderer`` None: the demonstration is captured at v*_demo of this very scene
    (the records before 2026-12-17); else a renderer of the unoccluded scene, where the demonstration is
    recorded by this robot in another scene (``record_tt_demo`` from seed DEMO_SEED + seed: the object
    elsewhere, no occluders), as trajectory transfer and a real robot have it."""
    state = task.randomise(seed, ts.config)
    calib = noise.sample_calibration(jax.random.PRNGKey(seed))
    camera = aloha.wrist_camera(*CAPTURE)
    if demo_renderer is None:
        demo = robot.record_demo_view(task, ts, state, calib, renderer, camera).obs
    else:
        demo = record_tt_demo(task, calib, seed=DEMO_SEED + seed, camera=camera, verify=False,
                              sensor=demo_renderer.sensor, renderer=demo_renderer).obs
    data = task.reset(ts, state)
    t0 = time.perf_counter()
    plan = plan_view(task, ts, data, calib, demo, config=config, renderer=renderer, checker=checker, seed=seed)
    wall = time.perf_counter() - t0
    rec = {"seed": seed, "occluders": occluders, "valid": plan.valid, "reason": plan.reason,
           "observer": plan.observer, "nearer_arm": nearer_arm(task, state), "roles_method": plan.roles.method,
           "timings_s": dict(plan.timings),
           "compute_s": plan.compute_seconds, "wall_s": wall, "exploration_sim_s": plan.exploration_sim_s,
           "heldout_psnr_reported_db": plan.heldout_psnr_reported, "heldout_psnr_aligned_db": plan.heldout_psnr,
           "goal_source": plan.goal_source}
    if plan.candidates is not None:
        rec["feasible_candidates"] = plan.candidates.num_feasible
    init = plan.initialisation
    if init is not None:
        n = init.scores.renders.num_rendered  # the feasible candidates (the rest are not rendered)
        rec["candidate_renders_per_s"] = n / max(init.scores.render_seconds, 1e-9)
        # the scoring's two halves (the rest of the stage: the registration and its renders)
        rec["initialisation_render_s"] = float(init.scores.render_seconds)
        rec["initialisation_match_s"] = float(init.scores.match_seconds)
    if plan.fit is not None and plan.heldout is not None:
        rec.update(heldout_psnrs(plan, config))
    if plan.fit is not None and len(set(plan.reconstruction.views)) >= 2:
        # observer views relative to the first (the gauge-free error a registration among them can fix)
        rep, fitted = fit_pose_errors(plan)
        rec["fit_views_relative_error_reported"] = rep.tolist()
        rec["fit_views_relative_error_fitted"] = fitted.tolist()
    T_obj = task.object_pose(ts, data)
    if init is not None and init.scores.valid:
        T_cand = host.to_matrix(plan.candidates.T_world_cam)[init.scores.top_k(1)[0]]
        rec["best_candidate_error_m"], rec["best_candidate_error_deg"] = demo_view_error(task, T_obj, T_cand)
    if init is not None and init.T_world_cam_init is not None:
        # believed robot frame vs the true object: includes the calibration error (about 1 cm)
        rec["init_error_m"], rec["init_error_deg"] = demo_view_error(task, T_obj, init.T_world_cam_init)
        rec["init_source"] = init.init_source
    if init is not None and init.registration is not None:
        rec["registration_inliers"] = init.registration.num_inliers.tolist()
        rec["registration_valid"] = init.registration.valid.tolist()
    if plan.refinement is not None:
        rec["refined_error_m"], rec["refined_error_deg"] = demo_view_error(task, T_obj, plan.refinement.T_world_cam)
    if plan.refine is not None:
        rec["refine_loss_init"] = float(plan.refine.initial_losses[plan.refine.start])
        rec["refine_loss_final"] = float(plan.refine.loss)
    best = plan.best_exploration_view()
    rec["vis_best_exploration"] = plan.exploration.views[best].key_visibility
    rec["key_pixels_best_exploration"] = plan.exploration.views[best].key_pixels
    if plan.reached is not None:
        rec["vis_reached"] = plan.reached.key_visibility
        rec["key_pixels_reached"] = plan.reached.key_pixels
        dt, dr = demo_view_error(task, T_obj, plan.reached.T_world_cam_true)
        rec["demo_view_error_m"], rec["demo_view_error_deg"] = dt, dr
    return rec


def with_tiles(config: PipelineConfig, tile_size: int | None, tile_capacity: int | None) -> PipelineConfig:
    """``config`` with its ``RenderConfig.tile_size`` / ``tile_capacity`` replaced where given (None: kept);
    PipelineConfig pushes its render setting down into the fit and eq. 7."""
    render = {k: v for k, v in (("tile_size", tile_size), ("tile_capacity", tile_capacity)) if v is not None}
    return dataclasses.replace(config, render=dataclasses.replace(config.render, **render)) if render else config


def demo_reachable_seeds(task, config: TaskConfig, n: int, first: int, skipped: list):
    """The first n seeds from ``first`` on whose v*_demo the observer can reach (``TaskState.demo_reachable``);
    the others are appended to ``skipped`` as (occluders, seed): no capture at v*_demo exists there."""
    seed = first
    while n > 0:
        if task.randomise(seed, config).demo_reachable:
            n -= 1
            yield seed
        else:
            skipped.append((bool(config.occluders), seed))
        seed += 1


def heldout_psnrs(plan, config: PipelineConfig) -> dict:
    """Held-out PSNRs (dB) beside the plan's own two (``heldout_metrics``: covered static pixels, at the
    reported pose and after test-time pose alignment):
    - ``heldout_psnr_reported_observed_db`` / ``heldout_psnr_aligned_observed_db``: the same two, on the covered
      pixels whose surface one of the fit's windows saw (``evaluate.views.observed_surface_mask``, true poses):
      how well the observed surface renders from the new view, apart from surface no view saw;
    - ``heldout_observed_fraction``: the share of the held-out window that is observed surface.
    Like the plan's, every region leaves out the arms' pixels where ``config.mask_arms``."""
    v = plan.exploration.views[plan.heldout.view]
    held = heldout_window(v, config)
    cam, img, dep, static = held.camera, held.rgb, held.depth, held.static
    seeing = []
    for i in dict.fromkeys(plan.reconstruction.views):
        o = plan.exploration.views[i]
        win = Window.around_mask(o.obj_mask, config.window)
        seeing.append((win.cut(o.depth), win.camera(o.camera), o.T_world_cam_true))
    observed = observed_surface_mask(dep, cam, v.T_world_cam_true, seeing)
    out = {"heldout_observed_fraction": float(observed.mean())}
    for name, T in (("reported", host.to_se3(v.T_world_cam_reported)),
                    ("aligned", host.to_se3(plan.heldout.T_world_cam_aligned))):
        covered = static & (np.asarray(render_in_robot_frame(plan.fit, cam, T, render=config.render).alpha) > 0.5)
        both = jax.numpy.asarray(covered & observed)
        out[f"heldout_psnr_{name}_observed_db"] = (
            float(heldout_psnr(plan.fit, cam, img, T, mask=both, render=config.render))
            if bool(both.any()) else float("nan"))
    return out


def _rate(xs) -> float | None:
    xs = list(xs)
    return float(np.mean(xs)) if xs else None


def summarise(scenes: list, skipped: list, name: str, meta: dict, out_dir: str) -> tuple[Bench, dict]:
    """The Bench (stage timings) and summary rates of the scenes so far."""
    bench = Bench(name, meta, out_dir)
    for stage in (*STAGES, "compute"):
        # a process's first scene carries its JIT compiles: reported apart, medians over the others
        times = [(r.get("first_in_process", i == 0),
                  r["compute_s"] if stage == "compute" else r["timings_s"].get(stage)) for i, r in enumerate(scenes)]
        first = [t for f, t in times if f and t is not None]
        rest = [t for f, t in times if not f and t is not None] or first
        if not rest:
            continue
        bench.add(stage, Timing(max(first or rest), float(np.median(rest)), float(np.min(rest)), float(np.max(rest)),
                                len(rest), rest))
    ratios = {}
    for stage, paper in PAPER_TABLE_III.items():
        row = bench._find(stage, {})
        if row is not None:
            ratios[stage] = paper / row["median_s"]
    occ = [r for r in scenes if r["occluders"] and "vis_reached" in r]
    free = [r for r in scenes if not r["occluders"] and "demo_view_error_m" in r]
    summary = {
        "scenes": len(scenes), "skipped_seeds_demo_unreachable": skipped,
        "valid_rate": _rate(r["valid"] for r in scenes),
        "roles_nearer_arm_rate": _rate(r["observer"] == r["nearer_arm"] for r in scenes),
        "occ_visibility_gain_rate": _rate(r["vis_reached"] > r["vis_best_exploration"] for r in occ),
        # the same comparison by the amount of key part shown (visible key pixels, 128 x 96) instead of the
        # fraction not hidden: a closer, more frontal view shows more of the part even when neither is hidden
        "occ_key_pixels_gain_rate": _rate(r["key_pixels_reached"] > r["key_pixels_best_exploration"] for r in occ
                                          if "key_pixels_reached" in r),
        "occ_vis_best_exploration_mean": _rate(r["vis_best_exploration"] for r in occ),
        "occ_vis_reached_mean": _rate(r["vis_reached"] for r in occ),
        "no_occ_within_10cm_20deg_rate": _rate(r["demo_view_error_m"] <= 0.10 and r["demo_view_error_deg"] <= 20
                                               for r in free),
        "fit_poses_closer_rate": _rate(np.all(np.array(r["fit_views_relative_error_fitted"])[:, 0]
                                              < np.array(r["fit_views_relative_error_reported"])[:, 0])
                                       for r in scenes if "fit_views_relative_error_fitted" in r),
        "fit_views_relative_error_mm_median": {
            k: (float(1000 * np.median([e[0] for r in scenes for e in r.get(f"fit_views_relative_error_{k}", [])]))
                if any(f"fit_views_relative_error_{k}" in r for r in scenes) else None)
            for k in ("reported", "fitted")},
        "refine_lowered_loss_rate": _rate(r["refine_loss_final"] <= r["refine_loss_init"] for r in scenes
                                          if "refine_loss_init" in r),
        **{f"{k}_median": (float(np.nanmedian([r[k] for r in scenes if k in r])) if any(k in r for r in scenes)
                           else None)
           for k in ("heldout_psnr_reported_db", "heldout_psnr_aligned_db", "heldout_psnr_reported_observed_db",
                     "heldout_psnr_aligned_observed_db", "heldout_observed_fraction")},
        "heldout_psnr_aligned_at_least_20db_rate": _rate(r["heldout_psnr_aligned_db"] >= 20.0 for r in scenes
                                                         if r.get("heldout_psnr_aligned_db") is not None),
        "candidate_renders_per_s_median": float(np.median([r["candidate_renders_per_s"] for r in scenes
                                                           if "candidate_renders_per_s" in r] or [np.nan])),
        # steady state: the first plan of a process holds the compiles
        **{f"{k}_median": (float(np.median([r[k] for r in scenes if k in r and not r.get("first_in_process")]))
                           if any(k in r and not r.get("first_in_process") for r in scenes) else None)
           for k in ("initialisation_render_s", "initialisation_match_s")},
        "paper_over_ours": ratios,
    }
    return bench, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="pick_mug")
    ap.add_argument("--seeds", type=int, default=5, help="occluded scenes")
    ap.add_argument("--no-occ-seeds", type=int, default=0, help="unoccluded scenes")
    ap.add_argument("--first-seed", type=int, default=0, help="scene seeds are first-seed, first-seed + 1, ...")
    ap.add_argument("--fast", action="store_true", help="PipelineConfig.fast()")
    ap.add_argument("--roles", choices=("match", "location"), default="location", help="PipelineConfig.roles")
    ap.add_argument("--sensor-noise", choices=("off", "d405"), default="off", help="wrist-camera noise (sim.sensor)")
    ap.add_argument("--no-mask-arms", action="store_true", help="PipelineConfig.mask_arms=False (the arms' pixels "
                    "in the fit and in the held-out PSNR)")
    ap.add_argument("--demo-scene", choices=("other", "same"), default="other",
                    help="record the demonstration in another scene of the task (the object moved, no occluders; "
                    "default) or at v*_demo of the test scene itself (the records before 2026-12-17)")
    ap.add_argument("--planner-world", choices=("perceived", "truth"), default="perceived",
                    help="PipelineConfig.planner_world (truth: the records before 2026-12-17)")
    ap.add_argument("--actor-rule", choices=("random", "travel"), default="random",
                    help="TaskConfig.actor_rule (travel: the records before 2026-12-17)")
    ap.add_argument("--fit-steps", type=int, default=None, help="FitConfig.steps (default: the config's)")
    ap.add_argument("--num-gaussians", type=int, default=None, help="FitConfig.num_gaussians (default: the config's)")
    ap.add_argument("--tile-size", type=int, default=None, help="RenderConfig.tile_size (default: the config's)")
    ap.add_argument("--tile-capacity", type=int, default=None,
                    help="RenderConfig.tile_capacity (default: the config's)")
    ap.add_argument("--out-dir", default=RESULTS_DIR)
    ap.add_argument("--name", default="pipeline")
    ap.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                    help="run nothing: combine the scenes of these records (e.g. parallel runs) into --name")
    args = ap.parse_args()
    os.makedirs(args.out_dir, exist_ok=True)
    config = PipelineConfig.fast() if args.fast else PipelineConfig()
    config = dataclasses.replace(config, roles=args.roles, mask_arms=not args.no_mask_arms,
                                 planner_world=args.planner_world)
    fit = {k: v for k, v in (("steps", args.fit_steps), ("num_gaussians", args.num_gaussians)) if v is not None}
    if fit:
        config = dataclasses.replace(config, fit=dataclasses.replace(config.fit, **fit))
    config = with_tiles(config, args.tile_size, args.tile_capacity)
    task = get_task(args.task)
    scenes, skipped = [], []
    meta = {"task": args.task, "fast": args.fast, "roles": args.roles, "sensor_noise": args.sensor_noise,
            "demo_scene": args.demo_scene, "planner_world": args.planner_world, "actor_rule": args.actor_rule,
            "config": repr(config)}
    demo_renderer = None
    if args.demo_scene == "other" and not args.merge:
        demo_renderer = SceneRenderer(task.build(TaskConfig()).scene,
                                      sensor=sensor_preset(args.sensor_noise, seed=args.first_seed))
    if args.merge:
        parts = [json.load(open(p)) for p in args.merge]
        meta = {**parts[0]["config"], "merged_from": [os.path.basename(p) for p in args.merge]}
        for part in parts:
            scenes += part["scenes"]
            skipped += [tuple(x) for x in part["summary"].get("skipped_seeds_demo_unreachable", [])]
    for occ, n in ((True, args.seeds), (False, args.no_occ_seeds)) if not args.merge else ():
        if n <= 0:
            continue
        ts = task.build(TaskConfig(occluders=occ, actor_rule=args.actor_rule))
        renderer = SceneRenderer(ts.scene, sensor=sensor_preset(args.sensor_noise, seed=args.first_seed))
        checker = motion.CollisionChecker(ts.scene)
        for seed in demo_reachable_seeds(task, ts.config, n, args.first_seed, skipped):
            rec = run_scene(task, ts, seed, occ, config, renderer, checker, demo_renderer)
            rec["first_in_process"] = not scenes
            scenes.append(rec)
            # the scenes so far, atomically: an interrupted run keeps them
            partial, summary = summarise(scenes, skipped, args.name, meta, args.out_dir)
            write_json(os.path.join(args.out_dir, f"{args.name}.json"),
                       {"benchmark": args.name, "partial": True, "config": meta, "rows": partial.rows,
                        "summary": summary, "scenes": scenes})
            print(f"[{len(scenes)}/{args.seeds + args.no_occ_seeds}] {'occ' if occ else 'no occ'} seed {seed}: "
                  f"valid={rec['valid']} compute {rec['compute_s']:.1f} s, vis {rec['vis_best_exploration']:.2f} -> "
                  f"{rec.get('vis_reached', float('nan')):.2f}; view error (cm/deg) candidate "
                  f"{100 * rec.get('best_candidate_error_m', np.nan):.1f}/{rec.get('best_candidate_error_deg', np.nan):.0f}"
                  f" init ({rec.get('init_source')}) {100 * rec.get('init_error_m', np.nan):.1f}/"
                  f"{rec.get('init_error_deg', np.nan):.0f} refined {100 * rec.get('refined_error_m', np.nan):.1f}/"
                  f"{rec.get('refined_error_deg', np.nan):.0f} reached {100 * rec.get('demo_view_error_m', np.nan):.1f}/"
                  f"{rec.get('demo_view_error_deg', np.nan):.0f}", flush=True)
    bench, summary = summarise(scenes, skipped, args.name, meta, args.out_dir)
    bench.finish({"summary": summary, "scenes": scenes})
    print("\nstage            first (s)  median (s)  paper Table III (s)")
    for row in bench.rows:
        p = PAPER_TABLE_III.get(row["variant"], sum(PAPER_TABLE_III.values()) if row["variant"] == "compute" else None)
        print(f"{row['variant']:<16} {row['compile_s']:9.1f}  {row['median_s']:10.1f}  {'' if p is None else f'{p:.0f}'}")
    for k, v in summary.items():
        print(f"{k}: {v}")


if __name__ == "__main__":
    main()
