"""Batch environment: determinism, validation, the CPU backend against plain mj_step, MJX against CPU."""

import jax
import mujoco
import numpy as np
import pytest

from obact_jax.sim import aloha
from obact_jax.sim.batch import ACTION_DIM, AlohaEnv, ResetConfig, State

HOME_ACTION = np.concatenate([aloha.HOME_JOINTS, [1.0]] * 2)


@pytest.fixture(scope="module")
def scene():
    return aloha.build_scene()


@pytest.fixture(scope="module")
def cpu_env(scene):
    env = AlohaEnv(scene, backend="mujoco")
    yield env
    env.close()


def _actions(n_steps, batch, seed=0, scale=0.03):
    rng = np.random.default_rng(seed)
    return HOME_ACTION + np.cumsum(rng.normal(0.0, scale, (n_steps, batch, ACTION_DIM)), axis=0)


def test_reset_is_deterministic(cpu_env):
    cfg = ResetConfig(batch_size=3, joint_noise=0.05)
    a, b = cpu_env.reset(jax.random.key(7), cfg), cpu_env.reset(jax.random.key(7), cfg)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    c = cpu_env.reset(jax.random.key(8), cfg)
    assert np.abs(a.qpos - c.qpos).max() > 1e-3
    assert a.qpos.shape == (3, cpu_env.model.nq) and a.ctrl.shape == (3, 14)


def test_step_is_deterministic(cpu_env):
    s0 = cpu_env.reset(jax.random.key(0), ResetConfig(batch_size=2, joint_noise=0.05))
    acts = _actions(5, 2)
    runs = []
    for _ in range(2):
        s = s0
        for a in acts:
            s = cpu_env.step(s, a)
        runs.append(s.qpos)
    np.testing.assert_array_equal(runs[0], runs[1])


def test_cpu_backend_matches_plain_mj_step(scene, cpu_env):
    """mujoco.rollout path (state packing, substeps, ctrl mapping) against a hand-written loop."""
    b = 3
    s = cpu_env.reset(jax.random.key(1), ResetConfig(batch_size=b, joint_noise=0.1))
    acts = _actions(20, b, seed=3)
    m = scene.model
    ref = []
    for i in range(b):
        d = mujoco.MjData(m)
        d.qpos[:] = s.qpos[i]
        q = []
        for a in acts:
            d.ctrl[:] = cpu_env.action_to_ctrl(a[i : i + 1])[0]
            d.qacc_warmstart[:] = 0.0  # the env starts every control step cold
            for _ in range(scene.config.n_substeps):
                mujoco.mj_step(m, d)
            q.append(d.qpos.copy())
        ref.append(np.stack(q))
    ref = np.stack(ref, axis=1)
    for t, a in enumerate(acts):
        s = cpu_env.step(s, a)
        np.testing.assert_allclose(s.qpos, ref[t], atol=1e-9)
    assert np.all(s.step == 20)
    np.testing.assert_allclose(s.time, 20 * scene.config.n_substeps * scene.config.timestep)


def test_action_mapping_round_trip_and_tracking(scene, cpu_env):
    a = HOME_ACTION.copy()
    a[6], a[13] = 0.25, 0.75
    ctrl = cpu_env.action_to_ctrl(a[None])
    np.testing.assert_allclose(cpu_env.ctrl_to_action(ctrl)[0], a, atol=1e-12)
    lo, hi = aloha.FINGER_RANGE
    assert np.isclose(ctrl[0, scene.arm_ctrl_adr["left"][6]], lo + 0.25 * (hi - lo))
    # Position control tracks a target within 0.5 s.
    s = cpu_env.reset(jax.random.key(0), ResetConfig(batch_size=1))
    target = HOME_ACTION.copy()
    target[:6] += np.array([0.3, 0.2, -0.2, 0.3, 0.3, -0.3])
    for _ in range(25):
        s = cpu_env.step(s, target[None])
    assert np.abs(cpu_env.arm_joints(s, "left")[0] - target[:6]).max() < 0.01


