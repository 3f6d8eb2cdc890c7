"""Insert Coin: a coin already in the actor's gripper (weld, as the issue allows) and a closed container with
a narrow slot in its lid; the actor brings the coin edge-on over the slot, lowers it into the slot and
lets go (weld off, fingers open); success when the coin is inside the container.  Key part: the slot
frame (the four lid pieces bordering the slot).

Object frame: origin on the table under the container centre; the slot runs along x_obj on the lid.
Coin frame: disc axis along z; in the gripper the disc faces the finger pads (axis = ee y).
"""

from __future__ import annotations

import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.sim import aloha
from obact_jax.sim.tasks import _common as C
from obact_jax.sim.tasks.base import Task, TaskConfig, TaskScene, TaskState, Trajectory

HALF = (0.06, 0.05)  # container outer half sizes x, y
WALL = 0.005
LID_Z = 0.09  # lid bottom; lid top at LID_Z + 2 * LID_HALF
LID_HALF = 0.005
SLOT_HALF = (0.025, 0.008)  # slot half length (x) and half width (y)
LIP_W = 0.008  # width of the key-part lips beside the slot
COIN_R, COIN_HALF_T = 0.015, 0.0025
COIN_IN_EE = 0.045  # coin centre along the approach axis from the ee site
INSERT = 0.015  # how far the coin's lowest point goes below the lid top before release
_BODY_RGBA = (0.3, 0.55, 0.35, 1.0)
_SLOT_RGBA = (0.85, 0.15, 0.1, 1.0)


class InsertCoin(Task):
    name = "insert_coin"
    object_name = "coinbox"
    key_part = ("coinbox/g7", "coinbox/g8", "coinbox/g9", "coinbox/g10")
    footprint_radius = 0.08
    welded = "coin"
    weld_gripper = 0.05
    episode_s = 5.5
    demo_target = (0.0, 0.0, LID_Z + 2 * LID_HALF)
    demo_distance = 0.30
    demo_elevation_deg = 55.0

    def objects(self, config: TaskConfig):
        hx, hy = HALF
        wh = LID_Z / 2 - 0.005
        top = LID_Z + LID_HALF
        lid = dict(rgba=_BODY_RGBA, mass=0.05)
        key = dict(rgba=_SLOT_RGBA, mass=0.02)
        sx, sy = SLOT_HALF
        plate_w = (hy - sy - LIP_W) / 2
        end_l = (hx - sx) / 2
        g = (
            aloha.GeomSpec("box", (hx, hy, 0.005), pos=(0, 0, 0.005), rgba=_BODY_RGBA, mass=1.0),  # g0 floor
            aloha.GeomSpec("box", (WALL, hy, wh), pos=(hx - WALL, 0, 0.01 + wh), rgba=_BODY_RGBA, mass=0.2),
            aloha.GeomSpec("box", (WALL, hy, wh), pos=(-hx + WALL, 0, 0.01 + wh), rgba=_BODY_RGBA, mass=0.2),
            aloha.GeomSpec("box", (hx - 2 * WALL, WALL, wh), pos=(0, hy - WALL, 0.01 + wh), rgba=_BODY_RGBA, mass=0.2),
            aloha.GeomSpec("box", (hx - 2 * WALL, WALL, wh), pos=(0, -hy + WALL, 0.01 + wh), rgba=_BODY_RGBA, mass=0.2),
            aloha.GeomSpec("box", (hx, plate_w, LID_HALF), pos=(0, hy - plate_w, top), **lid),  # g5 lid plates
            aloha.GeomSpec("box", (hx, plate_w, LID_HALF), pos=(0, -hy + plate_w, top), **lid),
            aloha.GeomSpec("box", (hx, LIP_W / 2, LID_HALF + 0.001), pos=(0, sy + LIP_W / 2, top + 0.001), **key),  # g7
            aloha.GeomSpec("box", (hx, LIP_W / 2, LID_HALF + 0.001), pos=(0, -sy - LIP_W / 2, top + 0.001), **key),
            aloha.GeomSpec("box", (end_l, sy, LID_HALF + 0.001), pos=(sx + end_l, 0, top + 0.001), **key),  # g9
            aloha.GeomSpec("box", (end_l, sy, LID_HALF + 0.001), pos=(-sx - end_l, 0, top + 0.001), **key),
        )
        box = aloha.ObjectSpec("coinbox", g, pos=(0.0, 0.5, 0.0))
        coin = aloha.ObjectSpec(
            "coin", (aloha.GeomSpec("cylinder", (COIN_R, COIN_HALF_T), rgba=(0.9, 0.75, 0.2, 1.0), mass=0.01),),
            pos=(0.0, -0.5, 0.3),
        )
        return (box, coin)

    def T_gripper_welded(self) -> np.ndarray:
        # Disc axis along the closing axis (ee y); centre COIN_IN_EE beyond the ee site along the approach.
        R = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
        return host.pose(R, (aloha.EE_OFFSET + COIN_IN_EE, 0.0, 0.0))

    def key_centre_obj(self):
        return np.array([0.0, 0.0, LID_Z + 2 * LID_HALF])

    def _coin_in_box(self, ts: TaskScene, data: mujoco.MjData) -> np.ndarray:
        T = self.object_pose(ts, data)
        return host.inv(T)[:3, :3] @ data.xpos[ts.scene.object_body_id["coin"]] + host.inv(T)[:3, 3]

    def oracle(self, ts: TaskScene, state: TaskState) -> Trajectory:
        arm, T = state.actor, state.T_world_obj
        top = T[:3, 3] + np.array([0.0, 0.0, LID_Z + 2 * LID_HALF])
        R = C.top_down_rotation(T[:3, 1], self.forward_dir(arm, top))
        low = COIN_IN_EE + COIN_R  # coin's lowest point below the ee site

        def at(h):  # coin's lowest point h above the lid top
            return host.pose(R, top + np.array([0.0, 0.0, low + h]))

        g = self.weld_gripper
        keys = [(1.6, 0.08, g, True), (2.0, 0.08, g, True), (2.8, -INSERT, g, True), (3.1, -INSERT, g, True),
                (3.4, -INSERT, 1.0, False), (3.8, -INSERT, 1.0, False), (4.6, 0.1, 1.0, False)]
        Tw = np.stack([at(h) for _, h, _, _ in keys])
        return Trajectory(np.array([k[0] for k in keys]), self.to_base(arm, Tw), np.array([k[2] for k in keys]),
                          np.array([k[3] for k in keys]))

    def success(self, ts: TaskScene, data: mujoco.MjData) -> bool:
        p = self._coin_in_box(ts, data)
        return bool(abs(p[0]) < HALF[0] - 2 * WALL and abs(p[1]) < HALF[1] - 2 * WALL and 0.0 < p[2] < LID_Z)

    def progress(self, ts: TaskScene, data: mujoco.MjData) -> float:
        """1 inside; otherwise how far the coin's centre is below its reset height towards the lid bottom."""
        if self.success(ts, data):
            return 1.0
        p = self._coin_in_box(ts, data)
        return float(np.clip(1.0 - (p[2] - LID_Z) / 0.3, 0.0, 0.99))
