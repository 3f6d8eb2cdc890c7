"""Role assignment (§III-B): the arm whose exploration views match the demonstration best becomes
the observer, the other the actor.  The score per view is ``match_score`` (confidence-weighted
matches on the object) against the demonstration image; an arm's aggregate is the sum over its
views (or the max, which favours one very good view).

Beyond the paper, ``locate_demo_view`` + ``reassign_by_location``: register the exploration RGB-D views to
the RGB-D demonstration (matches lifted by depth, Procrustes-RANSAC) to estimate where v*_demo is in the
test scene, and make the observer the arm whose exploration cameras are nearer to it.  Under occlusion the
match score favours the arm whose views are *not* hidden, which is often the arm far from v*_demo; the
located view does not depend on how many matches survive, only on one view registering well.

Further beyond the paper, ``reassign_by_reach`` (method "reach"): the located demo camera also says where the
transferred keyframes will be (the demo's camera-frame keyframes carried by it), before the observer moves;
when the location rule's actor cannot reach them all and the other arm can, the two swap.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping, Sequence

import jax
import numpy as np

from obact_jax.geometry import Camera
from obact_jax.vision import Matcher, SiftMatcher, match_scores, relative_object_pose


@dataclasses.dataclass(frozen=True)
class RoleAssignment:
    """observer, actor: arm names; view_scores: arm -> (V,) float32 match score per exploration view;
    aggregate: arm -> float; valid: False when no view of either arm has a match on the object
    (the observer is then the first arm, arbitrarily); reason: '' or why not valid; location: the
    ``DemoLocation`` that ``exploration_roles`` found with method "location" (valid or not), else None."""

    observer: str
    actor: str
    view_scores: dict
    aggregate: dict
    valid: bool
    reason: str
    method: str = "match"  # "match" (the paper), "location" (reassign_by_location), "reach" (reassign_by_reach)
    location: "DemoLocation | None" = None


def assign_roles(
    demo_image,
    demo_mask,
    arm_images: Mapping[str, Sequence],
    arm_masks: Mapping[str, Sequence] | None = None,
    *,
    matcher: Matcher | None = None,
    aggregate: str = "sum",
) -> RoleAssignment:
    """Pick the observer among exactly two arms.

    demo_image: (H, W, 3) float in [0, 1] or uint8; demo_mask: (H, W) object mask or None;
    arm_images: {arm: V images (H', W', 3)} in a fixed order (ties go to the first arm);
    arm_masks: {arm: V object masks (H', W')} or None (whole images); matcher: default SiftMatcher();
    aggregate: "sum" or "max" over an arm's views.
    """
    if aggregate not in ("sum", "max"):
        raise ValueError(f"aggregate must be 'sum' or 'max', got {aggregate!r}")
    arms = list(arm_images)
    if len(arms) != 2:
        raise ValueError(f"arm_images must name exactly two arms, got {arms}")
    if arm_masks is not None and set(arm_masks) != set(arms):
        raise ValueError(f"arm_masks must have the same arms as arm_images ({arms}), got {list(arm_masks)}")
    matcher = SiftMatcher() if matcher is None else matcher
    ref_mask = None if demo_mask is None else np.asarray(demo_mask) > 0.5
    view_scores, agg = {}, {}
    for arm in arms:
        imgs = arm_images[arm]
        if len(imgs) == 0:
            raise ValueError(f"arm_images[{arm!r}] must hold at least one image")
        masks = None if arm_masks is None else [np.asarray(m) > 0.5 for m in arm_masks[arm]]
        s = match_scores(matcher, demo_image, ref_mask, imgs, masks)
        view_scores[arm] = s
        agg[arm] = float(s.sum() if aggregate == "sum" else s.max())
    # strict '>' so ties keep the first arm
    observer = arms[1] if agg[arms[1]] > agg[arms[0]] else arms[0]
    actor = arms[0] if observer == arms[1] else arms[1]
    valid = max(agg.values()) > 0.0
    return RoleAssignment(observer=observer, actor=actor, view_scores=view_scores, aggregate=agg, valid=valid,
                          reason="" if valid else "no exploration view has a match on the object")


@dataclasses.dataclass(frozen=True)
class DemoLocation:
    """T_world_cam: (4, 4) estimated pose of the demonstration camera in the test scene (robot frame;
    identity when not valid); view: index of the exploration view it came from (-1 if none);
    num_inliers: that registration's inliers; valid: some view registered with >= min_inliers."""

    T_world_cam: np.ndarray
    view: int
    num_inliers: int
    valid: bool


def locate_demo_view(key, demo_rgb, demo_depth, demo_mask, demo_camera: Camera, views: Sequence, *,
                     matcher: Matcher | None = None, min_inliers: int = 6,
                     inlier_threshold: float = 0.005) -> DemoLocation:
    """Where the demonstration camera is in the test scene, from the best-registering exploration view.

    demo_rgb: (H, W, 3); demo_depth: (H, W) metres; demo_mask: (H, W) bool; views: sequence of
    (rgb (H', W', 3), depth (H', W'), mask (H', W') bool, camera, T_world_cam (4, 4) reported) tuples.
    For each view, object matches lifted by both depths give Delta (demo-camera object points -> view
    camera); the demo camera is then ``T_world_cam @ Delta``.  The registration with most inliers wins
    (``min_inliers`` 6, as for trajectory transfer: at 8 one occluded Pick Mug scene registered in no view).
    """
    matcher = SiftMatcher() if matcher is None else matcher
    demo_mask = np.asarray(demo_mask, bool)
    best = DemoLocation(np.eye(4), -1, 0, False)
    for i, (rgb, depth, mask, camera, T_world_cam) in enumerate(views):
        mask = np.asarray(mask, bool)
        if not mask.any() or not demo_mask.any():
            continue
        m = matcher(demo_rgb, rgb, demo_mask, mask)
        rel = relative_object_pose(jax.random.fold_in(key, i), m, np.asarray(demo_depth, np.float32),
                                   np.asarray(depth, np.float32), demo_camera, camera,
                                   inlier_threshold=inlier_threshold, min_inliers=min_inliers)
        n = int(rel.num_inliers)
        if bool(rel.valid) and n > best.num_inliers:
            T = np.asarray(T_world_cam, np.float64) @ np.asarray(rel.delta_T_cam_obj.as_matrix(), np.float64)
            if np.isfinite(T).all():
                best = DemoLocation(T, i, n, True)
    return best


