"""Eq. 7 view refinement: from a perturbed camera pose, descend the SE(3) loss back towards a demo view.

A synthetic scene (a textured box labelled "object" on a checkered table) is rendered at a demonstration
pose; ``refine_views`` starts 3 cm / 8 deg away and minimises eq. 7 (the descriptor similarity to the demo's
object; no gripper term here) through the differentiable rasteriser.

    python examples/refine_view.py
"""

import jax
import jax.numpy as jnp

from obact_jax.active import RefineConfig, refine_views
from obact_jax.geometry import SE3, Camera, host, look_at
from obact_jax.splat import Gaussians, RenderConfig, render


def scene(n_obj=1500, n_table=1500):
    """A 6 x 4 x 8 cm box of random colours (feature channel 0 = 1) on a 40 cm checkered table."""
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    box = jax.random.uniform(k1, (n_obj, 3), minval=-1, maxval=1) * jnp.array([0.03, 0.02, 0.04])
    box = box + jnp.array([0.0, 0.0, 0.04])
    table = jnp.concatenate([jax.random.uniform(k2, (n_table, 2), minval=-0.2, maxval=0.2), jnp.zeros((n_table, 1))], 1)
    checker = ((jnp.floor(table[:, 0] / 0.04) + jnp.floor(table[:, 1] / 0.04)) % 2)[:, None] * 0.5 + 0.25
    colors = jnp.concatenate([jax.random.uniform(k3, (n_obj, 3)), jnp.repeat(checker, 3, 1)])
    label = jnp.concatenate([jnp.ones(n_obj), jnp.zeros(n_table)])[:, None]
    return Gaussians.from_points(jnp.concatenate([box, table]), colors, scales=0.004, opacity=0.9, features=label)


def main():
    gaussians, cam = scene(), Camera.d405(96, 72)
    T_demo = look_at(jnp.array([0.3, 0.1, 0.25]), jnp.array([0.0, 0.0, 0.04]))
    demo = render(gaussians, cam, T_demo.inverse(), tile_capacity=1024)
    start = T_demo @ SE3.exp(jnp.array([0.02, -0.015, 0.015, 0.08, -0.08, 0.06]))  # about 3 cm, 8 deg off

    config = RefineConfig(steps=40, render=RenderConfig(tile_capacity=1024))
    res = refine_views(gaussians, cam, start, demo.rgb, demo.features[..., 0], config=config)
    for name, T in (("start", start), ("refined", res.pose)):
        dt, dr = host.pose_error(host.to_matrix(T), host.to_matrix(T_demo))
        print(f"{name:8s} pose error to the demo view: {100 * dt:.1f} cm, {dr:.1f} deg")
    print(f"eq. 7 loss {float(res.initial_losses[0]):.4f} -> {res.loss:.4f} (kept step {res.step} of "
          f"{config.steps}), valid={res.valid}")


if __name__ == "__main__":
    main()
