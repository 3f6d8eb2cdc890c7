"""Private helpers shared by the task modules: scene extension through
``mujoco.MjSpec`` (slide-jointed child bodies, welds, a movable view camera), stepping with position
targets, and segmentation/RGB-D rendering with ``mujoco.Renderer``.

Why these exist here: ``aloha.build_scene`` inserts free or world-fixed primitive bodies only; the drawers
and the nail need slide joints under a free parent, the hammer and coin need a weld to the actor's gripper,
and the visibility tests need a camera at an arbitrary pose.  Everything is added *after* ``build_scene``,
on a copy of its MJCF, and the scene's index tables are recomputed by name, so the robot model stays the
other module's business.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Sequence

import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.sim import aloha, textures

VIEW_BODY = "tasks_view"  # mocap body carrying the free view camera
VIEW_CAMERA = "tasks_view/cam"
KEY_GROUP = 2  # geom group of key-part geoms (rendered alone for the visibility denominator)
VIEW_FOVY = 58.0  # D405-like vertical field of view, as the wrist cameras


def top_down_rotation(closing_dir, forward_dir) -> np.ndarray:
    """R_world_ee of a top-down grasp: approach (ee x) straight down, fingers closing along
    ``closing_dir`` (ee y, horizontal), sign chosen so ee z points along ``forward_dir`` (away from
    the arm base: the wrist's natural side)."""
    x = np.array([0.0, 0.0, -1.0])
    y = np.array([closing_dir[0], closing_dir[1], 0.0], float)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    if np.dot(z[:2], np.asarray(forward_dir, float)[:2]) < 0:
        y, z = -y, -z
    return np.stack([x, y, z], axis=1)


def base_pose_np(arm: str) -> np.ndarray:
    """T_world_base of an arm (4, 4) from the scene builder's constants."""
    return host.pose(host.quat_to_mat(aloha.BASE_QUAT[arm]), aloha.BASE_POS[arm])


# --------------------------------------------------------------------------------------------------
# Scene extension
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ChildBody:
    """A body under a task object, on a slide joint (or fixed when ``axis`` is None).

    parent: body name (a task object); name: child name (its geoms are named ``<object>/<name>_g<i>`` so
    they carry the object's segmentation label); pos/quat in the parent frame; axis: slide axis in the
    child frame; range (m); frictionloss (N) and damping (N s/m) of the joint.
    """

    parent: str
    name: str
    geoms: tuple[aloha.GeomSpec, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    axis: tuple[float, float, float] | None = (1.0, 0.0, 0.0)
    range: tuple[float, float] = (0.0, 0.1)
    frictionloss: float = 0.0
    damping: float = 0.0
    armature: float = 0.0  # kg of reflected inertia; keeps the soft friction-loss constraint from creeping


_GEOM_ENUM = {
    "box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
}


def _add_geom(spec, body, name: str, g: aloha.GeomSpec, textured: bool) -> None:
    size = list(g.size) + [0.0] * (3 - len(g.size))
    kw = dict(name=name, type=_GEOM_ENUM[g.type], size=size, pos=list(g.pos), quat=list(g.quat),
              rgba=list(g.rgba), friction=list(g.friction))
    geom = body.add_geom(**kw)
    if textured and g.material is None:  # the same procedural texture as aloha.objects_to_mjcf gives
        spec.add_texture(name=f"{name}/tex", type=mujoco.mjtTexture.mjTEXTURE_CUBE,
                         file=textures.texture_file(name), gridsize=list(textures.GRID_SIZE),
                         gridlayout=textures.GRID_LAYOUT)
        mat = spec.add_material(name=f"{name}/mat")
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{name}/tex"
        geom.material = f"{name}/mat"
    if g.mass is not None:
        geom.mass = g.mass
    if g.collide:
        geom.contype, geom.conaffinity, geom.condim = 1, 1, 4
    else:
        geom.contype, geom.conaffinity = 0, 0


@dataclasses.dataclass(frozen=True, eq=False)
class Extension:
    """What ``extend_scene`` added: view camera and mocap ids, weld equality ids per (object, arm)."""

    view_camera_id: int
    view_mocap_id: int
    weld_ids: dict
    joint_qpos_adr: dict  # child name -> qpos address of its slide joint


def extend_scene(
    scene: aloha.AlohaScene,
    children: Sequence[ChildBody] = (),
    welds: Sequence[tuple[str, np.ndarray]] = (),
    key_geoms: Sequence[str] = (),
) -> tuple[aloha.AlohaScene, Extension]:
    """A new AlohaScene with child bodies, inactive welds and a mocap view camera added.

    welds: (object name, T_gripperlink_object (4, 4)) -- one inactive weld per arm is added for each, so
    the actor (chosen per episode) activates its own through ``data.eq_active``; contacts between the
    object and both grippers are excluded (the weld holds it, not the pads).
    key_geoms: geom names put in ``KEY_GROUP`` so the key part can be rendered alone.
    """
    spec = mujoco.MjSpec.from_string(scene.xml)
    for c in children:
        parent = spec.body(c.parent)
        if parent is None:
            raise ValueError(f"children: parent body {c.parent!r} is not in the scene")
        body = parent.add_body(name=f"{c.parent}/{c.name}", pos=list(c.pos), quat=list(c.quat))
        if c.axis is not None:
            body.add_joint(name=f"{c.parent}/{c.name}/slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=list(c.axis),
                           range=list(c.range), frictionloss=c.frictionloss, damping=c.damping,
                           armature=c.armature)
        for i, g in enumerate(c.geoms):
            _add_geom(spec, body, f"{c.parent}/{c.name}_g{i}", g, scene.config.textured)
    for obj, T_gl_obj in welds:
        T_obj_gl = host.inv(np.asarray(T_gl_obj, float))
        for arm in aloha.ARMS:
            data = np.zeros(12)
            data[3:6] = T_obj_gl[:3, 3]
            data[6:10] = host.mat_to_quat(T_obj_gl[:3, :3])
            data[10] = 1.0
            spec.add_equality(name=f"{obj}/weld_{arm}", type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                              name1=obj, name2=f"{arm}/gripper_link", data=data, active=False,
                              solref=[0.004, 1.0])
            for link in ("gripper_link", "left_finger_link", "right_finger_link"):
                spec.add_exclude(bodyname1=obj, bodyname2=f"{arm}/{link}")
    for name in key_geoms:
        g = spec.geom(name)
        if g is None:
            raise ValueError(f"key_geoms: geom {name!r} is not in the scene")
        g.group = KEY_GROUP
    vb = spec.worldbody.add_body(name=VIEW_BODY, mocap=True, pos=[0.0, 0.0, 2.0])
    vb.add_camera(name=VIEW_CAMERA, fovy=VIEW_FOVY)
    model = spec.compile()
    xml = spec.to_xml()

    def nid(kind, name):
        i = mujoco.mj_name2id(model, kind, name)
        if i < 0:
            raise ValueError(f"{name!r} missing from the extended model")
        return i

    J, B, G = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM
    old_label = {}
    for g in range(scene.model.ngeom):
        old_label[mujoco.mj_id2name(scene.model, G, g) or f"#{g}"] = int(scene.geom_label[g])
    obj_label = {o.name: scene.labels.index(o.label or o.name) for o in scene.objects}
    geom_label = np.zeros(model.ngeom, np.int32)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, G, g) or ""
        if name in old_label:
            geom_label[g] = old_label[name]
        else:
            geom_label[g] = obj_label.get(name.split("/", 1)[0], 0)
    arm_qpos, arm_qvel, fing, ctrl, cams, ees, bases = {}, {}, {}, {}, {}, {}, {}
    for a in aloha.ARMS:
        ids = [nid(J, f"{a}/{j}") for j in aloha.JOINT_NAMES]
        arm_qpos[a] = np.array([model.jnt_qposadr[i] for i in ids])
        arm_qvel[a] = np.array([model.jnt_dofadr[i] for i in ids])
        fing[a] = np.array([model.jnt_qposadr[nid(J, f"{a}/left_finger")], model.jnt_qposadr[nid(J, f"{a}/right_finger")]])
        ctrl[a] = np.array([nid(mujoco.mjtObj.mjOBJ_ACTUATOR, f"{a}/{j}") for j in (*aloha.JOINT_NAMES, "gripper")])
        cams[f"{a}/wrist"] = nid(mujoco.mjtObj.mjOBJ_CAMERA, f"{a}/wrist")
        ees[a] = nid(mujoco.mjtObj.mjOBJ_SITE, f"{a}/ee")
        bases[a] = nid(B, f"{a}/base_link")
    obj_qpos, obj_body = {}, {}
    for o in scene.objects:
        obj_body[o.name] = nid(B, o.name)
        obj_qpos[o.name] = int(model.jnt_qposadr[nid(J, f"{o.name}/free")]) if o.free else -1
    new = dataclasses.replace(
        scene, model=model, xml=xml, geom_label=geom_label, arm_qpos_adr=arm_qpos, arm_qvel_adr=arm_qvel,
        finger_qpos_adr=fing, arm_ctrl_adr=ctrl, object_qpos_adr=obj_qpos, object_body_id=obj_body,
        camera_id=cams, ee_site_id=ees, base_body_id=bases,
    )
    weld_ids = {}
    for obj, _ in welds:
        for a in aloha.ARMS:
            weld_ids[(obj, a)] = nid(mujoco.mjtObj.mjOBJ_EQUALITY, f"{obj}/weld_{a}")
    jadr = {}
    for c in children:
        if c.axis is not None:
            jadr[c.name] = int(model.jnt_qposadr[nid(J, f"{c.parent}/{c.name}/slide")])
    ext = Extension(
        view_camera_id=nid(mujoco.mjtObj.mjOBJ_CAMERA, VIEW_CAMERA),
        view_mocap_id=int(model.body_mocapid[nid(B, VIEW_BODY)]),
        weld_ids=weld_ids, joint_qpos_adr=jadr,
    )
    return new, ext


# --------------------------------------------------------------------------------------------------
# Stepping
# --------------------------------------------------------------------------------------------------
def gripper_target(opening) -> np.ndarray:
    """Normalised gripper command (0 closed .. 1 open) -> finger joint target (m) in aloha.FINGER_RANGE."""
    o = np.clip(np.asarray(opening, np.float64), 0.0, 1.0)
    lo, hi = aloha.FINGER_RANGE
    return lo + o * (hi - lo)


def gripper_opening(target) -> np.ndarray:
    """Inverse of ``gripper_target``."""
    lo, hi = aloha.FINGER_RANGE
    return (np.asarray(target, np.float64) - lo) / (hi - lo)


def control_step(scene: aloha.AlohaScene, data: mujoco.MjData, ctrl: np.ndarray) -> None:
    """One 50 Hz control step: hold the position targets ``ctrl`` (nu,) for n_substeps physics steps."""
    data.ctrl[:] = ctrl
    mujoco.mj_step(scene.model, data, nstep=scene.config.n_substeps)


def ee_pose_world(scene: aloha.AlohaScene, data: mujoco.MjData, arm: str) -> np.ndarray:
    """(4, 4) world pose of an arm's ee site (from the last mj_forward / mj_step)."""
    sid = scene.ee_site_id[arm]
    return host.pose(data.site_xmat[sid].reshape(3, 3), data.site_xpos[sid])


def body_pose(model_or_scene, data: mujoco.MjData, body_id: int) -> np.ndarray:
    return host.pose(data.xmat[body_id].reshape(3, 3), data.xpos[body_id])


# --------------------------------------------------------------------------------------------------
# Rendering (mujoco.Renderer, EGL headless)
# --------------------------------------------------------------------------------------------------
_RENDERERS: dict = {}


def _renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    """One cached renderer per (model, size); the cache holds the model so its id stays unique."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    key = (id(model), width, height)
    hit = _RENDERERS.get(key)
    if hit is not None and hit[1] is model:
        return hit[0]
    if len(_RENDERERS) >= 8:
        for r, _ in _RENDERERS.values():
            r.close()
        _RENDERERS.clear()
    r = mujoco.Renderer(model, height=height, width=width)
    _RENDERERS[key] = (r, model)
    return r


def set_view_camera(ext: Extension, data: mujoco.MjData, T_world_cam_cv: np.ndarray) -> None:
    """Place the free view camera at an OpenCV pose (MuJoCo cameras look down -z, y up)."""
    R_gl = T_world_cam_cv[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    data.mocap_pos[ext.view_mocap_id] = T_world_cam_cv[:3, 3]
    data.mocap_quat[ext.view_mocap_id] = host.mat_to_quat(R_gl)


def render(model: mujoco.MjModel, data: mujoco.MjData, camera: int, width: int, height: int,
           rgb: bool = True, depth: bool = True, seg: bool = True, only_group: int | None = None) -> dict:
    """Render from camera id: rgb (H, W, 3) uint8, depth (H, W) float32 metres, seg (H, W) int32 geom id
    (-1 background).  only_group: draw only that geom group (key part alone)."""
    r = _renderer(model, width, height)
    opt = mujoco.MjvOption()
    if only_group is not None:
        opt.geomgroup[:] = 0
        opt.geomgroup[only_group] = 1
    out = {}
    r.update_scene(data, camera=camera, scene_option=opt)
    if rgb:
        out["rgb"] = r.render().copy()
    if depth:
        r.enable_depth_rendering()
        out["depth"] = r.render().astype(np.float32)
        r.disable_depth_rendering()
    if seg:
        r.enable_segmentation_rendering()
        s = r.render()
        r.disable_segmentation_rendering()
        ids = s[..., 0].astype(np.int32)
        ids[s[..., 1] != int(mujoco.mjtObj.mjOBJ_GEOM)] = -1
        out["seg"] = ids
    return out


def key_visibility(model, data, camera: int, key_ids: np.ndarray, width: int = 128, height: int = 96) -> tuple[float, int]:
    """Fraction of the key part's pixels that are visible from ``camera``: pixels of key geoms in the full
    render over pixels of the key geoms rendered alone.  Returns (fraction, alone pixel count)."""
    full = render(model, data, camera, width, height, rgb=False, depth=False)["seg"]
    alone = render(model, data, camera, width, height, rgb=False, depth=False, only_group=KEY_GROUP)["seg"]
    n_alone = int(np.isin(alone, key_ids).sum())
    if n_alone == 0:
        return 0.0, 0
    n_vis = int((np.isin(full, key_ids) & np.isin(alone, key_ids)).sum())
    return n_vis / n_alone, n_alone
