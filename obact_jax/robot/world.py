"""The world the robot plans in: its own model at its believed joints, the table, and an occupancy map of
what its wrist cameras saw.  No simulator object, occluder or distractor pose and no true joint enters it.

``OccupancyMap``: a voxel grid over the workspace above the table, built from depth captures back-projected
through the *reported* camera poses (``Observation.T_world_cam_reported``).  What is dropped before voxelising:

- invalid depth (0 = a D405 hole, non-finite, beyond ``max_depth``) and points outside the workspace box;
- the table: points within ``table_clearance + table_slope * depth`` of the plane z = 0 (the robot knows its
  table; it is in the robot's own model).  The clearance grows with the reading's depth because the reported
  pose's rotation error (hand-eye 0.5 deg, base 0.3 deg a axis) tilts the back-projected table: on Pick Mug a
  left-wrist view reads the far table 1-2 cm above the plane at 0.8-1 m, which a fixed 1.2 cm clearance kept
  as a wall of speckle along the right arm's side;
- the robot itself: points within ``self_margin`` of the robot's geoms posed at the capture's *believed*
  configuration (encoder readings, the believed base-to-base transform): a model-based self-filter, as a real
  robot's, not the simulator's segmentation.  The margin covers calibration error (mm) and flying pixels at
  the arm's silhouette.
- the tool the robot holds (``HeldTool``: Hammer Nail's hammer, Insert Coin's coin, held by the actor's gripper
  from the start): the same self-filter with the tool's geoms at the grasp it was handed, as a real robot
  knows a tool in its hand (MoveIt's attached collision objects).  Without it the captured tool became voxels
  inside its own gripper's pads, so every configuration of either arm was "in collision" with the map
  (Hammer Nail: no feasible candidate view in 48 of 60 AV episodes of the fair-v1 grid).  The held tool is not
  an obstacle in the contact checks (the other arm could be planned into it; the physics then decides).

Voxel size 1.5 cm (``MapConfig.voxel``): the objects and occluders are 3-10 cm, the gripper pads 1.2 cm
thick, and a path is checked every 0.02 rad (about 1 cm at the gripper), so a finer grid buys nothing the
motion check can use; 1.5 cm keeps the table-wide grid at 120 x 60 x 40 cells and over-approximates every
surface by at most one voxel, a safety margin of the order of the calibration error.

Noise: a voxel counts as a seen surface only with ``min_hits`` depth points in it (at the subsampled
``pixel_stride``): a D405 speckle or an edge's flying pixel hits one voxel once, a real surface patch at
30-50 cm puts 5-10 points in each voxel it crosses.

Unseen space.  Behind each confirmed surface point, a ``shell`` of 2 cm along the viewing ray counts as
occupied (objects have thickness: the mug's wall, a box occluder's body), and everything else is free.  The
shell of a point at an object's silhouette runs past the object's edge by up to its length, so a longer
one eats free space beside every object: 3 cm refused the demonstration view itself on occluded Pick Mug
(seed 0, the fingers beside an occluder), 2 cm does not.  The
alternative, unknown = occupied, walls off everything behind each object and below the arms' start poses
(six wrist views leave most of the workspace unseen from some side), so that no exploration move or
candidate view would be feasible; the price of "free" is that geometry no camera saw is not avoided.  That
is the honest outcome of planning on perception: such contacts play out in the physics (``robot.drive``,
``Task.execute``) and count.

``PerceivedChecker``: the planners' checker interface (``contacts``, ``in_collision``, ``.scene``,
``.config``; ``sim.motion.plan_path`` / ``path_is_free`` / the RRT call nothing else) on that world.  The
robot-robot and robot-table contacts are MuJoCo's narrow phase on a copy of the scene's model with every task
object, occluder and distractor geom switched off and the second arm's base at the believed base pose;
robot-map contacts are points sampled on each robot geom's surface looked up in the grid (no model
compile per map; a geom whose bounding sphere meets no occupied voxel is skipped by a summed-volume-table
query).  Its configurations are *believed* ones (arm joints = encoder readings); ``robot.motion`` maps the
physics' joints to them (``planning_qpos``) and planned paths back to servo targets (``servo_targets``).

Allowed contacts: ``allow_near(points, radius)`` lets the gripper (palm, pads, camera body) overlap occupied
voxels within ``radius`` of given points, e.g. the transferred grasp keyframes or the reconstruction's
object centre (both from the robot's own estimates, never the true object pose).  No caller plans into a
grasp today (the actor's trajectory runs open-loop, ``Task.execute``), so it is off by default.

Host-side numpy; float64 poses, float32 point clouds.
"""

