"""Occluders (tall boxes that hide the key part from exploration views drawn at random) and harmless distractors.

The paper's occluded scenario: something stands between the fixed cameras and the task object.  The
placement knows only the object (its pose, footprint and key part), the actor's reach corridor (the task's
keep-out segments, e.g. object -> actor base) and the exploration ring: the k hidden views are drawn at
random (the scene's seeded rng) among the ring views that face the object, and each box goes on the sight
line from its view to the key part.  It never sees the demonstration (v*_demo, the demo cameras or their
sight lines), so a box may hide v*_demo too, or stand where the observer's gripper goes there, as a box on
a real table would: the occluded gain is not built into the scenes.  Whether v*_demo ended up occluded is
a truth diagnostic computed after the placement (``sight_line_blocked``, ``TaskState.demo_view_occluded``),
never an input to it.
"""

from __future__ import annotations

import math

import numpy as np

from obact_jax.geometry import host
from obact_jax.sim import aloha

OCC_HALF = (0.05, 0.012, 0.14)  # half sizes (m): 10 cm wide, 28 cm tall
OCC_MASS = 0.4
CORRIDOR_HALF_WIDTH = 0.10  # keep occluders this far from the object -> actor-base segment (m)
KEY_RADIUS = 0.02  # sight lines are checked to the key part's centre and to points this far around it (m)
FACING_DEG = 35.0  # a ring view faces the object when the key part is within this of its optical axis
# Occluder centres keep this far (horizontally) from every exploration camera, so the wrist, fingers and the
# arm's approach stay clear: without it, 25-35 % of Pick Mug / Retrieve Pack exploration views became
# unreachable (the box stood where the gripper goes) instead of showing the occluder.
EYE_CLEARANCE = 0.15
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


def facing_views(views: np.ndarray, key_c: np.ndarray, max_deg: float = FACING_DEG) -> np.ndarray:
    """Indices (n,) of the camera poses ``views`` (V, 4, 4) whose optical axis points within ``max_deg`` of
    the key part's centre ``key_c`` (3,) and whose eye is at least 0.1 m from it horizontally."""
    out = []
    for v, T in enumerate(np.asarray(views, float)):
        d = np.asarray(key_c, float) - T[:3, 3]
        if np.linalg.norm(d[:2]) >= 0.1 and _angle_deg(T[:3, 2], d) <= max_deg:
            out.append(v)
    return np.array(out, np.int64)


def sight_line_blocked(eye: np.ndarray, key_c: np.ndarray, occluder_poses: np.ndarray, margin: float = 0.0) -> bool:
    """Whether any occluder box (poses (k, 4, 4), half sizes ``OCC_HALF``) crosses a sight line from ``eye``
    (3,) to the key part's centre ``key_c`` (3,) or to the four points ``KEY_RADIUS`` around it (horizontally),
    within ``margin`` (m).  Geometry only: the truth diagnostic of a camera pose being occluded."""
    ring = [np.zeros(3)] + [np.array([dx, dy, 0.0]) for dx, dy in ((KEY_RADIUS, 0), (-KEY_RADIUS, 0),
                                                                  (0, KEY_RADIUS), (0, -KEY_RADIUS))]
    eye, key_c = np.asarray(eye, float), np.asarray(key_c, float)
    return any(_segment_hits_box(key_c + o, eye, T, OCC_HALF, margin) for T in np.asarray(occluder_poses)
               for o in ring)


def place_occluders(rng: np.random.Generator, T_world_obj: np.ndarray, footprint: float, key_c: np.ndarray,
                    keepout: list, views: np.ndarray, k: int):
    """Poses (k, 4, 4) of k occluders and the exploration view (k,) each hides.

    T_world_obj (4, 4), footprint (m, the object's bounding circle), key_c (3,) the key part's centre
    (world), keepout [(a (2,), b (2,)), ...] the actor's corridor segments, views (V, 4, 4) the exploration
    ring's camera poses.  Nothing about the demonstration goes in (see the module docstring).

    The views facing the object (``facing_views``) are taken in a random order drawn from ``rng``; for each
    the occluder goes on the horizontal line from the key part towards the camera, at the nearest distance
    that clears the object footprint, crosses the line of sight below its top, keeps ``EYE_CLEARANCE`` from
    every exploration camera (so the arms' approach to the ring stays free) and stays clear of the actor's
    corridor (relaxed in steps when too few views admit a box).  The first k views of that order that admit
    one are hidden.  An occluder no view admits is parked on a far table corner, with view index -1.
    """
    obj = T_world_obj[:2, 3]
    views = np.asarray(views, float)
    top = 2 * OCC_HALF[2] - 0.03
    facing = facing_views(views, key_c)
    order = [int(v) for v in rng.permutation(facing)]
    for corridor in (CORRIDOR_HALF_WIDTH, 0.08, 0.07):
        placed, chosen, poses = [], [], []
        for v in order:
            eye = views[v][:3, 3]
            d = eye[:2] - key_c[:2]
            D = float(np.linalg.norm(d))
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
                placed.append(c)
                chosen.append(v)
                poses.append(_occluder_pose(c, eye))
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
