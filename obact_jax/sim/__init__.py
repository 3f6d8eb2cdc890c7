"""Simulated bimanual ALOHA (MuJoCo): scene, rendering, kinematics, IK, motion, batch stepping, noise.

Importing this package sets ``MUJOCO_GL=egl`` (headless) unless the user chose a backend: MuJoCo picks
its GL platform when it is first imported, so the default must be in place before ``import mujoco``.

    aloha       build_scene / insert_objects, ObjectSpec / GeomSpec / MaterialSpec, the robot's numbers
    kinematics  pure-JAX FK (fk_links, fk_ee, fk_camera), ArmParams (T_world_base, T_ee_cam)
    ik          solve_ik (batched damped least squares, several seeds), IKConfig, IKResult
    motion      CollisionChecker, plan_path, execute_path, MotionConfig, MotionPlan
    batch       AlohaEnv(scene, backend='mujoco'|'mjx').reset / .step, State, ResetConfig
    render      SceneRenderer.render -> RenderResult (rgb, depth, seg, poses), gripper_mask (M_grip)
    noise       sample_calibration / perfect_calibration, believed vs true poses
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from obact_jax.sim import aloha, batch, ik, kinematics, motion, noise, render  # noqa: E402
from obact_jax.sim.aloha import (  # noqa: E402
    ARMS, AlohaScene, GeomSpec, MaterialSpec, ObjectSpec, SceneConfig, build_scene, insert_objects,
)
from obact_jax.sim.batch import AlohaEnv, ResetConfig, State  # noqa: E402
from obact_jax.sim.ik import IKConfig, IKResult, solve_ik  # noqa: E402
from obact_jax.sim.kinematics import ArmParams, arm_params, fk_camera, fk_ee, fk_links  # noqa: E402
from obact_jax.sim.motion import CollisionChecker, MotionConfig, MotionPlan, execute_path, plan_path  # noqa: E402
from obact_jax.sim.noise import Calibration, CalibrationNoiseConfig, perfect_calibration, sample_calibration  # noqa: E402
from obact_jax.sim.render import RenderResult, SceneRenderer, gripper_mask  # noqa: E402

__all__ = [
    "aloha", "batch", "ik", "kinematics", "motion", "noise", "render",
    "ARMS", "AlohaScene", "GeomSpec", "MaterialSpec", "ObjectSpec", "SceneConfig", "build_scene", "insert_objects",
    "AlohaEnv", "ResetConfig", "State", "IKConfig", "IKResult", "solve_ik",
    "ArmParams", "arm_params", "fk_camera", "fk_ee", "fk_links",
    "CollisionChecker", "MotionConfig", "MotionPlan", "execute_path", "plan_path",
    "Calibration", "CalibrationNoiseConfig", "perfect_calibration", "sample_calibration",
    "RenderResult", "SceneRenderer", "gripper_mask",
]
