"""The record of one trajectory-transfer episode: one frozen record per stage, composed into ``TTRecord``.

Each field says what it is and whether it is what the robot *believed* / decided (the method's own
quantities) or simulator *truth*, used for scoring and diagnostics only (the method never sees it).
``TTRecord.to_json()`` is the flat mapping written to ``episodes.jsonl``; a stage the episode did not reach
is None and its keys are absent there.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

TRANSFER_TOL_M, TRANSFER_TOL_DEG = 0.01, 5.0  # keyframes off by more than this: a 'transfer' failure
IK_OK_MIN = 0.98  # under this fraction of dense IK steps feasible: an 'ik' failure


@dataclasses.dataclass(frozen=True)
class RolesStage:
    """Stages 1-2: exploration (six views, both arms) and the observer / actor roles."""

    observer: str  # the arm that observes the test scene (method's choice; the task's welded arm acts)
    actor: str  # the arm the method assigns to act
    task_actor: str  # truth: the task's own choice of actor for this scene
    swapped: bool  # the observer is not the demo's observer (roles swapped w.r.t. the demo)
    valid: bool  # some exploration view matched the demo image (method); written as ``roles_valid``
    method: str  # the roles method asked for ("location" or "match"); ``roles_method``
    decided_by: str  # the method that decided ("match" where no view registered to the demo); ``roles_by``
    view_scores: Mapping[str, tuple]  # arm -> (3,) match scores of its exploration views against the demo
    exploration_reached: tuple  # (6,) bool: each exploration view was reached (believed IK + free path)
    exploration_visibility: tuple  # truth: (6,) key-part visibility 0..1 at each exploration view
    static_view: int  # index 0..5 of the observer's exploration view with the highest match score
    yaw_rel_deg: float  # truth: object yaw minus the demo's, degrees in [-180, 180)
    # the exploration's simulated arm-motion time, s (``Exploration.sim_seconds``: what a real robot's moves
    # would take at the simulated speed, beside the wall time of computing it); None in a view-cache entry
    # written before the field existed; written only when set
    exploration_sim_s: float | None = None

    def to_json(self) -> dict:
        out = {"task_actor": self.task_actor, "yaw_rel_deg": self.yaw_rel_deg, "observer": self.observer,
               "actor": self.actor, "swapped": self.swapped, "roles_valid": self.valid,
               "roles_method": self.method, "roles_by": self.decided_by,
               "view_scores": {a: list(v) for a, v in self.view_scores.items()},
               "exploration_reached": list(self.exploration_reached),
               "exploration_visibility": list(self.exploration_visibility), "static_view": self.static_view}
        if self.exploration_sim_s is not None:
            out["exploration_sim_s"] = self.exploration_sim_s
        return out


@dataclasses.dataclass(frozen=True)
class ViewStage:
    """Stage 3: the test image, from the AV view (``plan_view``) or an exploration view (static, fallback)."""

    camera_mode: str  # "static" or "av": what was asked (not written here; ``TTRecord.camera_mode``)
    test_view: str  # "av" or f"exploration{v}": where the test image was taken
    observer_moved: bool  # the observer's path there was free and it moved (else the earlier capture)
    actor_home: bool  # the actor's path home was free and it went there
    av_valid: bool | None  # the AV plan's validity (None in static mode)
    av_reason: str  # why the AV plan is invalid ("" otherwise)
    av_fallback: bool  # AV mode fell back to the static exploration view
    av_timings: Mapping[str, float] | None  # AV mode only: the pipeline's stage -> wall s
    av_goal_source: str | None  # AV mode only: where the AV goal pose came from (``ViewPlan.goal_source``)
    # AV mode only: the pipeline's stage -> largest tile overflow of its renders (``ViewPlan.render_overflow``;
    # non-zero = truncated renders)
    av_render_overflow: Mapping[str, int] | None
    view_err_m: float  # truth: test camera vs demo camera, both in their object frames, metres
    view_err_deg: float  # truth: the same, degrees
    key_visibility: float  # truth: key-part visibility 0..1 at the test view
    object_pixels: int  # object-mask pixels of the test image (the robot's mask)
    object_moved_m: float  # truth: object displacement since the reset, metres (before execution)
    test_view_ok: bool  # the test image shows the object (mask non-empty)

    def to_json(self) -> dict:
        out = {}
        if self.camera_mode == "av":
            out.update(av_timings=dict(self.av_timings or {}), av_goal_source=self.av_goal_source,
                       av_render_overflow=dict(self.av_render_overflow or {}))
        out.update(test_view=self.test_view, observer_moved=self.observer_moved, actor_home=self.actor_home,
                   view_err_m=self.view_err_m, view_err_deg=self.view_err_deg, av_valid=self.av_valid,
                   av_reason=self.av_reason, av_fallback=self.av_fallback, key_visibility=self.key_visibility,
                   object_pixels=self.object_pixels, object_moved_m=self.object_moved_m,
                   test_view_ok=self.test_view_ok)
        return out


@dataclasses.dataclass(frozen=True)
class PoseStage:
    """Stage 4: the relative object pose Delta^C T_obj (demo camera -> test camera) from matches."""

    num_matches: int  # matches between the demo and test images (on the object masks)
    num_lifted: int  # matches with depth on both sides
    num_inliers: int  # Procrustes-RANSAC inliers (5 mm)
    rmse_m: float  # inlier RMSE of the estimate, metres (method)
    valid: bool  # Delta^C was estimated (enough inliers); ``pose_valid``
    delta_err_m: float  # truth: Delta^C vs the true one (camera origin), metres
    delta_err_deg: float  # truth: the same, degrees
    key_point_err_m: float  # truth: the key part's centre moved by the estimate vs by the truth, metres

    def to_json(self) -> dict:
        return {"num_matches": self.num_matches, "num_lifted": self.num_lifted, "num_inliers": self.num_inliers,
                "rmse_m": self.rmse_m, "pose_valid": self.valid, "delta_err_m": self.delta_err_m,
                "delta_err_deg": self.delta_err_deg, "key_point_err_m": self.key_point_err_m}


@dataclasses.dataclass(frozen=True)
class TransferStage:
    """Stage 5: the demo trajectory moved to the test actor's base with the believed poses."""

    transfer_err_m: float  # truth: transferred keyframes vs the demo's carried with the true object, metres
    transfer_err_deg: float  # truth: the same, degrees
    transfer_err_truedelta_m: float  # truth: the same with the true Delta^C (calibration error alone), m
    transfer_err_truedelta_deg: float  # truth: the same, degrees
    keyframes_ok: float  # fraction of the transferred keyframes the actor reaches (believed IK)
    executor: str  # the arm that executes (the actor, or the observer with ``reassign_actor``)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class ExecutionStage:
    """Stage 6: the open-loop execution on the physics, scored by the task's predicate (truth)."""

    success: bool  # truth: the task's success predicate
    progress: float  # truth: the task's progress 0..1
    stable: bool  # truth: the physics stayed stable
    ik_ok: float  # fraction of the dense IK steps feasible (believed kinematics)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def failure_label(success: bool, roles_valid: bool = True, test_view_ok: bool = True, pose_valid: bool = False,
                  transfer_err_m: float | None = None, transfer_err_deg: float | None = None,
                  ik_ok: float | None = None) -> str:
    """A coarse label of what limited a failed episode (first match wins):
    'roles' no exploration view matches; 'view' the test image shows no object; 'pose' Delta^C not
    estimated (too few inliers); 'transfer' keyframes off by more than TRANSFER_TOL
    (pose estimate or calibration); 'ik' under IK_OK_MIN of the dense IK feasible; 'physics' otherwise
    (grasp slipped, collision, contact).  '' for a success."""
    if success:
        return ""
    if not roles_valid:
        return "roles"
    if not pose_valid:
        return "pose" if test_view_ok else "view"
    if transfer_err_m is None or transfer_err_deg is None or ik_ok is None:
        raise ValueError("failure_label: a valid pose needs transfer_err_m, transfer_err_deg and ik_ok")
    if transfer_err_m > TRANSFER_TOL_M or transfer_err_deg > TRANSFER_TOL_DEG:
        return "transfer"
    if ik_ok < IK_OK_MIN:
        return "ik"
    return "physics"