from __future__ import annotations

import copy
import dataclasses

import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.robot.observation import Observation
from obact_jax.sim import aloha, motion, noise
from obact_jax.sim.aloha import AlohaScene

PLANNER_WORLDS = ("perceived", "truth")
_ROBOT_PARTS = ("arm", "gripper", "camera")
_GRIPPER_PARTS = ("gripper", "camera")


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """voxel: m, edge of a cell.  lo / hi: m, the workspace box (world frame; the table top is z = 0).
    table_clearance, table_slope: points below ``table_clearance + table_slope * depth`` (m; depth the
    reading's z-depth) are the table; the shell stops at ``table_clearance``.  shell: m occupied behind a seen surface,
    along the ray.  min_hits: depth points a voxel needs to count as seen.  self_margin: m, points this near
    the robot's believed geoms are the robot.  max_depth: m, farther readings are dropped.  pixel_stride:
    every n-th pixel in each image direction is used."""

    voxel: float = 0.015
    lo: tuple = (-0.9, 0.05, 0.0)
    hi: tuple = (0.9, 0.95, 0.6)
    table_clearance: float = 0.008
    table_slope: float = 0.02
    shell: float = 0.02
    min_hits: int = 3
    self_margin: float = 0.02
    max_depth: float = 1.0
    pixel_stride: int = 2

    def __post_init__(self):
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise ValueError(f"lo and hi must be 3 numbers with hi > lo, got {self.lo}, {self.hi}")
        if not (self.voxel > 0 and self.shell >= 0 and self.self_margin >= 0 and self.max_depth > 0
                and self.table_clearance >= 0 and self.table_slope >= 0):
            raise ValueError("voxel and max_depth must be > 0; shell, self_margin, table_clearance, table_slope >= 0")
        if not (isinstance(self.min_hits, int) and self.min_hits >= 1 and isinstance(self.pixel_stride, int)
                and self.pixel_stride >= 1):
            raise ValueError(f"min_hits and pixel_stride must be ints >= 1, got {self.min_hits}, {self.pixel_stride}")

    @property
    def shape(self) -> tuple[int, int, int]:
        n = np.ceil((np.asarray(self.hi) - np.asarray(self.lo)) / self.voxel - 1e-9).astype(int)
        return int(n[0]), int(n[1]), int(n[2])


