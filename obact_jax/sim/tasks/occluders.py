"""Occluders (tall boxes that hide the key part from chosen exploration views) and harmless distractors.

Occluders stand between the key part and an exploration camera, on the table, clear of the task object's
footprint, of the actor's reach corridor (the task's keep-out segments, e.g. object -> actor base) and of the demonstration view's line of
sight, (both mirror demo views), so they make the static views worse without making the task physically impossible.
"""

from __future__ import annotations

import math

import numpy as np

from obact_jax.sim import aloha
from obact_jax.sim.tasks import _common as C

OCC_HALF = (0.05, 0.012, 0.14)  # half sizes (m): 10 cm wide, 28 cm tall
OCC_MASS = 0.4
CORRIDOR_HALF_WIDTH = 0.10  # keep occluders this far from the object -> actor-base segment (m)
DEMO_CLEARANCE_DEG = 40.0
PARK_X, PARK_Y = (-0.78, 0.78), 0.12  # far table corners for occluders no view admits  # and this far (horizontal angle at the key part) from the demo camera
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


def place_occluders(rng: np.random.Generator, T_world_obj: np.ndarray, footprint: float, key_c: np.ndarray,
                    keepout: list, demo_eyes: np.ndarray, views: np.ndarray, k: int):
    """Poses (k, 4, 4) of k occluders and the exploration view (k,) each hides.

    For each candidate view (random order) the occluder goes on the horizontal line from the key part
    towards the camera, at the nearest distance that clears the object footprint and still crosses the
    line of sight below its top; views whose occluder would block the actor's corridor or the demo view
    are skipped (the clearances are relaxed in steps when too few views remain).  An occluder no view
    admits is parked on a far table corner, with view index -1.
    """
    obj = T_world_obj[:2, 3]
    demo_dirs = [e[:2] - key_c[:2] for e in np.reshape(demo_eyes, (-1, 3))]
    top = 2 * OCC_HALF[2] - 0.03
    order = rng.permutation(len(views))
    # Relax the corridor and demo-view clearances step by step when the strict ones leave too few views.
    for corridor, clearance in ((CORRIDOR_HALF_WIDTH, DEMO_CLEARANCE_DEG), (0.08, 30.0), (0.07, 20.0), (0.07, 10.0)):
        placed, chosen = [], []
        for v in order:
            eye = views[v][:3, 3]
            d = eye[:2] - key_c[:2]
            D = float(np.linalg.norm(d))
            if D < 0.1 or any(_angle_deg(d, dd) < clearance for dd in demo_dirs):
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
                placed.append(c)
                chosen.append(int(v))
                break
            if len(chosen) == k:
                break
        if len(chosen) == k:
            break
    poses = []
    for c, v in zip(placed, chosen):
        d = views[v][:2, 3] - c
        yaw = math.atan2(d[1], d[0]) + math.pi / 2  # wide face (box x) across the line of sight
        poses.append(C.pose(C.rot_z(yaw), (c[0], c[1], OCC_HALF[2])))
    for i in range(len(chosen), k):  # no admissible view left: park it on a far table corner
        poses.append(C.pose(None, (PARK_X[i % 2], PARK_Y, OCC_HALF[2])))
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
        out.append(C.pose(C.rot_z(rng.uniform(-math.pi, math.pi)), (c[0], c[1], z)))
    return np.stack(out) if out else np.zeros((0, 4, 4))
