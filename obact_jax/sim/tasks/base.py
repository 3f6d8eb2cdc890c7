"""The shared task base: configuration, seeded reset state, the scripted-oracle trajectory and its execution
through IK with position targets at 50 Hz, demonstration views and the six exploration poses.

A task is a subclass of ``Task`` that declares its objects (``objects``, ``children``, ``welded``), its key
part (geom names), an object frame (the pose of ``object_name``), a success predicate and progress on the
physics state, and an oracle that maps the true object pose to end-effector waypoints in the actor's base
frame (ACT's scripted-policy style: (time, pose, gripper) keyframes, linearly / slerp interpolated).

Conventions: poses are numpy (4, 4) float64 here (host-side physics set-up; the JAX geometry types are for
the differentiable parts).  Object frames: origin on the table under the object, z up, +x towards the key
part.  ``nominal_yaw`` turns +x to face the front of the table (-y world), between the two arms; the
randomised yaw is nominal + U(-max_yaw_deg, max_yaw_deg).  Gripper commands are normalised openings
(0 closed .. 1 open, ``sim.control.gripper_target``).
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.geometry.se3 import SE3
from obact_jax.sim import aloha, control, ik, kinematics
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.tasks import _common as C
from obact_jax.sim.tasks import occluders as occ

WORKSPACE_CENTRE = np.array([0.0, 0.5, 0.0])
EXPLORATION_RADIUS = 0.30  # horizontal distance of the exploration cameras from the centre (m)
EXPLORATION_HEIGHT = 0.32  # camera height above the table (m)
EXPLORATION_TARGET_Z = 0.06  # the cameras look at this height above the centre
# Six azimuths 60 deg apart (deg from world +x); the left arm (x < 0) takes the three on its side.
EXPLORATION_AZIMUTHS_DEG = (120.0, 180.0, 240.0, 300.0, 0.0, 60.0)
EXPLORATION_ARMS = ("left", "left", "left", "right", "right", "right")

IK_KEY = ik.IKConfig(n_seeds=8, n_iters=60)
IK_DENSE = ik.IKConfig(n_seeds=1, n_iters=12, pos_tol=2e-3, rot_tol_deg=1.0)
IK_CHUNK = 256  # dense IK runs on fixed-size chunks so it compiles once per process
IK_CAMERA = ik.IKConfig(n_seeds=64, n_iters=100)  # camera placement: one-off, many seeds
CAMERA_POS_TOL, CAMERA_ROT_TOL_DEG = 0.005, 2.0  # a view is reachable within these
# How the task picks its actor among the qualifying arms (``Task.assign_roles``): "random" (seeded by the scene;
# the default, so welded-tool tasks test both arms) or "travel" (the least oracle joint travel: the rule before
# the fair protocol, kept for comparisons).
ACTOR_RULES = ("random", "travel")


VIEWS_PER_ARM = 3  # the paper's exploration: three views per arm, six in all


def exploration_azimuths(views_per_arm: int = VIEWS_PER_ARM) -> tuple[tuple[float, ...], tuple[str, ...]]:
    """Azimuths (deg from world +x) of 2 n exploration views evenly spaced around the workspace, n =
    ``views_per_arm`` >= 1 (360 / 2n deg apart), and the arm taking each: the left arm the n centred on
    180 deg (its side), then the right arm the n centred on 0 deg, each side in increasing azimuth.  n = 3
    gives ``EXPLORATION_AZIMUTHS_DEG`` and ``EXPLORATION_ARMS`` (the paper's six views)."""
    if isinstance(views_per_arm, bool) or not isinstance(views_per_arm, int) or views_per_arm < 1:
        raise ValueError(f"views_per_arm must be an int >= 1, got {views_per_arm!r}")
    if views_per_arm == VIEWS_PER_ARM:
        return EXPLORATION_AZIMUTHS_DEG, EXPLORATION_ARMS
    n, step = views_per_arm, 180.0 / views_per_arm
    left = [180.0 + (k - (n - 1) / 2) * step for k in range(n)]
    right = [((k - (n - 1) / 2) * step) % 360.0 for k in range(n)]
    return tuple(left + right), ("left",) * n + ("right",) * n


def exploration_poses(views_per_arm: int = VIEWS_PER_ARM) -> tuple[np.ndarray, tuple[str, ...]]:
    """The shared exploration camera poses: (2n, 4, 4) T_world_cam (OpenCV) and the arm that takes each,
    n = ``views_per_arm`` (default 3: the paper's six views, 60 deg apart).

    Evenly spaced around the workspace centre at ``EXPLORATION_RADIUS`` and ``EXPLORATION_HEIGHT``, all
    looking at the centre; indices 0..n-1 are on the left arm's side, n..2n-1 on the right arm's
    (``exploration_azimuths``).  The scenes' occluders are placed against the default six, whatever count
    a method explores with: the scene does not know the method.
    """
    target = WORKSPACE_CENTRE + np.array([0.0, 0.0, EXPLORATION_TARGET_Z])
    azimuths, arms = exploration_azimuths(views_per_arm)
    out = []
    for az in azimuths:
        a = math.radians(az)
        eye = WORKSPACE_CENTRE + np.array([EXPLORATION_RADIUS * math.cos(a), EXPLORATION_RADIUS * math.sin(a),
                                           EXPLORATION_HEIGHT])
        out.append(host.look_at_np(eye, target))
    return np.stack(out), arms


# --------------------------------------------------------------------------------------------------
# Configuration and state
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Static task options (hashable: a scene is compiled once per task and config).

    occluders: add ``n_occluded_views`` tall boxes hiding the key part from that many exploration views.
    distractors: add two small harmless objects away from the task object.
    max_yaw_deg: yaw half-range around the task's nominal yaw (180: the full circle).
    x_range, y_range: object position range on the table (m, world), in front of both arms.
    actor: 'left' / 'right', or None to let the task choose (``actor_rule`` among the arms that qualify).
    actor_rule: ``ACTOR_RULES``: "random" (default) or "travel" (the least joint travel; the old rule).
    """

    occluders: bool = False
    distractors: bool = False
    max_yaw_deg: float = 180.0
    x_range: tuple[float, float] = (-0.08, 0.08)
    y_range: tuple[float, float] = (0.42, 0.58)
    actor: str | None = None
    n_occluded_views: int = 2
    actor_rule: str = "random"
    scene: aloha.SceneConfig = aloha.SceneConfig()

    def __post_init__(self):
        if not 0.0 <= self.max_yaw_deg <= 180.0:
            raise ValueError(f"max_yaw_deg must be in [0, 180], got {self.max_yaw_deg}")
        if self.actor is not None and self.actor not in aloha.ARMS:
            raise ValueError(f"actor must be None or one of {aloha.ARMS}, got {self.actor!r}")
        for n, r in (("x_range", self.x_range), ("y_range", self.y_range)):
            if len(r) != 2 or not r[0] <= r[1]:
                raise ValueError(f"{n} must be (lo, hi) with lo <= hi, got {r}")
        if not 0 <= self.n_occluded_views <= 6:
            raise ValueError(f"n_occluded_views must be in [0, 6], got {self.n_occluded_views}")
        if self.actor_rule not in ACTOR_RULES:
            raise ValueError(f"actor_rule must be one of {ACTOR_RULES}, got {self.actor_rule!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class TaskState:
    """A seeded reset: T_world_obj (4, 4), yaw (rad), actor/observer arm names, occluder poses (k, 4, 4)
    and the exploration view each hides (k,), distractor poses (m, 4, 4), demo_mirror, and whether the
    observer's wrist camera can reach that v*_demo (nominal kinematics): where it cannot, no real capture at
    v*_demo exists in this scene (``record_demo_view`` refuses it).  demo_view_occluded: truth, computed
    after the placement (which never reads it): an occluder crosses a sight line from that v*_demo
    (``T_world_obj @ demo_view(demo_mirror)``) to the key part (``occluders.sight_line_blocked``).
    actor_rule: the rule that chose the actor (``TaskConfig.actor_rule``)."""

    seed: int
    T_world_obj: np.ndarray
    yaw: float
    actor: str
    observer: str
    occluder_poses: np.ndarray
    occluded_views: np.ndarray
    distractor_poses: np.ndarray
    demo_mirror: bool = False  # which of the two mirror demo views the observer takes
    demo_reachable: bool = True
    demo_view_occluded: bool = False
    actor_rule: str = "random"


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """Oracle keyframes for the actor: times (K,) s (increasing, > 0), T_base_ee (K, 4, 4) in the actor's base
    frame, gripper (K,) normalised opening, weld (K,) bool: the welded object stays attached after it."""

    times: np.ndarray
    T_base_ee: np.ndarray
    gripper: np.ndarray
    weld: np.ndarray

    def __post_init__(self):
        k = len(self.times)
        if self.T_base_ee.shape != (k, 4, 4) or self.gripper.shape != (k,) or self.weld.shape != (k,):
            raise ValueError("times, T_base_ee, gripper and weld must have matching lengths")
        if k == 0 or np.any(np.diff(self.times) <= 0) or self.times[0] <= 0:
            raise ValueError(f"times must be positive and increasing, got {self.times}")

    def shifted(self, dx_world: np.ndarray, arm: str) -> "Trajectory":
        """The same trajectory displaced by a world vector (for 'wrong trajectory' tests)."""
        d_base = C.base_pose_np(arm)[:3, :3].T @ np.asarray(dx_world, float)
        T = self.T_base_ee.copy()
        T[:, :3, 3] += d_base
        return dataclasses.replace(self, T_base_ee=T)


@dataclasses.dataclass(frozen=True, eq=False)
class TaskScene:
    """A compiled task scene: the AlohaScene plus the task's index tables (host-side, hashed by identity).

    renderer: the scene's exact (noise-free) ``SceneRenderer``, which owns its GL contexts (made on first
    use, one per image size, freed with the TaskScene): key-part visibility and recorded episodes use it."""

    task: str
    config: TaskConfig
    scene: aloha.AlohaScene
    ext: C.Extension
    key_geom_ids: np.ndarray
    object_body_id: int
    occluder_names: tuple[str, ...]
    distractor_names: tuple[str, ...]
    renderer: SceneRenderer

    @property
    def model(self) -> mujoco.MjModel:
        return self.scene.model


@dataclasses.dataclass(frozen=True, eq=False)
class RolloutResult:
    """Executed oracle: success, progress (final), q (T, 6) commanded actor joints, gripper (T,) targets,
    ik_ok (T,) dense IK feasibility, t (T,) times of the control steps, stable (no NaN/Inf reset)."""

    success: bool
    progress: float
    q: np.ndarray
    gripper: np.ndarray
    ik_ok: np.ndarray
    t: np.ndarray
    stable: bool = True


@dataclasses.dataclass(frozen=True, eq=False)
class ExecutionPlan:
    """An open-loop execution, planned (``Task.plan_execution``): per 50 Hz control step i the full actuator
    targets ctrl[i] (n, nu) float64 and equality activations eq_active[i] (n, neq) uint8, each held for the
    scene's n_substeps physics steps; the trajectory part as in ``RolloutResult`` (q (T, 6) commanded actor
    joints, gripper (T,), ik_ok (T,), t (T,)); n = T + the settle steps."""

    arm: str
    ctrl: np.ndarray
    eq_active: np.ndarray
    q: np.ndarray
    gripper: np.ndarray
    ik_ok: np.ndarray
    t: np.ndarray

    @property
    def num_steps(self) -> int:
        return int(self.ctrl.shape[0])


# --------------------------------------------------------------------------------------------------
# IK of trajectories
# --------------------------------------------------------------------------------------------------
def interpolate(traj: Trajectory, T_base_ee0: np.ndarray, gripper0: float, hz: float = aloha.CONTROL_HZ):
    """Dense 50 Hz targets from keyframes, starting at (T_base_ee0, gripper0) at t = 0.

    Returns t (T,), T_base_ee (T, 4, 4), gripper (T,), weld (T,), seg (T,) keyframe index each step is
    heading to.  Position is linear, orientation slerp, gripper linear (ACT's scripted policies).
    """
    times = np.concatenate([[0.0], traj.times])
    Ts = np.concatenate([T_base_ee0[None], traj.T_base_ee])
    grips = np.concatenate([[gripper0], traj.gripper])
    quats = [host.mat_to_quat(T[:3, :3]) for T in Ts]
    n = int(round(traj.times[-1] * hz))
    t = (np.arange(n) + 1) / hz
    out_T = np.zeros((n, 4, 4))
    out_g = np.zeros(n)
    seg = np.zeros(n, np.int64)
    for i, ti in enumerate(t):
        k = min(int(np.searchsorted(times, ti - 1e-9)), len(times) - 1)
        k = max(k, 1)
        s = float(np.clip((ti - times[k - 1]) / (times[k] - times[k - 1]), 0.0, 1.0))
        out_T[i] = host.pose(host.quat_to_mat(host.slerp(quats[k - 1], quats[k], s)), (1 - s) * Ts[k - 1][:3, 3] + s * Ts[k][:3, 3])
        out_g[i] = (1 - s) * grips[k - 1] + s * grips[k]
        seg[i] = k - 1
    weld = traj.weld[seg]
    return t, out_T, out_g, weld, seg


def solve_keyframes(arm: str, T_base_ee: np.ndarray, q0: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe IK, each warm-started from the previous solution (8 seeds each). -> q (K, 6), ok (K,)."""
    params = kinematics.ArmParams(SE3.identity(), kinematics.T_ee_cam())
    key = jax.random.PRNGKey(seed)
    qs, oks = [], []
    q = np.asarray(q0, np.float32)
    for i, T in enumerate(T_base_ee):
        r = ik.solve_ik(jax.random.fold_in(key, i), host.to_se3(T[None]), params, q_init=q[None], config=IK_KEY)
        q = np.asarray(r.q[0])
        qs.append(q)
        oks.append(bool(r.feasible[0]))
    return np.stack(qs), np.array(oks)


def solve_dense(T_base_ee: np.ndarray, q_init: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dense IK warm-started from ``q_init`` (T, 6), in fixed chunks of IK_CHUNK. -> q (T, 6), ok (T,)."""
    params = kinematics.ArmParams(SE3.identity(), kinematics.T_ee_cam())
    n = len(T_base_ee)
    qs, oks = [], []
    for s in range(0, n, IK_CHUNK):
        Tc, qc = T_base_ee[s:s + IK_CHUNK], q_init[s:s + IK_CHUNK]
        m = len(Tc)
        if m < IK_CHUNK:  # pad with the last target so the jitted shape stays fixed
            Tc = np.concatenate([Tc, np.repeat(Tc[-1:], IK_CHUNK - m, 0)])
            qc = np.concatenate([qc, np.repeat(qc[-1:], IK_CHUNK - m, 0)])
        r = ik.solve_ik(jax.random.PRNGKey(0), host.to_se3(Tc), params, q_init=qc, config=IK_DENSE)
        qs.append(np.asarray(r.q)[:m])
        oks.append(np.asarray(r.feasible)[:m])
    return np.concatenate(qs), np.concatenate(oks)


def trajectory_joints(arm: str, traj: Trajectory, q_start: np.ndarray, gripper0: float):
    """Joint targets for a trajectory: keyframe IK, joint-space interpolation as warm starts, dense IK.

    Returns t (T,), q (T, 6), gripper (T,), weld (T,), ik_ok (T,).
    """
    T0 = np.asarray(host.to_matrix(kinematics.fk_ee_base(jnp.asarray(q_start, jnp.float32))))
    t, Td, g, weld, seg = interpolate(traj, T0, gripper0)
    qk, _ = solve_keyframes(arm, traj.T_base_ee, q_start)
    qk = np.concatenate([np.asarray(q_start, float)[None], qk])
    times = np.concatenate([[0.0], traj.times])
    s = np.clip((t - times[seg]) / (times[seg + 1] - times[seg]), 0.0, 1.0)[:, None]
    q_init = (1 - s) * qk[seg] + s * qk[seg + 1]
    q, ok = solve_dense(Td, q_init)
    return t, q, g, weld, ok


def keyframes_feasible(T_base_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched reachability check of many ee poses in one call (any count: the IK pads its rows to a few
    compiled sizes), each from HOME_JOINTS with 8 seeds.  T_base_ee: (N, 4, 4) -> q (N, 6), ok (N,)."""
    params = kinematics.ArmParams(SE3.identity(), kinematics.T_ee_cam())
    r = ik.solve_ik(jax.random.PRNGKey(0), host.to_se3(np.asarray(T_base_ee)), params, q_init=aloha.HOME_JOINTS,
                    config=IK_KEY)
    return np.asarray(r.q), np.asarray(r.feasible)


def plan_travel(q: np.ndarray) -> float:
    """Joint travel (rad) from HOME_JOINTS through keyframe joints q (K, 6)."""
    return float(np.abs(np.diff(np.concatenate([aloha.HOME_JOINTS[None], q]), axis=0)).sum())


def camera_ik_batch(arm: str, T_world_cam: np.ndarray, seed: int = 0, *, params: kinematics.ArmParams | None = None,
                    q_init: np.ndarray | None = None, config: ik.IKConfig = IK_CAMERA):
    """camera_ik for (N, 4, 4) poses in one call -> q (N, 6), reachable (N,), pos_err (N,) m, rot_err (N,) deg.

    params: the arm's kinematics (default the nominal ones; ``robot.camera_ik`` passes the believed
    calibration's); q_init: (N, 6) IK starts (default ``config``'s seeds); reachable means within
    CAMERA_POS_TOL m and CAMERA_ROT_TOL_DEG of the target under ``params``."""
    params = kinematics.arm_params(arm) if params is None else params
    r = ik.solve_ik(jax.random.PRNGKey(seed), host.to_se3(np.asarray(T_world_cam)), params, frame="camera",
                    q_init=q_init, config=config)
    pe, re = np.asarray(r.pos_err, np.float64), np.degrees(np.asarray(r.rot_err, np.float64))
    return np.asarray(r.q, np.float64), (pe <= CAMERA_POS_TOL) & (re <= CAMERA_ROT_TOL_DEG), pe, re


def camera_ik(arm: str, T_world_cam: np.ndarray, seed: int = 0) -> tuple[np.ndarray, bool, float, float]:
    """Joints placing ``arm``'s wrist camera (OpenCV) at T_world_cam (4, 4).

    Returns q (6,), reachable (within CAMERA_POS_TOL m and CAMERA_ROT_TOL_DEG), pos_err (m), rot_err (deg).
    """
    T = np.asarray(T_world_cam, np.float64)
    q, ok, pe, re = camera_ik_batch(arm, np.stack([T, T]), seed)  # batch of 2: shares camera_ik_batch's compile
    return q[0], bool(ok[0]), float(pe[0]), float(re[0])


@functools.lru_cache(maxsize=8)
def exploration_joints(views_per_arm: int = VIEWS_PER_ARM) -> tuple[np.ndarray, np.ndarray]:
    """Joints (2n, 6) of the arm taking each exploration pose (``exploration_poses(views_per_arm)``) and
    reachable (2n,)."""
    poses, arms = exploration_poses(views_per_arm)
    out = [camera_ik(a, T, seed=i) for i, (T, a) in enumerate(zip(poses, arms))]
    return np.stack([o[0] for o in out]), np.array([o[1] for o in out])


# --------------------------------------------------------------------------------------------------
# The task base class
# --------------------------------------------------------------------------------------------------
class Task(abc.ABC):
    """Base class of the five tasks.  Subclasses set the class attributes and implement the abstract
    methods; everything else (scene compilation, reset, oracle execution, views) is shared."""

    name: str = ""
    object_name: str = ""  # body whose pose is the object frame
    key_part: tuple[str, ...] = ()  # geom names of the key part
    nominal_yaw: float = -math.pi / 2  # +x_obj faces -y world (the table front)
    footprint_radius: float = 0.1  # bounding circle of the object on the table (m), for placement
    welded: str | None = None  # object held by the actor's gripper at reset (weld)
    weld_gripper: float = 0.0  # normalised gripper opening that holds the welded object
    episode_s: float = 6.0
    settle_s: float = 0.5  # physics time after the last keyframe before success is read
    demo_distance: float = 0.32
    demo_elevation_deg: float = 50.0
    demo_azimuth_deg: float = 35.0  # off the +x_obj axis, towards +y_obj (the mirror view takes -y_obj)
    demo_target: tuple[float, float, float] = (0.0, 0.0, 0.05)  # look-at point in the object frame

    # ---- to implement --------------------------------------------------------------------------
    @abc.abstractmethod
    def objects(self, config: TaskConfig) -> tuple[aloha.ObjectSpec, ...]:
        """Task ObjectSpecs (free bodies at nominal poses; ``reset`` sets the real pose)."""

    def children(self) -> tuple[C.ChildBody, ...]:
        """Slide-jointed bodies under the task objects (drawers, nail)."""
        return ()

    def T_gripper_welded(self) -> np.ndarray:
        """Pose of the welded object in the gripper link frame (4, 4). Only tasks with ``welded`` set use it."""
        raise ValueError(f"task {self.name!r} has no welded object")

    @abc.abstractmethod
    def oracle(self, ts: TaskScene, state: TaskState) -> Trajectory:
        """Privileged scripted trajectory of the actor (end-effector keyframes in its base frame)."""

    @abc.abstractmethod
    def success(self, ts: TaskScene, data: mujoco.MjData) -> bool:
        """The task's success predicate on the physics state."""

    @abc.abstractmethod
    def progress(self, ts: TaskScene, data: mujoco.MjData) -> float:
        """Dense progress in [0, 1] for debugging."""

    def reset_extra(self, ts: TaskScene, state: TaskState, data: mujoco.MjData) -> None:
        """Hook for task-specific initial state (after object poses are written)."""

    # ---- scene ---------------------------------------------------------------------------------
    def build(self, config: TaskConfig = TaskConfig()) -> TaskScene:
        """Compile (once per task type and config) the scene with this task's objects."""
        return _build_cached(type(self), config)

    def _build(self, config: TaskConfig) -> TaskScene:
        objs = list(occ.occluder_specs(config.n_occluded_views if config.occluders else 0))
        objs += list(occ.distractor_specs(2 if config.distractors else 0))
        objs += list(self.objects(config))
        scene = aloha.build_scene(config.scene, objs)
        welds = [(self.welded, self.T_gripper_welded())] if self.welded else []
        scene, ext = C.extend_scene(scene, self.children(), welds, self.key_part)
        G = mujoco.mjtObj.mjOBJ_GEOM
        key_ids = np.array([mujoco.mj_name2id(scene.model, G, n) for n in self.key_part], np.int32)
        if np.any(key_ids < 0):
            raise ValueError(f"key part geoms {self.key_part} not all in the scene")
        return TaskScene(
            task=self.name, config=config, scene=scene, ext=ext, key_geom_ids=key_ids,
            object_body_id=scene.object_body_id[self.object_name],
            occluder_names=tuple(o.name for o in objs if o.name.startswith("occluder")),
            distractor_names=tuple(o.name for o in objs if o.name.startswith("distractor")),
            renderer=SceneRenderer(scene),
        )

    # ---- randomisation and reset --------------------------------------------------------------
    def randomise(self, seed, config: TaskConfig = TaskConfig()) -> TaskState:
        """Seeded reset state.  seed: int, numpy Generator, or a jax PRNG key."""
        seed_int, rng = _rng(seed)
        T, yaw = self._draw_placement(rng, config)
        actor, mirror, demo_ok = self._split_roles(T, config.actor, rng, config.actor_rule)
        observer = [a for a in aloha.ARMS if a != actor][0]
        key_c = T[:3, :3] @ self.key_centre_obj() + T[:3, 3]
        poses, views = self.place_occluders(rng, T, actor, config.n_occluded_views if config.occluders else 0)
        dposes = (occ.place_distractors(rng, T, self.footprint_radius, actor, poses, 2) if config.distractors
                  else np.zeros((0, 4, 4)))
        # truth diagnostic, after the placement: did a box end up on v*_demo's sight lines?
        demo_occ = bool(len(poses)) and occ.sight_line_blocked((T @ self.demo_view(mirror))[:3, 3], key_c, poses)
        return TaskState(seed_int, T, yaw, actor, observer, poses, views, dposes, mirror, demo_ok, demo_occ,
                         config.actor_rule)

    def placement(self, seed, config: TaskConfig = TaskConfig()) -> tuple[np.ndarray, float]:
        """The object pose ``randomise(seed, config)`` draws, alone (no roles' IK, no occluders): T_world_obj
        (4, 4) and yaw (rad, in [-pi, pi))."""
        return self._draw_placement(_rng(seed)[1], config)

    def _draw_placement(self, rng: np.random.Generator, config: TaskConfig) -> tuple[np.ndarray, float]:
        x = rng.uniform(*config.x_range)
        y = rng.uniform(*config.y_range)
        yaw = self.nominal_yaw + math.radians(rng.uniform(-config.max_yaw_deg, config.max_yaw_deg))
        yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
        return host.pose(host.rot_z(yaw), (x, y, 0.0)), yaw

    def assign_roles(self, T_world_obj: np.ndarray, actor: str | None, rng: np.random.Generator,
                     rule: str = "random") -> tuple[str, bool]:
        """(actor, demo mirror flag).

        An arm qualifies as actor when it can execute the oracle (all its oracle keyframes have an IK
        solution: ``plan_cost`` < 100) and the other arm, the observer, reaches v*_demo or its mirror with
        its wrist camera.  rule "random": one qualifying arm drawn from ``rng`` (the scene's); "travel": the
        one with the least joint travel (the rule before the fair protocol, which always picked the
        better-placed arm).  ``actor`` forces the actor.  When no arm qualifies, the least infeasible plan
        wins under either rule (and recording will refuse).  One uniform is drawn from ``rng`` whatever
        the rule and outcome, so the rest of the scene's draws do not depend on them.
        """
        actor, mirror, _ = self._split_roles(T_world_obj, actor, rng, rule)
        return actor, mirror

    def _split_roles(self, T_world_obj: np.ndarray, actor: str | None, rng: np.random.Generator,
                     rule: str = "random") -> tuple[str, bool, bool]:
        """``assign_roles`` plus whether the observer reaches the chosen demo view."""
        if rule not in ACTOR_RULES:
            raise ValueError(f"rule must be one of {ACTOR_RULES}, got {rule!r}")
        other = lambda a: [b for b in aloha.ARMS if b != a][0]  # noqa: E731
        cands = [actor] if actor is not None else list(aloha.ARMS)
        cost = {a: self.plan_cost(a, T_world_obj) for a in cands}
        views = np.stack([T_world_obj @ self.demo_view(m) for m in (False, True)])
        split = {}  # arm -> (mirror, the observer reaches that demo view, it reaches either)
        for a in cands:
            _, ok, pe, _ = camera_ik_batch(other(a), views)
            mirror = bool(ok[1] and (not ok[0] or pe[1] < pe[0])) if ok.any() else bool(pe[1] < pe[0])
            split[a] = (mirror, bool(ok[int(mirror)]), bool(ok.any()))
        u = float(rng.uniform())
        qualify = [a for a in cands if cost[a] < 100.0 and split[a][2]]
        if rule == "random" and qualify:
            a = qualify[min(int(u * len(qualify)), len(qualify) - 1)]
        else:
            # Feasible plans first; among infeasible ones the least infeasible; then a reachable demo view;
            # then the least travel (ties: ARMS order).
            a = min(cands, key=lambda a: (cost[a] >= 100.0, cost[a] if cost[a] >= 100.0 else 0.0, not split[a][2],
                                          cost[a]))
        return a, split[a][0], split[a][1]

    def place_occluders(self, rng: np.random.Generator, T_world_obj: np.ndarray, actor: str,
                        k: int) -> tuple[np.ndarray, np.ndarray]:
        """k occluders for the object at T_world_obj (4, 4) with ``actor`` acting: their poses (k, 4, 4) and
        the exploration view (k,) each hides (``occluders.place_occluders``).  It reads the object pose, the
        footprint, the key part, the actor's corridor (``keepout``) and the exploration ring, never the demo
        view (the paper's occluded scenario, not one built around the demonstration)."""
        if k == 0:
            return np.zeros((0, 4, 4)), np.zeros(0, np.int64)
        key_c = T_world_obj[:3, :3] @ self.key_centre_obj() + T_world_obj[:3, 3]
        return occ.place_occluders(rng, T_world_obj, self.footprint_radius, key_c, self.keepout(T_world_obj, actor),
                                   exploration_poses()[0], k)

    def keepout(self, T_world_obj: np.ndarray, actor: str) -> list:
        """Segments [(a (2,), b (2,)), ...] on the table that occluders keep clear of: the actor's reach."""
        return [(T_world_obj[:2, 3], aloha.BASE_POS[actor][:2])]

    def plan_cost(self, arm: str, T_world_obj: np.ndarray) -> float:
        """100 x (oracle keyframes without an IK solution) + joint travel (rad) for ``arm`` as actor."""
        key = (arm, T_world_obj.tobytes())
        cache = self.__dict__.setdefault("_plan_costs", {})
        if key not in cache:
            st = TaskState(0, T_world_obj, 0.0, arm, [b for b in aloha.ARMS if b != arm][0], np.zeros((0, 4, 4)),
                           np.zeros(0, np.int64), np.zeros((0, 4, 4)))
            traj = self.oracle(None, st)
            q, ok = keyframes_feasible(traj.T_base_ee)
            if len(cache) > 512:
                cache.clear()
            cache[key] = 100.0 * float((~ok).sum()) + plan_travel(q)
        return cache[key]

    def key_centre_obj(self) -> np.ndarray:
        """Centre of the key part in the object frame (3,), from the geoms at their reset pose."""
        return np.asarray(self.demo_target, float)

    def reset(self, ts: TaskScene, state: TaskState) -> mujoco.MjData:
        """MjData at the reset state: arms home (observer too), objects placed, weld of the actor active."""
        sc = ts.scene
        m = sc.model
        d = mujoco.MjData(m)
        d.qpos[:] = sc.home_qpos()
        d.ctrl[:] = sc.home_ctrl()
        d.eq_active[:] = m.eq_active0
        for i, name in enumerate(ts.occluder_names):
            _set_free(sc, d, name, state.occluder_poses[i])
        for i, name in enumerate(ts.distractor_names):
            _set_free(sc, d, name, state.distractor_poses[i])
        for o in self.objects(ts.config):
            if o.name == self.welded:
                continue
            if o.name == self.object_name:
                _set_free(sc, d, o.name, state.T_world_obj)
            else:
                _set_free(sc, d, o.name, state.T_world_obj @ self.T_obj_part(o.name))
        if self.welded:
            mujoco.mj_kinematics(m, d)
            gl = m.body(f"{state.actor}/gripper_link").id
            T_w_gl = control.body_pose(d, gl)
            _set_free(sc, d, self.welded, T_w_gl @ self.T_gripper_welded())
            d.eq_active[ts.ext.weld_ids[(self.welded, state.actor)]] = 1
            fq = control.gripper_target(self.weld_gripper)
            d.qpos[sc.finger_qpos_adr[state.actor]] = fq
            d.ctrl[sc.arm_ctrl_adr[state.actor][6]] = fq
        self.reset_extra(ts, state, d)
        mujoco.mj_forward(m, d)
        return d

    def T_obj_part(self, name: str) -> np.ndarray:
        """Reset pose of a secondary free object in the object frame (tasks with several free bodies)."""
        return np.eye(4)

    def object_pose(self, ts: TaskScene, data: mujoco.MjData) -> np.ndarray:
        """Current world pose of the object frame (4, 4)."""
        return control.body_pose(data, ts.object_body_id)

    # ---- views ---------------------------------------------------------------------------------
    def demo_view(self, mirror: bool = False) -> np.ndarray:
        """v*_demo: OpenCV camera pose in the object frame (4, 4), on the key part's side (+x_obj),
        ``demo_azimuth_deg`` towards +y_obj, ``demo_elevation_deg`` up, ``demo_distance`` from
        ``demo_target``, image up = world up.  Every task object is mirror-symmetric about its x-z
        plane, so ``mirror=True`` (azimuth towards -y_obj) is the same view seen from the other side:
        one of the two is reachable by the observer arm for most object poses."""
        az = -self.demo_azimuth_deg if mirror else self.demo_azimuth_deg
        return self.demo_view_at(az, self.demo_elevation_deg, self.demo_distance)

    def demo_view_at(self, az_deg: float, el_deg: float, dist: float, target_offset=(0.0, 0.0, 0.0)) -> np.ndarray:
        tgt = np.asarray(self.demo_target, float) + np.asarray(target_offset, float)
        a, e = math.radians(az_deg), math.radians(el_deg)
        eye = tgt + dist * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        return host.look_at_np(eye, tgt)

    def demo_views(self, n: int, seed: int = 0, mirror: bool = False) -> np.ndarray:
        """n varied demonstration views around v*_demo (n, 4, 4) in the object frame: azimuth +-20 deg,
        elevation +-8 deg, distance +-4 cm, look-at point +-1.5 cm.  The first is v*_demo itself."""
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        rng = np.random.default_rng(seed)
        sgn = -1.0 if mirror else 1.0
        out = [self.demo_view(mirror)]
        for _ in range(n - 1):
            out.append(self.demo_view_at(sgn * (self.demo_azimuth_deg + rng.uniform(-20, 20)),
                                         self.demo_elevation_deg + rng.uniform(-8, 8),
                                         self.demo_distance + rng.uniform(-0.04, 0.04), rng.uniform(-0.015, 0.015, 3)))
        return np.stack(out)

    def place_arm(self, ts: TaskScene, data: mujoco.MjData, arm: str, q: np.ndarray) -> None:
        """Put an arm at joints q (6,) (teleport; position targets follow) and update kinematics."""
        data.qpos[ts.scene.arm_qpos_adr[arm]] = q
        data.ctrl[ts.scene.arm_ctrl_adr[arm][:6]] = q
        mujoco.mj_forward(ts.model, data)

    def observer_joints(self, state: TaskState, T_obj_cam: np.ndarray | None = None, seed: int = 0):
        """Observer joints putting its wrist camera at T_world_obj @ T_obj_cam (default: the state's demo
        view).  Returns (q (6,), reachable, (pos_err m, rot_err deg), T_obj_cam)."""
        if T_obj_cam is None:
            T_obj_cam = self.demo_view(state.demo_mirror)
        q, ok, pe, re = camera_ik(state.observer, state.T_world_obj @ T_obj_cam, seed)
        return q, ok, (pe, re), T_obj_cam

    def wrist_visibility(self, ts: TaskScene, data: mujoco.MjData, arm: str, width: int = 128,
                         height: int = 96) -> float:
        """Fraction (0..1) of the key part's pixels visible in ``arm``'s wrist camera (see wrist_key_view)."""
        return self.wrist_key_view(ts, data, arm, width, height)[0]

    def wrist_key_view(self, ts: TaskScene, data: mujoco.MjData, arm: str, width: int = 128,
                       height: int = 96) -> tuple[float, int]:
        """(fraction visible, visible key-part pixels at width x height) in ``arm``'s wrist camera, seen
        through the capture frustum (``aloha.wrist_camera(width, height)``): the fraction says how little is
        hidden (key pixels in the full render / key pixels rendered alone), the pixel count how much of the
        key part the image shows.  ``data``'s kinematics must be current (after mj_forward)."""
        frac, alone = ts.renderer.geom_visibility(data, f"{arm}/wrist", ts.key_geom_ids, C.KEY_GROUP,
                                                  intrinsics=aloha.wrist_camera(width, height))
        return frac, int(round(frac * alone))

    def exploration_visibility(self, ts: TaskScene, data: mujoco.MjData, width: int = 128,
                               height: int = 96) -> np.ndarray:
        """(6,) key-part visibility from the six exploration poses, each taken by its arm's wrist camera
        (the other arm as in ``data``).  ``data`` is restored afterwards."""
        qs, _ = exploration_joints()
        out = np.zeros(6)
        for v, arm in enumerate(EXPLORATION_ARMS):
            q_prev = data.qpos[ts.scene.arm_qpos_adr[arm]].copy()
            c_prev = data.ctrl[ts.scene.arm_ctrl_adr[arm][:6]].copy()
            self.place_arm(ts, data, arm, qs[v])
            out[v] = self.wrist_visibility(ts, data, arm, width, height)
            data.qpos[ts.scene.arm_qpos_adr[arm]] = q_prev
            data.ctrl[ts.scene.arm_ctrl_adr[arm][:6]] = c_prev
        mujoco.mj_forward(ts.model, data)
        return out

    def key_visibility(self, ts: TaskScene, data: mujoco.MjData, T_world_cam: np.ndarray, width: int = 128,
                       height: int = 96) -> float:
        """Fraction (0..1) of the key part's pixels visible from an OpenCV camera pose T_world_cam (4, 4)
        through the wrist camera's frustum (``aloha.wrist_camera(width, height)``): key pixels in the full
        render / key pixels rendered alone.  0 when the key part is outside the image.  Updates ``data``'s
        kinematics (mj_kinematics), nothing else."""
        T = np.asarray(T_world_cam, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_cam must be a finite (4, 4) pose, got shape {T.shape}")
        mujoco.mj_kinematics(ts.model, data)
        frac, _ = ts.renderer.geom_visibility(data, host.to_se3(T), ts.key_geom_ids, C.KEY_GROUP,
                                              intrinsics=aloha.wrist_camera(width, height))
        return frac

    # ---- oracle execution ---------------------------------------------------------------------
    def execute(
        self,
        ts: TaskScene,
        state: TaskState,
        traj: Trajectory,
        data: mujoco.MjData | None = None,
        before_step: Callable[[int, float, mujoco.MjData, np.ndarray], None] | None = None,
        encoder_offset: np.ndarray | None = None,
    ) -> tuple[RolloutResult, mujoco.MjData]:
        """Run a trajectory on the actor through IK with position targets at 50 Hz; the observer holds its
        joints.  before_step(i, t_i, data, action (7,)) is called before control step i is applied
        (t_i = i / 50 s; action = actor joint targets + normalised gripper), for recording.

        encoder_offset: (6,) rad, the actor's encoder error (``noise.Calibration.encoder_offset[arm]``:
        reading = truth + offset).  IK then runs on readings (the start is the reading of the true joints)
        and a commanded reading puts the joint at ``reading - offset``; ``q`` of the result holds the
        commanded readings.  None: no encoder error.  ``sim.tasks.rollout.execute_many`` runs many of these
        in one threaded ``mujoco.rollout`` call with the same result."""
        d = self.reset(ts, state) if data is None else data
        plan = self.plan_execution(ts, state, traj, d, encoder_offset)
        self.step_plan(ts, plan, d, before_step)
        return self.finish_execution(ts, plan, d), d

    def step_plan(self, ts: TaskScene, plan: "ExecutionPlan", data: mujoco.MjData,
                  before_step: Callable[[int, float, mujoco.MjData, np.ndarray], None] | None = None) -> None:
        """Advance ``data`` through ``plan``'s control steps, one 50 Hz step at a time (``execute``'s loop)."""
        for i in range(plan.num_steps):
            data.eq_active[:] = plan.eq_active[i]
            if before_step is not None:
                j = min(i, len(plan.t) - 1)
                before_step(i, i / aloha.CONTROL_HZ, data, np.concatenate([plan.q[j], [plan.gripper[j]]]))
            control.control_step(ts.scene, data, plan.ctrl[i])

    def plan_execution(self, ts: TaskScene, state: TaskState, traj: Trajectory, data: mujoco.MjData,
                       encoder_offset: np.ndarray | None = None) -> "ExecutionPlan":
        """The open-loop controls of ``execute`` from the current ``data`` (not changed): dense IK of the
        trajectory on ``state.actor``, then per 50 Hz control step the full ctrl vector and eq_active."""
        sc = ts.scene
        arm = state.actor
        off = np.zeros(6) if encoder_offset is None else np.asarray(encoder_offset, np.float64).reshape(6)
        q0 = data.qpos[sc.arm_qpos_adr[arm]].copy() + off
        g0 = control.gripper_opening(data.ctrl[sc.arm_ctrl_adr[arm][6]])
        t, q, g, weld, ok = trajectory_joints(arm, traj, q0, float(g0))
        n = len(t) + int(round(self.settle_s * aloha.CONTROL_HZ))
        j = np.minimum(np.arange(n), len(t) - 1)  # the last target is held while the scene settles
        ctrl = np.repeat(data.ctrl[None].astype(np.float64), n, axis=0)
        ctrl[:, sc.arm_ctrl_adr[arm][:6]] = q[j] - off
        ctrl[:, sc.arm_ctrl_adr[arm][6]] = control.gripper_target(g[j])
        eq = np.repeat(data.eq_active[None].copy(), n, axis=0)
        weld_id = ts.ext.weld_ids.get((self.welded, arm)) if self.welded else None
        if weld_id is not None:
            eq[:, weld_id] = np.asarray(weld, bool)[j]
        return ExecutionPlan(arm, ctrl, eq, q, g, ok, t)

    def finish_execution(self, ts: TaskScene, plan: "ExecutionPlan", data: mujoco.MjData) -> RolloutResult:
        """Score ``data`` after ``plan`` ran: success and progress on the physics, and stability."""
        # MuJoCo resets the state after a NaN/Inf acceleration: such a rollout never counts as a success.
        stable = int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number) == 0 and bool(np.isfinite(data.qpos).all())
        return RolloutResult(stable and bool(self.success(ts, data)), float(self.progress(ts, data)), plan.q,
                             plan.gripper, plan.ik_ok, plan.t, stable)

    def run_oracle(self, seed, config: TaskConfig = TaskConfig()) -> RolloutResult:
        """Reset from ``seed``, run the oracle, return the result."""
        ts = self.build(config)
        state = self.randomise(seed, config)
        res, _ = self.execute(ts, state, self.oracle(ts, state))
        return res

    # ---- helpers for subclasses -----------------------------------------------------------------
    @staticmethod
    def to_base(arm: str, T_world: np.ndarray) -> np.ndarray:
        """World pose(s) -> the arm's base frame."""
        return host.inv(C.base_pose_np(arm)) @ T_world

    @staticmethod
    def forward_dir(arm: str, p_world: np.ndarray) -> np.ndarray:
        """Horizontal unit direction from the arm base to a point."""
        d = np.asarray(p_world, float)[:2] - aloha.BASE_POS[arm][:2]
        return np.array([*(d / max(np.linalg.norm(d), 1e-9)), 0.0])


def _set_free(scene: aloha.AlohaScene, d: mujoco.MjData, name: str, T: np.ndarray) -> None:
    adr = scene.object_qpos_adr[name]
    d.qpos[adr:adr + 3] = T[:3, 3]
    d.qpos[adr + 3:adr + 7] = host.mat_to_quat(T[:3, :3])


def _rng(seed) -> tuple[int, np.random.Generator]:
    if isinstance(seed, np.random.Generator):
        s = int(seed.integers(0, 2**31 - 1))
        return s, np.random.default_rng(s)
    if isinstance(seed, (int, np.integer)):
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        return int(seed), np.random.default_rng(int(seed))
    try:  # a jax PRNG key
        s = int(jax.random.randint(seed, (), 0, 2**31 - 1))
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"seed must be an int, a numpy Generator or a jax PRNG key, got {type(seed).__name__}") from e
    return s, np.random.default_rng(s)


@functools.lru_cache(maxsize=32)
def _build_cached(cls: type, config: TaskConfig) -> TaskScene:
    return cls()._build(config)
