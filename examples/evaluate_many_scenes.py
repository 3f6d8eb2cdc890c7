"""Evaluate a policy over many scenes at once: every step is one batched render (``jax.vmap``), one batched
ACT call and one batched physics step, with the scene axis split over the local devices (``jax.sharding``:
GPUs, or CPU devices from ``XLA_FLAGS=--xla_force_host_platform_device_count=2``).  The physics is
``sim.batch.AlohaEnv``: C MuJoCo's threaded rollout here (``BACKEND = "mujoco"``, the fast one on a CPU), or
MJX on the devices too with ``BACKEND = "mjx"`` (for GPUs; its CPU compile takes minutes).

Each of 8 scenes hides a target (a blob of Gaussians) somewhere in front of the robot; the policy sees a
static camera's image of it and the 14 joint targets it last sent, and moves both arms; the outcome per
scene is how far the left gripper ends from the target.  The policy is a randomly initialised tiny ACT, so
the outcomes mean nothing: a trained one (``evaluate.bc.load_policy``) drops in for ``params, cfg, stats``.

    python examples/evaluate_many_scenes.py
"""

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from obact_jax.geometry import Camera, look_at
from obact_jax.imitation import NormStats, act_init, policy_step, tiny_config
from obact_jax.sim import aloha
from obact_jax.sim.batch import AlohaEnv, ResetConfig
from obact_jax.sim.kinematics import arm_params, fk_ee
from obact_jax.splat import Gaussians, render

SCENES, STEPS, BACKEND = 8, 5, "mujoco"


def main():
    mesh = Mesh(np.array(jax.devices()), ("scenes",))
    split = NamedSharding(mesh, PartitionSpec("scenes"))  # the leading (scene) axis over the devices
    put = lambda x: jax.device_put(jnp.asarray(x, jnp.float32), split)  # noqa: E731
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    targets = put(jnp.array([0.0, 0.45, 0.05]) + jax.random.uniform(k1, (SCENES, 3), minval=-0.1, maxval=0.1))
    blob = Gaussians.from_points(0.015 * jax.random.normal(k2, (300, 3)), jnp.full((300, 3), 0.8), scales=0.006,
                                 opacity=0.9)  # the target's Gaussians about the origin
    cam, T_cam_world = Camera.d405(64, 48), look_at(jnp.array([0.0, 0.0, 0.5]), jnp.array([0.0, 0.45, 0.0])).inverse()
    observe = jax.jit(jax.vmap(lambda t: render(blob.replace(means=blob.means + t), cam, T_cam_world).rgb))
    env = AlohaEnv(aloha.build_scene(aloha.SceneConfig(table=False, cone="pyramidal")), backend=BACKEND)
    state = env.reset(k3, ResetConfig(batch_size=SCENES))  # every field (SCENES, ...); MJX's: split like the scenes
    state = jax.device_put(state, split) if BACKEND == "mjx" else state
    cfg = tiny_config(image_height=48, image_width=64, state_dim=14, action_dim=14)
    home = jnp.asarray(np.concatenate([aloha.HOME_JOINTS, [1.0]] * 2), jnp.float32)
    stats = NormStats(home, jnp.full(14, 0.1), home, jnp.full(14, 0.05))  # random actions stay near home
    params = jax.device_put(act_init(jax.random.key(1), cfg), NamedSharding(mesh, PartitionSpec()))  # on every device
    for _ in range(STEPS):
        images = observe(targets)[:, None]  # (SCENES, 1 camera, 48, 64, 3), split like the scenes
        chunk = policy_step(params, cfg, stats, images, put(env.ctrl_to_action(state.ctrl)))  # (SCENES, 8, 14)
        state = env.step(state, chunk[:, 0] if BACKEND == "mjx" else np.asarray(chunk[:, 0]))
    print(f"{SCENES} scenes on {len(jax.devices())} device(s); images {images.shape}, actions {chunk.shape}")
    ee = fk_ee(put(env.arm_joints(state, "left")), arm_params("left")).translation()
    for shard in jnp.linalg.norm(ee - targets, axis=-1).addressable_shards:  # each device: its scenes' outcomes
        for i, d in zip(range(SCENES)[shard.index[0]], np.asarray(shard.data)):
            print(f"scene {i} on {shard.device}: left gripper ends {100 * d:.1f} cm from its target")


if __name__ == "__main__":
    main()
