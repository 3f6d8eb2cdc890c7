"""Open Drawer: a unit of three drawers on slide joints; the actor opens the *second* (middle) drawer by its
handle by at least ``SUCCESS_OPEN`` (8 cm).  Key part: the middle drawer's handle (bar and posts).

Object frame: origin on the table under the cabinet centre, +x out of the drawer fronts.  The grasp is
horizontal (approach -x_obj) with the fingers closing vertically on the handle bar, then a straight pull.
Drawers are children of the cabinet (parent-child contacts are off), so only the joint range and the
joint friction act on them.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.sim import aloha
from obact_jax.sim.tasks import _common as C
from obact_jax.sim.tasks.base import (
    Task, TaskConfig, TaskScene, TaskState, Trajectory, keyframes_feasible, plan_travel, solve_keyframes,
)

HALF = (0.07, 0.09)  # cabinet half depth (x) and width (y)
BAY_Z0, BAY_H, DIVIDER = 0.02, 0.06, 0.005
BAY_CENTRES = tuple(BAY_Z0 + k * (BAY_H + DIVIDER) + BAY_H / 2 for k in range(3))
TOP_Z = BAY_Z0 + 3 * BAY_H + 2 * DIVIDER
FRONT_X = 0.082  # drawer front face (closed)
BAR_X, BAR_HALF = 0.104, (0.006, 0.04, 0.011)
SLIDE_RANGE = (0.0, 0.11)
SUCCESS_OPEN = 0.08
PULL = 0.105
TARGET = 1  # the second drawer (0 = bottom)
GRASP_X = FRONT_X + 0.006 + 0.0375  # ee so that the finger tips stop 6 mm before the front
_WOOD = (0.55, 0.4, 0.28, 1.0)
_FRONT = (0.8, 0.75, 0.65, 1.0)


class OpenDrawer(Task):
    name = "open_drawer"
    object_name = "cabinet"
    key_part = ("cabinet/drawer1_g2", "cabinet/drawer1_g3", "cabinet/drawer1_g4")
    footprint_radius = 0.13
    episode_s = 6.0
    demo_target = (BAR_X, 0.0, BAY_CENTRES[TARGET])
    demo_distance = 0.30
    demo_elevation_deg = 40.0
    demo_azimuth_deg = 75.0  # from the side of the unit: the observer is not the arm in front of it

    def objects(self, config: TaskConfig):
        hx, hy = HALF
        wall_h = (TOP_Z - BAY_Z0) / 2
        zc = BAY_Z0 + wall_h
        g = [
            aloha.GeomSpec("box", (hx, hy, 0.01), pos=(0, 0, 0.01), rgba=_WOOD, mass=1.2),
            aloha.GeomSpec("box", (hx, hy, 0.005), pos=(0, 0, TOP_Z + 0.005), rgba=_WOOD, mass=0.4),
            aloha.GeomSpec("box", (hx, 0.01, wall_h), pos=(0, hy - 0.01, zc), rgba=_WOOD, mass=0.4),
            aloha.GeomSpec("box", (hx, 0.01, wall_h), pos=(0, -hy + 0.01, zc), rgba=_WOOD, mass=0.4),
            aloha.GeomSpec("box", (0.01, hy - 0.02, wall_h), pos=(-hx + 0.01, 0, zc), rgba=_WOOD, mass=0.4),
        ]
        for k in range(2):
            z = BAY_Z0 + (k + 1) * BAY_H + k * DIVIDER + DIVIDER / 2
            g.append(aloha.GeomSpec("box", (hx - 0.01, hy - 0.02, DIVIDER / 2), pos=(0.0, 0, z), rgba=_WOOD, mass=0.1))
        return (aloha.ObjectSpec("cabinet", tuple(g), pos=(0.0, 0.5, 0.0)),)

    def children(self):
        out = []
        hf = BAR_HALF
        post_len = (BAR_X - hf[0] - FRONT_X) / 2
        for k, z in enumerate(BAY_CENTRES):
            handle_rgba = (0.85, 0.15, 0.1, 1.0) if k == TARGET else (0.3, 0.3, 0.32, 1.0)
            hkw = dict(rgba=handle_rgba, mass=0.01, friction=(2.0, 0.03, 0.001))
            geoms = (
                aloha.GeomSpec("box", (0.05, HALF[1] - 0.025, BAY_H / 2 - 0.004), pos=(0.012, 0, 0), rgba=_FRONT,
                               mass=0.15),
                aloha.GeomSpec("box", (0.006, HALF[1] - 0.002, BAY_H / 2 + 0.001), pos=(FRONT_X - 0.006, 0, 0),
                               rgba=_FRONT, mass=0.05),
                aloha.GeomSpec("box", hf, pos=(BAR_X, 0, 0), **hkw),
                aloha.GeomSpec("box", (post_len, 0.006, 0.006), pos=(FRONT_X + post_len, 0.034, 0), **hkw),
                aloha.GeomSpec("box", (post_len, 0.006, 0.006), pos=(FRONT_X + post_len, -0.034, 0), **hkw),
            )
            out.append(C.ChildBody(parent="cabinet", name=f"drawer{k}", geoms=geoms, pos=(0.0, 0.0, z),
                                   axis=(1.0, 0.0, 0.0), range=SLIDE_RANGE, frictionloss=1.0, damping=3.0,
                                   armature=0.3))
        return tuple(out)

    def key_centre_obj(self):
        return np.array([BAR_X - 0.01, 0.0, BAY_CENTRES[TARGET]])

    def keepout(self, T_world_obj: np.ndarray, actor: str) -> list:
        """Occluders stay clear of the reach (handle -> actor base) and of the pull zone in front."""
        p, xo = T_world_obj[:2, 3], T_world_obj[:2, 0]
        front = p + 0.2 * xo
        return [(front, aloha.BASE_POS[actor][:2]), (p, p + 0.4 * xo)]

    def plan_cost(self, arm: str, T_world_obj: np.ndarray) -> float:
        """Keyframe IK cost of the pull plan; arms behind the unit are out."""
        fwd, p = T_world_obj[:2, 0], T_world_obj[:2, 3]
        b = aloha.BASE_POS[arm][:2] - p
        if np.dot(fwd, b / np.linalg.norm(b)) < -0.2:
            return 1e4
        return self._plan(arm, T_world_obj)[0]

    def opening(self, ts: TaskScene, data: mujoco.MjData, k: int = TARGET) -> float:
        return float(data.qpos[ts.ext.joint_qpos_adr[f"drawer{k}"]])

    # (time s, offset along x_obj from the grasp, height over the grasp, gripper): a via point high in front
    # of the unit (the straight line from home may cross the cabinet), then a horizontal approach and pull.
    _KEYS = ((1.2, 0.16, 0.16, 1.0), (2.0, 0.09, 0.0, 1.0), (2.7, 0.0, 0.0, 1.0), (3.2, 0.0, 0.0, 0.0),
             (3.5, 0.0, 0.0, 0.0), (5.1, PULL, 0.0, 0.0), (5.4, PULL, 0.0, 0.0))

    def _plan(self, arm: str, T: np.ndarray) -> tuple[float, np.ndarray]:
        """(cost, T_base_ee keyframes).  The fingers close vertically on the bar; the approach may turn
        about the vertical by up to 45 deg towards the arm (the pinch still straddles the bar) and the
        wrist may roll either way: the smallest turn whose keyframes all have IK solutions is kept
        (least joint travel among those), else the least infeasible plan."""
        ck = (arm, T.tobytes())
        if ck in self._cache:
            return self._cache[ck]
        xo, zo = T[:3, 0], np.array([0.0, 0.0, 1.0])
        p = T[:3, :3] @ np.array([GRASP_X, 0.0, BAY_CENTRES[TARGET]]) + T[:3, 3]
        plans, levels = [], []
        for level, turns in enumerate(((0.0,), (25.0, -25.0), (45.0, -45.0))):
            for turn in turns:
                x = host.rot_z(math.radians(turn)) @ -xo
                for sgn in (1.0, -1.0):
                    y = sgn * zo
                    R = np.stack([x, y, np.cross(x, y)], axis=1)
                    plans.append(self.to_base(arm, np.stack([host.pose(R, p + d * xo + h * zo)
                                                             for _, d, h, _ in self._KEYS])))
                    levels.append(level)
        k = len(self._KEYS)
        q, ok = keyframes_feasible(np.concatenate(plans))  # all candidates in one IK call
        ranked = []
        for i, Tb in enumerate(plans):
            qi, oki = q[i * k:(i + 1) * k], ok[i * k:(i + 1) * k]
            cost = (~oki).sum() * 100.0 + plan_travel(qi)
            ranked.append(((cost >= 100.0, levels[i], cost), cost, Tb))  # feasible first, smallest turn
        ranked.sort(key=lambda r: r[0])
        # Execution warm-starts each keyframe from the previous one: confirm the ranking that way (it can
        # land in another IK branch than the independent check).  Keep the first candidate that is
        # feasible without a branch switch between keyframes (that sweeps the arm through the scene),
        # else the least infeasible one.
        best = None
        for _, _, Tb in ranked:
            qc, okc = solve_keyframes(arm, Tb, aloha.HOME_JOINTS)
            jump = np.abs(np.diff(qc, axis=0)).max()
            cost = 100.0 * float((~okc).sum()) + plan_travel(qc)
            if okc.all() and jump < 1.2:
                best = (cost, Tb)
                break
            if best is None or cost < best[0]:
                best = (cost + 50.0 * (jump >= 1.2), Tb)
        if len(self._cache) > 256:
            self._cache.clear()
        self._cache[ck] = best
        return best

    def __init__(self):
        self._cache: dict = {}

    def oracle(self, ts: TaskScene, state: TaskState) -> Trajectory:
        _, Tb = self._plan(state.actor, state.T_world_obj)
        return Trajectory(np.array([k[0] for k in self._KEYS]), Tb, np.array([k[3] for k in self._KEYS]),
                          np.zeros(len(self._KEYS), bool))

    def success(self, ts: TaskScene, data: mujoco.MjData) -> bool:
        return self.opening(ts, data) >= SUCCESS_OPEN

    def progress(self, ts: TaskScene, data: mujoco.MjData) -> float:
        return float(np.clip(self.opening(ts, data) / SUCCESS_OPEN, 0.0, 1.0))
