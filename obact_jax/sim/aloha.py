"""The simulated bimanual ALOHA: two ViperX-300s arms, a table, wrist cameras, task objects.

The model is generated as an MJCF string (no asset files), so it is reproducible and easy to read.
Conventions:
- Arms are named ``'left'`` (base at (-0.469, 0.5, 0), facing +x) and ``'right'`` (base at
  (0.469, 0.5, 0), turned 180 deg about z, facing -x).  The table top is the plane z = 0.
- Joint chain, offsets and ranges are DESIGN.md section 5 (ACT / Menagerie).  ``kinematics.py`` holds
  the same numbers for the pure-JAX forward kinematics; a test checks the two agree.
- End-effector frame ``<arm>/ee``: a site on the gripper link at ``EE_OFFSET`` along its x axis, between
  the finger pads.  Axes as the gripper link: x = approach, y = finger opening direction, z = "up" at home.
- Wrist camera ``<arm>/wrist``: fixed on the gripper link, pose ``T_EE_CAM`` (OpenCV axes) in the ee frame,
  above the palm and tilted down so the finger tips are in view (the paper's M_grip).  Its intrinsics are
  ``wrist_camera(width, height)``, the one definition; the MJCF camera's ``fovy`` is derived from it.
- Robot geoms have contype 2 and world/object geoms contype 1, see ``SceneConfig.robot_self_collision``.
- Every collision geom is a primitive (box, capsule, sphere, cylinder) because MJX compiles mesh
  collisions for minutes (DESIGN.md section 6).  The same geoms are drawn.
- Control at 50 Hz: ``timestep`` 0.002 s and ``n_substeps`` 10 physics steps per control step.
- Position actuators with ACT's gains (kp 800/1600/800/10/50/20, fingers 200) plus damping ``kv``;
  dof damping is zero and Euler damping is disabled (the MJX CPU Cholesky deadlock, DESIGN.md 6).
  Arm links are gravity compensated (``gravcomp``), as the real servos hold their pose.
- One actuator a gripper drives the left finger; an equality constraint makes the right finger follow.
  A finger joint q is the distance of the finger body from the gripper centre line, q in
  [0.021, 0.057] m (ACT's range); the gap between the pads is ``2 * (q - FINGER_PAD_INSET)``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.geometry.camera import Camera, cv_pose_to_gl_np
from obact_jax.sim import textures

ARMS: tuple[str, ...] = ("left", "right")
JOINT_NAMES: tuple[str, ...] = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
LINK_NAMES: tuple[str, ...] = (
    "shoulder_link", "upper_arm_link", "upper_forearm_link", "lower_forearm_link", "wrist_link", "gripper_link",
)
# parent -> child offsets (m) and joint axes in the child frame (DESIGN.md section 5).
LINK_OFFSETS = np.array(
    [[0.0, 0.0, 0.079], [0.0, 0.0, 0.04805], [0.05955, 0.0, 0.3], [0.2, 0.0, 0.0], [0.1, 0.0, 0.0],
     [0.069744, 0.0, 0.0]]
)
JOINT_AXES = np.array([[0, 0, 1], [0, 1, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], dtype=float)
JOINT_LIMITS = np.array(
    [[-3.14158, 3.14158], [-1.85005, 1.25664], [-1.76278, 1.6057], [-3.14158, 3.14158], [-1.8675, 2.23402],
     [-3.14158, 3.14158]]
)
BASE_POS = {"left": np.array([-0.469, 0.5, 0.0]), "right": np.array([0.469, 0.5, 0.0])}
BASE_QUAT = {"left": np.array([1.0, 0.0, 0.0, 0.0]), "right": np.array([0.0, 0.0, 0.0, 1.0])}  # wxyz
KP = (800.0, 1600.0, 800.0, 10.0, 50.0, 20.0)
KV = (40.0, 60.0, 40.0, 1.0, 2.0, 1.0)  # chosen for well-damped steps at these gains (see tests)
ARMATURE = (0.1, 0.1, 0.1, 0.01, 0.01, 0.005)
FORCE_LIMIT = (150.0, 300.0, 150.0, 20.0, 30.0, 20.0)
FINGER_RANGE = (0.021, 0.057)
FINGER_KP, FINGER_KV = 200.0, 5.0
FINGER_PAD_INSET = 0.0195  # pad inner face sits this far inside the finger body frame
EE_OFFSET = 0.12  # ee site on the gripper link x axis (m), the centre of the pads
# ACT's start pose (joints) and an open gripper; both arms.
HOME_JOINTS = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])
TIMESTEP = 0.002
N_SUBSTEPS = 10
CONTROL_HZ = 1.0 / (TIMESTEP * N_SUBSTEPS)

# Wrist camera mount: position in the ee frame and a downward tilt about the ee y axis.
CAM_POS_EE = np.array([-0.074, 0.0, 0.045])
CAM_TILT_DEG = 20.0


def _cam_rotation_ee(tilt_deg: float = CAM_TILT_DEG) -> np.ndarray:
    """R_ee_cam (OpenCV axes): optical axis = ee x tilted down, image right = -ee y."""
    t = math.radians(tilt_deg)
    z = np.array([math.cos(t), 0.0, -math.sin(t)])
    x = np.array([0.0, -1.0, 0.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def T_ee_cam_matrix() -> np.ndarray:
    """The true (built-in) hand-eye transform T_ee_cam, (4, 4) float64, OpenCV camera axes."""
    m = np.eye(4)
    m[:3, :3] = _cam_rotation_ee()
    m[:3, 3] = CAM_POS_EE
    return m


CAPTURE_SIZE = (320, 240)  # the wrist camera's capture size (width, height); the MJCF camera is 4:3 at it


def wrist_camera(width: int = CAPTURE_SIZE[0], height: int = CAPTURE_SIZE[1]) -> Camera:
    """The wrist camera's pinhole intrinsics at width x height: the one definition of the wrist camera,
    used by the captures, key-part visibility, recorded episodes and the MJCF camera's ``fovy``.

    The D405 model (``Camera.d405``): 87 deg horizontal field of view at every size, square pixels, the
    principal point at the image centre, so the vertical field of view follows from the aspect ratio
    (56.2 deg at 16:9, 70.9 deg at 4:3 such as 320 x 240).  A real D405 in a 4:3 mode is a crop of its
    16:9 sensor instead: the vertical field stays (56.2 deg) and the horizontal one narrows (to 70.9 deg).
    This model keeps the horizontal field because the method's captures, and the numbers the benchmarks
    recorded, were taken with it; the crop rule (or any other for non-16:9 sizes) would be one edit here.
    Raises ValueError for non-positive or non-int sizes.
    """
    return Camera.d405(width, height)


def wrist_fovy_deg() -> float:
    """Vertical field of view (deg) of ``wrist_camera()`` at ``CAPTURE_SIZE``: the MJCF wrist camera's
    ``fovy``.  MuJoCo's own camera at any 4:3 size then has exactly ``wrist_camera``'s frustum."""
    return float(wrist_camera().fovy_deg)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in np.ravel(v))


# --------------------------------------------------------------------------------------------------
# Task objects
# --------------------------------------------------------------------------------------------------
_GEOM_TYPES = ("box", "sphere", "capsule", "cylinder", "ellipsoid")
_GEOM_NSIZE = {"box": 3, "sphere": 1, "capsule": 2, "cylinder": 2, "ellipsoid": 3}


@dataclasses.dataclass(frozen=True)
class MaterialSpec:
    """A procedural texture (no files): builtin 'checker', 'gradient' or 'flat', two colours, repeat."""

    builtin: str = "checker"
    rgb1: tuple[float, float, float] = (0.8, 0.2, 0.2)
    rgb2: tuple[float, float, float] = (0.2, 0.2, 0.8)
    texrepeat: tuple[float, float] = (2.0, 2.0)
    texture_file: str | None = None  # optional PNG path instead of the builtin

    def __post_init__(self):
        if self.texture_file is None and self.builtin not in ("checker", "gradient", "flat"):
            raise ValueError(f"builtin must be 'checker', 'gradient' or 'flat', got {self.builtin!r}")


@dataclasses.dataclass(frozen=True)
class GeomSpec:
    """One primitive geom of a task object (collides and is drawn).

    type: 'box' | 'sphere' | 'capsule' | 'cylinder' | 'ellipsoid'; size: MuJoCo half-sizes
    (box 3, sphere 1, capsule/cylinder (radius, half-length), ellipsoid 3); pos/quat (wxyz) in the body.
    mass: kg (None: density 1000 kg/m^3 from the volume).  collide=False makes it visual only.
    MJX has no cylinder-box collider: the scene's MJX variant (``sim.mjx_model``, used by backend 'mjx')
    collides colliding cylinders as 16-sided convex prisms; the C model keeps the cylinders.
    """

    type: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.8, 0.3, 0.2, 1.0)
    mass: float | None = None
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    material: MaterialSpec | None = None
    collide: bool = True

    def __post_init__(self):
        if self.type not in _GEOM_TYPES:
            raise ValueError(f"type must be one of {_GEOM_TYPES}, got {self.type!r}")
        if len(self.size) != _GEOM_NSIZE[self.type] or any(not (s > 0) for s in self.size):
            raise ValueError(f"size for a {self.type} must be {_GEOM_NSIZE[self.type]} positive numbers, got {self.size}")
        if self.mass is not None and not self.mass > 0:
            raise ValueError(f"mass must be positive, got {self.mass}")


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """A task object: a body with primitive geoms.

    name: unique body name (also its segmentation label unless ``label`` is given).
    pos, quat (wxyz): initial world pose.  free=True gives it a free joint (7 qpos, 6 qvel);
    free=False welds it to the world (static fixtures).
    """

    name: str
    geoms: tuple[GeomSpec, ...]
    pos: tuple[float, float, float] = (0.0, 0.5, 0.05)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    free: bool = True
    label: str | None = None

    def __post_init__(self):
        if not self.name or "/" in self.name or " " in self.name or '"' in self.name:
            raise ValueError(f"name must be a non-empty identifier without '/', spaces or quotes, got {self.name!r}")
        if len(self.geoms) == 0:
            raise ValueError(f"object {self.name!r} needs at least one geom")


def objects_to_mjcf(objects: Sequence[ObjectSpec], textured: bool = False) -> tuple[str, str]:
    """MJCF for task objects: (asset xml, worldbody xml).  Geoms are named ``<object>/g<i>``.

    textured: geoms without a material get the procedural texture of ``sim.textures`` (cube-mapped)."""
    assets, bodies = [], []
    for obj in objects:
        joint = f'<freejoint name="{obj.name}/free"/>' if obj.free else ""
        geoms = []
        for i, g in enumerate(obj.geoms):
            gname = f"{obj.name}/g{i}"
            extra = ""
            if g.material is None and textured:
                path = textures.texture_file(gname)
                assets.append(f'<texture name="{gname}/tex" type="cube" file="{path}" gridsize="{textures.GRID_SIZE[0]} '
                              f'{textures.GRID_SIZE[1]}" gridlayout="{textures.GRID_LAYOUT}"/>')
                assets.append(f'<material name="{gname}/mat" texture="{gname}/tex"/>')
                extra += f' material="{gname}/mat"'
            if g.material is not None:
                mat = g.material
                if mat.texture_file is not None:
                    assets.append(f'<texture name="{gname}/tex" type="2d" file="{mat.texture_file}"/>')
                else:
                    assets.append(
                        f'<texture name="{gname}/tex" type="2d" builtin="{mat.builtin}" rgb1="{_fmt(mat.rgb1)}" '
                        f'rgb2="{_fmt(mat.rgb2)}" width="128" height="128"/>'
                    )
                assets.append(
                    f'<material name="{gname}/mat" texture="{gname}/tex" texrepeat="{_fmt(mat.texrepeat)}" '
                    f'texuniform="true"/>'
                )
                extra += f' material="{gname}/mat"'
            if g.mass is not None:
                extra += f' mass="{g.mass:.10g}"'
            coll = 'contype="1" conaffinity="1" condim="4"' if g.collide else 'contype="0" conaffinity="0"'
            geoms.append(
                f'<geom name="{gname}" type="{g.type}" size="{_fmt(g.size)}" pos="{_fmt(g.pos)}" quat="{_fmt(g.quat)}" '
                f'rgba="{_fmt(g.rgba)}" friction="{_fmt(g.friction)}" {coll}{extra}/>'
            )
        bodies.append(
            f'<body name="{obj.name}" pos="{_fmt(obj.pos)}" quat="{_fmt(obj.quat)}">{joint}{"".join(geoms)}</body>'
        )
    return "\n".join(assets), "\n".join(bodies)


# --------------------------------------------------------------------------------------------------
# The robot
# --------------------------------------------------------------------------------------------------
def _arm_mjcf(arm: str) -> str:
    p = arm + "/"
    cam_m = T_ee_cam_matrix()
    # MuJoCo cameras look down -z with y up (OpenGL axes).  Mount on the gripper link.
    cam_quat = host.mat_to_quat(cv_pose_to_gl_np(cam_m)[:3, :3])
    cam_pos_g = cam_m[:3, 3] + np.array([EE_OFFSET, 0.0, 0.0])
    arm_rgba = "0.25 0.25 0.27 1"
    grip_rgba = "0.12 0.12 0.12 1"
    lim = JOINT_LIMITS
    o = LINK_OFFSETS
    # Collision capsules cover each link from its joint to the next one.
    return f"""
