"""The view cache: what stages 1-3 of an episode left (exploration, roles, the test view), stored once per
scene so the trajectory-transfer grid, the behaviour-cloning grid and the ablations run the active-vision
loop once per scene instead of once per method.

An entry holds the roles and view records, the test capture, the exploration's occupancy map (the planning
world of the later moves) and the physics state after stage 3 (``mujoco.mj_getState`` with
``mjSTATE_INTEGRATION``: positions, velocities, controls, warm start, weld activations), so a method that
starts from a cached view continues from the very physics the loop left: the same test image, the same
arm poses, the same object.

The key (``ViewKey``) is everything the stages read: task, the scene's TaskConfig, episode seed, camera mode,
protocol, roles method, the robot (a digest of its calibration and sensor noise), the pipeline config and
the demonstration (a digest of its image, depth, mask and reported pose).  An AV entry is also stored under
the roles' outcome in place of their rule (``tt.assigned_view_key``), which other role rules look up after
stages 1-2.  A changed key is a miss and is
recomputed; an entry that exists but cannot be read, or whose stored key differs from the asked one, is an
error naming the file.  ``VIEW_FORMAT`` names the stages' numerics: bump it with any change that moves them
(the code that wrote an entry is recorded beside it, ``CachedView.code``).

Files: ``DIR/<task>/<digest>.npz`` (``digest``: SHA-256 of the key's JSON), written atomically.  An entry is
about 0.5 MB, most of it the test capture's pixels and the map's points; ``export_slim`` writes the AV
entries without them (about 5 KB: the physics state at the test capture renders the image again, checked
against its digest; the map keeps its voxels), small enough to commit beside a grid's store so that the
plans outlive a checkout (``benchmarks/in_progress.sh``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os

import jax
import mujoco
import numpy as np

from obact_jax._io import atomic_write_bytes, load_npz
from obact_jax.geometry import Camera
from obact_jax.robot import Observation
from obact_jax.robot.world import MapConfig, OccupancyMap

VIEW_FORMAT = "obact-view-v2"  # v2: the renderer's camera pose in float64 NumPy
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def digest(*parts) -> str:
    """Hex SHA-256 (24 characters) of arrays, strings and numbers, in order (arrays by dtype, shape and bytes)."""
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, (np.ndarray, jax.Array)):
            a = np.ascontiguousarray(np.asarray(p))
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(repr(p).encode())
        h.update(b"|")
    return h.hexdigest()[:24]


def robot_digest(calib, sensor) -> str:
    """The robot a view was taken by: every array of its calibration (``sim.noise.Calibration``) and its
    sensor noise config (None: exact renders)."""
    return digest(*jax.tree_util.tree_leaves(calib), repr(sensor))


def observation_digest(obs: Observation) -> str:
    """A capture's identity: its image, depth, object mask, intrinsics and reported pose."""
    cam = obs.camera
    return digest(obs.rgb, obs.depth, obs.obj_mask, float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy),
                  cam.width, cam.height, np.asarray(obs.T_world_cam_reported, np.float64))


@dataclasses.dataclass(frozen=True)
class ViewKey:
    """What stages 1-3 of an episode depend on.  robot: ``robot_digest``; pipeline: the repr of the
    ``PipelineConfig`` (AV planning, the planning world); demo: ``observation_digest`` of the demonstration
    image the roles and the plan match against."""

    task: str
    scene: str  # the repr of the scene's TaskConfig (occluders, distractors, ranges, actor rule)
    seed: int
    camera_mode: str
    protocol: str
    roles_method: str
    robot: str
    pipeline: str
    demo: str
    format: str = VIEW_FORMAT

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    def file_digest(self) -> str:
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:32]