@dataclasses.dataclass(frozen=True, eq=False)
class OccupancyMap:
    """The voxel map of the captures so far.  points: (N, 3) float32 world points kept after filtering
    (surface readings); origins: (N, 3) float32 the camera centre (reported) each was seen from;
    occupied: (X, Y, Z) bool, ``config.shape``; num_views: captures integrated.  points_kept: False for a
    map stored without its points (a slim view-cache entry): it plans as the full map did, but cannot grow,
    since ``add`` voxelises from the points."""

    config: MapConfig
    points: np.ndarray
    origins: np.ndarray
    occupied: np.ndarray
    num_views: int
    points_kept: bool = True

    @staticmethod
    def empty(config: MapConfig = MapConfig()) -> "OccupancyMap":
        """No capture yet: everything free (the robot and the table are in the robot's model)."""
        z = np.zeros((0, 3), np.float32)
        return OccupancyMap(config, z, z, np.zeros(config.shape, bool), 0)

    def add(self, points: np.ndarray, origins: np.ndarray, views: int = 1) -> "OccupancyMap":
        """A new map with filtered points (N, 3) seen from origins (N, 3) added (``views`` captures)."""
        if not self.points_kept:
            raise ValueError("this occupancy map was stored without its points (a slim view-cache entry) and "
                             "cannot take more captures")
        points, origins = np.asarray(points, np.float32), np.asarray(origins, np.float32)
        if points.ndim != 2 or points.shape[1] != 3 or origins.shape != points.shape:
            raise ValueError(f"points and origins must both be (N, 3), got {points.shape}, {origins.shape}")
        P = np.concatenate([self.points, points])
        O = np.concatenate([self.origins, origins])
        return OccupancyMap(self.config, P, O, _voxelise(self.config, P, O), self.num_views + int(views))

    def index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Voxel indices (N, 3) int of world points (N, 3) and whether each lies inside the grid (N,) bool."""
        c = self.config
        ijk = np.floor((np.asarray(points, np.float64) - np.asarray(c.lo)) / c.voxel).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.asarray(c.shape)), axis=-1)
        return ijk, inside

    def is_occupied(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: world points (N, 3) in an occupied voxel (outside the grid: free)."""
        ijk, inside = self.index(points)
        out = np.zeros(len(ijk), bool)
        i = ijk[inside]
        out[inside] = self.occupied[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def centres(self) -> np.ndarray:
        """(M, 3) world centres of the occupied voxels."""
        c = self.config
        return (np.argwhere(self.occupied) + 0.5) * c.voxel + np.asarray(c.lo)


def _voxelise(config: MapConfig, P: np.ndarray, O: np.ndarray) -> np.ndarray:
    """Occupied grid from surface points P (N, 3) seen from O (N, 3): voxels with >= min_hits points, and the
    shell behind each point of such a voxel."""
    shape = config.shape
    occ = np.zeros(shape, bool)
    if len(P) == 0:
        return occ
    m = OccupancyMap(config, P, O, occ, 0)
    ijk, inside = m.index(P)
    flat = np.ravel_multi_index(tuple(np.where(inside[:, None], ijk, 0).T), shape)
    counts = np.bincount(flat[inside], minlength=int(np.prod(shape)))
    seen = inside & (counts[flat] >= config.min_hits)
    occ.reshape(-1)[flat[seen]] = True
    if config.shell > 0 and seen.any():
        p = P[seen].astype(np.float64)
        d = p - O[seen]
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        step = 0.5 * config.voxel
        for t in np.arange(step, config.shell + 1e-9, step):
            q = p + t * d
            q = q[q[:, 2] >= config.table_clearance]
            j, ok = m.index(q)
            j = j[ok]
            occ[j[:, 0], j[:, 1], j[:, 2]] = True
    return occ


# ---------------------------------------------------------------------------------------------- geometry
def _geom_sdf(types: np.ndarray, sizes: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Signed distance of geom-frame points local (G, N, 3) to boxes / capsules / cylinders (G,) of sizes (G, 3):
    (G, N)."""
    out = np.empty(local.shape[:2])
    box = types == mujoco.mjtGeom.mjGEOM_BOX
    if box.any():
        q = np.abs(local[box]) - sizes[box][:, None, :]
        out[box] = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    cap = types == mujoco.mjtGeom.mjGEOM_CAPSULE
    if cap.any():
        loc = local[cap]
        z = np.clip(loc[..., 2], -sizes[cap][:, None, 1], sizes[cap][:, None, 1])
        out[cap] = np.linalg.norm(loc - np.stack([0 * z, 0 * z, z], -1), axis=-1) - sizes[cap][:, None, 0]
    cyl = types == mujoco.mjtGeom.mjGEOM_CYLINDER
    if cyl.any():
        loc = local[cyl]
        q = np.stack([np.linalg.norm(loc[..., :2], axis=-1) - sizes[cyl][:, None, 0],
                      np.abs(loc[..., 2]) - sizes[cyl][:, None, 1]], -1)
        out[cyl] = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    return out


_SDF_TYPES = (int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER))


def _surface_samples(gtype: int, size: np.ndarray, spacing: float) -> np.ndarray:
    """Points (n, 3) in a geom's frame on a lattice of ``spacing``, within one spacing inside its surface."""
    if gtype == mujoco.mjtGeom.mjGEOM_BOX:
        half = np.asarray(size, float)
    elif gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        half = np.array([size[0], size[0], size[0] + size[1]])
    else:
        raise ValueError(f"robot geoms must be boxes or capsules (sim.aloha), got geom type {gtype}")
    axes = [np.linspace(-h, h, max(2, int(np.ceil(2 * h / spacing)) + 1)) for h in half]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sd = _geom_sdf(np.array([gtype]), np.asarray(size, float)[None], pts[None])[0]
    return pts[(sd <= 1e-9) & (sd >= -spacing)]


@dataclasses.dataclass(frozen=True, eq=False)
class HeldTool:
    """A tool in one gripper as the robot knows it: the holding arm and the tool's geoms in that arm's gripper-link
    frame (its shape and the grasp it was handed; never its simulated pose).  arm: 'left' or 'right';
    types: (G,) MuJoCo geom types (box, capsule, cylinder); sizes: (G, 3) MuJoCo geom sizes;
    T_link_geom: (G, 4, 4) each geom's pose in the gripper link frame."""

    arm: str
    types: np.ndarray
    sizes: np.ndarray
    T_link_geom: np.ndarray

    def __post_init__(self):
        if self.arm not in aloha.ARMS:
            raise ValueError(f"arm must be one of {aloha.ARMS}, got {self.arm!r}")
        g = len(self.types)
        if np.shape(self.sizes) != (g, 3) or np.shape(self.T_link_geom) != (g, 4, 4) or g == 0:
            raise ValueError(f"a HeldTool needs G >= 1 geoms: types (G,), sizes (G, 3), T_link_geom (G, 4, 4); got "
                             f"{np.shape(self.types)}, {np.shape(self.sizes)}, {np.shape(self.T_link_geom)}")
        bad = set(int(t) for t in self.types) - set(_SDF_TYPES)
        if bad:
            raise ValueError(f"held tool geoms must be boxes, capsules or cylinders, got geom types {sorted(bad)}")


def held_tool(scene: AlohaScene, body: str, arm: str, T_link_body: np.ndarray) -> HeldTool:
    """The ``HeldTool`` of the scene's object body ``body`` held by ``arm`` with the grasp ``T_link_body`` (4, 4),
    the body's pose in the gripper link frame (a task's ``T_gripper_welded()``): every geom of that body as the
    scene's model defines it (its shape, not its simulated pose)."""
    m = scene.model
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    if b < 0:
        raise ValueError(f"body: {body!r} is not a body of the scene")
    geoms = np.nonzero(m.geom_bodyid == b)[0]
    if len(geoms) == 0:
        raise ValueError(f"body: {body!r} has no geoms")
    T = np.asarray(T_link_body, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_link_body must be a finite (4, 4) pose, got shape {T.shape}")
    T_body_geom = np.stack([host.pose(host.quat_to_mat(m.geom_quat[g]), m.geom_pos[g]) for g in geoms])
    return HeldTool(arm, m.geom_type[geoms].copy(), m.geom_size[geoms].copy(), T @ T_body_geom)


def task_held_tool(task, ts, arm: str | None) -> HeldTool | None:
    """The tool a task's actor holds from the start (``task.welded``, e.g. Hammer Nail's hammer) in ``arm``'s
    gripper; None for tasks without one or when ``arm`` is None.  task: a ``sim.tasks`` Task; ts: its TaskScene."""
    if task.welded is None or arm is None:
        return None
    return held_tool(ts.scene, task.welded, arm, task.T_gripper_welded())


class PerceivedChecker:
    """Robot contacts of believed configurations against the robot's own model, the table and ``occupancy``.

    scene: the task scene (its qpos layout; its objects' entries are ignored); calib: the robot's calibration
    (the believed right base places the second arm; the encoder readings map the physics' joints into
    believed ones); occupancy: the map (None = empty: robot + table only); config: the planners' settings;
    held: the tool a gripper holds (``HeldTool``), part of the robot for the captures' self-filter
    (``observed_points``).  Holds a scratch MjData (not thread-safe).  ``with_map`` and ``allow_near`` return
    new checkers sharing the compiled model.
    """

    world = "perceived"

    def __init__(self, scene: AlohaScene, calib: noise.Calibration, occupancy: OccupancyMap | None = None,
                 config: motion.MotionConfig = motion.MotionConfig(), *, held: HeldTool | None = None, _shared=None):
        if not isinstance(scene, AlohaScene):
            raise ValueError(f"scene must be a sim.aloha.AlohaScene, got {type(scene).__name__}")
        if occupancy is not None and not isinstance(occupancy, OccupancyMap):
            raise ValueError(f"occupancy must be an OccupancyMap or None, got {type(occupancy).__name__}")
        if held is not None and not isinstance(held, HeldTool):
            raise ValueError(f"held must be a HeldTool or None, got {type(held).__name__}")
        self.scene = scene
        self.calib = calib
        self.config = config
        self.held = held
        self.occupancy = OccupancyMap.empty() if occupancy is None else occupancy
        self._shared = self._compile(scene, calib) if _shared is None else _shared
        self._allowed = np.zeros(self.occupancy.config.shape, bool)
        self._refresh()

    # ---- construction
    @staticmethod
    def _compile(scene: AlohaScene, calib: noise.Calibration) -> dict:
        m = copy.copy(scene.model)
        labels = scene.labels
        part = [lab.split("/", 1)[1] if "/" in lab else "" for lab in labels]
        robot_label = np.array([p in _ROBOT_PARTS for p in part])
        gl = scene.geom_label
        is_robot = robot_label[gl] & (m.geom_contype == 2)
        is_table = np.array([labels[i] == "table" for i in gl])
        keep = is_robot | is_table
        # the robot knows itself and its table only: every other geom (task objects, occluders,
        # distractors) is off, whatever its pose in qpos
        m.geom_contype[~keep] = 0
        m.geom_conaffinity[~keep] = 0
        m.geom_conaffinity[is_robot] |= 2  # robot-robot contacts on, as sim.motion.CollisionChecker
        body_keep = np.unique(m.geom_bodyid[keep])
        off = np.setdiff1d(np.arange(m.nbody), body_keep)
        m.body_contype[off] = 0
        m.body_conaffinity[off] = 0
        m.body_conaffinity[np.unique(m.geom_bodyid[is_robot])] |= 2
        for arm in aloha.ARMS:  # the bases where the robot believes them
            T = host.to_matrix(calib.believed[arm].T_world_base)
            b = scene.base_body_id[arm]
            m.body_pos[b] = T[:3, 3]
            m.body_quat[b] = host.mat_to_quat(T[:3, :3])
        geoms = np.nonzero(is_robot)[0]
        grip = np.array([part[gl[g]] in _GRIPPER_PARTS for g in geoms])
        return dict(model=m, data=mujoco.MjData(m), robot=robot_label, geoms=geoms, gripper=grip,
                    types=m.geom_type[geoms].copy(), sizes=m.geom_size[geoms].copy(),
                    radius=m.geom_rbound[geoms].copy(), samples={})

    def with_map(self, occupancy: OccupancyMap) -> "PerceivedChecker":
        """The same robot with another map (the allowed region is reset)."""
        return PerceivedChecker(self.scene, self.calib, occupancy, self.config, held=self.held, _shared=self._shared)

    def with_config(self, config: motion.MotionConfig) -> "PerceivedChecker":
        out = PerceivedChecker(self.scene, self.calib, self.occupancy, config, held=self.held, _shared=self._shared)
        out._allowed = self._allowed
        out._refresh()
        return out

    def allow_near(self, points: np.ndarray, radius: float) -> "PerceivedChecker":
        """A checker on which the gripper may overlap occupied voxels within ``radius`` (m) of ``points`` (K, 3)
        (e.g. grasp keyframes or the reconstruction's object centre)."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        if not (radius >= 0 and np.all(np.isfinite(pts))):
            raise ValueError("allow_near needs finite points (K, 3) and radius >= 0")
        out = PerceivedChecker(self.scene, self.calib, self.occupancy, self.config, held=self.held,
                               _shared=self._shared)
        centres = (np.argwhere(np.ones(self.occupancy.config.shape, bool)) + 0.5) * self.occupancy.config.voxel \
            + np.asarray(self.occupancy.config.lo)
        near = np.zeros(len(centres), bool)
        for p in pts:
            near |= np.linalg.norm(centres - p, axis=1) <= radius
        out._allowed = self._allowed | near.reshape(self.occupancy.config.shape)
        out._refresh()
        return out

    def _refresh(self):
        occ = self.occupancy.occupied
        self._blocking = occ  # for every robot geom but the gripper's
        self._blocking_grip = occ & ~self._allowed
        # summed-volume tables: occupied voxels in a box in 8 lookups
        self._sat = _summed(self._blocking)
        self._sat_grip = _summed(self._blocking_grip)

    def _samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Per robot geom its geom-frame surface samples: (list of (n_g, 3))."""
        sp = 0.5 * self.occupancy.config.voxel
        cache = self._shared["samples"]
        if sp not in cache:
            cache[sp] = [_surface_samples(int(t), s, sp) for t, s in zip(self._shared["types"], self._shared["sizes"])]
        return cache[sp]

    # ---- belief <-> physics
    def planning_qpos(self, data: mujoco.MjData) -> np.ndarray:
        """The believed configuration (nq,) of the physics state ``data``: each arm's joints as its encoders
        read them (``noise.measured_joints``, clipped to the joint limits), the fingers as read; every other
        entry at the model's default (ignored: those geoms are off)."""
        sc = self.scene
        q = sc.model.qpos0.copy()
        for arm in aloha.ARMS:
            q[sc.arm_qpos_adr[arm]] = self.to_planning(arm, data.qpos[sc.arm_qpos_adr[arm]])
            q[sc.finger_qpos_adr[arm]] = data.qpos[sc.finger_qpos_adr[arm]]
        return q

    def to_planning(self, arm: str, q_true: np.ndarray) -> np.ndarray:
        """Joints (..., 6) of the physics as the robot believes them: the encoder readings."""
        q = np.asarray(noise.measured_joints(self.calib, arm, np.asarray(q_true, np.float32)), np.float64)
        return np.clip(q, aloha.JOINT_LIMITS[:, 0], aloha.JOINT_LIMITS[:, 1])

    def to_targets(self, arm: str, q_believed: np.ndarray) -> np.ndarray:
        """Believed joints (..., 6) (commanded readings) as the servo targets the physics takes (``robot.
        true_joints``)."""
        q = np.asarray(noise.command_to_true(self.calib, arm, np.asarray(q_believed, np.float32)), np.float64)
        return np.clip(q, aloha.JOINT_LIMITS[:, 0], aloha.JOINT_LIMITS[:, 1])

    # ---- the map from captures
    def observed_points(self, obs: Observation, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A capture's depth as world points (N, 3) through its reported pose, with invalid readings, the
        table and the robot (its geoms at the believed configuration ``qpos`` (nq,) of the capture, margin
        ``MapConfig.self_margin``) removed; and the camera centre of each (N, 3)."""
        c = self.occupancy.config
        s = c.pixel_stride
        depth = np.asarray(obs.depth, np.float64)[::s, ::s]
        cam = obs.camera
        v, u = np.mgrid[0:obs.depth.shape[0]:s, 0:obs.depth.shape[1]:s]
        ok = np.isfinite(depth) & (depth > 0) & (depth < c.max_depth)
        z = depth[ok]
        x = (u[ok] + 0.5 - float(cam.cx)) / float(cam.fx) * z
        y = (v[ok] + 0.5 - float(cam.cy)) / float(cam.fy) * z
        T = np.asarray(obs.T_world_cam_reported, np.float64)
        P = np.stack([x, y, z], 1) @ T[:3, :3].T + T[:3, 3]
        lo, hi = np.asarray(c.lo), np.asarray(c.hi)
        keep = np.all((P >= lo) & (P < hi), axis=1) & (P[:, 2] >= c.table_clearance + c.table_slope * z)
        P = P[keep]
        if len(P):
            P = P[self.robot_distance(P, qpos) > c.self_margin]
        return P.astype(np.float32), np.broadcast_to(T[:3, 3], P.shape).astype(np.float32)

    def add_capture(self, obs: Observation, qpos: np.ndarray) -> "PerceivedChecker":
        """This checker with ``obs`` integrated into its map (``qpos``: the believed configuration at the
        capture, ``planning_qpos`` of the physics then)."""
        return self.add_captures([obs], [qpos])

    def add_captures(self, observations, qposes) -> "PerceivedChecker":
        """``add_capture`` for several captures at once (one voxelisation)."""
        pts = [self.observed_points(o, q) for o, q in zip(observations, qposes)]
        if not pts:
            return self
        occ = self.occupancy.add(np.concatenate([p for p, _ in pts]), np.concatenate([o for _, o in pts]),
                                 views=len(pts))
        return self.with_map(occ)

    def robot_distance(self, points: np.ndarray, qpos: np.ndarray) -> np.ndarray:
        """(N,) m from world points (N, 3) to the nearest robot geom (and held tool geom) at believed
        configuration ``qpos`` (nq,) (negative inside)."""
        xpos, xmat = self._pose(qpos)
        sh = self._shared
        pts = np.asarray(points, np.float64)
        local = np.einsum("gij,gni->gnj", xmat, pts[None] - xpos[:, None, :])
        dist = _geom_sdf(sh["types"], sh["sizes"], local).min(0)
        if self.held is not None:
            # the tool's geoms ride on the holding arm's gripper link, posed by the same forward kinematics
            d, b = sh["data"], self.scene.model.body(f"{self.held.arm}/gripper_link").id
            T_link = host.pose(d.xmat[b].reshape(3, 3), d.xpos[b])
            T = T_link @ self.held.T_link_geom
            local = np.einsum("gij,gni->gnj", T[:, :3, :3], pts[None] - T[:, None, :3, 3])
            dist = np.minimum(dist, _geom_sdf(self.held.types, self.held.sizes, local).min(0))
        return dist

    def _pose(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m, d = self._shared["model"], self._shared["data"]
        qpos = np.asarray(qpos, np.float64)
        if qpos.shape != (m.nq,):
            raise ValueError(f"qpos must have shape ({m.nq},), got {qpos.shape}")
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        g = self._shared["geoms"]
        return d.geom_xpos[g].copy(), d.geom_xmat[g].reshape(-1, 3, 3).copy()

    # ---- the planners' interface
    def contacts(self, qpos: np.ndarray) -> list[tuple[str, str, float]]:
        """Robot contacts of a believed configuration: [(label1, label2, dist)].  Robot-robot and robot-table
        from MuJoCo (dist < -penetration_tol); robot-map as (robot label, 'occupancy', -voxel / 2): a geom
        surface sample in an occupied voxel (the gripper's outside the allowed region)."""
        sh = self._shared
        m, d = sh["model"], sh["data"]
        xpos, xmat = self._pose(qpos)
        mujoco.mj_collision(m, d)
        gl = self.scene.geom_label
        labels = self.scene.labels
        out = []
        for c in d.contact[: d.ncon]:
            if c.dist >= -self.config.penetration_tol:
                continue
            l1, l2 = int(gl[c.geom1]), int(gl[c.geom2])
            if sh["robot"][l1] or sh["robot"][l2]:
                out.append((labels[l1], labels[l2], float(c.dist)))
        if not self.occupancy.occupied.any():
            return out
        cfg = self.occupancy.config
        lo, vox, shape = np.asarray(cfg.lo), cfg.voxel, np.asarray(cfg.shape)
        r = sh["radius"][:, None]
        a = np.floor((xpos - r - lo) / vox).astype(np.int64)
        b = np.floor((xpos + r - lo) / vox).astype(np.int64) + 1
        grip = sh["gripper"]
        near = np.where(grip, _box_counts(self._sat_grip, a, b), _box_counts(self._sat, a, b)) > 0
        samples = self._samples()
        hit_labels = []
        for k in np.nonzero(near)[0]:
            occ = self._blocking_grip if grip[k] else self._blocking
            ijk = np.floor((samples[k] @ xmat[k].T + xpos[k] - lo) / vox).astype(np.int64)
            i = ijk[np.all((ijk >= 0) & (ijk < shape), axis=1)]
            if occ[i[:, 0], i[:, 1], i[:, 2]].any():
                lab = labels[gl[sh["geoms"][k]]]
                if lab not in hit_labels:
                    hit_labels.append(lab)
        out.extend((lab, "occupancy", -0.5 * vox) for lab in hit_labels)
        return out

    def in_collision(self, qpos: np.ndarray) -> bool:
        return len(self.contacts(qpos)) > 0


def _summed(occ: np.ndarray) -> np.ndarray:
    """Summed-volume table of a bool grid (X, Y, Z) -> (X+1, Y+1, Z+1) int32 (zero-padded in front)."""
    s = np.zeros(tuple(n + 1 for n in occ.shape), np.int32)
    s[1:, 1:, 1:] = occ.astype(np.int32).cumsum(0).cumsum(1).cumsum(2)
    return s


def _box_counts(sat: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Occupied voxels with index in [a, b) (G, 3) (clipped to the grid) from a summed-volume table: (G,)."""
    n = np.asarray(sat.shape) - 1
    a, b = np.clip(a, 0, n), np.clip(b, 0, n)
    b = np.maximum(a, b)
    (x0, y0, z0), (x1, y1, z1) = a.T, b.T
    return (sat[x1, y1, z1] - sat[x0, y1, z1] - sat[x1, y0, z1] - sat[x1, y1, z0]
            + sat[x0, y0, z1] + sat[x0, y1, z0] + sat[x1, y0, z0] - sat[x0, y0, z0])


def is_perceived(checker) -> bool:
    """Whether ``checker`` plans in the perceived world (else it is the simulator-truth checker)."""
    return isinstance(checker, PerceivedChecker)


__all__ = ["PLANNER_WORLDS", "HeldTool", "MapConfig", "OccupancyMap", "PerceivedChecker", "held_tool", "is_perceived",
           "task_held_tool"]
