"""What the viewer draws, as plain arrays (no viser here, so it is testable alone): the Gaussians as
centres, covariances, colours and opacities; the robot's links as triangle meshes at a ``RobotPose``; the
colour of each camera by role and score."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from obact_jax.viewer.data import ARMS, RobotPose, ViewerCamera

# role -> RGB 0..255 (candidates are coloured by score instead)
ROLE_COLOURS = {"exploration": (40, 110, 255), "initial": (255, 200, 0), "refined": (230, 0, 230),
                "reached": (0, 200, 60), "demo": (230, 30, 30), "demo_truth": (120, 0, 0)}
ACTOR_COLOUR = (255, 130, 0)  # the actor's exploration views (the observer's take the role colour)
INFEASIBLE_COLOUR = (150, 150, 150)
# a perceptually ordered ramp (viridis' end points and middle), low score -> high score
_RAMP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float64)


@dataclasses.dataclass(frozen=True, eq=False)
class SplatArrays:
    """Gaussians as a splat renderer takes them: centres (N, 3), covariances (N, 3, 3), rgb (N, 3) in
    [0, 1], opacity (N, 1) in (0, 1); all in the reconstruction frame, float32."""

    centres: np.ndarray
    covariances: np.ndarray
    rgb: np.ndarray
    opacity: np.ndarray


def splat_arrays(gaussians) -> SplatArrays:
    """``SplatArrays`` of a ``splat.Gaussians`` (colour from the degree-0 SH term: the view-independent
    colour)."""
    from obact_jax.geometry.host import quat_to_mat
    from obact_jax.splat.gaussians import SH_C0
    q = np.asarray(gaussians.quats, np.float64)
    R = quat_to_mat(q / np.linalg.norm(q, axis=-1, keepdims=True))
    s2 = np.exp(2.0 * np.asarray(gaussians.log_scales, np.float64))
    cov = np.einsum("nij,nj,nkj->nik", R, s2, R)
    rgb = np.clip(np.asarray(gaussians.sh, np.float64)[:, 0, :] * SH_C0 + 0.5, 0.0, 1.0)
    op = 1.0 / (1.0 + np.exp(-np.asarray(gaussians.opacity_logits, np.float64)))
    return SplatArrays(np.asarray(gaussians.means, np.float32), cov.astype(np.float32), rgb.astype(np.float32),
                       op[:, None].astype(np.float32))


def score_colour(score: float, lo: float, hi: float) -> tuple[int, int, int]:
    """RGB 0..255 of ``score`` on the ramp from ``lo`` (dark) to ``hi`` (bright)."""
    t = 0.5 if not hi > lo else float(np.clip((score - lo) / (hi - lo), 0.0, 1.0))
    x = t * (len(_RAMP) - 1)
    i = min(int(x), len(_RAMP) - 2)
    c = (1 - (x - i)) * _RAMP[i] + (x - i) * _RAMP[i + 1]
    return tuple(int(round(v)) for v in c)


def camera_colour(cam: ViewerCamera, score_range: tuple[float, float], observer: str = "") -> tuple[int, int, int]:
    """A camera's frustum colour: candidates by score (grey when infeasible or unscored), the actor's
    exploration views orange, every other role its ``ROLE_COLOURS``."""
    if cam.role == "candidate":
        if not cam.feasible or cam.score is None:
            return INFEASIBLE_COLOUR
        return score_colour(cam.score, *score_range)
    if cam.role == "exploration" and observer and cam.arm != observer:
        return ACTOR_COLOUR
    return ROLE_COLOURS[cam.role]


def score_range(cameras) -> tuple[float, float]:
    """(lowest, highest) score of the feasible scored candidates ((0, 1) when there are none)."""
    s = [c.score for c in cameras if c.role == "candidate" and c.feasible and c.score is not None]
    return (min(s), max(s)) if s else (0.0, 1.0)


@dataclasses.dataclass(frozen=True, eq=False)
class LinkMesh:
    """One robot geom as a world-frame triangle mesh: vertices (V, 3), faces (F, 3) int, rgb 0..255."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    rgb: tuple


@functools.cache
def _robot_scene():
    from obact_jax.sim import aloha
    return aloha.build_scene()


def robot_meshes(pose: RobotPose) -> list[LinkMesh]:
    """The arms' geoms (links, grippers, wrist cameras) of the simulator's ALOHA model posed at ``pose``,
    as world-frame meshes (boxes, capsules, cylinders, spheres; the table is left out)."""
    import mujoco
    import trimesh

    scene = _robot_scene()
    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.home_qpos()
    for a in ARMS:
        d.qpos[scene.arm_qpos_adr[a]] = pose.joints[a]
        d.qpos[scene.finger_qpos_adr[a]] = pose.fingers[a]
    mujoco.mj_kinematics(m, d)
    G = mujoco.mjtGeom
    out = []
    for g in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name.split("/", 1)[0] not in ARMS:
            continue
        t, size = int(m.geom_type[g]), m.geom_size[g]
        if t == G.mjGEOM_BOX:
            mesh = trimesh.creation.box(extents=2.0 * size)
        elif t == G.mjGEOM_CAPSULE:
            mesh = trimesh.creation.capsule(height=2.0 * size[1], radius=size[0], count=[12, 12])
        elif t == G.mjGEOM_CYLINDER:
            mesh = trimesh.creation.cylinder(radius=size[0], height=2.0 * size[1], sections=16)
        elif t == G.mjGEOM_SPHERE:
            mesh = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
        else:  # nothing else is in the arms' model; skip rather than draw a wrong shape
            continue
        R = d.geom_xmat[g].reshape(3, 3)
        v = np.asarray(mesh.vertices) @ R.T + d.geom_xpos[g]
        rgb = tuple(int(round(255 * c)) for c in m.geom_rgba[g][:3])
        out.append(LinkMesh(name.replace("/", "_"), v.astype(np.float32), np.asarray(mesh.faces, np.int32), rgb))
    return out


def render_camera(data, gaussians, cam: ViewerCamera) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1]: ``gaussians`` (reconstruction frame, placed by ``data.T_world_recon``)
    rendered by ``splat.render`` at ``cam`` (its world pose and intrinsics): the 3DGS picture at any camera."""
    from obact_jax import splat
    from obact_jax.geometry import host
    from obact_jax.geometry.se3 import Sim3
    from obact_jax.active.pipeline import PipelineConfig

    T_world_recon = Sim3(np.asarray(data.T_world_recon, np.float32))
    T_recon_cam = T_world_recon.inverse().transform_pose(host.to_se3(cam.T_world_cam))
    out = splat.render(gaussians, cam.intrinsics.camera(), T_recon_cam.inverse(),
                       config=PipelineConfig().render)  # as the pipeline renders
    return np.clip(np.asarray(out.rgb, np.float32), 0.0, 1.0)


__all__ = ["ACTOR_COLOUR", "INFEASIBLE_COLOUR", "LinkMesh", "ROLE_COLOURS", "SplatArrays", "camera_colour",
           "render_camera", "robot_meshes", "score_colour", "score_range", "splat_arrays"]
