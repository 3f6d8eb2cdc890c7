"""A viewer folder (``viewer.data``) from one active-vision plan: ``save_plan_views`` is what ``obact demo``
and the AV episodes of ``obact eval --save-views`` call after ``active.pipeline.plan_view``."""

from __future__ import annotations

import os

import numpy as np

from obact_jax.geometry import host
from obact_jax.viewer.data import SCENE_FILE, Intrinsics, RobotPose, ViewerCamera, ViewerData, write_viewer_data

ARMS = ("left", "right")


def robot_pose(scene, qpos: np.ndarray) -> RobotPose:
    """The ``RobotPose`` of a full qpos (nq,) of an ``sim.aloha.AlohaScene``."""
    q = np.asarray(qpos, np.float64)
    return RobotPose({a: q[scene.arm_qpos_adr[a]] for a in ARMS},
                     {a: float(q[scene.finger_qpos_adr[a][0]]) for a in ARMS})


def plan_views(plan, demo, *, title: str, robot: RobotPose | None = None, demo_truth: np.ndarray | None = None,
               info: dict | None = None) -> tuple[ViewerData, object, dict]:
    """(``ViewerData``, the Gaussians or None, {image name: (H, W, 3)}) of ``plan`` (an
    ``active.pipeline.ViewPlan``) against the demonstration capture ``demo`` (a ``robot.Observation``).
    robot: the final robot pose; demo_truth: (4, 4) v*_demo in the test scene (simulator truth) or None;
    info: extra values for the panel (plan validity, roles and the goal source are always given)."""
    cams, images = [], {}
    expl = plan.exploration
    for i, v in enumerate(expl.views):
        role = "observer" if v.arm == plan.observer else "actor"
        reached = bool(expl.reached[i])
        name = f"explore_{i}"
        if reached:
            images[name] = v.rgb
        cams.append(ViewerCamera(
            name, "exploration", v.T_world_cam_reported if reached else expl.T_world_cam_target[i],
            Intrinsics.of(v.camera), arm=v.arm, image=f"images/{name}.png" if reached else "",
            note=f"exploration view {i}, {v.arm} arm ({role})"
                 + (f", key part {100 * v.key_visibility:.0f} % visible" if reached else ", not reached")))
    init = plan.initialisation
    work = Intrinsics.of(init.work_camera) if init is not None else Intrinsics.of(demo.camera)
    if plan.candidates is not None:
        T = host.to_matrix(plan.candidates.T_world_cam)
        feas = np.asarray(plan.candidates.feasible, bool)
        scores = None if init is None else np.asarray(init.scores.scores, np.float64)
        for i in range(len(T)):
            s = None if scores is None or not feas[i] else float(scores[i])
            cams.append(ViewerCamera(
                f"candidate_{i}", "candidate", T[i], work, arm=plan.observer, score=s, feasible=bool(feas[i]),
                note=f"candidate {i}: " + ("infeasible (IK or collision)" if not feas[i]
                                           else "not scored" if s is None else f"match score {s:.3f}")))
    ref = plan.refinement
    if init is not None and init.T_world_cam_init is not None:
        has = ref is not None and "initial" in ref.renders
        if has:
            images["render_initial"] = ref.renders["initial"][0]
        cams.append(ViewerCamera("initial", "initial", init.T_world_cam_init, work, arm=plan.observer,
                                 render="images/render_initial.png" if has else "",
                                 note=f"initial view of eq. 7 ({init.init_source})"))
    if ref is not None:
        images["render_refined"] = ref.renders["refined"][0]
        cams.append(ViewerCamera("refined", "refined", ref.T_world_cam, work, arm=plan.observer,
                                 render="images/render_refined.png",
                                 note="refined view (eq. 7)" + ("" if ref.result.valid else
                                                                f", invalid: {ref.result.reason}")))
    if plan.reached is not None:
        r = plan.reached
        images["reached"] = r.rgb
        cams.append(ViewerCamera("reached", "reached", r.T_world_cam_reported, Intrinsics.of(r.camera), arm=r.arm,
                                 image="images/reached.png",
                                 note=f"reached view ({plan.goal_source}), key part {100 * r.key_visibility:.0f} % "
                                      f"visible"))
    images["demo"] = demo.rgb
    loc = plan.roles.location
    if loc is not None and loc.valid:
        cams.append(ViewerCamera("demo", "demo", loc.T_world_cam, Intrinsics.of(demo.camera), image="images/demo.png",
                                 note=f"the demonstration camera as located from exploration view {loc.view} "
                                      f"({loc.num_inliers} inliers); image: the demonstration"))
    if demo_truth is not None:
        cams.append(ViewerCamera("demo_truth", "demo_truth", demo_truth, Intrinsics.of(demo.camera),
                                 image="images/demo.png",
                                 note="v*_demo relative to the test object (simulator truth); image: the "
                                      "demonstration"))
    fit = plan.fit
    gaussians = None if fit is None else fit.gaussians
    T_recon = (np.array([1.0, 0, 0, 0, 0, 0, 0, 1.0]) if fit is None
               else np.asarray(fit.T_robot_recon.wxyz_xyz_s, np.float64))
    centre = plan.centre if plan.centre is not None else np.mean([c.T_world_cam[:3, 3] for c in cams], axis=0)
    panel = {"valid": bool(plan.valid), "reason": plan.reason, "observer": plan.observer, "actor": plan.actor,
             "goal": plan.goal_source, "gaussians": 0 if gaussians is None else int(gaussians.num_gaussians)}
    panel.update(info or {})
    data = ViewerData(title=title, cameras=tuple(cams), scene=SCENE_FILE if gaussians is not None else "",
                      T_world_recon=T_recon, robot=robot, look_at=np.asarray(centre, np.float64), info=panel)
    return data, gaussians, images


def save_plan_views(folder: str | os.PathLike, plan, demo, **kwargs) -> str:
    """Write ``plan_views(plan, demo, **kwargs)`` into ``folder`` (``write_viewer_data``); returns the path of
    its views.json."""
    data, gaussians, images = plan_views(plan, demo, **kwargs)
    return write_viewer_data(folder, data, gaussians, images)


__all__ = ["plan_views", "robot_pose", "save_plan_views"]
