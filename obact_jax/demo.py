"""``obact demo``: the whole active-vision loop on an embedded scene (Pick Mug with an occluder).

Records the demonstration (the robot at v*_demo in another scene of the task: the object elsewhere, no
occluders), runs ``active.pipeline.plan_view`` (stages 1-8) on the occluded test scene with a progress line
per stage, writes PNGs of every stage and a ``summary.json`` into the output folder, and prints the
stage timing table next to the paper's Table III and the key-part visibility at the best exploration
view versus at the reached view.

It also writes the run's viewer data into ``OUT/viewer/`` (``viewer.data``: the Gaussians as an Inria .ply,
every camera's pose, intrinsics and score, the robot's final joints; ``obact view OUT`` serves it) and,
with ``video``, ``OUT/videos/demo.mp4``: the observer's wrist camera through the robot's moves
(exploration, then the move to the reached view), held a second at the reached view.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time

import cv2
import jax
import numpy as np

from obact_jax._io import atomic_write_bytes
from obact_jax import robot
from obact_jax.active.pipeline import PAPER_TABLE_III, STAGES, PipelineConfig, ViewPlan, plan_view
from obact_jax.evaluate.tt_demo import DEMO_SEED, record_tt_demo
from obact_jax.sim import aloha, noise, video as _video
from obact_jax.sim.sensor import SensorNoiseConfig
from obact_jax.sim.tasks import get_task
from obact_jax.sim.tasks.base import TaskConfig

DEFAULT_TASK = "pick_mug"
DEFAULT_SEED = 0
CAPTURE = aloha.CAPTURE_SIZE


def _png(path: str, rgb: np.ndarray) -> None:
    img = rgb if rgb.dtype == np.uint8 else (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    atomic_write_bytes(path, buf.tobytes())


def _overlay(rgb: np.ndarray, grip: np.ndarray, obj: np.ndarray | None = None) -> np.ndarray:
    """Render with the gripper mask tinted red (and the object mask outlined green)."""
    out = np.clip(rgb, 0, 1).copy()
    g = np.clip(grip, 0, 1)[..., None]
    out = out * (1 - 0.5 * g) + 0.5 * g * np.array([1.0, 0.1, 0.1])
    if obj is not None and obj.any():
        edge = obj & ~cv2.erode(obj.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        out[edge] = (0.1, 1.0, 0.2)
    return out


def write_pictures(out: str, demo: robot.Observation, plan: ViewPlan) -> list[str]:
    """PNGs of every stage; returns their names."""
    names = []

    def put(name, img):
        _png(os.path.join(out, name), img)
        names.append(name)

    put("demo.png", demo.rgb)
    init = plan.initialisation
    if init is not None:
        put("demo_window.png", init.demo.rgb)
    for i, v in enumerate(plan.exploration.views):
        role = "observer" if v.arm == plan.observer else "actor"
        put(f"explore_{i}_{v.arm}_{role}.png", v.rgb)
    for k, (rgb, m) in ({} if plan.refinement is None else plan.refinement.renders).items():
        put(f"3dgs_{k}.png", _overlay(rgb, init.grip_mask, m))
    if plan.reached is not None:
        put("reached.png", plan.reached.rgb)
    return names


def timing_table(plan: ViewPlan) -> str:
    rows = ["| stage | this run (s) | paper Table III (s, RTX 4080) |", "|---|---:|---:|"]
    for s in STAGES:
        if s in plan.timings:
            extra = f" (simulated {plan.exploration_sim_s:.1f} s of motion)" if s == "exploration" else ""
            paper = PAPER_TABLE_III.get(s)
            rows.append(f"| {s}{extra} | {plan.timings[s]:.1f} | {'' if paper is None else f'{paper:.0f}'} |")
    rows.append(f"| **compute (stages 2-7)** | **{plan.compute_seconds:.1f}** | **{sum(PAPER_TABLE_III.values()):.0f}** |")
    return "\n".join(rows)


VIEWER_DIR = "viewer"
VIDEO_PATH = os.path.join("videos", "demo.mp4")


def where_to_look(out: str, pictures: list[str], video: bool) -> str:
    """The lines ``obact demo`` ends with: where its pictures, viewer data and video are, and how to open
    them."""
    o = os.path.abspath(out)
    lines = [f"pictures: {len(pictures)} PNGs in {o} (e.g. {os.path.join(o, 'reached.png')}; any image viewer)",
             f"3D viewer: obact view {out}   then open http://127.0.0.1:8080 in a browser (the Gaussians, every "
             f"camera coloured by role and score, the robot; click a camera for its image and render; needs "
             f"pip install -e '.[viewer]')"]
    if video:
        lines.append(f"video: {os.path.join(o, VIDEO_PATH)} (the observer's wrist camera through the moves; any "
                     f"video player or browser)")
    else:
        lines.append("video: rerun with --video for the observer's view of the robot's moves as an MP4")
    return "\n".join(lines)


def run_demo(out: str = "obact_demo", *, task_name: str = DEFAULT_TASK, seed: int = DEFAULT_SEED,
             occluders: bool = True, config: PipelineConfig = PipelineConfig(), stream=sys.stderr,
             sensor: SensorNoiseConfig | None = None, video: bool = False) -> dict:
    """Run the demo and write its outputs into ``out``; returns the summary dict (also summary.json).
    sensor: the wrist cameras' noise (``sim.sensor``; None = exact renders); video: also write
    ``out``/videos/demo.mp4 (module docstring)."""
    t_start = time.perf_counter()

    def say(msg):
        print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", file=stream, flush=True)

    os.makedirs(out, exist_ok=True)
    say(f"building {task_name} (occluders {'on' if occluders else 'off'}), seed {seed}")
    task = get_task(task_name)
    cfg = TaskConfig(occluders=occluders)
    ts = task.build(cfg)
    state = task.randomise(seed, cfg)
    calib = noise.sample_calibration(jax.random.PRNGKey(seed))
    tools = robot.SceneTools.open(ts, sensor)
    renderer = tools.renderer
    camera = aloha.wrist_camera(*CAPTURE)
    # the demonstration is recorded in another scene of the task (the object elsewhere, no occluders), as a
    # robot records it before the test: the test scene's own v*_demo may stand behind or inside an occluder
    say("recording the demonstration at v*_demo in another scene of the task")
    demo = record_tt_demo(task, calib, seed=DEMO_SEED + seed, camera=camera, verify=False, sensor=sensor).obs
    data = task.reset(ts, state)
    trace = _video.StateTrace(_video.film_every()) if video else None
    if trace is not None:
        trace.mark(data)
    plan = plan_view(task, ts, data, calib, demo, config=config, renderer=renderer, checker=tools.checker, seed=seed,
                     progress=say, on_step=trace)
    say("writing pictures and the viewer data")
    pictures = write_pictures(out, demo, plan)
    from obact_jax.viewer.plan import robot_pose, save_plan_views
    save_plan_views(os.path.join(out, VIEWER_DIR), plan, demo,
                    title=f"obact demo: {task_name}, seed {seed}, occluders {'on' if occluders else 'off'}",
                    robot=robot_pose(ts.scene, data.qpos),
                    demo_truth=state.T_world_obj @ task.demo_view(state.demo_mirror))
    if trace is not None:
        say("filming the observer's moves")
        t0 = time.perf_counter()
        trace.states += [np.array(data.qpos)] * int(_video.FILM_HZ)  # a second at the reached view
        frames = _video.film(ts.renderer, trace.states, f"{plan.observer}/wrist", width=CAPTURE[0], height=CAPTURE[1])
        _video.write_mp4(os.path.join(out, VIDEO_PATH), frames, _video.FILM_HZ)
        say(f"wrote {len(frames)} frames in {time.perf_counter() - t0:.1f} s")
    best = plan.best_exploration_view()
    vis_best = plan.exploration.views[best].key_visibility
    vis_max = max(plan.exploration.views[i].key_visibility for i in plan.exploration.of_arm(plan.observer))
    vis_reached = plan.reached.key_visibility if plan.reached is not None else float("nan")
    px_best = plan.exploration.views[best].key_pixels
    px_reached = plan.reached.key_pixels if plan.reached is not None else None
    summary = {
        "task": task_name, "seed": seed, "occluders": occluders,
        "sensor_noise": None if renderer.sensor is None else dataclasses.asdict(renderer.sensor),
        "valid": plan.valid, "reason": plan.reason,
        "observer": plan.observer, "actor": plan.actor, "task_observer": state.observer,
        "timings_s": plan.timings, "compute_s": plan.compute_seconds, "exploration_sim_s": plan.exploration_sim_s,
        "heldout_psnr_db": plan.heldout_psnr, "heldout_psnr_reported_db": plan.heldout_psnr_reported,
        "feasible_candidates": None if plan.candidates is None
        else plan.candidates.num_feasible, "candidates": None if plan.candidates is None else plan.candidates.count,
        "refine_initial_losses": None if plan.refine is None else plan.refine.initial_losses.tolist(),
        "refine_final_losses": None if plan.refine is None else plan.refine.final_losses.tolist(),
        "goal_source": plan.goal_source,
        # stage -> the largest tile overflow of its renders (0 = exact; non-zero = truncated renders)
        "render_overflow": dict(plan.render_overflow), "key_visibility": {
            "best_exploration_view": {"index": best, "visibility": vis_best, "key_pixels": px_best},
            "max_over_observer_views": vis_max, "reached_view": vis_reached, "reached_key_pixels": px_reached},
        "pictures": pictures, "viewer": os.path.join(VIEWER_DIR, "views.json"),
        "video": VIDEO_PATH if video else None, "wall_s": time.perf_counter() - t_start,
    }
    atomic_write_bytes(os.path.join(out, "summary.json"),
                       json.dumps(summary, indent=2, default=lambda o: o.item() if hasattr(o, "item") else str(o))
                       .encode())
    print(timing_table(plan))
    print()
    fmt = lambda v: "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.0f} %"  # noqa: E731
    print(f"observer: {plan.observer}, actor: {plan.actor}; plan {'valid' if plan.valid else 'INVALID: ' + plan.reason}")
    print(f"key-part visibility: best exploration view (#{best}, by match score) {fmt(vis_best)}, "
          f"reached view {fmt(vis_reached)} (best of the observer's three: {fmt(vis_max)}); visible key-part pixels "
          f"(128 x 96) {px_best} -> {px_reached}")
    print(f"held-out PSNR {plan.heldout_psnr:.1f} dB after test-time pose alignment ({plan.heldout_psnr_reported:.1f} dB "
          f"at the reported pose); outputs in {os.path.abspath(out)}")
    print(where_to_look(out, pictures, video))
    if plan.max_render_overflow > 0:
        print(f"WARNING: truncated renders (tile overflow by stage {plan.render_overflow}); raise "
              f"PipelineConfig.render.tile_capacity (now {config.render.tile_capacity})", file=stream)
    return summary
