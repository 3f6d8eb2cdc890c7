"""Hammer Nail: a hammer already in the actor's gripper (weld, as the issue allows), a nail standing in a
block; success when the nail is driven down by at least ``DEPTH``.  Key part: the nail head.

The nail is a slide joint (z) with Coulomb friction (``frictionloss``) under the block, so it only moves
when the hammer head pushes with more than that force, and stays where it was driven.  Object frame:
origin on the table under the block centre.  Hammer frame: origin at the grip, handle along +x, head at
x = HEAD_X with its striking face towards -z.
"""

from __future__ import annotations

import numpy as np

import mujoco

from obact_jax.geometry import host
from obact_jax.sim import aloha
from obact_jax.sim.tasks import _common as C
from obact_jax.sim.tasks.base import Task, TaskConfig, TaskScene, TaskState, Trajectory

BLOCK_HALF = (0.05, 0.05, 0.03)
NAIL_OUT = 0.044  # nail head top above the block top at reset (m)
NAIL_RANGE = (-0.034, 0.0)
NAIL_FRICTION = 4.0  # N of Coulomb friction in the slide joint
DEPTH = 0.02  # success: driven at least this far (m)
HEAD_X = 0.14  # head centre along the handle from the grip (m)
FACE_BELOW = 0.055  # striking face below the grip (m), lower than the finger tips (0.0375)


class HammerNail(Task):
    name = "hammer_nail"
    object_name = "nail_block"
    key_part = ("nail_block/nail_g0",)
    footprint_radius = 0.075
    welded = "hammer"
    weld_gripper = 0.33  # pads just on the 2.6 cm handle
    episode_s = 5.0
    demo_target = (0.0, 0.0, 2 * BLOCK_HALF[2] + NAIL_OUT - 0.01)
    demo_distance = 0.32
    demo_elevation_deg = 45.0

    def objects(self, config: TaskConfig):
        block = aloha.ObjectSpec(
            "nail_block",
            (aloha.GeomSpec("box", BLOCK_HALF, pos=(0, 0, BLOCK_HALF[2]), rgba=(0.6, 0.45, 0.25, 1.0), mass=1.0),),
            pos=(0.0, 0.5, 0.0),
        )
        hammer = aloha.ObjectSpec(
            "hammer",
            (aloha.GeomSpec("box", (0.09, 0.013, 0.009), pos=(0.05, 0, 0), rgba=(0.45, 0.3, 0.15, 1.0), mass=0.06),
             aloha.GeomSpec("cylinder", (0.018, 0.035), pos=(HEAD_X, 0, -(FACE_BELOW - 0.035)),
                            rgba=(0.35, 0.35, 0.4, 1.0), mass=0.12)),
            pos=(0.0, -0.5, 0.3),
        )
        return (block, hammer)

    def children(self):
        head_z = NAIL_OUT - 0.004
        return (
            C.ChildBody(
                parent="nail_block", name="nail",
                geoms=(aloha.GeomSpec("cylinder", (0.013, 0.004), pos=(0, 0, head_z), rgba=(0.85, 0.1, 0.1, 1.0),
                                      mass=0.01),
                       aloha.GeomSpec("cylinder", (0.003, head_z / 2), pos=(0, 0, head_z / 2),
                                      rgba=(0.7, 0.7, 0.75, 1.0), mass=0.005, collide=False)),
                pos=(0.0, 0.0, 2 * BLOCK_HALF[2]), axis=(0.0, 0.0, 1.0), range=NAIL_RANGE,
                frictionloss=NAIL_FRICTION, damping=2.0, armature=1.0,
            ),
        )

    def T_gripper_welded(self) -> np.ndarray:
        # Handle along the ee z axis, striking face towards the approach axis (ee x), grip at the ee site.
        R = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
        return host.pose(R, (aloha.EE_OFFSET, 0.0, 0.0))

    def key_centre_obj(self):
        return np.array([0.0, 0.0, 2 * BLOCK_HALF[2] + NAIL_OUT - 0.004])

    def nail_depth(self, ts: TaskScene, data: mujoco.MjData) -> float:
        return float(-data.qpos[ts.ext.joint_qpos_adr["nail"]])

    def oracle(self, ts: TaskScene, state: TaskState) -> Trajectory:
        arm, T = state.actor, state.T_world_obj
        top = T[:3, 3] + np.array([0.0, 0.0, 2 * BLOCK_HALF[2] + NAIL_OUT])
        u = self.forward_dir(arm, top)
        closing = np.cross(u, [0.0, 0.0, -1.0])
        R = C.top_down_rotation(closing, u)

        def ee_for(h):  # striking face h above the reset nail top
            return top - HEAD_X * u + np.array([0.0, 0.0, FACE_BELOW + h])

        keys = [(1.6, 0.08), (2.0, 0.08), (2.35, -0.012), (2.8, 0.06), (3.2, 0.06), (3.5, -0.03), (3.9, -0.03),
                (4.4, 0.08)]
        Tw = np.stack([host.pose(R, ee_for(h)) for _, h in keys])
        n = len(keys)
        return Trajectory(np.array([k[0] for k in keys]), self.to_base(arm, Tw), np.full(n, self.weld_gripper),
                          np.ones(n, bool))

    def success(self, ts: TaskScene, data: mujoco.MjData) -> bool:
        return self.nail_depth(ts, data) >= DEPTH

    def progress(self, ts: TaskScene, data: mujoco.MjData) -> float:
        return float(np.clip(self.nail_depth(ts, data) / DEPTH, 0.0, 1.0))