<body name="{p}base_link" pos="{_fmt(BASE_POS[arm])}" quat="{_fmt(BASE_QUAT[arm])}">
  <geom name="{p}base" type="box" size="0.06 0.06 0.035" pos="0 0 0.035" rgba="{arm_rgba}" class="arm"/>
  <body name="{p}shoulder_link" pos="{_fmt(o[0])}" gravcomp="1">
    <joint name="{p}waist" axis="0 0 1" range="{_fmt(lim[0])}" armature="{ARMATURE[0]}"/>
    <geom name="{p}shoulder" type="capsule" size="0.04" fromto="0 0 0.0 0 0 0.03" rgba="{arm_rgba}" class="arm"/>
    <body name="{p}upper_arm_link" pos="{_fmt(o[1])}" gravcomp="1">
      <joint name="{p}shoulder" axis="0 1 0" range="{_fmt(lim[1])}" armature="{ARMATURE[1]}"/>
      <geom name="{p}upper_arm" type="capsule" fromto="0 0 0.03 {_fmt(o[2])}" size="0.03" rgba="{arm_rgba}" class="arm"/>
      <body name="{p}upper_forearm_link" pos="{_fmt(o[2])}" gravcomp="1">
        <joint name="{p}elbow" axis="0 1 0" range="{_fmt(lim[2])}" armature="{ARMATURE[2]}"/>
        <geom name="{p}upper_forearm" type="capsule" fromto="0.03 0 0 0.2 0 0" size="0.027" rgba="{arm_rgba}" class="arm"/>
        <body name="{p}lower_forearm_link" pos="{_fmt(o[3])}" gravcomp="1">
          <joint name="{p}forearm_roll" axis="1 0 0" range="{_fmt(lim[3])}" armature="{ARMATURE[3]}"/>
          <geom name="{p}lower_forearm" type="capsule" fromto="0.02 0 0 0.085 0 0" size="0.025" rgba="{arm_rgba}" class="arm"/>
          <body name="{p}wrist_link" pos="{_fmt(o[4])}" gravcomp="1">
            <joint name="{p}wrist_angle" axis="0 1 0" range="{_fmt(lim[4])}" armature="{ARMATURE[4]}"/>
            <geom name="{p}wrist" type="capsule" fromto="0 0 0 0.045 0 0" size="0.022" rgba="{arm_rgba}" class="arm"/>
            <body name="{p}gripper_link" pos="{_fmt(o[5])}" gravcomp="1">
              <joint name="{p}wrist_rotate" axis="1 0 0" range="{_fmt(lim[5])}" armature="{ARMATURE[5]}"/>
              <geom name="{p}palm" type="box" size="0.02 0.048 0.02" pos="0.045 0 0" rgba="{grip_rgba}" class="arm"/>
              <geom name="{p}camera_body" type="box" size="0.0115 0.021 0.012" pos="{_fmt(cam_pos_g - [0.0115, 0, 0])}"
                    quat="{_fmt(host.mat_to_quat(host.rot_y(math.radians(CAM_TILT_DEG))))}" rgba="0.6 0.6 0.62 1" class="arm"/>
              <site name="{p}ee" pos="{EE_OFFSET} 0 0" size="0.004" rgba="1 0 0 0.5" group="4"/>
              <camera name="{p}wrist" pos="{_fmt(cam_pos_g)}" quat="{_fmt(cam_quat)}" fovy="{wrist_fovy_deg():.10g}"/>
              <body name="{p}left_finger_link" pos="0.065 0 0" gravcomp="1">
                <joint name="{p}left_finger" type="slide" axis="0 1 0" range="{_fmt(FINGER_RANGE)}" armature="0.01"/>
                <geom name="{p}left_pad" type="box" size="0.0375 0.006 0.012" pos="0.0375 {-(FINGER_PAD_INSET - 0.006):.6f} 0"
                      rgba="{grip_rgba}" class="finger"/>
              </body>
              <body name="{p}right_finger_link" pos="0.065 0 0" gravcomp="1">
                <joint name="{p}right_finger" type="slide" axis="0 -1 0" range="{_fmt(FINGER_RANGE)}" armature="0.01"/>
                <geom name="{p}right_pad" type="box" size="0.0375 0.006 0.012" pos="0.0375 {FINGER_PAD_INSET - 0.006:.6f} 0"
                      rgba="{grip_rgba}" class="finger"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
