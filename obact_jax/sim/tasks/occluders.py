"""Occluders (tall boxes that hide the key part from chosen exploration views) and harmless distractors.

Occluders stand between the key part and the exploration cameras most like the demonstration view, on the
table, clear of the task object's footprint, of the actor's reach corridor (the task's keep-out segments, e.g.
object -> actor base) and of the demonstration cameras' sight lines (both mirror demo views), so they make
the static views worse without hiding the key part from v*_demo or making the task physically impossible.
"""

from __future__ import annotations

import math

import numpy as np

from obact_jax.geometry import host
from obact_jax.sim import aloha

OCC_HALF = (0.05, 0.012, 0.14)  # half sizes (m): 10 cm wide, 28 cm tall
OCC_MASS = 0.4
CORRIDOR_HALF_WIDTH = 0.10  # keep occluders this far from the object -> actor-base segment (m)
DEMO_MARGIN = 0.01  # occluders keep this far (m) off the demo cameras' sight lines to the key part
KEY_RADIUS = 0.02  # sight lines are checked to the key part's centre and to points this far around it (m)
# Occluder centres keep this far (horizontally) from every exploration camera, so the wrist, fingers and the
# arm's approach stay clear: without it, 25-35 % of Pick Mug / Retrieve Pack exploration views became
# unreachable (the box stood where the gripper goes) instead of showing the occluder.
EYE_CLEARANCE = 0.15
# ... and clear of the gripper of a wrist camera at v*_demo: a segment from the demo eye GRIPPER_REACH along its
# line of sight, inflated by GRIPPER_MARGIN (the fingers sit ahead of and below the camera).  Without it the
# occluder kept v*_demo's view clear but stood where its gripper goes: the observer at v*_demo touched an
# occluder in 12 of 15 occluded Insert Coin scenes (2/20 Hammer Nail, 1/10 Pick Mug), and on Pick Mug 3 of 10
# refined views 1-3 cm from v*_demo were unreachable, so the observer fell back to a candidate 15-18 cm away.
# 0.16 / 0.04 is the smallest setting tried that clears every demo pose (seeds 0-19).
GRIPPER_REACH, GRIPPER_MARGIN = 0.16, 0.04
PARK_X, PARK_Y = (-0.78, 0.78), 0.12  # far table corners for occluders no view admits
_DISTRACTOR_GEOMS = (
    aloha.GeomSpec("sphere", (0.022,), rgba=(0.2, 0.6, 0.9, 1.0), mass=0.05),
    aloha.GeomSpec("box", (0.02, 0.03, 0.02), rgba=(0.9, 0.8, 0.2, 1.0), mass=0.05),
)


def occluder_specs(k: int) -> tuple[aloha.ObjectSpec, ...]:
    """k occluder ObjectSpecs (free bodies named occluder<i>; reset places them)."""
    cols = [(0.45, 0.5, 0.55, 1.0), (0.55, 0.45, 0.4, 1.0), (0.4, 0.55, 0.45, 1.0)]
    return tuple(
        aloha.ObjectSpec(f"occluder{i}", (aloha.GeomSpec("box", OCC_HALF, rgba=cols[i % 3], mass=OCC_MASS),),
                         pos=(0.0, -0.3 - 0.3 * i, OCC_HALF[2]))
        for i in range(k)
    )


def distractor_specs(m: int) -> tuple[aloha.ObjectSpec, ...]:
    return tuple(
        aloha.ObjectSpec(f"distractor{i}", (_DISTRACTOR_GEOMS[i % 2],), pos=(0.5, -0.3 - 0.2 * i, 0.03))
        for i in range(m)
    )


def _seg_dist(p, a, b) -> float:
    ab = b - a
    s = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + s * ab)))


def _angle_deg(u, v) -> float:
    c = np.dot(u, v) / max(np.linalg.norm(u) * np.linalg.norm(v), 1e-12)
    return math.degrees(math.acos(np.clip(c, -1.0, 1.0)))


def _segment_hits_box(a, b, T_world_box, half, margin: float) -> bool:
    """Whether the 3-D segment a -> b passes within ``margin`` of the box (slab test on the inflated box)."""
    R, t = T_world_box[:3, :3], T_world_box[:3, 3]
    p, d = R.T @ (a - t), R.T @ (b - a)
    h = np.asarray(half) + margin
    lo, hi = 0.0, 1.0
    for i in range(3):
        if abs(d[i]) < 1e-12:
            if abs(p[i]) > h[i]:
                return False
            continue
        t0, t1 = sorted(((-h[i] - p[i]) / d[i], (h[i] - p[i]) / d[i]))
        lo, hi = max(lo, t0), min(hi, t1)
        if lo > hi:
            return False
    return True


def _occluder_pose(c: np.ndarray, eye: np.ndarray) -> np.ndarray:
    d = eye[:2] - c
    yaw = math.atan2(d[1], d[0]) + math.pi / 2  # wide face (box x) across the line of sight
    return host.pose(host.rot_z(yaw), (c[0], c[1], OCC_HALF[2]))


