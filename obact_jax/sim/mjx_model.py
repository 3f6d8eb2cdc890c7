"""The MJX variant of a scene: the model MJX steps, how it differs from the MuJoCo C model, and why.

MJX (the JAX MuJoCo) has a fixed-shape pipeline: every candidate geom pair is collided every step and every
contact slot is a constraint row whether it touches or not, and under ``vmap`` its loops with a batched exit
test run the slowest environment's iteration count for all.  The C model of ``aloha.build_scene`` as it is
ran 8-36 env-steps/s under MJX on the 2-core CPU (issue 26).  Profile of one vmapped physics step, batch 16,
the bare-table scene (52 contact slots), 2026-12-17 on this CPU (loaded): 5.4 ms per env, of which the
constraint solver 4.9 ms.  The causes and what this module does about each:

1. **The elliptic cone's Newton Hessian** (MJX ``solver._update_gradient``) is built as a dense
   (nefc x nefc) matrix with one scatter per contact, then J^T C J: O(nefc^2 nv) per solver iteration,
   with nefc-squared memory per environment (the super-linear slowdown with the batch, and 2 GB at batch
   16k).  ``fast_elliptic_hessian`` swaps in the same sum computed per contact
   (sum_c J_c^T H_c J_c over the 3-6 rows of each cone: O(ncon 36 nv^2)) while MJX's step is traced.
   Same mathematics; ``tests/test_sim_mjx.py`` checks it against MJX's own to float32 rounding.
   (The cone blocks are summed as broadcasts: a batched dot of 6 x 6 blocks is one tiny GEMM per block on
   the CPU.)  The elliptic solver step then costs 1.3-1.6x the pyramidal one, from about 10x.
2. **Line search iterations**: MJX runs its line search as a scan of ``ls_iterations`` steps with a
   ``cond`` that, under ``vmap``, executes every step for everyone.  The scene's 50 (a maximum for C
   MuJoCo, which exits early) became 50 evaluations per Newton iteration.  ``ls_iterations`` 8 here: the
   Newton iterations still exit on the scene's tolerance, so the solution is converged either way.
3. **Contact slots that never touch**: robot links against the table box, and in the task scenes every
   robot geom against every object geom (90-640 candidate pairs, each box pair 4 contact slots).  MJX's own
   broad phase (``max_geom_pairs``: per collision-function group, the k pairs nearest by bounding sphere)
   and contact cap (``max_contact_points``: per condim group the k deepest contacts) bound the work.  They
   are exact while no more than k pairs / contacts of a group can touch; ``contact_overflow`` flags a step
   where that may have failed (more than k pairs with overlapping bounding spheres, or all k kept contacts
   touching), so a run that relied on a dropped contact is reported, never silently wrong.
4. **The table box** would win every bounding-sphere contest (its sphere is 1 m across), so it is a plane
   at the same height here (planes are outside MJX's broad phase and always collided).  The table top is
   1.8 x 0.9 m; an object leaving it has failed its task anyway.  Likewise the drawers of a cabinet (sibling
   bodies on parallel slides, apart across the slide: they can never touch, and C MuJoCo finds no contact
   between them) are excluded pairs here, since their bounding spheres overlap for good.

The caps' defaults (48 pairs, 48 contacts) come from C MuJoCo on the variants running every task's oracle
with occluders and distractors (2026-12-17): at most 40 box-box pairs of a group had overlapping bounding
spheres at once, and at most 33 condim-4 contacts touched at once.

What MJX lacks: a cylinder-box collider.  **Cylinders become convex prisms** (``cylinder_sides`` faces
around, radius chosen so the prism's inscribed and circumscribed radii straddle the cylinder's by the same
factor: 16 sides, +-0.97 %, 0.4 mm on the 4 cm mug), collided with MJX's convex-convex separating-axis
routine.  Capsules were the other option; a capsule has rounded ends, so a mug or a coin on a capsule
would not stand on the table.

Everything else is the C model's: geom ids, bodies, joints, actuators, equalities, friction, solref /
solimp, timestep, integrator and the solver's tolerance.  Bodies keep the C model's masses and inertias
(``mj_setConst`` then recomputes the derived constants), so only the collision shapes differ.  The
friction cone defaults to the C model's (elliptic); ``cone='pyramidal'`` is about 2x faster in MJX and is
a physics change (what mujoco_playground's ALOHA uses), so it is never the default.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from obact_jax.sim import aloha

_CONES = ("elliptic", "pyramidal")


@dataclasses.dataclass(frozen=True)
class MjxConfig:
    """How the MJX variant differs from the C model (module docstring says why).

    cone: None (the C model's), 'elliptic' or 'pyramidal' (a physics change).  ls_iterations: line search
    steps per Newton iteration (all of them run under vmap).  iterations: None (the C model's maximum;
    Newton exits early) or a cap.  plane_table: the table box as a plane at its top.  cylinder_sides:
    faces around the convex prism that replaces each colliding cylinder (>= 6).  max_geom_pairs /
    max_contact_points: MJX's broad-phase and contact caps (None: no cap).  fast_elliptic_hessian: build
    the elliptic cone's Newton Hessian per contact (same result, see the module docstring).  lapack: False
    factors the Newton Hessian in jnp and the mass matrix with MJX's sparse (jnp) path, no LAPACK call:
    jaxlib's CPU LAPACK deadlocks when two XLA CPU devices call it at once (``AlohaEnv`` sets it when it
    splits a batch over several CPU devices).
    """

    cone: str | None = None
    ls_iterations: int = 8
    iterations: int | None = None
    plane_table: bool = True
    cylinder_sides: int = 16
    max_geom_pairs: int | None = 48
    max_contact_points: int | None = 48
    fast_elliptic_hessian: bool = True
    lapack: bool = True

    def __post_init__(self):
        if self.cone is not None and self.cone not in _CONES:
            raise ValueError(f"cone must be None or one of {_CONES}, got {self.cone!r}")
        if not (isinstance(self.ls_iterations, int) and self.ls_iterations >= 1):
            raise ValueError(f"ls_iterations must be an int >= 1, got {self.ls_iterations!r}")
        if self.iterations is not None and not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"iterations must be None or an int >= 1, got {self.iterations!r}")
        if not (isinstance(self.cylinder_sides, int) and self.cylinder_sides >= 6):
            raise ValueError(f"cylinder_sides must be an int >= 6, got {self.cylinder_sides!r}")
        for n in ("max_geom_pairs", "max_contact_points"):
            v = getattr(self, n)
            if v is not None and not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{n} must be None or an int >= 1, got {v!r}")
        if not self.lapack and not self.fast_elliptic_hessian:
            raise ValueError("lapack=False needs fast_elliptic_hessian=True (the jnp Newton step is the fast one)")


@dataclasses.dataclass(frozen=True)
class _CapCheck:
    """Static tables of the overflow test.  pair_groups: per broad-phase-culled group (geom pairs (P, 2),
    bounding-sphere threshold (P,) = rbound1 + rbound2 + margin, k).  contact_slices: per capped condim
    group (start, stop) in the contact arrays."""

    pair_groups: tuple
    contact_slices: tuple
    max_contact_points: int


@dataclasses.dataclass(frozen=True, eq=False)
class MjxModel:
    """A scene's MJX variant.  model: the variant's ``mujoco.MjModel`` (same geom / body / joint ids as the
    C model; C MuJoCo can step it too, which separates the collider change from the engine); mx: the
    ``mjx.Model``; config: the ``MjxConfig``; prism_geoms: ids of the geoms that were cylinders."""

    model: mujoco.MjModel
    mx: object
    config: MjxConfig
    prism_geoms: tuple[int, ...]
    checks: _CapCheck

    def step(self, d):
        """One MJX physics step of data ``d`` (traced inside jit; the fast Hessian is in place while it
        traces).  Returns (data, overflow bool: a contact cap may have dropped a touching contact)."""
        from mujoco import mjx

        with _solver_patch(self.config.fast_elliptic_hessian, self.config.lapack):
            d = mjx.step(self.mx, d)
        return d, contact_overflow(self, d)


def prism_radius(radius: float, sides: int) -> float:
    """Vertex radius of a ``sides``-gon prism whose inscribed and circumscribed radii straddle ``radius``
    by the same factor (their geometric mean is ``radius``)."""
    return float(radius) / math.sqrt(math.cos(math.pi / sides))


def _prism_vertices(radius: float, half_length: float, sides: int) -> np.ndarray:
    a = 2.0 * np.pi * (np.arange(sides) + 0.5) / sides
    r = prism_radius(radius, sides)
    ring = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
    top = np.concatenate([ring, np.full((sides, 1), half_length)], axis=1)
    return np.concatenate([top, top * np.array([1.0, 1.0, -1.0])]).ravel()


def _colliding(g) -> bool:
    return bool(g.contype or g.conaffinity)


def _separated_slide_siblings(model: mujoco.MjModel) -> list[tuple[str, str]]:
    """Body pairs that can never touch: siblings under one parent, each on one slide joint of the same axis
    (the drawers of a cabinet), whose colliding geoms are apart across that axis (a separating axis normal
    to the slide stays separating under any slides).  Their bounding spheres overlap for good, so MJX's
    broad phase would spend its pairs on them; C MuJoCo finds no contact between them either."""
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    slide = {}
    for b in range(model.nbody):
        j0, nj = model.body_jntadr[b], model.body_jntnum[b]
        if nj == 1 and model.jnt_type[j0] == mujoco.mjtJoint.mjJNT_SLIDE:
            slide[b] = d.xaxis[j0] / np.linalg.norm(d.xaxis[j0])

    def extent(b, u):  # interval of body b's colliding geoms along the world direction u
        lo, hi = np.inf, -np.inf
        for g in range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b]):
            if not (model.geom_contype[g] or model.geom_conaffinity[g]):
                continue
            R = d.geom_xmat[g].reshape(3, 3)
            c = d.geom_xpos[g] + R @ model.geom_aabb[g, :3]
            r = np.abs(R.T @ u) @ model.geom_aabb[g, 3:] + model.geom_margin[g]
            lo, hi = min(lo, c @ u - r), max(hi, c @ u + r)
        return lo, hi

    out = []
    bodies = sorted(slide)
    for i, b1 in enumerate(bodies):
        for b2 in bodies[i + 1:]:
            a = slide[b1]
            if model.body_parentid[b1] != model.body_parentid[b2] or abs(a @ slide[b2]) < 1 - 1e-9:
                continue
            u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            for w in (u, np.cross(a, u)):
                (l1, h1), (l2, h2) = extent(b1, w), extent(b2, w)
                if h1 < l2 or h2 < l1:
                    out.append((model.body(b1).name, model.body(b2).name))
                    break
    return out


def build_mjx_model(scene: aloha.AlohaScene, config: MjxConfig = MjxConfig()) -> MjxModel:
    """The MJX variant of ``scene`` (an ``AlohaScene``; a task scene's is ``ts.scene``).  The C model
    (``scene.model``) is not touched.  Raises ValueError when MJX cannot run the variant."""
    from mujoco import mjx

    if not isinstance(scene, aloha.AlohaScene):
        raise ValueError(f"scene must be an AlohaScene, got {type(scene).__name__}")
    if not isinstance(config, MjxConfig):
        raise ValueError(f"config must be an MjxConfig, got {type(config).__name__}")
    base = scene.model
    spec = mujoco.MjSpec.from_string(scene.xml)
    for b1, b2 in _separated_slide_siblings(base):
        spec.add_exclude(bodyname1=b1, bodyname2=b2)
    prisms = []
    for g in spec.geoms:
        if g.type == mujoco.mjtGeom.mjGEOM_CYLINDER and _colliding(g):
            name = f"{g.name}/prism" if g.name else f"prism{len(prisms)}"
            spec.add_mesh(name=name, uservert=_prism_vertices(g.size[0], g.size[1], config.cylinder_sides).tolist())
            g.type, g.meshname = mujoco.mjtGeom.mjGEOM_MESH, name
            prisms.append(g.name)
        if config.plane_table and g.name == "table":
            top = np.asarray(g.pos, float) + np.array([0.0, 0.0, g.size[2]])
            g.type, g.pos, g.size = mujoco.mjtGeom.mjGEOM_PLANE, top.tolist(), [g.size[0], g.size[1], 0.05]
    if config.max_geom_pairs is not None:
        spec.add_numeric(name="max_geom_pairs", data=[float(config.max_geom_pairs)])
    if config.max_contact_points is not None:
        spec.add_numeric(name="max_contact_points", data=[float(config.max_contact_points)])
    model = spec.compile()
    if model.ngeom != base.ngeom or model.nbody != base.nbody or model.nq != base.nq or model.nu != base.nu:
        raise RuntimeError("the MJX variant must keep the C model's geoms, bodies, joints and actuators")
    # The C model's inertias (a prism's differs slightly from its cylinder's); then the derived constants.
    for f in ("body_mass", "body_inertia", "body_ipos", "body_iquat"):
        getattr(model, f)[:] = getattr(base, f)
    mujoco.mj_setConst(model, mujoco.MjData(model))
    model.opt.ls_iterations = config.ls_iterations
    if not config.lapack:  # MJX's sparse mass matrix is factored in jnp
        model.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
    if config.iterations is not None:
        model.opt.iterations = config.iterations
    if config.cone is not None:
        model.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC if config.cone == "elliptic" else mujoco.mjtCone.mjCONE_PYRAMIDAL
    try:
        mx = mjx.put_model(model)
    except NotImplementedError as e:
        raise ValueError(f"scene cannot run on MJX: {e}") from e
    ids = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in prisms)
    return MjxModel(model=model, mx=mx, config=config, prism_geoms=ids, checks=_cap_checks(model, mx, config))


def _cap_checks(model: mujoco.MjModel, mx, config: MjxConfig) -> _CapCheck:
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver as cd

    groups = []
    counts: dict[int, int] = {}
    for key, pairs in cd._geom_groups(model).items():
        p = np.array([(g1, g2) for g1, g2, _ in pairs], np.int32)
        n = len(p)
        culled = (config.max_geom_pairs is not None and n > config.max_geom_pairs
                  and not (set(key.types) & cd._GEOM_NO_BROADPHASE))
        if culled:
            thr = model.geom_rbound[p[:, 0]] + model.geom_rbound[p[:, 1]] + model.geom_margin[p].sum(1)
            groups.append((jnp.asarray(p), jnp.asarray(thr, jnp.float32), int(config.max_geom_pairs)))
            n = config.max_geom_pairs
        counts[key.condim] = counts.get(key.condim, 0) + n * cd._COLLISION_FUNC[key.types].ncon
    slices = []
    if config.max_contact_points is not None:
        dim = np.asarray(mjx.make_data(mx)._impl.contact.dim)
        for c in sorted(counts):
            if counts[c] > config.max_contact_points:
                idx = np.flatnonzero(dim == c)
                slices.append((int(idx[0]), int(idx[-1]) + 1))
    return _CapCheck(tuple(groups), tuple(slices), config.max_contact_points or 0)


def contact_overflow(mm: MjxModel, d) -> jax.Array:
    """() bool for one environment's data after a step: a contact cap may have dropped a touching contact
    (more bounding-sphere overlaps in a culled group than ``max_geom_pairs``, or every one of a capped
    condim group's ``max_contact_points`` kept contacts touching).  Conservative: it may flag a step that
    lost nothing, never the reverse.  Uses the geom poses the step collided (MJX leaves them in ``d``)."""
    out = jnp.zeros((), bool)
    for pairs, thr, k in mm.checks.pair_groups:
        x = d.geom_xpos[pairs]
        dist = jnp.linalg.norm(x[:, 1] - x[:, 0], axis=-1) - thr
        out |= jnp.sum(dist < 0) > k
    con = d._impl.contact
    for a, b in mm.checks.contact_slices:
        out |= jnp.all(con.dist[a:b] < con.includemargin[a:b])
    return out


# ---------------------------------------------------------------------------------------------------------
# The Newton step: the elliptic cone's Hessian per contact, and a Cholesky without LAPACK
# ---------------------------------------------------------------------------------------------------------
_PATCH_LOCK = threading.RLock()


def _mjx_solver():
    from mujoco.mjx._src import solver

    return solver


_ORIG_UPDATE_GRADIENT = None


def _cholesky_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """x with a x = b for one small SPD (n, n) matrix a and (n,) b, in jnp (no LAPACK call): jaxlib's CPU
    LAPACK deadlocks when several XLA CPU devices call it at once (DESIGN.md section 6)."""
    n = a.shape[0]
    idx = jnp.arange(n)

    def column(j, a):  # right-looking: column j of L, then the trailing update
        below = idx > j
        d = jnp.sqrt(jnp.maximum(a[j, j], 1e-30))
        col = jnp.where(below, a[:, j] / d, 0.0).at[j].set(d)
        a = a - jnp.where(below[:, None] & below[None, :], col[:, None] * col[None, :], 0.0)
        return a.at[:, j].set(col)

    L = jnp.tril(jax.lax.fori_loop(0, n, column, a))

    def fwd(i, y):
        return y.at[i].set((b[i] - L[i] @ y) / L[i, i])  # y[i:] is still 0

    y = jax.lax.fori_loop(0, n, fwd, jnp.zeros_like(b))

    def bwd(k, x):
        i = n - 1 - k
        return x.at[i].set((y[i] - L[:, i] @ x) / L[i, i])

    return jax.lax.fori_loop(0, n, bwd, jnp.zeros_like(b))


def _newton_gradient(m, d, ctx, fast_hessian: bool, lapack: bool):
    """MJX's ``solver._update_gradient`` for the Newton solver: H = M + J^T (diag(D active) + blockdiag(H_c)) J
    (elliptic cones' blocks H_c summed per contact with ``fast_hessian``, instead of MJX's dense
    (nefc x nefc) matrix with one scatter per contact), then Mgrad = H^-1 grad (through LAPACK, or
    ``_cholesky_solve`` without ``lapack``).  Other cases: MJX's own."""
    from mujoco.mjx._src import support
    from mujoco.mjx._src.types import ConeType, SolverType

    elliptic = m.opt.cone == ConeType.ELLIPTIC
    if m.opt.solver != SolverType.NEWTON or (elliptic and not fast_hessian and lapack):
        return _ORIG_UPDATE_GRADIENT(m, d, ctx)
    if elliptic and not fast_hessian:
        raise ValueError("lapack=False needs fast_elliptic_hessian=True with the elliptic cone")
    grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint
    J = d._impl.efc_J
    h = (J.T * (d._impl.efc_D * ctx.active)) @ J
    if elliptic:
        dim = np.asarray(d._impl.contact.dim)  # static: shapes are fixed at trace time
        adr = np.asarray(d._impl.contact.efc_address)
        cones = np.flatnonzero(dim > 1)  # ctx.h rows: the contacts with dim > 1, in contact order
        for c in sorted(set(dim[cones].tolist())):
            sel = np.flatnonzero(dim[cones] == c)  # cones of this condim: their c rows and H_c[:c, :c]
            rows = adr[cones[sel]][:, None] + np.arange(c)
            if np.array_equal(rows.ravel(), np.arange(rows[0, 0], rows[0, 0] + rows.size)):
                Jc = J[rows[0, 0]:rows[0, 0] + rows.size].reshape(len(sel), c, -1)  # one block of rows: a slice
            else:
                Jc = J[rows]  # (n, c, nv)
            # H_c J_c as a broadcast sum, not a dot: a batched dot of tiny blocks runs one GEMM per block on
            # the CPU (10 ms per solver iteration at batch 256); then one (c n)-long contraction
            hj = jnp.sum(ctx.h[sel, :c, :c, None] * Jc[:, None, :, :], axis=2)
            h = h + Jc.reshape(-1, J.shape[1]).T @ hj.reshape(-1, J.shape[1])
    h = support.full_m(m, d) + h
    h = 0.5 * (h + h.T)  # as MJX: symmetric for the Cholesky
    if lapack:
        mgrad = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(h), grad)
    else:
        mgrad = _cholesky_solve(h, grad)
    return ctx.replace(grad=grad, Mgrad=mgrad)


@contextlib.contextmanager
def _solver_patch(fast_hessian: bool, lapack: bool = True):
    """While tracing: MJX's solver uses ``_newton_gradient`` (a no-op for MJX's own settings)."""
    global _ORIG_UPDATE_GRADIENT
    if not fast_hessian and lapack:
        yield
        return
    solver = _mjx_solver()
    with _PATCH_LOCK:
        if _ORIG_UPDATE_GRADIENT is None:
            _ORIG_UPDATE_GRADIENT = solver._update_gradient
        before = solver._update_gradient
        solver._update_gradient = functools.partial(_newton_gradient, fast_hessian=fast_hessian, lapack=lapack)
        try:
            yield
        finally:
            solver._update_gradient = before


__all__ = ["MjxConfig", "MjxModel", "build_mjx_model", "contact_overflow", "prism_radius"]