def test_bad_input(scene, cpu_env):
    s = cpu_env.reset(jax.random.key(0), ResetConfig(batch_size=2))
    with pytest.raises(ValueError, match="action"):
        cpu_env.step(s, np.zeros((2, 13)))
    with pytest.raises(ValueError, match="action"):
        cpu_env.step(s, np.zeros((3, 14)))
    bad = np.tile(HOME_ACTION, (2, 1))
    bad[1, 4] = np.nan
    with pytest.raises(ValueError, match="action"):
        cpu_env.step(s, bad)
    with pytest.raises(ValueError, match="backend"):
        AlohaEnv(scene, backend="warp")
    with pytest.raises(ValueError, match="batch_size"):
        cpu_env.reset(jax.random.key(0), ResetConfig(batch_size=0))
    with pytest.raises(ValueError, match="qpos"):
        cpu_env.reset(jax.random.key(0), ResetConfig(batch_size=2, qpos=np.zeros(3)))
    with pytest.raises(ValueError, match="state"):
        cpu_env.step("state", bad)


def _agreement(scene, n_steps, batch):
    cpu = AlohaEnv(scene, backend="mujoco")
    mjx_env = AlohaEnv(scene, backend="mjx")
    cfg = ResetConfig(batch_size=batch, joint_noise=0.1)
    sc, sm = cpu.reset(jax.random.key(0), cfg), mjx_env.reset(jax.random.key(0), cfg)
    assert isinstance(sm, State) and sm.qpos.dtype == np.float32
    err = 0.0
    for a in _actions(n_steps, batch, seed=5):
        sc, sm = cpu.step(sc, a), mjx_env.step(sm, a)
        err = max(err, float(np.abs(sc.qpos - np.asarray(sm.qpos)).max()))
    assert mjx_env._mjx_step._cache_size() == 1  # committed inputs: no recompilation
    cpu.close()
    return err, sc, sm


def test_mjx_matches_cpu_over_100_steps_contact_free():
    """Arms, equality-coupled fingers, actuators, Newton solver; no contact pairs (compiles fast)."""
    scene = aloha.build_scene(aloha.SceneConfig(table=False, cone="pyramidal"))
    err, sc, sm = _agreement(scene, 100, 3)
    assert err < 1e-4, err
    assert not np.asarray(sm.done).any()


@pytest.mark.slow
def test_mjx_matches_cpu_with_contacts():
    """Full scene with a box resting on the table (MJX compile takes minutes on the CPU)."""
    box = aloha.ObjectSpec("box", (aloha.GeomSpec("box", (0.02, 0.02, 0.02), mass=0.1),), pos=(0.0, 0.5, 0.0199))
    scene = aloha.build_scene(objects=[box])
    err, sc, sm = _agreement(scene, 100, 2)
    assert err < 1e-3, err


def test_inserted_object_rests_on_table():
    mat = aloha.MaterialSpec("checker", (0.9, 0.1, 0.1), (0.1, 0.1, 0.9))
    box = aloha.ObjectSpec("box", (aloha.GeomSpec("box", (0.02, 0.03, 0.025), mass=0.1, material=mat),),
                           pos=(0.0, 0.45, 0.06))
    scene = aloha.insert_objects(aloha.build_scene(), [box])
    assert "box" in scene.labels and scene.object_qpos_adr["box"] >= 0
    env = AlohaEnv(scene, backend="mujoco")
    s = env.reset(jax.random.key(0), ResetConfig(batch_size=1))
    adr = scene.object_qpos_adr["box"]
    np.testing.assert_allclose(s.qpos[0, adr:adr + 3], [0.0, 0.45, 0.06])
    for _ in range(50):  # 1 s
        s = env.step(s, HOME_ACTION[None])
    np.testing.assert_allclose(s.qpos[0, adr:adr + 3], [0.0, 0.45, 0.025], atol=2e-3)
    assert np.abs(s.qvel[0]).max() < 1e-2
    env.close()
    with pytest.raises(ValueError, match="unique"):
        aloha.build_scene(objects=[box, box])
    with pytest.raises(ValueError, match="size"):
        aloha.GeomSpec("sphere", (0.1, 0.2))
    with pytest.raises(ValueError, match="name"):
        aloha.ObjectSpec("a/b", (aloha.GeomSpec("sphere", (0.1,)),))


