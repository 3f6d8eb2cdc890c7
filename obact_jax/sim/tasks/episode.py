"""Recording a demonstration episode: the observer's wrist camera at a demonstration view, the actor running
the scripted oracle, and per control step the observer's RGB-D + segmentation, both arms' joints and
end-effector poses and the actor's action, stored as a plain ``Episode`` record (numpy arrays) that later
code turns into trajectory-transfer demos and ACT datasets.

Frame i is observed at t[i] = i * dt *before* action[i] is applied (ACT's (obs_t, action_t) pairing).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from obact_jax.geometry import host
from obact_jax.geometry.camera import gl_pose_to_cv_np
from obact_jax._io import atomic_write
from obact_jax.sim import aloha, control
from obact_jax.sim.tasks.base import Task, TaskConfig

_ARRAY_FIELDS = ("t", "rgb", "depth", "seg", "key_mask", "joints", "fingers", "ee_world", "action", "T_world_cam",
                 "T_world_obj", "intrinsics", "T_obj_cam_demo", "q_observer")
_META_FIELDS = ("task", "seed", "actor", "observer", "dt", "success", "labels", "width", "height", "camera_err")


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """One recorded demonstration (T frames of H x W).

    t: (T,) s; rgb: (T, H, W, 3) uint8; depth: (T, H, W) float32 m (0 = nothing); seg: (T, H, W) int16
    label ids into ``labels`` (0 background); key_mask: (T, H, W) bool key-part pixels;
    joints: (T, 2, 6) both arms (``aloha.ARMS`` order) rad; fingers: (T, 2) finger joint m;
    ee_world: (T, 2, 4, 4); action: (T, 7) actor joint targets (rad) + normalised gripper;
    T_world_cam: (T, 4, 4) observer camera (OpenCV); T_world_obj: (T, 4, 4) object frame;
    intrinsics: (4,) fx, fy, cx, cy (pixels) of ``aloha.wrist_camera(width, height)``, the frames' camera;
    T_obj_cam_demo: (4, 4) the requested view;
    q_observer: (6,) observer joints; camera_err: (pos m, rot deg) of the observer's IK to that view.
    """

    task: str
    seed: int
    actor: str
    observer: str
    dt: float
    success: bool
    labels: tuple[str, ...]
    width: int
    height: int
    camera_err: tuple[float, float]
    t: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray
    seg: np.ndarray
    key_mask: np.ndarray
    joints: np.ndarray
    fingers: np.ndarray
    ee_world: np.ndarray
    action: np.ndarray
    T_world_cam: np.ndarray
    T_world_obj: np.ndarray
    intrinsics: np.ndarray
    T_obj_cam_demo: np.ndarray
    q_observer: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def save(self, path: str) -> None:
        """Write an .npz atomically (temp file + rename)."""
        meta = {k: getattr(self, k) for k in _META_FIELDS}
        meta["labels"] = np.array(self.labels)
        atomic_write(path, lambda f: np.savez_compressed(f, **{k: getattr(self, k) for k in _ARRAY_FIELDS},
                                                         **{f"meta_{k}": np.asarray(v) for k, v in meta.items()}))

    @staticmethod
    def load(path: str) -> "Episode":
        z = np.load(path, allow_pickle=False)
        kw = {k: z[k] for k in _ARRAY_FIELDS}
        for k in _META_FIELDS:
            v = z[f"meta_{k}"]
            kw[k] = tuple(str(x) for x in v) if k == "labels" else (tuple(float(x) for x in v) if k == "camera_err"
                                                                     else v.item())
        kw["seed"], kw["width"], kw["height"] = int(kw["seed"]), int(kw["width"]), int(kw["height"])
        kw["success"] = bool(kw["success"])
        return Episode(**kw)


def record_episode(
    task: Task,
    seed,
    config: TaskConfig = TaskConfig(),
    *,
    T_obj_cam: np.ndarray | None = None,
    width: int = 128,
    height: int = 96,
    stride: int = 1,
    require_reachable: bool = True,
) -> Episode:
    """Reset ``task`` from ``seed``, put the observer's wrist camera at the demonstration view
    (``T_obj_cam`` in the object frame, default the state's v*_demo), run the oracle on the actor and
    record every ``stride``-th control step through the wrist camera's intrinsics
    (``aloha.wrist_camera(width, height)``, the captures' frustum) with ``task.build(config).renderer``.

    Raises ValueError when the view is not reachable by the observer and ``require_reachable``.
    """
    if width < 8 or height < 8:
        raise ValueError(f"width and height must be >= 8, got {width}x{height}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    ts = task.build(config)
    state = task.randomise(seed, config)
    q_obs, ok, err, T_obj_cam = task.observer_joints(state, T_obj_cam, seed=state.seed)
    if require_reachable and not ok:
        raise ValueError(f"the demonstration view is not reachable by the observer ({state.observer}) for seed "
                         f"{state.seed}: IK error {err[0] * 1e3:.1f} mm, {err[1]:.1f} deg")
    sc = ts.scene
    d = task.reset(ts, state)
    task.place_arm(ts, d, state.observer, q_obs)
    cam_name = f"{state.observer}/wrist"
    cam = sc.camera_id[cam_name]
    camera = aloha.wrist_camera(width, height)
    key_ids = ts.key_geom_ids
    frames: dict[str, list] = {k: [] for k in ("t", "rgb", "depth", "seg", "key_mask", "joints", "fingers", "ee_world",
                                             "action", "T_world_cam", "T_world_obj")}

    def observe(t: float, action: np.ndarray):
        r = ts.renderer.render(d, cam_name, intrinsics=camera)
        frames["t"].append(t)
        frames["rgb"].append(r.rgb)
        frames["depth"].append(r.depth)
        frames["seg"].append(r.seg.astype(np.int16))
        frames["key_mask"].append(np.isin(r.geom, key_ids))
        frames["joints"].append(np.stack([d.qpos[sc.arm_qpos_adr[a]] for a in aloha.ARMS]))
        frames["fingers"].append(np.array([d.qpos[sc.finger_qpos_adr[a][0]] for a in aloha.ARMS]))
        frames["ee_world"].append(np.stack([control.ee_pose_world(sc, d, a) for a in aloha.ARMS]))
        frames["action"].append(action)
        # float64 from the physics (r.T_world_cam is the same pose in float32)
        frames["T_world_cam"].append(gl_pose_to_cv_np(host.pose(d.cam_xmat[cam].reshape(3, 3), d.cam_xpos[cam])))
        frames["T_world_obj"].append(task.object_pose(ts, d))

    def before_step(i, t, data, action):
        if i % stride == 0:
            observe(t, action)

    res, d = task.execute(ts, state, task.oracle(ts, state), data=d, before_step=before_step)
    arr = {k: np.asarray(v) for k, v in frames.items()}
    return Episode(
        task=task.name, seed=state.seed, actor=state.actor, observer=state.observer, dt=stride / aloha.CONTROL_HZ,
        success=res.success, labels=sc.labels, width=width, height=height, camera_err=err,
        intrinsics=np.array([float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)]),
        T_obj_cam_demo=np.asarray(T_obj_cam), q_observer=q_obs, **arr,
    )