</body>"""


def _arm_actuators(arm: str) -> str:
    p = arm + "/"
    lines = []
    for i, j in enumerate(JOINT_NAMES):
        lines.append(
            f'<position name="{p}{j}" joint="{p}{j}" kp="{KP[i]}" kv="{KV[i]}" ctrlrange="{_fmt(JOINT_LIMITS[i])}" '
            f'forcerange="{-FORCE_LIMIT[i]} {FORCE_LIMIT[i]}"/>'
        )
    lines.append(
        f'<position name="{p}gripper" joint="{p}left_finger" kp="{FINGER_KP}" kv="{FINGER_KV}" '
        f'ctrlrange="{_fmt(FINGER_RANGE)}" forcerange="-40 40"/>'
    )
    return "\n".join(lines)


def _arm_excludes(arm: str) -> str:
    """Contacts between links of one arm that touch by construction (grandparent/sibling pairs, and the
    base with the shoulder: MuJoCo does not filter a parent welded to the world)."""
    p = arm + "/"
    pairs = [
        ("base_link", "shoulder_link"), ("base_link", "upper_arm_link"), ("shoulder_link", "upper_forearm_link"),
        ("upper_forearm_link", "wrist_link"), ("lower_forearm_link", "gripper_link"),
        ("wrist_link", "left_finger_link"), ("wrist_link", "right_finger_link"),
        ("left_finger_link", "right_finger_link"),
    ]
    return "\n".join(f'<exclude body1="{p}{a}" body2="{p}{b}"/>' for a, b in pairs)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static scene options.  timestep (s) x n_substeps = one control step (default 50 Hz).

    solver_iterations: Newton iterations (exits early; 4 is not converged, DESIGN.md 6).
    offscreen: largest render size (width, height) the GL buffer allows.
    robot_self_collision: whether the *physics* resolves robot-robot contacts (arm-arm, link-link).  Off by
    default: it adds many box pairs that make MJX slow, and the motion checker (``motion.py``) rejects
    such paths anyway using a copy of the model with them on.  Robot-table and robot-object contacts
    are always on (world and object geoms: contype 1; robot geoms: contype 2, conaffinity 1 or 3).
    textured: task-object geoms without a material get a procedural texture (``sim.textures``) so feature
    matching works on them; False keeps them flat-shaded.
    cone: friction cone, 'elliptic' (better grasps) or 'pyramidal' (MJX 3.17 fails to trace an elliptic
    cone in a scene with no possible contacts, e.g. ``table=False`` and no objects).
    """

    timestep: float = TIMESTEP
    n_substeps: int = N_SUBSTEPS
    solver_iterations: int = 100
    ls_iterations: int = 50
    table: bool = True
    offscreen: tuple[int, int] = (1280, 960)
    robot_self_collision: bool = False
    cone: str = "elliptic"
    textured: bool = True

    def __post_init__(self):
        if not self.timestep > 0:
            raise ValueError(f"timestep must be positive, got {self.timestep}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"cone must be 'elliptic' or 'pyramidal', got {self.cone!r}")
        if self.n_substeps < 1:
            raise ValueError(f"n_substeps must be >= 1, got {self.n_substeps}")


def scene_mjcf(config: SceneConfig = SceneConfig(), objects: Sequence[ObjectSpec] = ()) -> str:
    """The whole scene as an MJCF string (robot, table, lights, ``objects``)."""
    obj_assets, obj_bodies = objects_to_mjcf(objects, textured=config.textured)
    table = (
        '<geom name="table" type="box" size="0.9 0.45 0.02" pos="0 0.5 -0.02" material="table_mat" '
        'contype="1" conaffinity="1" condim="3"/>'
        if config.table else ""
    )
    arms = "\n".join(_arm_mjcf(a) for a in ARMS)
    acts = "\n".join(_arm_actuators(a) for a in ARMS)
    excl = "\n".join(_arm_excludes(a) for a in ARMS)
    eqs = "\n".join(
        f'<joint name="{a}/finger_coupling" joint1="{a}/right_finger" joint2="{a}/left_finger" '
        f'polycoef="0 1 0 0 0" solref="0.005 1"/>'
        for a in ARMS
    )
    w, h = config.offscreen
    robot_aff = 3 if config.robot_self_collision else 1
    return f"""<mujoco model="obact_aloha">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{config.timestep}" integrator="Euler" solver="Newton" iterations="{config.solver_iterations}"
          ls_iterations="{config.ls_iterations}" cone="{config.cone}" impratio="10">
    <flag eulerdamp="disable"/>
  </option>
  <visual>
    <global offwidth="{w}" offheight="{h}"/>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="0.01" zfar="50"/>
  </visual>
  <statistic center="0 0.5 0.2" extent="1.0"/>
  <default>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <default class="arm"><geom contype="2" conaffinity="{robot_aff}" condim="3" density="800"/></default>
    <default class="finger"><geom contype="2" conaffinity="{robot_aff}" condim="4" friction="1.5 0.005 0.0001" density="800"/></default>
  </default>
  <asset>
    <texture name="table_tex" type="2d" builtin="checker" rgb1="0.55 0.45 0.35" rgb2="0.5 0.41 0.32" width="256" height="256"/>
    <material name="table_mat" texture="table_tex" texrepeat="8 4" texuniform="false" reflectance="0"/>
    {obj_assets}
  </asset>
  <worldbody>
    <light name="top" pos="0 0.5 2.5" dir="0 0 -1" directional="true" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1" castshadow="false"/>
    <light name="front" pos="0 -1.0 1.5" dir="0 0.6 -0.8" directional="true" diffuse="0.3 0.3 0.3" specular="0 0 0" castshadow="false"/>
    {table}
    {arms}
    {obj_bodies}
  </worldbody>
  <contact>
    {excl}
  </contact>
  <equality>
    {eqs}
  </equality>
  <actuator>
    {acts}
  </actuator>
</mujoco>"""


# --------------------------------------------------------------------------------------------------
# Scene handle
# --------------------------------------------------------------------------------------------------
# Segmentation labels of the robot and table; task objects append their own.
ROBOT_LABELS: tuple[str, ...] = ("background", "table", "left/arm", "left/gripper", "left/camera",
                                 "right/arm", "right/gripper", "right/camera")
# Label ids of the two arms' parts in every scene (the robot's labels come first, objects after).
ARM_LABEL_IDS: tuple[int, ...] = tuple(i for i, name in enumerate(ROBOT_LABELS) if "/" in name)


def _geom_robot_label(name: str) -> str:
    if name == "table":
        return "table"
    arm, part = name.split("/", 1)
    if part in ("palm", "left_pad", "right_pad"):
        return f"{arm}/gripper"
    if part == "camera_body":
        return f"{arm}/camera"
    return f"{arm}/arm"


@dataclasses.dataclass(frozen=True, eq=False)
class AlohaScene:
    """A compiled scene and its index tables (host-side, not a pytree; hashed by identity).

    model: mujoco.MjModel.  labels: segmentation label names, label id = index (0 = background).
    geom_label: (ngeom,) int32 label id of each geom.  arm_qpos_adr[arm]: (6,) qpos addresses of the joints;
    finger_qpos_adr[arm]: (2,) left/right finger; arm_ctrl_adr[arm]: (7,) actuators (6 joints, gripper).
    object_qpos_adr[name]: first qpos address of a free object's joint (7 values: pos, quat wxyz), or -1.
    """

    model: mujoco.MjModel
    xml: str
    config: SceneConfig
    objects: tuple[ObjectSpec, ...]
    labels: tuple[str, ...]
    geom_label: np.ndarray
    arm_qpos_adr: dict
    arm_qvel_adr: dict
    finger_qpos_adr: dict
    arm_ctrl_adr: dict
    object_qpos_adr: dict
    object_body_id: dict
    camera_id: dict
    ee_site_id: dict
    base_body_id: dict

    @property
    def nu(self) -> int:
        return self.model.nu

    @property
    def wrist_cameras(self) -> tuple[str, ...]:
        return tuple(f"{a}/wrist" for a in ARMS)

    def label_id(self, label: str) -> int:
        if label not in self.labels:
            raise ValueError(f"label must be one of {self.labels}, got {label!r}")
        return self.labels.index(label)

    def home_qpos(self) -> np.ndarray:
        """(nq,) float64: both arms at HOME_JOINTS, grippers open, objects at their spec poses."""
        q = self.model.qpos0.copy()
        for a in ARMS:
            q[self.arm_qpos_adr[a]] = HOME_JOINTS
            q[self.finger_qpos_adr[a]] = FINGER_RANGE[1]
        return q

    def home_ctrl(self) -> np.ndarray:
        """(nu,) float64 actuator targets holding the home pose, grippers open."""
        c = np.zeros(self.model.nu)
        for a in ARMS:
            c[self.arm_ctrl_adr[a][:6]] = HOME_JOINTS
            c[self.arm_ctrl_adr[a][6]] = FINGER_RANGE[1]
        return c


def build_scene(config: SceneConfig = SceneConfig(), objects: Sequence[ObjectSpec] = ()) -> AlohaScene:
    """Compile the ALOHA scene with task ``objects`` inserted into the world.

    Returns an ``AlohaScene``; build a new one (``insert_objects``) to change the objects, never edit
    ``scene.model`` after an MJX model was made from it.
    """
    objects = tuple(objects)
    names = [o.name for o in objects]
    if len(set(names)) != len(names):
        raise ValueError(f"objects must have unique names, got {names}")
    reserved = {"table", *ARMS, "background"}
    for n in names:
        if n in reserved:
            raise ValueError(f"object name {n!r} is reserved")
    xml = scene_mjcf(config, objects)
    model = mujoco.MjModel.from_xml_string(xml)

    labels = list(ROBOT_LABELS)
    for o in objects:
        lab = o.label or o.name
        if lab not in labels:
            labels.append(lab)
    obj_label = {o.name: labels.index(o.label or o.name) for o in objects}
    geom_label = np.zeros(model.ngeom, np.int32)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        obj = name.split("/", 1)[0]
        if obj in obj_label:
            geom_label[g] = obj_label[obj]
        elif name:
            geom_label[g] = labels.index(_geom_robot_label(name))

    def jid(n):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)

    arm_qpos, arm_qvel, fing, ctrl, cams, ees, bases = {}, {}, {}, {}, {}, {}, {}
    for a in ARMS:
        ids = [jid(f"{a}/{j}") for j in JOINT_NAMES]
        arm_qpos[a] = np.array([model.jnt_qposadr[i] for i in ids])
        arm_qvel[a] = np.array([model.jnt_dofadr[i] for i in ids])
        fing[a] = np.array([model.jnt_qposadr[jid(f"{a}/left_finger")], model.jnt_qposadr[jid(f"{a}/right_finger")]])
        ctrl[a] = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{a}/{j}") for j in (*JOINT_NAMES, "gripper")]
        )
        cams[f"{a}/wrist"] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, f"{a}/wrist")
        ees[a] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{a}/ee")
        bases[a] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{a}/base_link")
    obj_qpos, obj_body = {}, {}
    for o in objects:
        obj_body[o.name] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, o.name)
        obj_qpos[o.name] = int(model.jnt_qposadr[jid(f"{o.name}/free")]) if o.free else -1
    return AlohaScene(
        model=model, xml=xml, config=config, objects=objects, labels=tuple(labels), geom_label=geom_label,
        arm_qpos_adr=arm_qpos, arm_qvel_adr=arm_qvel, finger_qpos_adr=fing, arm_ctrl_adr=ctrl,
        object_qpos_adr=obj_qpos, object_body_id=obj_body, camera_id=cams, ee_site_id=ees, base_body_id=bases,
    )


def insert_objects(scene: AlohaScene, objects: Sequence[ObjectSpec]) -> AlohaScene:
    """A new scene: ``scene``'s configuration and objects plus ``objects`` (the scene is not modified)."""
    return build_scene(scene.config, (*scene.objects, *objects))
