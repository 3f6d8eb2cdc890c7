"""Private helpers shared by the task modules: scene extension through ``mujoco.MjSpec`` (slide-jointed
child bodies, welds, the key part's geom group) and the top-down grasp and arm-base poses the oracles use.

Why these exist here: ``aloha.build_scene`` inserts free or world-fixed primitive bodies only; the drawers
and the nail need slide joints under a free parent, the hammer and coin need a weld to the actor's gripper,
and the key-part visibility needs the key part in its own geom group (``KEY_GROUP``) so that
``render.SceneRenderer.geom_visibility`` can draw it alone.  Everything is added *after* ``build_scene``,
on a copy of its MJCF, and the scene's index tables are recomputed by name, so the robot model stays the
other module's business.  Stepping and pose reads are public in ``sim.control``; rendering is
``sim.render``.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import mujoco
import numpy as np

from obact_jax.geometry import host
from obact_jax.sim import aloha, textures

KEY_GROUP = 2  # geom group of key-part geoms (rendered alone for the visibility denominator)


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
    """What ``extend_scene`` added: weld equality ids per (object, arm), slide-joint qpos addresses."""

    weld_ids: dict
    joint_qpos_adr: dict  # child name -> qpos address of its slide joint


def extend_scene(
    scene: aloha.AlohaScene,
    children: Sequence[ChildBody] = (),
    welds: Sequence[tuple[str, np.ndarray]] = (),
    key_geoms: Sequence[str] = (),
) -> tuple[aloha.AlohaScene, Extension]:
    """A new AlohaScene with child bodies and inactive welds added, and the key part in ``KEY_GROUP``.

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
    return new, Extension(weld_ids=weld_ids, joint_qpos_adr=jadr)

