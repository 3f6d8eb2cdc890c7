"""Render a Gaussian scene, then take the SE(3) tangent gradient of a photometric loss through the rasteriser.

The README's usage block as a script:

    python examples/render_pose_gradient.py
"""

import jax
import jax.numpy as jnp

from obact_jax import optim
from obact_jax.geometry import SE3, Camera, look_at
from obact_jax.splat import Gaussians, render


def main():
    points = jax.random.uniform(jax.random.key(0), (2000, 3), minval=-0.1, maxval=0.1)
    scene = Gaussians.from_points(points, jnp.full((2000, 3), 0.6), scales=0.005, opacity=0.9)
    cam = Camera.d405(128, 96)                                                  # D405-like intrinsics
    T_world_cam = look_at(eye=jnp.array([0.4, 0.0, 0.3]), target=jnp.zeros(3))  # OpenCV camera pose
    target = render(scene, cam, T_world_cam.inverse(), tile_capacity=2048).rgb

    def loss(delta):  # photometric loss as a function of an SE(3) tangent step (translation, rotation)
        T = T_world_cam @ SE3.exp(delta + jnp.array([0.01, 0, 0, 0, 0.02, 0]))
        return jnp.mean((render(scene, cam, T.inverse(), tile_capacity=2048).rgb - target) ** 2)

    loss_and_grad = jax.jit(jax.value_and_grad(loss))                           # one compile for both uses
    value, grad = loss_and_grad(jnp.zeros(6))
    print(f"loss at the perturbed pose: {float(value):.5f}")
    print("pose gradient (tx ty tz rx ry rz):", grad)                          # through the rasteriser

    # the same gradient drives an optimiser (init/update pairs, like optax) back towards the target pose
    opt = optim.adamw(1e-3, weight_decay=1e-4)
    delta, state = jnp.zeros(6), opt.init(jnp.zeros(6))
    for _ in range(20):
        value, grad = loss_and_grad(delta)
        updates, state = opt.update(grad, state, delta)
        delta = optim.apply_updates(delta, updates)
    print(f"loss after 20 Adam steps: {float(loss_and_grad(delta)[0]):.5f}")

if __name__ == "__main__":
    main()
