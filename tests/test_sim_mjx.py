"""The MJX variant (sim.mjx_model) and open-loop task execution on MJX (sim.tasks.rollout_mjx).

Fast tests build variants and trace tiny models only; the equality of task executions on MJX and on C
MuJoCo (the tolerance and why) is the slow ``test_mjx_task_execution_matches_mujoco``.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from obact_jax.sim import aloha, mjx_model
from obact_jax.sim.mjx_model import MjxConfig, build_mjx_model

_TINY = """<mujoco>
  <option cone="elliptic" impratio="10" timestep="0.002"/>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1" condim="{condim_floor}"/>
    <body name="box" pos="0 0 0.05"><freejoint/><geom type="box" size="0.05 0.04 0.05" condim="{condim_box}"/></body>
    <body name="ball" pos="0.3 0 0.05"><freejoint/><geom type="sphere" size="0.05" condim="3"/></body>
  </worldbody>
</mujoco>"""


def _tiny(condim_box=4, condim_floor=3):
    return mujoco.MjModel.from_xml_string(_TINY.format(condim_box=condim_box, condim_floor=condim_floor))


def test_config_and_scene_validation():
    for bad in (dict(cone="box"), dict(ls_iterations=0), dict(iterations=0), dict(cylinder_sides=4),
                dict(max_geom_pairs=0), dict(max_contact_points=-1)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            MjxConfig(**bad)
    with pytest.raises(ValueError, match="scene"):
        build_mjx_model("scene")
    with pytest.raises(ValueError, match="config"):
        build_mjx_model(aloha.build_scene(aloha.SceneConfig(table=False)), config={})


def test_prism_radius_straddles_the_cylinder():
    for n in (8, 16, 32):
        r = mjx_model.prism_radius(0.04, n)
        inner = r * np.cos(np.pi / n)
        np.testing.assert_allclose(np.sqrt(inner * r), 0.04, rtol=1e-12)
    assert mjx_model.prism_radius(0.04, 16) / 0.04 - 1 < 0.0098  # +-0.97 % at 16 sides


def test_variant_changes_only_colliders():
    """A cylinder becomes a prism mesh and the table a plane at its top; ids, inertias and the derived
    constants stay the C model's; the C model is untouched."""
    can = aloha.ObjectSpec("can", (aloha.GeomSpec("cylinder", (0.03, 0.05), pos=(0, 0, 0.05)),
                                   aloha.GeomSpec("cylinder", (0.01, 0.01), collide=False)), pos=(0.0, 0.5, 0.0))
    scene = aloha.build_scene(objects=[can])
    before = scene.model.geom_type.copy()
    mm = build_mjx_model(scene)
    m, c = mm.model, scene.model
    np.testing.assert_array_equal(c.geom_type, before)
    G = mujoco.mjtObj.mjOBJ_GEOM
    g0, g1, tab = (mujoco.mj_name2id(c, G, n) for n in ("can/g0", "can/g1", "table"))
    assert mm.prism_geoms == (g0,)
    assert m.geom_type[g0] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_type[g1] == mujoco.mjtGeom.mjGEOM_CYLINDER
    assert m.geom_type[tab] == mujoco.mjtGeom.mjGEOM_PLANE
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert abs(d.geom_xpos[tab][2]) < 1e-12  # the plane is the table top (z = 0)
    # the prism's vertices sit at the straddling radius, its height the cylinder's
    v = m.mesh_vert[m.mesh_vertadr[m.geom_dataid[g0]]:][:m.mesh_vertnum[m.geom_dataid[g0]]]
    np.testing.assert_allclose(np.linalg.norm(v[:, :2], axis=1), mjx_model.prism_radius(0.03, 16), rtol=1e-5)
    np.testing.assert_allclose(np.ptp(v[:, 2]), 0.1, rtol=1e-5)
    for f in ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_invweight0", "dof_invweight0",
              "geom_friction", "geom_solref", "geom_solimp", "geom_condim", "geom_contype", "geom_conaffinity"):
        np.testing.assert_allclose(getattr(m, f), getattr(c, f), rtol=1e-6, atol=1e-12, err_msg=f)
    assert m.opt.ls_iterations == 8 and c.opt.ls_iterations == 50
    assert m.opt.cone == c.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert build_mjx_model(scene, MjxConfig(cone="pyramidal")).model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL


def test_drawers_of_a_cabinet_are_excluded_pairs_only_when_apart():
    """Sibling bodies on parallel slides whose geoms are apart across the slide never touch: excluded."""
    from obact_jax.sim.tasks import TaskConfig, get_task

    ts = get_task("open_drawer").build(TaskConfig())
    pairs = mjx_model._separated_slide_siblings(ts.model)
    assert len(pairs) >= 1 and all(a.startswith("cabinet/drawer") and b.startswith("cabinet/drawer") for a, b in pairs)
    xml = """<mujoco><worldbody><body name="p"><freejoint/><geom type="box" size=".1 .1 .01"/>
      <body name="a" pos="0 0 .1"><joint type="slide" axis="1 0 0"/><geom type="box" size=".05 .05 .02"/></body>
      <body name="b" pos="0 0 .13"><joint type="slide" axis="1 0 0"/><geom type="box" size=".05 .05 .02"/></body>
      <body name="c" pos="0 0 .5"><joint type="slide" axis="0 1 0"/><geom type="box" size=".05 .05 .02"/></body>
      </body></worldbody></mujoco>"""
    got = mjx_model._separated_slide_siblings(mujoco.MjModel.from_xml_string(xml))
    assert got == []  # a and b overlap across the slide; c slides along another axis


def _context(m, qvel):
    """MJX solver context of model ``m`` at its initial pose with velocity ``qvel`` (jitted)."""
    from mujoco import mjx
    from mujoco.mjx._src import forward, solver

    mx = mjx.put_model(m)

    def f(qvel):
        d = mjx.make_data(mx).replace(qvel=qvel)
        d = forward.fwd_position(mx, d)
        d = forward.fwd_velocity(mx, d)
        d = forward.fwd_actuation(mx, d)
        d = forward.fwd_acceleration(mx, d)
        with mjx_model._solver_patch(False):
            ctx = solver.Context.create(mx, d.replace(qacc=d.qacc_smooth))
        a = solver._update_gradient(mx, d, ctx)
        with mjx_model._solver_patch(True):
            b = solver._update_gradient(mx, d, ctx)
        return a.Mgrad, b.Mgrad, jnp.abs(ctx.h).max()

    return jax.jit(f)(jnp.asarray(qvel, jnp.float32))


@pytest.mark.parametrize("condim_box", [3, 4, 6])
def test_fast_elliptic_hessian_matches_mjx(condim_box):
    """The per-contact Hessian equals MJX's dense one, with sliding (middle-zone) cones active."""
    m = _tiny(condim_box=condim_box)
    m.qpos0[[2, 9]] = 0.049  # slightly into the floor: the contacts are active
    qvel = np.zeros(m.nv)
    qvel[[0, 6]] = 0.5  # sliding: the friction cones are in their middle zone (non-zero cone Hessians)
    qvel[5] = 2.0
    orig, fast, hmax = _context(m, qvel)
    assert float(hmax) > 0
    np.testing.assert_allclose(np.asarray(fast), np.asarray(orig), rtol=2e-4, atol=1e-5 * float(jnp.abs(orig).max()))
    assert mjx_model._mjx_solver()._update_gradient is mjx_model._ORIG_UPDATE_GRADIENT  # restored