@dataclasses.dataclass(frozen=True, eq=False)
class CachedView:
    """One scene's stages 1-3.  roles / view: the ``RolesStage`` / ``ViewStage`` records as JSON-ready
    dicts (``tt_record`` field names); test: the test capture; occupancy: the exploration's map (None when
    the planning world was the simulator's); physics: the ``STATE_SPEC`` state vector after stage 3;
    times: the stages' wall seconds as they ran; code: the code that computed it
    (``evaluate.grid.code_version``); T_world_obj: (4, 4) truth, the object's pose at the test view as the run
    read it (scoring only); capture_physics: the ``STATE_SPEC`` state at the test capture (the actor's move
    home comes after it), None where the test image is an exploration capture; test_info: what the store
    says of the test capture (arm, camera intrinsics [fx, fy, cx, cy, width, height], key visibility and
    pixels, ``digest``: its ``observation_digest``; None for an entry made here, not read).  A slim entry
    (``export_slim``) has no test pixels (``test`` None) and no map points: the test capture renders again
    from ``capture_physics`` and must match ``test_info["digest"]`` (``tt.scene_view``)."""

    roles: dict
    view: dict
    test: Observation | None
    occupancy: OccupancyMap | None
    physics: np.ndarray
    times: dict
    code: str
    T_world_obj: np.ndarray
    capture_physics: np.ndarray | None = None
    test_info: dict | None = None

    @property
    def slim(self) -> bool:
        return self.test is None


# ------------------------------------------------------------------------------------------ physics state
def physics_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """(n,) float64 integration state of ``data`` (``STATE_SPEC``)."""
    out = np.empty(mujoco.mj_stateSize(model, STATE_SPEC), np.float64)
    mujoco.mj_getState(model, data, out, STATE_SPEC)
    return out


def restore_physics(model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray) -> None:
    """Write a ``physics_state`` into ``data`` and recompute its kinematics (``mj_forward``)."""
    n = mujoco.mj_stateSize(model, STATE_SPEC)
    state = np.asarray(state, np.float64)
    if state.shape != (n,):
        raise ValueError(f"state must have shape ({n},) for this model, got {state.shape}")
    mujoco.mj_setState(model, data, state, STATE_SPEC)
    mujoco.mj_forward(model, data)


# ------------------------------------------------------------------------------------------ the store
def _pack(key: ViewKey, entry: CachedView, slim: bool = False) -> bytes:
    """The entry as npz bytes; slim: without the test pixels and the map's points (about 5 KB instead of
    0.5 MB), only for an entry whose test capture renders again (``capture_physics``)."""
    t = entry.test
    if t is None:
        raise ValueError("a slim entry cannot be packed again: it has no test capture")
    if slim and entry.capture_physics is None:
        raise ValueError("only an entry with its capture_physics can be slim (its test capture must render again)")
    arrays = {"physics": np.asarray(entry.physics, np.float64), "T_world_obj": np.asarray(entry.T_world_obj, np.float64),
              "test_T_world_cam_reported": np.asarray(t.T_world_cam_reported, np.float64),
              "test_T_world_cam_true": np.asarray(t.T_world_cam_true, np.float64),
              "test_q_true": np.asarray(t.q_true, np.float64)}
    if not slim:
        arrays.update(test_rgb=t.rgb, test_depth=t.depth, test_seg=t.seg, test_obj_mask=t.obj_mask)
    if entry.capture_physics is not None:
        arrays["capture_physics"] = np.asarray(entry.capture_physics, np.float64)
    occ = entry.occupancy
    if occ is not None:
        arrays["occ_occupied"] = occ.occupied
        if not slim:
            arrays.update(occ_points=occ.points, occ_origins=occ.origins)
    cam = t.camera
    meta = {"key": json.loads(key.to_json()), "roles": entry.roles, "view": entry.view, "times": entry.times,
            "code": entry.code, "slim": bool(slim),
            "test": {"arm": t.arm, "key_visibility": float(t.key_visibility), "key_pixels": int(t.key_pixels),
                     "camera": [float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy), int(cam.width),
                                int(cam.height)],
                     "digest": observation_digest(t)},
            "occupancy": None if occ is None else {"config": dataclasses.asdict(occ.config),
                                                   "num_views": int(occ.num_views),
                                                   "points_kept": bool(occ.points_kept and not slim)}}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _unpack(path: str, data: dict) -> tuple[dict, CachedView]:
    try:
        meta = json.loads(data["meta"].tobytes().decode())
        tm = meta["test"]
        slim = bool(meta.get("slim", False))
        test = None
        if not slim:
            fx, fy, cx, cy, w, h = tm["camera"]
            test = Observation(arm=tm["arm"], rgb=data["test_rgb"], depth=data["test_depth"], seg=data["test_seg"],
                               obj_mask=data["test_obj_mask"], camera=Camera.create(fx, fy, cx, cy, int(w), int(h)),
                               T_world_cam_reported=data["test_T_world_cam_reported"],
                               T_world_cam_true=data["test_T_world_cam_true"], q_true=data["test_q_true"],
                               key_visibility=float(tm["key_visibility"]), key_pixels=int(tm["key_pixels"]))
        occ = None
        if meta["occupancy"] is not None:
            cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in meta["occupancy"]["config"].items()}
            none = np.zeros((0, 3), np.float32)
            occ = OccupancyMap(MapConfig(**cfg), none if slim else data["occ_points"],
                               none if slim else data["occ_origins"], data["occ_occupied"],
                               int(meta["occupancy"]["num_views"]),
                               points_kept=bool(meta["occupancy"].get("points_kept", True)))
        capture = data["capture_physics"] if "capture_physics" in data else None
        if slim and capture is None:
            raise KeyError("capture_physics (a slim entry needs it)")
        entry = CachedView(meta["roles"], meta["view"], test, occ, data["physics"], dict(meta["times"]),
                           str(meta["code"]), data["T_world_obj"], capture, dict(tm))
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"view cache entry {path!r} is unreadable ({type(e).__name__}: {e}); delete it to "
                         f"recompute") from e
    return meta["key"], entry


