"""Batched rendering: 64 camera poses in one ``render`` call, and the same with ``jax.vmap(render)``.

``render`` takes a batch of poses directly (one compiled program for the whole batch); since it is a pure
JAX function it also composes with ``jax.vmap``. Both give the same images.

    python examples/batched_render.py
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax.geometry import Camera, look_at
from obact_jax.splat import Gaussians, render


def main():
    k1, k2 = jax.random.split(jax.random.key(0))
    scene = Gaussians.from_points(jax.random.uniform(k1, (2000, 3), minval=-0.1, maxval=0.1),
                                  jax.random.uniform(k2, (2000, 3)), scales=0.005, opacity=0.9)
    cam = Camera.d405(64, 48)
    az = jnp.linspace(0.0, 2 * jnp.pi, 64, endpoint=False)  # 64 cameras on a ring, all looking at the origin
    eyes = jnp.stack([0.4 * jnp.cos(az), 0.4 * jnp.sin(az), jnp.full_like(az, 0.25)], -1)
    T_cam_world = look_at(eyes, jnp.zeros(3)).inverse()  # SE3 of batch shape (64,)

    batched = jax.jit(lambda T: render(scene, cam, T, tile_capacity=1024).rgb)
    mapped = jax.jit(jax.vmap(lambda T: render(scene, cam, T, tile_capacity=1024).rgb))
    images = {}
    for name, f in (("one batched call", batched), ("jax.vmap(render)", mapped)):
        f(T_cam_world).block_until_ready()  # compile
        t0 = time.perf_counter()
        images[name] = f(T_cam_world).block_until_ready()
        print(f"{name}: {images[name].shape} in {1e3 * (time.perf_counter() - t0):.0f} ms")
    # on a CPU vmap computes both sides of the rasteriser's per-tile early exit: the batched call is the fast path
    diff = float(jnp.max(jnp.abs(images["one batched call"] - images["jax.vmap(render)"])))
    print(f"max difference between the two: {diff:.2e}")
    assert np.isfinite(diff) and diff < 1e-4

if __name__ == "__main__":
    main()
