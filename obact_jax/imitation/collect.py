r"""Demonstration datasets for behaviour cloning (paper section III-D, issue 22): ``obact collect``.

``collect(CollectConfig(out, task, camera, demos))`` records ``demos`` scripted-oracle demonstrations (the
stand-in for teleoperation) of one task, each seen by the observer's wrist camera held still, into a
dataset directory (the format of ``/work/bc_contract/CONTRACT.md``, read back by ``load_dataset``):

    DIR/dataset.json       ``DatasetInfo``: what was asked (task, camera, image size, stride, seeds, robots,
                           sensor noise, protocol, code, the scene and camera set-up) and what came of it
                           (demos kept, failures, frames, how often the actor hid the key part)
    DIR/episode_0000.npz   ``imitation.dataset.save_episode_npz``: images (T, 1, H, W, 3) uint8, proprio
                           (T, 10), action (T, 10), camera_pose (T, 9) float32; camera name "observer"
    DIR/episode_0000.json  the demo's sidecar: seeds, roles, view, key-part counts; truth only as truth_*
    DIR/failed_0000.json   a demo index whose every try failed (no episode; rare)
    DIR/videos/episode_0000.mp4  with ``video``: the observer's wrist camera (exact, 320 x 240) at every
                           frame of the demo (``sim.video``), named in the sidecar as ``video``

**Cameras.**  ``av``: per demo the observer's camera goes to a demonstration view drawn uniformly around
the task's v*_demo (the state's demo view, mirror side included, in the object frame): azimuth about the
object's vertical +-20 deg, elevation +-8 deg, distance +-4 cm, look-at point +-1.5 cm (``Task.demo_views``'
ranges).  The paper trains BC on several demonstration views covering the test-time views, v*_demo their
centre; the AV pipeline's reached views lie a median 3.6 cm / 12 deg from v*_demo (fair protocol, pick_mug,
``benchmarks/measured/2026-12-17/pipeline_fair_12x2.json``: refined error, quartiles 1.3-9.6 cm, 9-19 deg),
which these ranges cover up to about the upper quartile without leaving the arms' reach.  Objects over the
task's full randomisation range; the scene picks the roles (``TaskState.actor`` / ``observer``, the actor
drawn among the arms that qualify), so both arms act across the dataset.  ``static``: one camera pose for
the whole dataset, exploration pose ``STATIC_VIEW`` = 3 (azimuth 300 deg: front right, looking at the
workspace centre from 30 cm out and 32 cm up), taken by its arm (right), fixed in the world; the left arm
acts in every demo.  Of the six ring poses it sees the key part best over object yaws within 45 deg of the
demonstration pose (the reset visibility over 12 scenes a task: pick_mug 0.95, open_drawer 0.93,
hammer_nail 0.98, insert_coin 0.72; retrieve_pack's pack, inside its box, about 0.1 from every ring pose).
Object yaw within ``STATIC_MAX_YAW_DEG`` = 45 deg of the nominal (demonstration) yaw, as the paper
restricts static BC (``TaskConfig.max_yaw_deg``).  No occluders and no distractors in either: demos are
the occlusion-free training distribution.

**The robot.**  Demo d is recorded on robot d mod K of the population of ``obact eval`` with the same
seed (``evaluate.tt_context.run_calibration(seed, robot=d % K)``; an evaluation import, so that the demos
come from exactly the robots the policy is evaluated on): the observer's camera is put at the view by IK
with the believed calibration (the arm goes where the commanded encoder readings really put it), the actor
runs the oracle with its encoder error (``Task.execute(encoder_offset=...)``, as TT's execution), and the
images carry the wrist camera's sensor noise (``sim.sensor.sensor_preset(sensor_noise, seed + robot)``,
as ``evaluate.tt.robot_context``).

**What a frame stores** (every ``stride``-th 50 Hz control step, observed before that step is applied), all
through the robot's *believed* calibration: ``T_A_C`` = the believed base-to-base ^A T_O times the believed
forward kinematics of the observer's encoder readings times the believed hand-eye (``camera_pose``, the
robot-frame ablation's input); proprio = eq. 6, ``T_C_EA = T_A_C^-1 T_A_EA`` with T_A_EA the believed FK of
the actor's readings, and the gripper opening read from the fingers (normalised, ``control.gripper_opening``);
action = the commanded end-effector target at the next policy step (the FK of the commanded readings of
control step ``step + stride``, the last command past the plan's end) in the same camera frame, and the
commanded gripper (0 closed .. 1 open).  The closed loop maps a predicted action back with
``T_A_EA = T_A_C T_C_EA`` (``imitation.frames.decode_actions``).

**Key part hidden** (the paper's failure mode of static Retrieve Pack): a frame counts when at least
``KEY_HIDDEN_SHARE`` of the key part's pixels (rendered alone, in the image) show the actor instead (its
gripper, camera or links).  Such frames are kept; each sidecar has the per-frame flags and
``key_hidden_fraction``, dataset.json the frame-weighted fraction over the dataset.  Where the object hides
its own key part (Retrieve Pack's box walls from the static camera) the actor is not to blame: the
truth-only ``truth_key_occluded_fraction`` counts the frames showing less than that share, whatever hides it.

**Seeds.**  Try a of demo d of (seed, task, camera) resets the scene from ``demo_seed`` (SHA-256 in the
"obact-collect-v1" namespace), disjoint from ``obact eval``'s episode seeds (tests check a 5 x 2 x 100 grid).
Only successful oracle demos are kept: an unreachable view or a failed oracle moves to the next try, up to
``max_tries``; every failure is listed in dataset.json.

**Files and resume.**  Every file is written atomically; a demo is done once its sidecar exists (the .npz
is written first).  Rerunning with the same arguments skips the finished demos (nothing is rewritten when
none is left); ``--demos`` may grow; any other difference from the stored dataset.json is a
``DatasetMismatch`` naming the fields.  The demos may be recorded elsewhere (``--executor ray``:
``DemoWorker``s on Ray workers, ``obact_jax.executor``); this process alone writes the files.

Host-side numpy (4, 4) float64 poses, as ``sim.tasks``; the kinematics in batched float32 JAX calls.  The one
module of ``imitation`` that needs the simulator (MuJoCo): ``obact_jax.imitation`` does not import it, and
it imports ``evaluate`` (the robot population, the protocol name, the code version) only inside functions.
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import hashlib
import json
import math
import os
import time
from typing import Any

import jax.numpy as jnp
import mujoco
import numpy as np

from obact_jax import robot
from obact_jax._io import atomic_write_bytes
from obact_jax.executor import SerialExecutor
from obact_jax.geometry import host
from obact_jax.geometry.camera import gl_pose_to_cv_np
from obact_jax.imitation.dataset import Episode, load_episode_npz, save_episode_npz
from obact_jax.imitation.frames import encode_poses, pose_to_vector, vector_to_pose
from obact_jax.imitation.transfer import camera_in_actor_base
from obact_jax.sim import aloha, control, noise
from obact_jax.sim.kinematics import fk_ee_base
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.sensor import SENSOR_PRESETS, sensor_preset
from obact_jax.sim.tasks import TASKS, Task, TaskConfig, TaskScene, TaskState, get_task
from obact_jax.sim.tasks import _common as C
from obact_jax.sim.tasks.base import EXPLORATION_ARMS, exploration_poses

FORMAT = "obact-bc-v1"
CAMERAS = ("av", "static")
SEED_NAMESPACE = "obact-collect-v1"
SEED_BITS = 31
CAMERA_NAME = "observer"  # the one camera of every episode: the observer's wrist camera
MAX_TRIES = 10  # tries per demo index (seeds) before it is given up
# AV demonstration views: uniform half-ranges around v*_demo (the module docstring says why these)
VIEW_AZIMUTH_DEG = 20.0
VIEW_ELEVATION_DEG = 8.0
VIEW_DISTANCE_M = 0.04
VIEW_TARGET_M = 0.015
# Static camera: exploration pose 3 (azimuth 300 deg, the right arm's), the other arm acts
STATIC_VIEW = 3
STATIC_MAX_YAW_DEG = 45.0
KEY_HIDDEN_SHARE = 0.5  # a frame's key part counts as hidden when the actor covers this share of it
# dataset.json fields that must match for a rerun to continue a dataset (``demos`` may grow)
IDENTITY_FIELDS = ("format", "task", "camera", "seed", "robots", "sensor_noise", "width", "height", "stride",
                   "perfect_calibration", "max_tries", "protocol", "setup")


class DatasetMismatch(ValueError):
    """A rerun asks for a dataset other than the one in its output directory."""


class DemoFailed(ValueError):
    """One try of a demonstration failed: the view was unreachable or the oracle did not succeed."""


# ------------------------------------------------------------------------------------------ seeds
def demo_seed(seed: int, task: str, camera: str, demo: int, attempt: int = 0) -> int:
    """The scene seed of try ``attempt`` of demo ``demo``, in [0, 2**31).

    The first 8 bytes (little-endian) of SHA-256("obact-collect-v1|{seed}|{task}|{camera}|{demo}") for
    attempt 0 (with "|{attempt}" appended for the retries), masked to 31 bits: the construction of
    ``evaluate.grid.episode_seed`` in another namespace, so no demo scene is an evaluation scene (barring
    a 2^-31 collision, which the tests rule out for the paper's grid), and AV and static datasets of a
    task have their own scenes."""
    for name, v in (("seed", seed), ("demo", demo), ("attempt", attempt)):
        if isinstance(v, bool) or int(v) != v or v < 0:
            raise ValueError(f"{name} must be a non-negative int, got {v!r}")
    msg = f"{SEED_NAMESPACE}|{int(seed)}|{task}|{camera}|{int(demo)}"
    if attempt:
        msg += f"|{int(attempt)}"
    return int.from_bytes(hashlib.sha256(msg.encode()).digest()[:8], "little") & ((1 << SEED_BITS) - 1)


# ------------------------------------------------------------------------------------------ set-up
def static_camera() -> tuple[np.ndarray, str]:
    """The static datasets' camera: T_world_cam (4, 4) OpenCV (exploration pose ``STATIC_VIEW``) and the
    arm that holds it."""
    return exploration_poses()[0][STATIC_VIEW].copy(), EXPLORATION_ARMS[STATIC_VIEW]


def _other(arm: str) -> str:
    return [a for a in aloha.ARMS if a != arm][0]


def task_config(camera: str) -> TaskConfig:
    """The scenes of a dataset: ``TaskConfig()`` for 'av' (full yaw range, roles from the scene); for
    'static' yaw within ``STATIC_MAX_YAW_DEG`` of the nominal and the static camera's other arm acting."""
    if camera == "av":
        return TaskConfig()
    if camera == "static":
        return TaskConfig(max_yaw_deg=STATIC_MAX_YAW_DEG, actor=_other(static_camera()[1]))
    raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")


def setup_record(camera: str) -> dict:
    """How a dataset's scenes and camera are drawn (JSON; stored in dataset.json and compared on resume)."""
    cfg = task_config(camera)
    scene = dict(max_yaw_deg=cfg.max_yaw_deg, x_range=list(cfg.x_range), y_range=list(cfg.y_range),
                 actor=cfg.actor, actor_rule=cfg.actor_rule, occluders=cfg.occluders, distractors=cfg.distractors)
    if camera == "av":
        view = dict(centre="v*_demo (Task.demo_view of the state's mirror side), object frame",
                    distribution="uniform", azimuth_deg=VIEW_AZIMUTH_DEG, elevation_deg=VIEW_ELEVATION_DEG,
                    distance_m=VIEW_DISTANCE_M, target_m=VIEW_TARGET_M)
    else:
        T, arm = static_camera()
        view = dict(exploration_view=STATIC_VIEW, arm=arm, T_world_cam=_mat(T))
    return dict(scene=scene, view=view)


def av_view(task: Task, state: TaskState, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """A demonstration view around the state's v*_demo: T_obj_cam (4, 4) in the object frame and the drawn
    offsets {azimuth_deg, elevation_deg, distance_m, target_m (3,)} (uniform in the module's ranges; the
    azimuth offset turns away from the object's x axis on the mirror side as on the other)."""
    d_az = float(rng.uniform(-VIEW_AZIMUTH_DEG, VIEW_AZIMUTH_DEG))
    d_el = float(rng.uniform(-VIEW_ELEVATION_DEG, VIEW_ELEVATION_DEG))
    d_r = float(rng.uniform(-VIEW_DISTANCE_M, VIEW_DISTANCE_M))
    d_t = rng.uniform(-VIEW_TARGET_M, VIEW_TARGET_M, 3)
    sgn = -1.0 if state.demo_mirror else 1.0
    T = task.demo_view_at(sgn * (task.demo_azimuth_deg + d_az), task.demo_elevation_deg + d_el,
                          task.demo_distance + d_r, d_t)
    return T, dict(azimuth_deg=d_az, elevation_deg=d_el, distance_m=d_r, target_m=[float(x) for x in d_t])


def _mat(T: np.ndarray) -> list:
    return [[float(x) for x in row] for row in np.asarray(T, np.float64)]


# ------------------------------------------------------------------------------------------ records
@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """One ``obact collect`` run: ``demos`` demonstrations of ``task`` with the ``camera`` ('av' | 'static')
    into ``out``.  seed: the run seed (demo scenes, the robot population); robots: K (demo d on robot
    d mod K); sensor_noise: 'd405' | 'off'; width x height: the policy image (default 128 x 96, 4:3);
    stride: control steps per policy step (5: 10 Hz); perfect_calibration: no calibration error (belief =
    truth); max_tries: seeds tried per demo; progress: a tqdm bar; executor: where the demos are recorded
    (``obact_jax.executor``: ``SerialExecutor()``, this process, or a ``RayExecutor``; not part of the
    dataset's identity: the same files either way)."""

    out: str
    task: str
    camera: str
    demos: int
    seed: int = 0
    robots: int = 5
    sensor_noise: str = "d405"
    width: int = 128
    height: int = 96
    stride: int = 5
    perfect_calibration: bool = False
    max_tries: int = MAX_TRIES
    progress: bool = True
    executor: Any = SerialExecutor()
    video: bool = False  # an MP4 of each demo recorded in this run, from the observer's camera (DIR/videos/; not data)

    def __post_init__(self):
        if not isinstance(self.out, (str, os.PathLike)) or not os.fspath(self.out):
            raise ValueError(f"out must be a non-empty path, got {self.out!r}")
        object.__setattr__(self, "out", os.fspath(self.out))
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {sorted(TASKS)}, got {self.task!r}")
        if self.camera not in CAMERAS:
            raise ValueError(f"camera must be one of {CAMERAS}, got {self.camera!r}")
        if self.sensor_noise not in SENSOR_PRESETS:
            raise ValueError(f"sensor_noise must be one of {SENSOR_PRESETS}, got {self.sensor_noise!r}")
        for name, lo in (("demos", 1), ("seed", 0), ("robots", 1), ("width", 8), ("height", 8), ("stride", 1),
                         ("max_tries", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("perfect_calibration", "progress", "video"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
            object.__setattr__(self, name, bool(getattr(self, name)))
        if self.width > 1280 or self.height > 960:
            raise ValueError(f"width x height must be at most 1280 x 960, got {self.width} x {self.height}")
        if not callable(getattr(self.executor, "run", None)):
            raise ValueError(f"executor must be an obact_jax.executor executor (SerialExecutor, RayExecutor), "
                             f"got {self.executor!r}")


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
    """dataset.json: the request, the set-up and the results of a dataset.

    Request: format ("obact-bc-v1"), task, camera, demos (requested), seed, robots (K), sensor_noise,
    width, height, stride, perfect_calibration, max_tries, protocol (``evaluate.config.PROTOCOL``), code
    (``evaluate.grid.code_version()`` of the run that started the dataset; each sidecar names its own),
    setup (``setup_record``: scene ranges and the camera).  Results: episodes (demo indices kept, each an
    episode_XXXX.npz + .json), exhausted (demo indices whose every try failed), failures (one
    {demo, attempt, seed, reason} per failed try), frames (all kept frames), key_hidden_frames and
    key_hidden_fraction (of the frames), key_hidden_demos (demos with a hidden frame),
    truth_key_occluded_fraction (frames showing less than ``KEY_HIDDEN_SHARE`` of the key part, whatever hides
    it: the object itself, e.g. Retrieve Pack's box walls, or the actor), actors ({arm: demos}).
    ``policy_hz`` = 50 / stride."""

    task: str
    camera: str
    demos: int
    seed: int
    robots: int
    sensor_noise: str
    width: int
    height: int
    stride: int
    perfect_calibration: bool
    max_tries: int
    protocol: str
    code: str
    setup: dict
    episodes: tuple = ()
    exhausted: tuple = ()
    failures: tuple = ()
    frames: int = 0
    key_hidden_frames: int = 0
    key_hidden_fraction: float = 0.0
    key_hidden_demos: int = 0
    truth_key_occluded_fraction: float = 0.0
    actors: dict = dataclasses.field(default_factory=dict)
    format: str = FORMAT

    @property
    def policy_hz(self) -> float:
        return aloha.CONTROL_HZ / self.stride

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["policy_hz"] = self.policy_hz
        d["episodes"], d["exhausted"] = list(self.episodes), list(self.exhausted)
        d["failures"] = [dict(f) for f in self.failures]
        return json.loads(json.dumps(d))  # plain JSON types throughout

    @staticmethod
    def from_json(d: dict) -> "DatasetInfo":
        if not isinstance(d, dict):
            raise ValueError(f"dataset info must be a JSON object, got {type(d).__name__}")
        if d.get("format") != FORMAT:
            raise ValueError(f"dataset format must be {FORMAT!r}, got {d.get('format')!r}")
        names = {f.name for f in dataclasses.fields(DatasetInfo)}
        missing = sorted(n for n in names if n not in d and n not in _INFO_DEFAULTS)
        if missing:
            raise ValueError(f"dataset info lacks {missing}")
        kw = {k: v for k, v in d.items() if k in names}
        kw["episodes"] = tuple(int(x) for x in kw.get("episodes", ()))
        kw["exhausted"] = tuple(int(x) for x in kw.get("exhausted", ()))
        kw["failures"] = tuple(dict(f) for f in kw.get("failures", ()))
        return DatasetInfo(**kw)

    @staticmethod
    def of(config: CollectConfig, code: str = "") -> "DatasetInfo":
        """The info of a new dataset for ``config`` (no results yet)."""
        from obact_jax.evaluate.config import PROTOCOL
        return DatasetInfo(task=config.task, camera=config.camera, demos=config.demos, seed=config.seed,
                           robots=config.robots, sensor_noise=config.sensor_noise, width=config.width,
                           height=config.height, stride=config.stride,
                           perfect_calibration=config.perfect_calibration, max_tries=config.max_tries,
                           protocol=PROTOCOL, code=code, setup=setup_record(config.camera))


_INFO_DEFAULTS = {f.name for f in dataclasses.fields(DatasetInfo)
                  if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING}


@dataclasses.dataclass(frozen=True, eq=False)
class DemoRecord:
    """One recorded demonstration (T frames), what goes to disk and the truth the tests check it against.

    episode: the ``imitation.dataset.Episode`` (images (T, 1, H, W, 3) uint8, proprio (T, 10), action
    (T, 10), camera_pose (T, 9), believed, camera frame); actor, observer: arm names; camera_err: (pos m,
    rot deg) of the believed camera IK; steps: (T,) control step of each frame; q_actor, q_observer:
    (T, 6) true joints; q_command: (T, 6) commanded actor readings of each frame's action step;
    gripper_command: (T,); key_hidden: (T,) bool; key_visibility: (T,) float (truth: key-part masks);
    actor_gripper_pixels: (T,) int (the actor's gripper in the segmentation); progress: the task's at the
    end; truth_T_world_cam: (T, 4, 4) the camera's true pose; truth_T_world_ee: (T, 4, 4) the actor's true
    end-effector (ee site); truth_T_world_obj: (4, 4) the object at the reset; wall_s: recording time;
    truth_qpos: (T, nq) the physics' positions at each frame (what a video films)."""

    episode: Episode
    actor: str
    observer: str
    camera_err: tuple
    steps: np.ndarray
    q_actor: np.ndarray
    q_observer: np.ndarray
    q_command: np.ndarray
    gripper_command: np.ndarray
    key_hidden: np.ndarray
    key_visibility: np.ndarray
    actor_gripper_pixels: np.ndarray
    progress: float
    truth_T_world_cam: np.ndarray
    truth_T_world_ee: np.ndarray
    truth_T_world_obj: np.ndarray
    wall_s: float
    truth_qpos: np.ndarray | None = None

    @property
    def key_hidden_fraction(self) -> float:
        return float(np.mean(self.key_hidden)) if len(self.key_hidden) else 0.0


# ------------------------------------------------------------------------------------------ one demo
def record_demo(task: Task, ts: TaskScene, state: TaskState, calib: noise.Calibration, T_world_cam: np.ndarray, *,
                renderer: SceneRenderer | None = None, width: int = 128, height: int = 96, stride: int = 5,
                ik_seed: int = 0) -> DemoRecord:
    """Record one demonstration of ``task`` in scene ``ts`` from reset ``state`` on the robot of ``calib``.

    The observer's (``state.observer``) wrist camera goes to T_world_cam (4, 4) OpenCV by IK with the
    believed calibration (``ik_seed`` its IK seed; placed directly: a recording set-up, no motion planning),
    the actor runs the oracle with its encoder error, and every ``stride``-th control step is observed at
    width x height through ``renderer`` (default the scene's exact one; pass a ``SceneRenderer`` with the
    sensor noise).  Raises ``DemoFailed`` when the view is out of the observer's believed reach or the
    oracle does not succeed (the task's predicate on the physics).
    """
    t_start = time.perf_counter()
    observer, actor = state.observer, state.actor
    renderer = ts.renderer if renderer is None else renderer
    if renderer.scene is not ts.scene:
        raise ValueError("renderer must render the scene ts")
    q_cmd, ok, pe, re = robot.camera_ik(calib, observer, np.asarray(T_world_cam, np.float64)[None], seed=ik_seed)
    cam_err = (float(pe[0]), float(re[0]))
    if not bool(ok[0]):
        raise DemoFailed(f"view unreachable by the {observer} arm (believed IK off by {cam_err[0] * 1e3:.1f} mm, "
                         f"{cam_err[1]:.1f} deg)")
    sc, m = ts.scene, ts.model
    d = task.reset(ts, state)
    task.place_arm(ts, d, observer, robot.true_joints(calib, observer, q_cmd[0]))
    offset = np.asarray(calib.encoder_offset[actor], np.float64)
    plan = task.plan_execution(ts, state, task.oracle(ts, state), d, offset)
    camera = aloha.wrist_camera(width, height)
    cam_name = f"{observer}/wrist"
    cam_id = sc.camera_id[cam_name]
    key_ids = ts.key_geom_ids
    actor_labels = np.array([sc.label_id(f"{actor}/{p}") for p in ("arm", "gripper", "camera")])
    grip_label = sc.label_id(f"{actor}/gripper")
    rec: dict[str, list] = {k: [] for k in ("steps", "rgb", "q_actor", "q_observer", "finger", "hidden", "vis",
                                            "grip_px", "T_cam", "T_ee", "qpos")}

    def observe(i: int, t: float, data: mujoco.MjData, action: np.ndarray) -> None:
        if i % stride:
            return
        # mj_step leaves the derived poses one substep behind qpos: bring them to the state being observed
        # (no effect on the physics, which recomputes them from qpos at the next step)
        mujoco.mj_kinematics(m, data)
        mujoco.mj_camlight(m, data)
        full = renderer.render(data, cam_name, intrinsics=camera, depth=False)
        alone = renderer.render(data, cam_name, intrinsics=camera, rgb=False, depth=False, only_group=C.KEY_GROUP)
        key = np.isin(alone.geom, key_ids)
        n_key = int(key.sum())
        shown = np.isin(full.geom, key_ids) & key
        by_actor = key & np.isin(full.seg, actor_labels)
        rec["steps"].append(i)
        rec["qpos"].append(data.qpos.copy())
        rec["rgb"].append(full.rgb)
        rec["q_actor"].append(data.qpos[sc.arm_qpos_adr[actor]].copy())
        rec["q_observer"].append(data.qpos[sc.arm_qpos_adr[observer]].copy())
        rec["finger"].append(float(data.qpos[sc.finger_qpos_adr[actor][0]]))
        rec["hidden"].append(n_key > 0 and int(by_actor.sum()) >= KEY_HIDDEN_SHARE * n_key)
        rec["vis"].append(int(shown.sum()) / n_key if n_key else 0.0)
        rec["grip_px"].append(int((full.seg == grip_label).sum()))
        rec["T_cam"].append(gl_pose_to_cv_np(host.pose(data.cam_xmat[cam_id].reshape(3, 3), data.cam_xpos[cam_id])))
        rec["T_ee"].append(control.ee_pose_world(sc, data, actor))

    T_world_obj0 = task.object_pose(ts, d)
    task.step_plan(ts, plan, d, observe)
    res = task.finish_execution(ts, plan, d)
    if not res.success:
        why = "unstable physics" if not res.stable else f"progress {res.progress:.2f}"
        raise DemoFailed(f"the oracle failed ({why}; dense IK ok {float(np.mean(res.ik_ok)):.2f})")

    steps = np.asarray(rec["steps"], np.int64)
    n = plan.num_steps
    j = np.minimum(np.minimum(steps + stride, n - 1), len(plan.t) - 1)  # the command at the next policy step
    q_command, g_command = plan.q[j], plan.gripper[j]
    q_actor, q_observer = np.stack(rec["q_actor"]), np.stack(rec["q_observer"])
    # what the robot believes: FK of its encoder readings, its hand-eye and base-to-base calibration
    T_A_EA = robot.believed_ee_base(calib, actor, q_actor)
    T_A_EA_cmd = fk_ee_base(jnp.asarray(q_command, jnp.float32))  # the commands are readings already
    T_O_EO = robot.believed_ee_base(calib, observer, q_observer)
    T_A_C = camera_in_actor_base(T_O_EO, calib.believed[observer].T_ee_cam,
                                 robot.believed_base_to_base(calib, observer, actor))
    grip = control.gripper_opening(np.asarray(rec["finger"]))
    proprio, _ = encode_poses("camera", T_A_EA, jnp.asarray(grip, jnp.float32), T_A_C)
    action, _ = encode_poses("camera", T_A_EA_cmd, jnp.asarray(g_command, jnp.float32), T_A_C)
    episode = Episode(np.stack(rec["rgb"])[:, None], np.asarray(proprio), np.asarray(action),
                      np.asarray(pose_to_vector(T_A_C)), (CAMERA_NAME,))
    return DemoRecord(
        episode=episode, actor=actor, observer=observer, camera_err=cam_err, steps=steps, q_actor=q_actor,
        q_observer=q_observer, q_command=np.asarray(q_command, np.float64),
        gripper_command=np.asarray(g_command, np.float64), key_hidden=np.asarray(rec["hidden"], bool),
        key_visibility=np.asarray(rec["vis"], np.float64), actor_gripper_pixels=np.asarray(rec["grip_px"], np.int64),
        progress=float(res.progress), truth_T_world_cam=np.stack(rec["T_cam"]), truth_T_world_ee=np.stack(rec["T_ee"]),
        truth_T_world_obj=T_world_obj0, wall_s=time.perf_counter() - t_start, truth_qpos=np.stack(rec["qpos"]))


def _view_of(task: Task, state: TaskState, camera: str, seed: int) -> tuple[np.ndarray, dict]:
    """Where try ``seed`` sends the observer's camera: (T_world_cam (4, 4), the sidecar's view fields: view
    (4, 4) as requested, view_frame "object" (AV: T_obj_cam) or "world" (static: T_world_cam),
    view_offsets (AV: ``av_view``'s draw), mirror (AV: which side's v*_demo))."""
    if camera == "av":
        T_obj_cam, offsets = av_view(task, state, np.random.default_rng([seed, 1]))
        return state.T_world_obj @ T_obj_cam, dict(view=_mat(T_obj_cam), view_frame="object", view_offsets=offsets,
                                                   mirror=bool(state.demo_mirror))
    T, arm = static_camera()
    if state.observer != arm:  # task_config forces the other arm to act: a scene that did not is a bug
        raise RuntimeError(f"a static scene has the {state.observer} arm observing; the camera is the {arm} arm's")
    return T, dict(view=_mat(T), view_frame="world", view_offsets=None, mirror=None)


def _sidecar(rec: DemoRecord, *, demo: int, seed: int, robot_index: int, tries: int, failed: list, view: dict,
             calib: noise.Calibration, code: str) -> dict:
    """The JSON sidecar of a kept demo (``view``: ``_view_of``'s fields); truth only under truth_* keys."""
    ep = rec.episode
    V = np.asarray(view["view"], np.float64)
    # truth: the camera-frame proprio's error against the true relative pose, and the camera's pose errors
    T_C_EA_true = host.inv(rec.truth_T_world_cam) @ rec.truth_T_world_ee
    T_C_EA = host.to_matrix(vector_to_pose(jnp.asarray(ep.proprio)))
    reported = robot.reported_camera_pose(calib, rec.observer, rec.q_observer[0])
    T_view_true = (host.inv(rec.truth_T_world_obj) @ rec.truth_T_world_cam[0] if view["view_frame"] == "object"
                   else rec.truth_T_world_cam[0])
    T0 = rec.truth_T_world_obj
    return dict(
        demo=demo, seed=seed, robot_seed=robot_index, actor=rec.actor, observer=rec.observer, success=True,
        n_frames=len(ep), key_hidden_fraction=rec.key_hidden_fraction, key_hidden=[bool(x) for x in rec.key_hidden],
        actor_gripper_pixels=[int(x) for x in rec.actor_gripper_pixels], **view, camera_err=list(rec.camera_err),
        tries=tries, failed_tries=failed,
        steps=[int(s) for s in rec.steps], code=code, wall_s=rec.wall_s,
        truth_proprio_err=list(host.pose_error(T_C_EA, T_C_EA_true)),
        truth_camera_err=list(host.pose_error(reported, rec.truth_T_world_cam[0])),
        truth_view_err=list(host.pose_error(T_view_true, V)),
        truth_key_visibility=[float(v) for v in rec.key_visibility],
        truth_key_occluded_fraction=float(np.mean(rec.key_visibility < KEY_HIDDEN_SHARE)),
        truth_T_world_obj=_mat(T0), truth_yaw_deg=math.degrees(math.atan2(T0[1, 0], T0[0, 0])),
        truth_progress=rec.progress,
        truth_observer_drift_rad=float(np.abs(rec.q_observer - rec.q_observer[0]).max()))


# ------------------------------------------------------------------------------------------ the dataset
def _episode_path(out: str, demo: int, ext: str) -> str:
    return os.path.join(out, f"episode_{demo:04d}.{ext}")


def video_path(demo: int) -> str:
    """A demo's video relative to the dataset folder: videos/episode_XXXX.mp4."""
    return os.path.join("videos", f"episode_{demo:04d}.mp4")


def _failed_path(out: str, demo: int) -> str:
    return os.path.join(out, f"failed_{demo:04d}.json")


def _write_json(path: str, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1) + "\n").encode())


def _read_json(path: str, what: str):
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} {path!r} is not valid JSON ({e})") from e


def _sidecars(out: str) -> tuple[dict[int, dict], dict[int, dict]]:
    """({demo: sidecar} of the kept demos, {demo: record} of the given-up ones) found in ``out``."""
    kept, gone = {}, {}
    for p in glob.glob(os.path.join(out, "episode_[0-9][0-9][0-9][0-9].json")):
        s = _read_json(p, "demo sidecar")
        kept[int(s["demo"])] = s
    for p in glob.glob(os.path.join(out, "failed_[0-9][0-9][0-9][0-9].json")):
        s = _read_json(p, "failed demo record")
        gone[int(s["demo"])] = s
    return kept, gone


def _with_results(info: DatasetInfo, out: str) -> DatasetInfo:
    """``info`` with its results recomputed from the sidecars in ``out``."""
    kept, gone = _sidecars(out)
    failures = [dict(demo=d, **f) for d in sorted(set(kept) | set(gone))
                for f in (kept.get(d) or gone[d])["failed_tries"]]
    frames = sum(int(s["n_frames"]) for s in kept.values())
    hidden = sum(int(sum(s["key_hidden"])) for s in kept.values())
    occluded = sum(int(sum(v < KEY_HIDDEN_SHARE for v in s["truth_key_visibility"])) for s in kept.values())
    actors = {a: sum(s["actor"] == a for s in kept.values()) for a in aloha.ARMS}
    return dataclasses.replace(
        info, episodes=tuple(sorted(kept)), exhausted=tuple(sorted(gone)), failures=tuple(failures), frames=frames,
        key_hidden_frames=hidden, key_hidden_fraction=hidden / frames if frames else 0.0,
        key_hidden_demos=sum(any(s["key_hidden"]) for s in kept.values()),
        truth_key_occluded_fraction=occluded / frames if frames else 0.0, actors=actors)


def _check_same(stored: DatasetInfo, new: DatasetInfo, out: str) -> None:
    a, b = stored.to_json(), new.to_json()
    diff = [k for k in IDENTITY_FIELDS if a.get(k) != b.get(k)]
    if diff:
        parts = "; ".join(f"{k}: stored {a.get(k)!r}, asked {b.get(k)!r}" for k in diff)
        raise DatasetMismatch(f"{out} holds another dataset ({parts}); rerun with its arguments to continue it, or "
                              f"use another --out")
    if new.demos < stored.demos:
        raise DatasetMismatch(f"{out} holds a dataset of demos={stored.demos}; asked demos={new.demos} (demos may "
                              f"only grow: use --demos {stored.demos} or more, or another --out)")


def _open(config: CollectConfig) -> DatasetInfo:
    """The dataset info to continue: a new one for an empty or missing ``out``, else the stored one after
    checking it is the same dataset (``DatasetMismatch`` otherwise)."""
    from obact_jax.evaluate.grid import code_version
    out = config.out
    info_path = os.path.join(out, "dataset.json")
    if os.path.isdir(out) and os.listdir(out):
        if not os.path.exists(info_path):
            raise DatasetMismatch(f"{out} is not empty and holds no dataset.json: not a dataset directory; use an "
                                  f"empty or new --out")
        stored = DatasetInfo.from_json(_read_json(info_path, "dataset info"))
        _check_same(stored, DatasetInfo.of(config, stored.code), out)
        return dataclasses.replace(stored, demos=config.demos)
    os.makedirs(out, exist_ok=True)
    info = DatasetInfo.of(config, code_version())
    _write_json(info_path, info.to_json())
    return info


@dataclasses.dataclass(frozen=True, eq=False)
class DemoOutcome:
    """What one demo index came to, as a worker returns it for ``collect`` to write: ``demo``; ``episode``
    (the ``Episode`` to store, None when every try failed); ``record`` (the sidecar JSON of a kept demo, else
    the failed_XXXX.json record)."""

    demo: int
    episode: Episode | None
    record: dict


class DemoWorker:
    """Records demo indices of ``config``: ``worker(demos: list[int]) -> list[DemoOutcome]``, built once in
    each process that records (the task's scene, one renderer per robot, kept; ``close()`` releases them).
    It writes no dataset file: ``collect``, the one writer, stores what it returns (with ``config.video``, each
    demo's MP4, a file of its own, is written here, under ``config.out``: give an absolute path)."""

    def __init__(self, config: CollectConfig):
        from obact_jax.evaluate.grid import code_version
        self.config = config
        self.task = get_task(config.task)
        self.cfg = task_config(config.camera)
        self.ts = self.task.build(self.cfg)
        self.code = code_version()
        self.renderers: dict[int, SceneRenderer] = {}

    def demo(self, d: int) -> DemoOutcome:
        """Demo ``d``: up to ``max_tries`` seeds until the oracle succeeds (a ``DemoFailed`` try moves on)."""
        from obact_jax.evaluate.tt_context import run_calibration

        config, task, ts = self.config, self.task, self.ts
        r = d % config.robots
        calib = run_calibration(config.seed, config.perfect_calibration, robot=r)
        if r not in self.renderers:
            self.renderers[r] = SceneRenderer(ts.scene, sensor_preset(config.sensor_noise, seed=config.seed + r))
        failed = []
        for a in range(config.max_tries):
            s = demo_seed(config.seed, config.task, config.camera, d, a)
            state = task.randomise(s, self.cfg)
            T_world_cam, view = _view_of(task, state, config.camera, s)
            try:
                rec = record_demo(task, ts, state, calib, T_world_cam, renderer=self.renderers[r], width=config.width,
                                  height=config.height, stride=config.stride, ik_seed=s)
            except DemoFailed as e:
                failed.append(dict(attempt=a, seed=s, reason=str(e)))
                continue
            side = _sidecar(rec, demo=d, seed=s, robot_index=r, tries=a, failed=failed, view=view, calib=calib,
                            code=self.code)
            if config.video:  # filmed here, where the scene is: the video is this demo's own file
                from obact_jax.sim.video import film_to_mp4
                side["video"] = video_path(d)
                side["video_s"] = film_to_mp4(os.path.join(config.out, side["video"]), ts.renderer, rec.truth_qpos,
                                              rec.observer, fps=aloha.CONTROL_HZ / config.stride)
            return DemoOutcome(d, rec.episode, side)
        return DemoOutcome(d, None, dict(demo=d, robot_seed=r, failed_tries=failed, code=self.code))

    def __call__(self, demos: list[int]) -> list[DemoOutcome]:
        return [self.demo(int(d)) for d in demos]

    def close(self) -> None:
        for rd in self.renderers.values():
            rd.close()
        self.renderers = {}


def collect(config: CollectConfig) -> DatasetInfo:
    """Record ``config.demos`` demonstrations into ``config.out`` (resuming what is there) and return the
    dataset's info as written to dataset.json.  The demos are recorded by ``DemoWorker``s on
    ``config.executor`` (one demo a batch); this process writes every file, each demo's as it returns.
    Raises ``DatasetMismatch`` when ``out`` holds another dataset (the message names the differing fields)."""
    from tqdm import tqdm

    if not isinstance(config, CollectConfig):
        raise ValueError(f"config must be a CollectConfig, got {type(config).__name__}")
    info = _open(config)
    out = config.out
    info_path = os.path.join(out, "dataset.json")
    todo = [d for d in range(config.demos)
            if not os.path.exists(_episode_path(out, d, "json")) and not os.path.exists(_failed_path(out, d))]
    bar = tqdm(total=config.demos, initial=config.demos - len(todo), disable=not config.progress,
               desc=f"collect {config.task} {config.camera}", unit="demo")

    def on_result(_, outcomes: list[DemoOutcome]) -> None:
        nonlocal info
        for o in outcomes:
            if os.path.exists(_episode_path(out, o.demo, "json")) or os.path.exists(_failed_path(out, o.demo)):
                continue  # stored already: a demo is never written twice
            if o.episode is not None:
                save_episode_npz(_episode_path(out, o.demo, "npz"), o.episode)  # the .npz first: done = sidecar
                _write_json(_episode_path(out, o.demo, "json"), o.record)
            else:
                _write_json(_failed_path(out, o.demo), o.record)
            info = _with_results(info, out)
            _write_json(info_path, info.to_json())
            bar.update(1)

    try:
        worker = functools.partial(DemoWorker, dataclasses.replace(config, out=os.path.abspath(out)))
        config.executor.run(worker, [[d] for d in todo], on_result)
    finally:
        bar.close()
    final = _with_results(info, out)
    if final.to_json() != _read_json(info_path, "dataset info"):  # e.g. grown demos, or an interrupted update
        _write_json(info_path, final.to_json())
    return final


def summary(info: DatasetInfo, out: str) -> str:
    """One line on a dataset for the command line."""
    fails = len(info.failures)
    return (f"{out}: {len(info.episodes)}/{info.demos} {info.task} {info.camera} demos, {info.frames} frames at "
            f"{info.width}x{info.height} {info.policy_hz:g} Hz; actors {info.actors}; key part hidden by the actor in "
            f"{100 * info.key_hidden_fraction:.1f} % of the frames ({info.key_hidden_demos} demos); {fails} failed "
            f"tries" + (f", demos given up: {list(info.exhausted)}" if info.exhausted else ""))


def load_dataset(path: str | os.PathLike) -> tuple[DatasetInfo, list[Episode]]:
    """(the dataset.json record, the kept episodes in demo order) of a dataset directory.  Raises
    FileNotFoundError when there is no dataset.json, ValueError on a malformed one or an episode that does
    not match it (camera count, image size, dims)."""
    path = os.fspath(path)
    info_path = os.path.join(path, "dataset.json")
    if not os.path.exists(info_path):
        raise FileNotFoundError(f"{path!r} has no dataset.json: not an obact collect dataset")
    info = DatasetInfo.from_json(_read_json(info_path, "dataset info"))
    episodes = []
    for d in info.episodes:
        ep = load_episode_npz(_episode_path(path, d, "npz"))
        want = (1, info.height, info.width, 3)
        if ep.images.shape[1:] != want or ep.proprio.shape[1] != 10 or ep.action.shape[1] != 10 \
                or ep.camera_pose is None:
            raise ValueError(f"episode {d} of {path!r} does not match dataset.json: images {ep.images.shape[1:]} "
                             f"(want {want}), proprio {ep.proprio.shape}, action {ep.action.shape}, camera_pose "
                             f"{None if ep.camera_pose is None else ep.camera_pose.shape}")
        episodes.append(ep)
    return info, episodes


__all__ = ["CAMERAS", "CollectConfig", "DatasetInfo", "DatasetMismatch", "DemoFailed", "DemoOutcome", "DemoRecord",
           "DemoWorker", "FORMAT",
           "av_view", "collect", "demo_seed", "load_dataset", "record_demo", "setup_record", "static_camera",
           "summary", "task_config"]