def place_occluders(rng: np.random.Generator, T_world_obj: np.ndarray, footprint: float, key_c: np.ndarray,
                    keepout: list, demo_eyes: np.ndarray, views: np.ndarray, k: int):
    """Poses (k, 4, 4) of k occluders and the exploration view (k,) each hides.

    The views most like the demonstration (smallest horizontal angle to a demo camera, as seen from the
    key part) are blocked first: those are the views a static camera would use, so the occluders sit "in
    front of the demonstration-like direction" while the demo views themselves stay clear.  For each
    view in that order the occluder goes on the horizontal line from the key part towards the camera, at
    the nearest distance that clears the object footprint, crosses the line of sight below its top, keeps
    ``DEMO_MARGIN`` off every demo camera's sight lines to the key part and ``GRIPPER_MARGIN`` off the gripper of
    a wrist camera there, ``EYE_CLEARANCE`` from every exploration camera, and stays clear of the actor's
    corridor (relaxed in steps when too few views remain).  Ties are broken by ``rng``.  An occluder no
    view admits is parked on a far table corner, with view index -1.
    """
    obj = T_world_obj[:2, 3]
    eyes = np.reshape(demo_eyes, (-1, 3))
    demo_dirs = [e[:2] - key_c[:2] for e in eyes]
    top = 2 * OCC_HALF[2] - 0.03
    angle = [min(_angle_deg(v[:2, 3] - key_c[:2], dd) for dd in demo_dirs) for v in views]
    order = sorted(range(len(views)), key=lambda v: (angle[v], rng.uniform()))
    # sight lines of the demo cameras to the key part's centre and to points around it
    ring = [np.zeros(3)] + [np.array([dx, dy, 0.0]) for dx, dy in ((KEY_RADIUS, 0), (-KEY_RADIUS, 0),
                                                                  (0, KEY_RADIUS), (0, -KEY_RADIUS))]
    # Only the corridor is relaxed: keeping just the centre's sight line clear left v*_demo 36-54 % of the
    # drawer handle (Open Drawer), so an occluder that cannot keep them all clear is parked instead.
    for corridor in (CORRIDOR_HALF_WIDTH, 0.08, 0.07):
        placed, chosen, poses = [], [], []
        for v in order:
            eye = views[v][:3, 3]
            d = eye[:2] - key_c[:2]
            D = float(np.linalg.norm(d))
            if D < 0.1:
                continue
            d = d / D
            for s in np.arange(0.05, 0.26, 0.01):
                c = key_c[:2] + s * d
                h = key_c[2] + s * (eye[2] - key_c[2]) / D  # line-of-sight height above the occluder
                if h > top:
                    break
                if np.linalg.norm(c - obj) < footprint + 0.055:
                    continue
                if any(_seg_dist(c, a, b) < corridor for a, b in keepout) or any(np.linalg.norm(c - p) < 0.12 for p in placed):
                    break
                if min(np.linalg.norm(c - w[:2, 3]) for w in views) < EYE_CLEARANCE:
                    continue
                T = _occluder_pose(c, eye)
                if any(_segment_hits_box(key_c + o, e, T, OCC_HALF, DEMO_MARGIN) for e in eyes for o in ring):
                    continue  # farther out the box covers a smaller angle: it may clear the demo view there
                if any(_segment_hits_box(e, e + GRIPPER_REACH * (key_c - e) / np.linalg.norm(key_c - e), T, OCC_HALF,
                                         GRIPPER_MARGIN) for e in eyes):
                    continue
                placed.append(c)
                chosen.append(int(v))
                poses.append(T)
                break
            if len(chosen) == k:
                break
        if len(chosen) == k:
            break
    for i in range(len(chosen), k):  # no admissible view left: park it on a far table corner
        poses.append(host.pose(None, (PARK_X[i % 2], PARK_Y, OCC_HALF[2])))
        chosen.append(-1)
    return np.stack(poses), np.array(chosen, np.int64)


def place_distractors(rng: np.random.Generator, T_world_obj: np.ndarray, footprint: float, actor: str,
                      occluder_poses: np.ndarray, m: int) -> np.ndarray:
    """Poses (m, 4, 4) of small distractors on the table, away from the object, corridor and occluders."""
    obj = T_world_obj[:2, 3]
    base = aloha.BASE_POS[actor][:2]
    others = [p[:2, 3] for p in occluder_poses]
    out = []
    for i in range(m):
        for _ in range(200):
            c = np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.2, 0.8)])
            if (np.linalg.norm(c - obj) > footprint + 0.1 and _seg_dist(c, obj, base) > CORRIDOR_HALF_WIDTH
                    and all(np.linalg.norm(c - o) > 0.1 for o in others)):
                break
        others.append(c)
        z = 0.022 if i % 2 == 0 else 0.02
        out.append(host.pose(host.rot_z(rng.uniform(-math.pi, math.pi)), (c[0], c[1], z)))
    return np.stack(out) if out else np.zeros((0, 4, 4))