def test_contact_overflow_flags_a_full_cap():
    """A box resting on the floor touches with 4 contacts: a cap of 2 keeps 2 touching ones (flagged),
    a cap of 8 keeps all and the untouching ball's (not flagged)."""
    from mujoco import mjx

    for cap, want in ((2, True), (8, False)):
        spec = mujoco.MjSpec.from_string(_TINY.format(condim_box=3, condim_floor=3))
        spec.add_numeric(name="max_contact_points", data=[float(cap)])
        m = spec.compile()
        m.qpos0[2] = 0.0495
        mx = mjx.put_model(m)
        cfg = MjxConfig(max_contact_points=cap, max_geom_pairs=None)
        mm = mjx_model.MjxModel(m, mx, cfg, (), mjx_model._cap_checks(m, mx, cfg))
        d = jax.jit(lambda: mm.step(mjx.make_data(mx)))()
        assert bool(d[1]) == want, cap


@pytest.mark.slow
def test_mjx_task_execution_matches_mujoco():
    """Open-loop executions (each task's oracle, 2 scenes) on MJX equal C MuJoCo's within tolerance, and the
    traced form (a video's states) films the same motion.

    Tolerance: success and stability agree on every episode; the object's final position within 10 mm and
    progress within 0.1; the traces have the same frames and the robot's joints in them agree to 2 mrad.
    Why: MJX differs from the C model by float32 arithmetic, 16-sided prisms for cylinders (+-0.97 % radius),
    a plane table and an 8-step line search, and grasp / release / insertion events amplify any such
    difference.  On these scenes (no occluders) MJX lands within 0.01 mm of C; on scenes where the oracle's
    contacts are chaotic, C MuJoCo itself, started from the state rounded to float32, moves the mug by up to
    75 mm, and MJX stays within that spread with every success agreeing
    (``benchmarks/mjx_equality.py``, benchmarks/measured/2026-12-18/README.md).  Success agreement is the
    criterion that matters to the records; the position bound catches an execution that went elsewhere.
    """
    from obact_jax.sim.tasks import TASKS, TaskConfig
    from obact_jax.sim.tasks.rollout import ExecutionJob, execute_many_mjx, execute_many_traced

    for name, cls in TASKS.items():
        task = cls()
        tc = TaskConfig()
        ts = task.build(tc)
        jc, jm = [], []
        for seed in (0, 1):
            st = task.randomise(seed, tc)
            tr = task.oracle(ts, st)
            jc.append(ExecutionJob(task, ts, st, tr, task.reset(ts, st)))
            jm.append(ExecutionJob(task, ts, st, tr, task.reset(ts, st)))
        (c_runs, c_traces) = execute_many_traced(jc, every=5)
        for (rc, dc), e in zip(c_runs, execute_many_mjx(jm)):
            assert e.fallback is None, (name, e.fallback)
            assert e.result.success == rc.success and e.result.stable == rc.stable, name
            assert abs(e.result.progress - rc.progress) <= 0.1, name
            pc, pm = task.object_pose(ts, dc), task.object_pose(ts, e.data)
            assert np.linalg.norm(pc[:3, 3] - pm[:3, 3]) < 0.010, name
        if name == "pick_mug":  # the traced MJX runner, once
            arms = np.concatenate([ts.scene.arm_qpos_adr[a] for a in ("left", "right")])
            jt = [ExecutionJob(j.task, j.ts, j.state, j.traj, task.reset(ts, j.state)) for j in jm]
            (m_runs, m_traces) = execute_many_traced(jt, every=5, physics="mjx")
            for (rc, _), (rm, _), tc_, tm in zip(c_runs, m_runs, c_traces, m_traces):
                assert rm.success == rc.success and tm.shape == tc_.shape, name
                np.testing.assert_allclose(tm[:, arms], tc_[:, arms], rtol=0, atol=2e-3)


def test_cholesky_solve_without_lapack():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(7, 16, 16))
    a = a @ np.transpose(a, (0, 2, 1)) + 16 * np.eye(16)
    b = rng.normal(size=(7, 16))
    x = jax.jit(jax.vmap(mjx_model._cholesky_solve))(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, b[..., None])[..., 0], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="lapack"):
        MjxConfig(lapack=False, fast_elliptic_hessian=False)
    scene = aloha.build_scene(aloha.SceneConfig(table=False))
    assert build_mjx_model(scene, MjxConfig(lapack=False)).model.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