def reassign_by_location(roles: RoleAssignment, location: DemoLocation, arm_eyes: Mapping[str, np.ndarray]
                         ) -> RoleAssignment:
    """The observer is the arm whose exploration camera centres (arm -> (V, 3)) are nearer, on average, to
    the located demo camera; ``roles`` (the match-score assignment, whose view scores are kept) when the
    location is not valid."""
    if set(arm_eyes) != {roles.observer, roles.actor}:
        raise ValueError(f"arm_eyes must name the arms {roles.observer!r} and {roles.actor!r}, got {list(arm_eyes)}")
    if not location.valid:
        return roles
    eye = location.T_world_cam[:3, 3]
    d = {a: float(np.mean(np.linalg.norm(np.reshape(np.asarray(e, float), (-1, 3)) - eye, axis=1)))
         for a, e in arm_eyes.items()}
    observer = min(d, key=d.get)
    actor = roles.actor if observer == roles.observer else roles.observer
    return dataclasses.replace(roles, observer=observer, actor=actor, method="location")


def reassign_by_reach(roles: RoleAssignment, location: DemoLocation, T_cam_ee: np.ndarray,
                      reach: Callable[[str, np.ndarray], np.ndarray]) -> RoleAssignment:
    """Swap observer and actor when the actor cannot reach the transferred keyframes and the observer can.

    T_cam_ee: (K, 4, 4) the demo's end-effector keyframes in the demo camera's frame; carried by the located
    demo camera they are ``location.T_world_cam @ T_cam_ee`` in the robot's world (all from the exploration
    views' registration with reported poses: known before the observer moves).  reach(arm, T_world_ee
    (K, 4, 4)) -> (K,) bool: ``arm`` reaches each (believed kinematics).  ``roles`` unchanged when the
    location is not valid or the swap does not help; else method "reach"."""
    if not location.valid:
        return roles
    T_world_ee = np.asarray(location.T_world_cam, np.float64)[None] @ np.asarray(T_cam_ee, np.float64)
    if np.asarray(reach(roles.actor, T_world_ee), bool).all():
        return roles
    if not np.asarray(reach(roles.observer, T_world_ee), bool).all():
        return roles
    return dataclasses.replace(roles, observer=roles.actor, actor=roles.observer, method="reach")


ROLE_METHODS = ("match", "location")  # need the exploration and the demo capture only (the pipeline's options)
TRAJECTORY_ROLE_METHODS = ROLE_METHODS + ("reach",)  # "reach" also needs the demo's keyframes (trajectory transfer)


def exploration_roles(key, demo, exploration, *, method: str = "location", matcher: Matcher | None = None,
                      T_cam_ee: np.ndarray | None = None,
                      reach: Callable[[str, np.ndarray], np.ndarray] | None = None) -> RoleAssignment:
    """Stage 2 on a whole exploration: ``assign_roles`` (the paper's match score) and, for
    ``method="location"``, ``locate_demo_view`` + ``reassign_by_location`` on top of it; ``method="reach"``
    adds ``reassign_by_reach`` on top of that (needs ``T_cam_ee`` (K, 4, 4), the demo's keyframes in its
    camera frame, and ``reach``, see there).

    demo: an observation with rgb (H, W, 3), depth (H, W), obj_mask (H, W) and camera (the v*_demo capture);
    exploration: an ``active.explore.Exploration`` (views with rgb, depth, obj_mask, camera,
    T_world_cam_reported; ``reached`` per view; ``of_arm(arm)`` indices); key: jax PRNG key for RANSAC.
    """
    if method not in TRAJECTORY_ROLE_METHODS:
        raise ValueError(f"method must be one of {TRAJECTORY_ROLE_METHODS}, got {method!r}")
    if method == "reach" and (T_cam_ee is None or reach is None):
        raise ValueError("method 'reach' needs T_cam_ee (the demo's camera-frame keyframes) and reach")
    arms = tuple(dict.fromkeys(exploration.arms))
    roles = assign_roles(demo.rgb, demo.obj_mask, {a: exploration.images(a) for a in arms},
                         {a: exploration.masks(a) for a in arms}, matcher=matcher)
    if method == "match":
        return roles
    seen = [i for i, v in enumerate(exploration.views) if exploration.reached[i] and v.obj_mask.any()]
    views = [(v.rgb, v.depth, v.obj_mask, v.camera, v.T_world_cam_reported)
             for v in (exploration.views[i] for i in seen)]
    loc = locate_demo_view(key, demo.rgb, demo.depth, demo.obj_mask, demo.camera, views, matcher=matcher)
    eyes = {a: np.stack([exploration.views[i].T_world_cam_reported[:3, 3] for i in exploration.of_arm(a)])
            for a in arms}
    roles = dataclasses.replace(reassign_by_location(roles, loc, eyes), location=loc)
    return roles if method == "location" else reassign_by_reach(roles, loc, T_cam_ee, reach)

