"""Retrieve Pack: a small package at the bottom of a deep open box; the actor reaches in top-down, grasps it
and lifts it above the rim.  Key part: the package (the walls hide it from low views).

Object frame: origin on the table under the box centre; the package lies centred on the floor with its
long side along x_obj and is grasped across its short side (y_obj).
"""

from __future__ import annotations

import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.sim import aloha
from obact_jax.sim.tasks import _common as C
from obact_jax.sim.tasks.base import Task, TaskConfig, TaskScene, TaskState, Trajectory

BOX_HALF = 0.085  # outer half width (m)
WALL = 0.006  # wall half thickness
FLOOR = 0.01  # floor thickness
RIM = 0.14  # rim height above the table
PKG_HALF = (0.03, 0.018, 0.02)
PKG_Z = FLOOR + PKG_HALF[2]  # package centre height at rest
GRASP_Z = 0.05  # ee height for the grasp (finger tips 1.25 cm above the floor)
LIFT_Z = 0.34
_BOX_RGBA = (0.35, 0.5, 0.7, 1.0)


class RetrievePack(Task):
    name = "retrieve_pack"
    object_name = "bin"
    key_part = ("package/g0",)
    footprint_radius = 0.125
    episode_s = 6.5
    demo_target = (0.0, 0.0, PKG_Z)
    demo_distance = 0.36
    demo_elevation_deg = 72.0

    def objects(self, config: TaskConfig):
        h = (RIM - FLOOR) / 2
        zc = FLOOR + h
        o = BOX_HALF - WALL
        g = (
            aloha.GeomSpec("box", (BOX_HALF, BOX_HALF, FLOOR / 2), pos=(0, 0, FLOOR / 2), rgba=_BOX_RGBA, mass=0.6),
            aloha.GeomSpec("box", (WALL, BOX_HALF, h), pos=(o, 0, zc), rgba=_BOX_RGBA, mass=0.3),
            aloha.GeomSpec("box", (WALL, BOX_HALF, h), pos=(-o, 0, zc), rgba=_BOX_RGBA, mass=0.3),
            aloha.GeomSpec("box", (BOX_HALF - 2 * WALL, WALL, h), pos=(0, o, zc), rgba=_BOX_RGBA, mass=0.3),
            aloha.GeomSpec("box", (BOX_HALF - 2 * WALL, WALL, h), pos=(0, -o, zc), rgba=_BOX_RGBA, mass=0.3),
        )
        box = aloha.ObjectSpec("bin", g, pos=(0.0, 0.5, 0.0))
        pkg = aloha.ObjectSpec(
            "package",
            (aloha.GeomSpec("box", PKG_HALF, rgba=(0.9, 0.55, 0.1, 1.0), mass=0.08, friction=(2.0, 0.03, 0.001)),),
            pos=(0.0, 0.5, 0.2),
        )
        return (box, pkg)

    def T_obj_part(self, name: str) -> np.ndarray:
        return host.pose(None, (0.0, 0.0, PKG_Z))

    def key_centre_obj(self):
        return np.array([0.0, 0.0, PKG_Z])

    def _pkg_bottom(self, ts: TaskScene, data: mujoco.MjData) -> float:
        return float(data.xpos[ts.scene.object_body_id["package"]][2] - PKG_HALF[2])

    def oracle(self, ts: TaskScene, state: TaskState) -> Trajectory:
        arm, T = state.actor, state.T_world_obj
        c = T[:3, 3]
        R = C.top_down_rotation(T[:3, 1], self.forward_dir(arm, c))
        at = lambda z: host.pose(R, (c[0], c[1], z))  # noqa: E731
        keys = [(1.6, RIM + 0.15, 1.0), (2.0, RIM + 0.15, 1.0), (3.0, GRASP_Z, 1.0), (3.6, GRASP_Z, 0.0),
                (4.0, GRASP_Z, 0.0), (5.6, LIFT_Z, 0.0), (6.0, LIFT_Z, 0.0)]
        Tw = np.stack([at(z) for _, z, _ in keys])
        return Trajectory(np.array([k[0] for k in keys]), self.to_base(arm, Tw), np.array([k[2] for k in keys]),
                          np.zeros(len(keys), bool))

    def success(self, ts: TaskScene, data: mujoco.MjData) -> bool:
        rim = float(data.xpos[ts.object_body_id][2]) + RIM
        return self._pkg_bottom(ts, data) > rim

    def progress(self, ts: TaskScene, data: mujoco.MjData) -> float:
        rim = float(data.xpos[ts.object_body_id][2]) + RIM
        return float(np.clip((self._pkg_bottom(ts, data) - FLOOR) / (rim - FLOOR), 0.0, 1.0))