@dataclasses.dataclass(frozen=True)
class TTRecord:
    """One trajectory-transfer episode.  A stage that was not reached is None (the episode ended before:
    no roles, no pose)."""

    camera_mode: str  # "static" or "av"
    demo_seed: int  # the scene seed of the task's demonstration
    demo_observer: str  # the demo's observer arm
    demo_actor: str  # the demo's actor arm
    roles: RolesStage
    protocol: str  # the evaluation protocol (``evaluate.config.PROTOCOL``, e.g. "fair-v2")
    robot_seed: int  # the robot of the run's population (0..K-1): its calibration error and its demo
    distractors: bool  # the test scene has the two distractors
    demo_view_occluded: bool  # truth: an occluder crosses v*_demo's sight lines to the key part (this scene)
    demo_view_visibility: float  # truth: key-part visibility 0..1 from v*_demo at the reset (renderer)
    planner_world: str  # what the motion planning checked collisions against ("truth" or "perceived")
    view: ViewStage | None = None
    pose: PoseStage | None = None
    transfer: TransferStage | None = None
    execution: ExecutionStage | None = None
    times: Mapping[str, float] = dataclasses.field(default_factory=dict)  # stage -> wall s
    total_s: float = 0.0  # wall s of the whole episode
    # stages 1-3 came from the view cache (``evaluate.plan_cache``): their times are those of the run that
    # computed them; written as ``view_cached`` only when True
    view_cached: bool = False
    # the episode's media (``evaluate.media``), relative to the evaluation's folder: its video and its viewer
    # folder ('' when not written); written only when set
    video: str = ""
    viewer: str = ""
    # truth: the test camera's pose as the robot reports it (believed FK of the encoder readings through the
    # hand-eye and base calibration) vs its true pose, metres / degrees: the calibration error the episode's
    # decisions carry (None before a test view); written only when set
    test_cam_err_m: float | None = None
    test_cam_err_deg: float | None = None

    @property
    def success(self) -> bool:
        """Truth: the task succeeded (False when the execution was not reached)."""
        return self.execution is not None and self.execution.success

    @property
    def failure(self) -> str:
        """``failure_label`` of this episode ('' for a success)."""
        if self.execution is None and self.pose is not None and self.pose.valid:
            raise ValueError("TTRecord: a valid pose without an execution")
        return failure_label(
            self.success, self.roles.valid, True if self.view is None else self.view.test_view_ok,
            self.pose is not None and self.pose.valid,
            None if self.transfer is None else self.transfer.transfer_err_m,
            None if self.transfer is None else self.transfer.transfer_err_deg,
            None if self.execution is None else self.execution.ik_ok)

    def to_json(self) -> dict:
        """The flat JSON-able mapping of ``episodes.jsonl`` (the keys of the stages reached)."""
        ex = self.execution
        out = {"success": self.success, "progress": 0.0 if ex is None else ex.progress,
               "stable": True if ex is None else ex.stable, "demo_seed": self.demo_seed,
               "demo_observer": self.demo_observer, "demo_actor": self.demo_actor, "camera_mode": self.camera_mode,
               "protocol": self.protocol, "robot_seed": self.robot_seed, "distractors": self.distractors,
               "demo_view_occluded": self.demo_view_occluded, "demo_view_visibility": self.demo_view_visibility,
               "planner_world": self.planner_world}
        for stage in (self.roles, self.view, self.pose, self.transfer):
            if stage is not None:
                out.update(stage.to_json())
        out.update(times=dict(self.times), total_s=self.total_s)
        if self.view_cached:
            out["view_cached"] = True
        if ex is not None:
            out["ik_ok"] = ex.ik_ok
        for k in ("video", "viewer"):
            if getattr(self, k):
                out[k] = getattr(self, k)
        if self.test_cam_err_m is not None:
            out.update(test_cam_err_m=self.test_cam_err_m, test_cam_err_deg=self.test_cam_err_deg)
        out["failure"] = self.failure
        return out


__all__ = ["IK_OK_MIN", "TRANSFER_TOL_DEG", "TRANSFER_TOL_M", "ExecutionStage", "PoseStage", "RolesStage",
           "TTRecord", "ViewStage", "TransferStage", "failure_label"]
