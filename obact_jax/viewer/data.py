"""The viewer's on-disk format: what ``obact view`` needs of one active-vision run, written by ``obact demo``
and by AV episodes (``obact eval --save-views``), readable without the run that wrote it.

A viewer folder holds::

    views.json        ``ViewerData``: format, title, the reconstruction's placement, every camera, the robot
    scene.ply         the fitted Gaussians in the Inria 3DGS layout (``splat.ply``), reconstruction frame
    images/<name>.png the captures and 3DGS pictures the cameras refer to

Frames.  Every pose is the robot's world frame as the robot believes it (reported poses, as the pipeline
plans in): ``T_world_cam`` (4, 4) world-from-camera with OpenCV axes (x right, y down, z forward).  The
Gaussians stay in their reconstruction frame, bit for bit as fitted, and ``T_world_recon`` (the fit's
``T_robot_recon``, a similarity: wxyz quaternion, translation, scale) places them.  The robot is stored as
its true joint angles at the end of the run (6 per arm, and the finger opening); the viewer poses the
simulator's ALOHA model with them, a picture of where the arms stand rather than a measurement.

Roles of the cameras (``ROLES``): the six ``exploration`` captures (observer's and actor's), the
``candidate`` views of stage 5 (match ``score``, ``feasible``; scores are -1 where infeasible), the
``initial`` and ``refined`` views of stages 6-7 (with the 3DGS pictures at them), the ``reached`` capture
of stage 8, the ``demo`` view where the roles located the demonstration camera in the test scene (with the
demonstration image) and, where the writer knows it, ``demo_truth``: v*_demo relative to the test object
(simulator truth, for judging the reached view by eye).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
from typing import Mapping

import numpy as np

from obact_jax._io import atomic_write_bytes

FORMAT = "obact-viewer-v1"
DATA_FILE = "views.json"
SCENE_FILE = "scene.ply"
IMAGE_DIR = "images"
ROLES = ("exploration", "candidate", "initial", "refined", "reached", "demo", "demo_truth")
ARMS = ("left", "right")
MAX_SEARCH_DEPTH = 4  # folders below a run folder searched for viewer data (OUT/viewer/<cell>/<episode>/)


def _pose(name: str, T) -> np.ndarray:
    a = np.asarray(T, np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite (4, 4) pose, got shape {a.shape}")
    if not np.allclose(a[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name} must have [0, 0, 0, 1] as its last row, got {a[3]}")
    return a


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: focal lengths and principal point in pixels, the image size."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        for k in ("fx", "fy", "cx", "cy"):
            v = float(getattr(self, k))
            if not np.isfinite(v):
                raise ValueError(f"intrinsics.{k} must be finite, got {v}")
            object.__setattr__(self, k, v)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics fx, fy must be > 0, got {self.fx}, {self.fy}")
        for k in ("width", "height"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"intrinsics.{k} must be an int >= 1, got {v!r}")
            object.__setattr__(self, k, int(v))

    @staticmethod
    def of(camera) -> "Intrinsics":
        """From a ``geometry.Camera`` (unbatched)."""
        return Intrinsics(float(np.asarray(camera.fx)), float(np.asarray(camera.fy)), float(np.asarray(camera.cx)),
                          float(np.asarray(camera.cy)), int(camera.width), int(camera.height))

    def camera(self):
        """As a ``geometry.Camera``."""
        from obact_jax.geometry import Camera
        return Camera.create(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    @property
    def fovy(self) -> float:
        """Vertical field of view, radians (the principal point's offset ignored)."""
        return float(2.0 * np.arctan(0.5 * self.height / self.fy))


@dataclasses.dataclass(frozen=True)
class ViewerCamera:
    """One camera of the run.  name: unique in the run (e.g. 'explore_0', 'candidate_17'); role: one of
    ``ROLES``; T_world_cam: (4, 4) world-from-camera, OpenCV axes; intrinsics; arm: the wrist it was or
    would be taken by ('' if none); image / render: paths relative to the viewer folder of the capture and
    of the 3DGS picture at it ('' if none); score: the candidate's match score (None if not scored);
    feasible: the candidate's IK verdict (None if not a candidate); note: a short line for the panel."""

    name: str
    role: str
    T_world_cam: np.ndarray
    intrinsics: Intrinsics
    arm: str = ""
    image: str = ""
    render: str = ""
    score: float | None = None
    feasible: bool | None = None
    note: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ValueError(f"camera name must be a non-empty string without '/', got {self.name!r}")
        if self.role not in ROLES:
            raise ValueError(f"camera {self.name}: role must be one of {ROLES}, got {self.role!r}")
        object.__setattr__(self, "T_world_cam", _pose(f"camera {self.name}: T_world_cam", self.T_world_cam))
        if not isinstance(self.intrinsics, Intrinsics):
            raise ValueError(f"camera {self.name}: intrinsics must be an Intrinsics")
        if self.arm not in ("",) + ARMS:
            raise ValueError(f"camera {self.name}: arm must be '', 'left' or 'right', got {self.arm!r}")
        if self.score is not None:
            s = float(self.score)
            if not np.isfinite(s):
                raise ValueError(f"camera {self.name}: score must be finite or None, got {self.score!r}")
            object.__setattr__(self, "score", s)
        if self.feasible is not None:
            object.__setattr__(self, "feasible", bool(self.feasible))

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["T_world_cam"] = self.T_world_cam.tolist()
        return d

    @staticmethod
    def from_json(d: Mapping) -> "ViewerCamera":
        d = dict(d)
        d["intrinsics"] = Intrinsics(**d["intrinsics"])
        return ViewerCamera(**d)


@dataclasses.dataclass(frozen=True)
class RobotPose:
    """The robot at the end of the run: joints {arm: (6,) rad}, fingers {arm: finger travel m}
    (``sim.aloha.FINGER_RANGE``), true values (module docstring)."""

    joints: Mapping
    fingers: Mapping

    def __post_init__(self):
        j, f = {}, {}
        for arm in ARMS:
            if arm not in self.joints or arm not in self.fingers:
                raise ValueError(f"robot pose needs joints and fingers of both arms {ARMS}")
            q = np.asarray(self.joints[arm], np.float64)
            if q.shape != (6,) or not np.all(np.isfinite(q)):
                raise ValueError(f"robot joints[{arm!r}] must be 6 finite angles, got {q}")
            j[arm] = q
            f[arm] = float(self.fingers[arm])
            if not np.isfinite(f[arm]):
                raise ValueError(f"robot fingers[{arm!r}] must be finite, got {f[arm]}")
        object.__setattr__(self, "joints", j)
        object.__setattr__(self, "fingers", f)

    def to_json(self) -> dict:
        return {"joints": {a: self.joints[a].tolist() for a in ARMS}, "fingers": dict(self.fingers)}


@dataclasses.dataclass(frozen=True)
class ViewerData:
    """views.json.  title: one line naming the run; scene: the .ply file ('' when the run has no
    reconstruction); T_world_recon: (8,) the reconstruction's placement as a similarity (wxyz, xyz, scale);
    cameras: the ``ViewerCamera`` s; robot: the final ``RobotPose`` or None; look_at: (3,) where the viewer
    looks first (the object centre); info: a few values of the run for the panel (strings, numbers,
    bools)."""

    title: str
    cameras: tuple
    scene: str = ""
    T_world_recon: np.ndarray = dataclasses.field(
        default_factory=lambda: np.array([1.0, 0, 0, 0, 0, 0, 0, 1.0]))
    robot: RobotPose | None = None
    look_at: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    info: Mapping = dataclasses.field(default_factory=dict)
    format: str = FORMAT

    def __post_init__(self):
        if self.format != FORMAT:
            raise ValueError(f"viewer data format must be {FORMAT!r}, got {self.format!r}")
        cams = tuple(self.cameras)
        if any(not isinstance(c, ViewerCamera) for c in cams):
            raise ValueError("cameras must be ViewerCamera records")
        names = [c.name for c in cams]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got duplicates in {names}")
        object.__setattr__(self, "cameras", cams)
        s = np.asarray(self.T_world_recon, np.float64)
        if s.shape != (8,) or not np.all(np.isfinite(s)) or s[7] <= 0 or np.linalg.norm(s[:4]) == 0:
            raise ValueError(f"T_world_recon must be a finite (8,) similarity (wxyz, xyz, scale > 0), got {s}")
        object.__setattr__(self, "T_world_recon", s)
        la = np.asarray(self.look_at, np.float64)
        if la.shape != (3,) or not np.all(np.isfinite(la)):
            raise ValueError(f"look_at must be a finite (3,) point, got {la}")
        object.__setattr__(self, "look_at", la)
        if self.robot is not None and not isinstance(self.robot, RobotPose):
            raise ValueError("robot must be a RobotPose or None")
        bad = [k for k, v in self.info.items() if not isinstance(v, (str, int, float, bool, type(None)))]
        if bad:
            raise ValueError(f"info values must be strings, numbers, bools or None; not {bad}")
        object.__setattr__(self, "info", dict(self.info))

    def of_role(self, role: str) -> list[ViewerCamera]:
        return [c for c in self.cameras if c.role == role]

    def to_json(self) -> dict:
        return {"format": self.format, "title": self.title, "scene": self.scene,
                "T_world_recon": self.T_world_recon.tolist(), "look_at": self.look_at.tolist(),
                "robot": None if self.robot is None else self.robot.to_json(),
                "info": {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in self.info.items()},
                "cameras": [c.to_json() for c in self.cameras]}

    @staticmethod
    def from_json(d: Mapping) -> "ViewerData":
        rob = d.get("robot")
        return ViewerData(title=d["title"], cameras=tuple(ViewerCamera.from_json(c) for c in d["cameras"]),
                          scene=d.get("scene", ""), T_world_recon=np.asarray(d["T_world_recon"]),
                          robot=None if rob is None else RobotPose(rob["joints"], rob["fingers"]),
                          look_at=np.asarray(d.get("look_at", (0.0, 0.0, 0.0))), info=d.get("info", {}),
                          format=d.get("format", ""))


# ------------------------------------------------------------------------------------------ files
def _png(rgb: np.ndarray) -> bytes:
    import cv2
    img = np.asarray(rgb)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"images must be (H, W, 3), got shape {img.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
    if not ok:
        raise RuntimeError("could not encode a PNG")
    return buf.tobytes()


def write_viewer_data(folder: str | os.PathLike, data: ViewerData, gaussians=None,
                      images: Mapping[str, np.ndarray] | None = None) -> str:
    """Write ``data`` as ``folder``/views.json, ``gaussians`` (a ``splat.Gaussians``, reconstruction frame;
    None: none) as scene.ply and ``images`` ({relative path under images/ without extension: (H, W, 3) uint8
    or float in [0, 1]}) as PNGs, each file atomically (views.json last, so a folder with views.json is
    whole).  Every image or render a camera names must be among ``images``.  Returns the views.json path."""
    folder = os.fspath(folder)
    images = dict(images or {})
    paths = {f"{IMAGE_DIR}/{k}.png": v for k, v in images.items()}
    missing = sorted({p for c in data.cameras for p in (c.image, c.render) if p and p not in paths})
    if missing:
        raise ValueError(f"cameras name images that are not given: {missing}")
    if (gaussians is None) != (data.scene == ""):
        raise ValueError("data.scene must name the .ply exactly when gaussians are given")
    os.makedirs(folder, exist_ok=True)
    for rel, img in paths.items():
        atomic_write_bytes(os.path.join(folder, rel), _png(img))
    if gaussians is not None:
        from obact_jax.splat.ply import save_ply
        save_ply(os.path.join(folder, data.scene), gaussians)
    path = os.path.join(folder, DATA_FILE)
    atomic_write_bytes(path, (json.dumps(data.to_json(), indent=1) + "\n").encode())
    return path


def load_viewer_data(folder: str | os.PathLike):
    """(``ViewerData``, ``splat.Gaussians`` or None) of a viewer folder.  Raises FileNotFoundError without
    views.json, ValueError for a malformed one or a scene or image it names that is missing."""
    folder = os.fspath(folder)
    path = os.path.join(folder, DATA_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{folder!r} has no {DATA_FILE}: not a viewer folder (obact demo or obact eval "
                                f"--save-views writes them)")
    try:
        with open(path) as f:
            raw = json.load(f)
        data = ViewerData.from_json(raw)
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: malformed viewer data ({type(e).__name__}: {e})") from e
    missing = [p for c in data.cameras for p in (c.image, c.render)
               if p and not os.path.exists(os.path.join(folder, p))]
    if missing:
        raise ValueError(f"{path}: names images that are missing: {missing[:5]}")
    gaussians = None
    if data.scene:
        from obact_jax.splat.ply import load_ply
        gaussians = load_ply(os.path.join(folder, data.scene))
    return data, gaussians


def find_viewer_folders(run_dir: str | os.PathLike, max_depth: int = MAX_SEARCH_DEPTH) -> list[str]:
    """Every folder at or below ``run_dir`` (at most ``max_depth`` levels down) holding a views.json,
    sorted; raises FileNotFoundError when ``run_dir`` is not a folder."""
    run_dir = os.fspath(run_dir)
    if not os.path.isdir(run_dir):
        raise FileNotFoundError(f"run folder {run_dir!r} does not exist")
    found = []
    for depth in range(max_depth + 1):
        pattern = os.path.join(run_dir, *(["*"] * depth), DATA_FILE)
        found += [os.path.dirname(p) for p in glob.glob(pattern)]
    return sorted(set(os.path.normpath(p) for p in found))


__all__ = ["DATA_FILE", "FORMAT", "IMAGE_DIR", "Intrinsics", "ROLES", "RobotPose", "SCENE_FILE", "ViewerCamera",
           "ViewerData", "find_viewer_folders", "load_viewer_data", "write_viewer_data"]
