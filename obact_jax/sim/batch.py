"""Batched environment stepping with two backends behind one flag.

API in the style of brax / mujoco_playground::

    env = AlohaEnv(scene, backend="mujoco")        # or "mjx"
    state = env.reset(key, ResetConfig(batch_size=64))
    state = env.step(state, action)                # action: (B, 14)

An action is, per arm (left then right): six joint position targets in radians and one gripper command
normalised to [0, 1] (0 closed, 1 open); one ``step`` is one 50 Hz control step, i.e. ``n_substeps``
physics steps holding the targets.  Values outside the joint ranges are clipped (as MuJoCo clamps ctrl).

Backends (DESIGN.md section 6):
- ``'mujoco'`` (default, CPU): C MuJoCo through ``mujoco.rollout`` with a persistent thread pool;
  arrays are float64 numpy.  Fastest on this CPU machine (see benchmarks/bench_sim.py).
- ``'mjx'``: MJX on the scene's MJX variant (``sim.mjx_model``: cylinders as convex prisms, the table a
  plane, the line search and contact slots bounded; ``MjxConfig`` says what and why), ``vmap`` over the
  batch and a ``fori_loop`` over substeps inside one ``jit``, the batch split over the local devices when
  there are several (``shard_map``; each device runs its own solver loops); arrays are float32 jax arrays
  committed to the devices.  For GPUs with large batches.  ``State.overflow`` flags an environment whose
  step may have lost a touching contact to the contact caps, ``State.valid`` is neither that nor non-finite.
Both start every control step from a zero solver warm start, so they see the same inputs; with the
converged Newton solver they agree to float32 precision without contacts (tests/test_sim_batch.py).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from obact_jax._validate import check_finite, is_concrete
from obact_jax.sim import aloha
from obact_jax.sim.aloha import AlohaScene
from obact_jax.sim.mjx_model import MjxConfig, build_mjx_model

Array = jax.Array
BACKENDS = ("mujoco", "mjx")
ACTION_DIM = 14


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """Batched simulator state (B environments).

    qpos: (B, nq), qvel: (B, nv), act: (B, na), ctrl: (B, nu) last actuator targets, time: (B,) seconds,
    step: (B,) int32 control steps since reset, done: (B,) bool (set when the physics turns non-finite),
    overflow: (B,) bool (MJX: a step may have lost a touching contact to the contact caps, ``sim.mjx_model``;
    always False for 'mujoco').  float64 numpy arrays for the 'mujoco' backend, float32 jax arrays for 'mjx'.
    """

    qpos: Array
    qvel: Array
    act: Array
    ctrl: Array
    time: Array
    step: Array
    done: Array
    overflow: Array

    @property
    def batch_size(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def valid(self):
        """(B,) bool: finite physics and no contact-cap overflow since reset."""
        return ~self.done & ~self.overflow

    def replace(self, **kw) -> "State":
        return dataclasses.replace(self, **kw)


@dataclasses.dataclass(frozen=True)
class ResetConfig:
    """How ``reset`` builds the initial batch.

    batch_size: B.  qpos: (nq,) or (B, nq) initial positions (default: home pose, objects at their spec
    poses).  joint_noise: std (rad) of Gaussian noise added to the 12 arm joints (drawn from the key).
    """

    batch_size: int = 1
    qpos: np.ndarray | None = None
    joint_noise: float = 0.0


def arm_action(joints: np.ndarray, gripper: float) -> np.ndarray:
    """One arm's part of an action: joints (6,) radians and gripper in [0, 1] -> (7,)."""
    return np.concatenate([np.asarray(joints, np.float64).reshape(6), [float(gripper)]])