class ViewCache:
    """A directory of ``CachedView`` entries (``DIR/<task>/<digest>.npz``).  ``get`` returns None on a
    miss; ``put`` writes atomically.  Counts hits and misses (``hits``, ``misses``)."""

    def __init__(self, root: str | os.PathLike):
        self.root = os.fspath(root)
        self.hits = 0
        self.misses = 0

    def path(self, key: ViewKey) -> str:
        return os.path.join(self.root, key.task, f"{key.file_digest()}.npz")

    def get(self, key: ViewKey) -> CachedView | None:
        path = self.path(key)
        if not os.path.exists(path):
            self.misses += 1
            return None
        stored, entry = _unpack(path, load_npz(path, "view cache entry"))
        if stored != json.loads(key.to_json()):
            raise ValueError(f"view cache entry {path!r} holds another key than its name says ({stored} vs "
                             f"{key.to_json()}); delete it to recompute")
        self.hits += 1
        return entry

    def put(self, key: ViewKey, entry: CachedView) -> str:
        path = self.path(key)
        atomic_write_bytes(path, _pack(key, entry))
        return path


@dataclasses.dataclass(frozen=True)
class SlimExport:
    """What ``export_slim`` did: written (new slim entries), present (a file of that name already in the
    destination: not read again), skipped (entries of the source it leaves out: another camera mode, a rule's
    key, no capture state, a slim entry)."""

    written: int
    present: int
    skipped: int


def export_slim(src: str | os.PathLike, dst: str | os.PathLike, camera_mode: str = "av",
                assigned_only: bool = True) -> SlimExport:
    """Copy the view cache at ``src`` into ``dst`` as slim entries (``_pack(slim=True)``, about 5 KB each):
    small enough to commit, so the plans outlive a checkout.  Only ``camera_mode`` entries whose test capture
    renders again (``capture_physics``), and with ``assigned_only`` only those stored under the roles'
    outcome (``tt.assigned_view_key``: every role rule finds them after its cheap stages 1-2, so the rules'
    own keys would be copies).  An entry already in ``dst`` is kept as it is."""
    src, dst = os.fspath(src), os.fspath(dst)
    written = present = skipped = 0
    for task in sorted(os.listdir(src)) if os.path.isdir(src) else []:
        folder = os.path.join(src, task)
        if not os.path.isdir(folder):
            continue
        for name in sorted(os.listdir(folder)):
            if not name.endswith(".npz"):
                continue
            path, out = os.path.join(folder, name), os.path.join(dst, task, name)
            if os.path.exists(out):  # same name, same key: exported before (read nothing: ~0.5 MB an entry)
                present += 1
                continue
            stored, entry = _unpack(path, load_npz(path, "view cache entry"))
            if (stored["camera_mode"] != camera_mode or entry.capture_physics is None or entry.slim
                    or (assigned_only and not str(stored["roles_method"]).startswith("assigned:"))):
                skipped += 1
                continue
            atomic_write_bytes(out, _pack(ViewKey(**stored), entry, slim=True))
            written += 1
    return SlimExport(written, present, skipped)


__all__ = ["CachedView", "STATE_SPEC", "SlimExport", "VIEW_FORMAT", "ViewCache", "ViewKey", "digest", "export_slim",
           "observation_digest", "physics_state", "restore_physics", "robot_digest"]
