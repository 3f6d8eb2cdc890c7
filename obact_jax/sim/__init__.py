"""Simulated bimanual ALOHA (MuJoCo): scene, wrist camera, rendering, physics stepping, kinematics, IK,
motion, sensor and calibration noise, and the five ObAct tasks.

Importing this package sets ``MUJOCO_GL=egl`` (headless) unless the user chose a backend: MuJoCo picks
its GL platform when it is first imported, so the default must be in place before ``import mujoco``.

    aloha       build_scene / insert_objects, ObjectSpec / GeomSpec / MaterialSpec, the robot's numbers,
                wrist_camera (the one definition of the wrist camera's intrinsics)
    render      SceneRenderer.render -> RenderResult (rgb, depth, seg, geom ids, poses), geom_visibility,
                gripper_mask (M_grip)
    control     control_step (one 50 Hz position-control step), gripper_target / gripper_opening,
                ee_pose_world / body_pose
    kinematics  pure-JAX FK (fk_links, fk_ee, fk_camera), ArmParams (T_world_base, T_ee_cam)
    ik          solve_ik (batched damped least squares, several seeds), IKConfig, IKResult
    motion      CollisionChecker, plan_path, execute_path, MotionConfig, MotionPlan
    sensor      SensorNoiseConfig / sensor_preset (D405-like depth and colour noise), apply_sensor_noise
    noise       sample_calibration / perfect_calibration, believed vs true poses
    tasks       get_task(name) -> Task (Pick Mug, Hammer Nail, Open Drawer, Retrieve Pack, Insert Coin)
    batch       AlohaEnv(scene, backend='mujoco'|'mjx').reset / .step, State, ResetConfig
    mjx_model   build_mjx_model / MjxConfig: a scene's MJX variant (prisms for cylinders, a plane table,
                bounded line search and contact slots; what differs from the C model and why)

``AlohaEnv`` is the batched environment for users who want to step many ALOHA scenes (MuJoCo or MJX);
the method's own path does not use it: the tasks (``tasks``) step one ``mujoco.MjData`` through
``control.control_step`` and render with ``render.SceneRenderer``.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from obact_jax.sim import aloha, batch, control, ik, kinematics, motion, noise, render, sensor  # noqa: E402
from obact_jax.sim.aloha import (  # noqa: E402
    ARMS, AlohaScene, GeomSpec, MaterialSpec, ObjectSpec, SceneConfig, build_scene, insert_objects, wrist_camera,
)
from obact_jax.sim.batch import AlohaEnv, ResetConfig, State  # noqa: E402
from obact_jax.sim.ik import IKConfig, IKResult, solve_ik  # noqa: E402
from obact_jax.sim.kinematics import ArmParams, arm_params, fk_camera, fk_ee, fk_links  # noqa: E402
from obact_jax.sim.motion import CollisionChecker, MotionConfig, MotionPlan, execute_path, plan_path  # noqa: E402
from obact_jax.sim.noise import Calibration, CalibrationNoiseConfig, perfect_calibration, sample_calibration  # noqa: E402
from obact_jax.sim.render import RenderResult, SceneRenderer, gripper_mask  # noqa: E402
from obact_jax.sim.sensor import SensorNoiseConfig  # noqa: E402
# The tasks last: they import the modules above.
from obact_jax.sim import tasks  # noqa: E402
from obact_jax.sim.tasks import get_task  # noqa: E402

__all__ = [
    "aloha", "batch", "control", "ik", "kinematics", "motion", "noise", "render", "sensor", "tasks",
    "ARMS", "AlohaScene", "GeomSpec", "MaterialSpec", "ObjectSpec", "SceneConfig", "build_scene", "insert_objects",
    "wrist_camera", "get_task", "SensorNoiseConfig",
    "AlohaEnv", "ResetConfig", "State", "IKConfig", "IKResult", "solve_ik",
    "ArmParams", "arm_params", "fk_camera", "fk_ee", "fk_links",
    "CollisionChecker", "MotionConfig", "MotionPlan", "execute_path", "plan_path",
    "Calibration", "CalibrationNoiseConfig", "perfect_calibration", "sample_calibration",
    "RenderResult", "SceneRenderer", "gripper_mask",
]