def _chunked(fn, chunk: int):
    """vmap of ``fn`` over the leading axis, as a ``lax.map`` over chunks of ``chunk`` when that divides the
    batch into several."""
    def run(*xs):
        b = xs[0].shape[0]
        if not chunk or b <= chunk or b % chunk:
            return jax.vmap(fn)(*xs)
        out = jax.lax.map(lambda c: jax.vmap(fn)(*c), tuple(x.reshape(b // chunk, chunk, *x.shape[1:]) for x in xs))
        return jax.tree_util.tree_map(lambda y: y.reshape(b, *y.shape[2:]), out)

    return run


class AlohaEnv:
    """Pure reset/step over a compiled scene.  The env object only holds static things (models, pools);
    all per-episode data lives in ``State``.  nthread: threads of the 'mujoco' backend's persistent
    rollout pool (default: all cores; 0 runs on the calling thread).  mjx_config: the 'mjx' backend's
    ``MjxConfig`` (default ``MjxConfig()``; with ``lapack=False`` on several CPU devices); ``self.mjx_model`` is
    the variant it steps.  mjx_chunk: environments a device steps at once; a larger batch runs as a sequence
    of such chunks (``lax.map``), which keeps a CPU's working set in its caches (1.4x at 1024 a device on
    this CPU); default 128 on CPU devices, no chunking on accelerators; 0: none.

    Observations are rendered on request: ``SceneRenderer(scene).render(state.qpos[i], camera)``.
    """

    def __init__(self, scene: AlohaScene, backend: str = "mujoco", nthread: int | None = None,
                 mjx_config: MjxConfig | None = None, mjx_chunk: int | None = None):
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if (mjx_config is not None or mjx_chunk is not None) and backend != "mjx":
            raise ValueError(f"mjx_config and mjx_chunk are for backend 'mjx', got backend {backend!r}")
        self.scene = scene
        self.backend = backend
        self.model = scene.model
        self.n_substeps = scene.config.n_substeps
        m = self.model
        # Action -> ctrl: per arm 7 action entries to that arm's actuators.
        idx = np.concatenate([scene.arm_ctrl_adr[a] for a in aloha.ARMS])
        if sorted(idx.tolist()) != list(range(m.nu)):
            raise ValueError("scene actuators must be exactly the two arms' 14 actuators")
        self._ctrl_perm = np.argsort(idx)  # ctrl = action_like[ctrl_perm]
        lo, hi = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
        self._ctrl_lo, self._ctrl_hi = lo, hi
        self._is_gripper = np.zeros(m.nu, bool)
        for a in aloha.ARMS:
            self._is_gripper[scene.arm_ctrl_adr[a][6]] = True
        self._arm_joint_qpos = np.concatenate([scene.arm_qpos_adr[a] for a in aloha.ARMS])
        if backend == "mujoco":
            import mujoco.rollout as rollout

            self._nthread = (os.cpu_count() or 1) if nthread is None else int(nthread)
            self._rollout = rollout.Rollout(nthread=self._nthread)
            self._datas = [mujoco.MjData(m) for _ in range(max(1, self._nthread))]
            d = mujoco.MjData(m)
            self._state_template = np.zeros(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS))
            mujoco.mj_getState(m, d, self._state_template, mujoco.mjtState.mjSTATE_FULLPHYSICS)
            sizes = [mujoco.mj_stateSize(m, s) for s in (mujoco.mjtState.mjSTATE_TIME, mujoco.mjtState.mjSTATE_QPOS,
                                                           mujoco.mjtState.mjSTATE_QVEL, mujoco.mjtState.mjSTATE_ACT)]
            off = np.concatenate([[0], np.cumsum(sizes)])
            self._slices = {k: slice(int(off[i]), int(off[i + 1])) for i, k in enumerate(("time", "qpos", "qvel", "act"))}
        else:
            cfg = MjxConfig() if mjx_config is None else mjx_config
            if not isinstance(cfg, MjxConfig):
                raise ValueError(f"mjx_config must be an MjxConfig, got {type(cfg).__name__}")
            devs = jax.local_devices()
            self._mesh = jax.sharding.Mesh(np.array(devs), ("b",)) if len(devs) > 1 else None
            if mjx_chunk is not None and not (isinstance(mjx_chunk, int) and mjx_chunk >= 0):
                raise ValueError(f"mjx_chunk must be None or an int >= 0, got {mjx_chunk!r}")
            self._chunk = (128 if devs[0].platform == "cpu" else 0) if mjx_chunk is None else mjx_chunk
            if self._mesh is not None and devs[0].platform == "cpu":
                # jaxlib's CPU LAPACK deadlocks when two devices call it at once (DESIGN.md section 6)
                if not cfg.fast_elliptic_hessian:
                    raise ValueError("mjx_config: fast_elliptic_hessian=False factors with LAPACK, which deadlocks "
                                     f"on several CPU devices ({len(devs)} here); use one device")
                cfg = dataclasses.replace(cfg, lapack=False)
            try:
                self.mjx_model = build_mjx_model(scene, cfg)
            except ValueError as e:
                raise ValueError(f"scene cannot run on backend 'mjx': {e} Use backend='mujoco'.") from e
            self._mjx_step = self._make_mjx_step()

    # -- conversions -------------------------------------------------------------------------------
    def action_to_ctrl(self, action):
        """(B, 14) actions -> (B, nu) actuator targets (joint radians, finger metres), clipped to ranges."""
        xp = np if self.backend == "mujoco" else jnp
        a = action[:, self._ctrl_perm]
        span = self._ctrl_hi - self._ctrl_lo
        grip = self._ctrl_lo + xp.clip(a, 0.0, 1.0) * span
        ctrl = xp.where(self._is_gripper, grip, a)
        return xp.clip(ctrl, self._ctrl_lo, self._ctrl_hi)

    def ctrl_to_action(self, ctrl):
        """Inverse of ``action_to_ctrl`` on in-range values. (B, nu) -> (B, 14)."""
        xp = np if self.backend == "mujoco" else jnp
        span = self._ctrl_hi - self._ctrl_lo
        a = xp.where(self._is_gripper, (ctrl - self._ctrl_lo) / span, ctrl)
        inv = np.argsort(self._ctrl_perm)
        return a[:, inv]

    def arm_joints(self, state: State, arm: str):
        """(B, 6) joint angles of ``arm``."""
        if arm not in aloha.ARMS:
            raise ValueError(f"arm must be one of {aloha.ARMS}, got {arm!r}")
        return state.qpos[:, self.scene.arm_qpos_adr[arm]]

    # -- reset -------------------------------------------------------------------------------------
    def reset(self, key: Array, config: ResetConfig = ResetConfig()) -> State:
        """Initial batch.  The same key and config give the same state."""
        b = config.batch_size
        if not isinstance(b, (int, np.integer)) or b < 1:
            raise ValueError(f"batch_size must be a positive int, got {b!r}")
        if not config.joint_noise >= 0:
            raise ValueError(f"joint_noise must be >= 0, got {config.joint_noise}")
        m = self.model
        if config.qpos is None:
            qpos = np.broadcast_to(self.scene.home_qpos(), (b, m.nq)).copy()
        else:
            qpos = np.asarray(config.qpos, np.float64)
            if qpos.shape not in ((m.nq,), (b, m.nq)):
                raise ValueError(f"qpos must have shape ({m.nq},) or ({b}, {m.nq}), got {qpos.shape}")
            check_finite("qpos", qpos)
            qpos = np.broadcast_to(qpos, (b, m.nq)).copy()
        if config.joint_noise > 0:
            noise = np.asarray(jax.random.normal(key, (b, 12), jnp.float32), np.float64) * config.joint_noise
            qpos[:, self._arm_joint_qpos] += noise
            lim = np.concatenate([aloha.JOINT_LIMITS] * 2)
            qpos[:, self._arm_joint_qpos] = np.clip(qpos[:, self._arm_joint_qpos], lim[:, 0], lim[:, 1])
        # Hold the initial arm pose: targets = initial joints, grippers as the fingers start.
        ctrl = np.zeros((b, m.nu))
        for a in aloha.ARMS:
            ctrl[:, self.scene.arm_ctrl_adr[a][:6]] = qpos[:, self.scene.arm_qpos_adr[a]]
            ctrl[:, self.scene.arm_ctrl_adr[a][6]] = qpos[:, self.scene.finger_qpos_adr[a][0]]
        state = State(
            qpos=qpos, qvel=np.zeros((b, m.nv)), act=np.zeros((b, m.na)), ctrl=ctrl, time=np.zeros(b),
            step=np.zeros(b, np.int32), done=np.zeros(b, bool), overflow=np.zeros(b, bool),
        )
        if self.backend == "mjx":
            # Commit to the devices (split over them when the batch divides) so the first jitted call and
            # later ones share one compilation.
            state = jax.tree_util.tree_map(lambda x: x.astype(np.float32) if x.dtype == np.float64 else x, state)
            state = jax.device_put(state, self._sharding(b))
        return state

    def _sharding(self, b: int):
        if self._mesh is not None and b % self._mesh.size == 0:
            return jax.sharding.NamedSharding(self._mesh, jax.sharding.PartitionSpec("b"))
        return jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    # -- step --------------------------------------------------------------------------------------
    def _check_action(self, state: State, action) -> None:
        shape = tuple(np.shape(action))
        if shape != (state.batch_size, ACTION_DIM):
            raise ValueError(f"action must have shape ({state.batch_size}, {ACTION_DIM}), got {shape}")
        if is_concrete(action):
            check_finite("action", action)

    def step(self, state: State, action) -> State:
        """Advance every environment by one control step. action: (B, 14) -> new State."""
        if not isinstance(state, State):
            raise ValueError(f"state must be a State, got {type(state).__name__}")
        self._check_action(state, action)
        if self.backend == "mujoco":
            return self._step_mujoco(state, np.asarray(action, np.float64))
        return self._mjx_step(state, jnp.asarray(action, jnp.float32))

    def _step_mujoco(self, state: State, action: np.ndarray) -> State:
        m, b = self.model, state.batch_size
        ctrl = self.action_to_ctrl(action)
        init = np.broadcast_to(self._state_template, (b, self._state_template.size)).copy()
        init[:, self._slices["time"]] = state.time[:, None]
        init[:, self._slices["qpos"]] = state.qpos
        init[:, self._slices["qvel"]] = state.qvel
        init[:, self._slices["act"]] = state.act
        out, _ = self._rollout.rollout(
            m, self._datas, init, ctrl[:, None, :], nstep=self.n_substeps,
            initial_warmstart=np.zeros((b, m.nv)),
        )
        last = out[:, -1]
        qpos = last[:, self._slices["qpos"]]
        done = state.done | ~np.all(np.isfinite(qpos), axis=1)
        return State(
            qpos=qpos.copy(), qvel=last[:, self._slices["qvel"]].copy(), act=last[:, self._slices["act"]].copy(),
            ctrl=ctrl, time=last[:, 0].copy(), step=state.step + 1, done=done, overflow=state.overflow,
        )

    def _make_mjx_step(self):
        from mujoco import mjx

        mm, n_sub = self.mjx_model, self.n_substeps
        lo, hi = jnp.asarray(self._ctrl_lo, jnp.float32), jnp.asarray(self._ctrl_hi, jnp.float32)
        is_grip = jnp.asarray(self._is_gripper)
        perm = jnp.asarray(self._ctrl_perm)

        def one(qpos, qvel, act, time, ctrl):
            # a fresh Data: the control step starts from a zero warm start, as the 'mujoco' backend does
            d = mjx.make_data(mm.mx).replace(qpos=qpos, qvel=qvel, act=act, time=time, ctrl=ctrl)

            def sub(_, carry):
                d, ovf = carry
                d, o = mm.step(d)
                return d, ovf | o

            d, ovf = jax.lax.fori_loop(0, n_sub, sub, (d, jnp.zeros((), bool)))
            return d.qpos, d.qvel, d.act, d.time, ovf

        def batch(state: State, action: Array) -> State:
            a = action[:, perm]
            grip = lo + jnp.clip(a, 0.0, 1.0) * (hi - lo)
            ctrl = jnp.clip(jnp.where(is_grip, grip, a), lo, hi)
            qpos, qvel, act, time, ovf = _chunked(one, self._chunk)(state.qpos, state.qvel, state.act, state.time, ctrl)
            done = state.done | ~jnp.all(jnp.isfinite(qpos), axis=1)
            return State(qpos, qvel, act, ctrl, time, state.step + 1, done, state.overflow | ovf)

        if self._mesh is None:
            return jax.jit(batch)
        spec = jax.sharding.PartitionSpec("b")
        # shard_map, not a sharded jit: each device runs its own solver while-loops (a partitioned vmap would
        # join the devices at every loop test)
        split = jax.jit(jax.shard_map(batch, mesh=self._mesh, in_specs=(spec, spec), out_specs=spec, check_vma=False))
        whole = jax.jit(batch)  # a batch the devices do not divide: on one

        def step(state: State, action: Array) -> State:
            fn = whole if state.batch_size % self._mesh.size else split
            return fn(state, jax.device_put(action, state.qpos.sharding))

        step._cache_size = lambda: split._cache_size() + whole._cache_size()
        return step

    def close(self) -> None:
        if self.backend == "mujoco" and self._rollout is not None:
            self._rollout.close()
            self._rollout = None
