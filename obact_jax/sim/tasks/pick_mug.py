"""Pick Mug: a mug with a handle; the actor grasps it by the handle (top-down pinch across the handle's
flat sides) and lifts it.  Key part: the three handle boxes.

Object frame: origin on the table under the mug's axis, +x through the handle.  The mug is a 100 g
cylinder; the handle is a flat loop (two struts and an outer bar, 2.6 cm thick across) with high
friction and some torsional friction, so a pinch of the pads can carry the off-centre load.
"""

from __future__ import annotations


import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.sim import aloha
from obact_jax.sim.tasks import _common as C
from obact_jax.sim.tasks.base import Task, TaskConfig, TaskScene, TaskState, Trajectory

RADIUS, HALF_H = 0.04, 0.05
HANDLE_HALF_T = 0.013  # half thickness across the handle (tangential, along y_obj)
GRASP_OBJ = np.array([0.062, 0.0, 0.062])  # ee target in the object frame (pads centred on the handle)
LIFT = 0.15
SUCCESS_LIFT = 0.05
_HANDLE_FRICTION = (2.0, 0.03, 0.001)
_MUG_RGBA = (0.92, 0.9, 0.85, 1.0)
_HANDLE_RGBA = (0.85, 0.15, 0.1, 1.0)


class PickMug(Task):
    name = "pick_mug"
    object_name = "mug"
    key_part = ("mug/g1", "mug/g2", "mug/g3")
    footprint_radius = 0.085
    episode_s = 6.0
    demo_target = (0.06, 0.0, 0.055)
    demo_distance = 0.30
    demo_elevation_deg = 45.0

    def objects(self, config: TaskConfig):
        handle = dict(rgba=_HANDLE_RGBA, mass=0.01, friction=_HANDLE_FRICTION)
        geoms = (
            aloha.GeomSpec("cylinder", (RADIUS, HALF_H), pos=(0, 0, HALF_H), rgba=_MUG_RGBA, mass=0.07),
            aloha.GeomSpec("box", (0.02, HANDLE_HALF_T, 0.006), pos=(0.055, 0, 0.082), **handle),
            aloha.GeomSpec("box", (0.02, HANDLE_HALF_T, 0.006), pos=(0.055, 0, 0.030), **handle),
            aloha.GeomSpec("box", (0.006, HANDLE_HALF_T, 0.032), pos=(0.069, 0, 0.056), **handle),
        )
        return (aloha.ObjectSpec("mug", geoms, pos=(0.0, 0.5, 0.0)),)

    def key_centre_obj(self):
        return np.array([0.06, 0.0, 0.056])

    def oracle(self, ts: TaskScene, state: TaskState) -> Trajectory:
        arm, T = state.actor, state.T_world_obj
        p = T[:3, :3] @ GRASP_OBJ + T[:3, 3]
        R = C.top_down_rotation(T[:3, 1], self.forward_dir(arm, p))
        up = np.array([0.0, 0.0, 1.0])
        keys = [  # (time s, position, gripper)
            (1.6, p + 0.10 * up, 1.0),
            (2.6, p, 1.0),
            (3.2, p, 0.0),
            (3.6, p, 0.0),
            (5.2, p + LIFT * up, 0.0),
            (5.6, p + LIFT * up, 0.0),
        ]
        Tw = np.stack([host.pose(R, k[1]) for k in keys])
        return Trajectory(np.array([k[0] for k in keys]), self.to_base(arm, Tw), np.array([k[2] for k in keys]),
                          np.zeros(len(keys), bool))

    def _lift(self, ts: TaskScene, data: mujoco.MjData) -> float:
        # The COM height over its resting height (the resting COM is about HALF_H + handle offset).
        return float(data.xipos[ts.object_body_id][2] - self._rest_com_z(ts))

    def _rest_com_z(self, ts: TaskScene) -> float:
        return float(ts.model.body_ipos[ts.object_body_id][2])

    def _handle_held(self, ts: TaskScene, data: mujoco.MjData) -> bool:
        """Both pads of some arm touch the handle geoms."""
        key = set(int(i) for i in ts.key_geom_ids)
        for arm in aloha.ARMS:
            pads = {mujoco.mj_name2id(ts.model, mujoco.mjtObj.mjOBJ_GEOM, f"{arm}/{p}") for p in ("left_pad", "right_pad")}
            touched = set()
            for c in data.contact[: data.ncon]:
                g1, g2 = int(c.geom1), int(c.geom2)
                if g1 in pads and g2 in key:
                    touched.add(g1)
                elif g2 in pads and g1 in key:
                    touched.add(g2)
            if touched == pads:
                return True
        return False

    def success(self, ts: TaskScene, data: mujoco.MjData) -> bool:
        return self._lift(ts, data) >= SUCCESS_LIFT and self._handle_held(ts, data)

    def progress(self, ts: TaskScene, data: mujoco.MjData) -> float:
        return float(np.clip(self._lift(ts, data) / SUCCESS_LIFT, 0.0, 1.0)) * (0.5 + 0.5 * self._handle_held(ts, data))