def test_mjx_backend_options_are_checked():
    """mjx_config only with backend 'mjx'; the MJX variant carries the scene's cylinders (as prisms)."""
    from obact_jax.sim.mjx_model import MjxConfig

    scene = aloha.build_scene(aloha.SceneConfig(table=False, cone="pyramidal"))
    with pytest.raises(ValueError, match="mjx_config"):
        AlohaEnv(scene, backend="mujoco", mjx_config=MjxConfig())
    with pytest.raises(ValueError, match="mjx_chunk"):
        AlohaEnv(scene, backend="mjx", mjx_chunk=-1)
    env = AlohaEnv(scene, backend="mjx", mjx_config=MjxConfig(ls_iterations=4))
    assert env.mjx_model.model.opt.ls_iterations == 4 and scene.model.opt.ls_iterations == 50
    s = env.reset(jax.random.key(0), ResetConfig(batch_size=2))
    assert s.overflow.dtype == bool and not np.asarray(s.overflow).any() and np.asarray(s.valid).all()


def test_mjx_chunked_batch_matches_cpu():
    """A batch stepped as a sequence of chunks (lax.map) is the same physics: against the C backend."""
    scene = aloha.build_scene(aloha.SceneConfig(table=False, cone="pyramidal"))
    cpu, env = AlohaEnv(scene, backend="mujoco"), AlohaEnv(scene, backend="mjx", mjx_chunk=2)
    cfg = ResetConfig(batch_size=4, joint_noise=0.1)
    sc, sm = cpu.reset(jax.random.key(3), cfg), env.reset(jax.random.key(3), cfg)
    for a in _actions(5, 4, seed=2):
        sc, sm = cpu.step(sc, a), env.step(sm, a)
    np.testing.assert_allclose(np.asarray(sm.qpos), sc.qpos, atol=1e-4)
    cpu.close()


_TWO_DEVICES = """
import jax, numpy as np
from obact_jax.sim import aloha
from obact_jax.sim.batch import AlohaEnv, ResetConfig
from obact_jax.sim.mjx_model import MjxConfig
assert len(jax.local_devices()) == 2
scene = aloha.build_scene(aloha.SceneConfig(table=False, cone="pyramidal"))
try:
    AlohaEnv(scene, backend="mjx", mjx_config=MjxConfig(fast_elliptic_hessian=False))
    raise SystemExit("a LAPACK config on two CPU devices was accepted")
except ValueError as e:
    assert "fast_elliptic_hessian" in str(e), e
cpu, env = AlohaEnv(scene, backend="mujoco"), AlohaEnv(scene, backend="mjx")
assert not env.mjx_model.config.lapack
# a batch the devices do not divide is kept whole on one (stepped by a plain jit: one compile more, not here)
assert len(env.reset(jax.random.key(3), ResetConfig(batch_size=3)).qpos.sharding.device_set) == 1
cfg = ResetConfig(batch_size=2, joint_noise=0.1)
sc, sm = cpu.reset(jax.random.key(3), cfg), env.reset(jax.random.key(3), cfg)
assert len(sm.qpos.sharding.device_set) == 2  # split over the devices
a = np.concatenate([aloha.HOME_JOINTS, [1.0]] * 2) + np.zeros((2, 1))
for _ in range(3):
    sc, sm = cpu.step(sc, a), env.step(sm, a)
assert len(sm.qpos.sharding.device_set) == 2
np.testing.assert_allclose(np.asarray(sm.qpos), sc.qpos, atol=1e-4)
print("ok")
"""


def test_mjx_on_two_cpu_devices():
    """Two XLA CPU devices (a fresh process: the flag must precede JAX): the batch is split over them (one
    the devices do not divide is kept on one), the Newton step runs without LAPACK (jaxlib's CPU LAPACK deadlocked two devices), a LAPACK config is refused,
    and the physics is the C backend's."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"))
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", _TWO_DEVICES], env=env, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stdout[-2000:] + r.stderr[-4000:]


@pytest.mark.slow
def test_mjx_steps_a_standing_cylinder():
    """A can (cylinder: a convex prism in the MJX variant) stands on the table under MJX as under C MuJoCo."""
    can = aloha.ObjectSpec("can", (aloha.GeomSpec("cylinder", (0.03, 0.05), pos=(0, 0, 0.05), mass=0.1),),
                           pos=(0.0, 0.5, 0.001))
    scene = aloha.build_scene(objects=[can])
    err, sc, sm = _agreement(scene, 25, 2)
    adr = scene.object_qpos_adr["can"]
    np.testing.assert_allclose(np.asarray(sm.qpos)[:, adr + 2], 0.0, atol=1.5e-3)
    np.testing.assert_allclose(np.asarray(sm.qpos)[:, adr + 3], 1.0, atol=1e-3)  # upright
    assert np.asarray(sm.valid).all()
