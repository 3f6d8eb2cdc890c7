"""Pose recovery through the rasteriser: photometric descent on the SE(3) tangent."""

import time

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax import optim
from obact_jax.geometry import SE3, SO3, Camera, look_at, rotation_angle
from obact_jax.splat import Gaussians, render


def textured_scene(seed=0):
    """A textured floor, a box and a sphere: about 3k Gaussians with smooth colour patterns."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(-0.6, 0.6, 36), np.linspace(-0.6, 0.6, 36))
    floor = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], -1)
    floor_c = np.stack([0.5 + 0.4 * np.sin(9 * floor[:, 0]), 0.5 + 0.4 * np.cos(7 * floor[:, 1]),
                        0.5 + 0.4 * np.sin(5 * (floor[:, 0] + floor[:, 1]))], -1)
    # Box faces (0.3 m cube on the floor).
    f = rng.uniform(-0.15, 0.15, (900, 2))
    axis = rng.integers(0, 3, 900)
    sign = rng.choice([-0.15, 0.15], 900)
    box = np.zeros((900, 3))
    for a in range(3):
        sel = axis == a
        others = [b for b in range(3) if b != a]
        box[sel, a] = sign[sel]
        box[sel, others[0]] = f[sel, 0]
        box[sel, others[1]] = f[sel, 1]
    box += np.array([-0.2, 0.1, 0.15])
    box_c = np.stack([0.5 + 0.45 * np.sign(np.sin(25 * box[:, 0] + 20 * box[:, 2])), 0.3 + 0.2 * axis,
                      0.5 + 0.4 * np.cos(30 * box[:, 1])], -1)
    d = rng.normal(size=(800, 3))
    sphere = 0.15 * d / np.linalg.norm(d, axis=1, keepdims=True) + np.array([0.25, -0.15, 0.15])
    sph_c = np.stack([0.5 + 0.45 * np.sin(20 * sphere[:, 2]), 0.5 + 0.45 * np.cos(20 * sphere[:, 0]),
                      0.2 + 0.0 * sphere[:, 0]], -1)
    pts = np.concatenate([floor, box, sphere])
    cols = np.clip(np.concatenate([floor_c, box_c, sph_c]), 0.02, 0.98)
    return Gaussians.from_points(pts.astype(np.float32), cols.astype(np.float32), scales=0.02, opacity=0.9)


def test_pose_recovery_from_5deg_3cm():
    g = textured_scene()
    cam = Camera.from_fovy(60.0, 64, 64)
    T_true = look_at(jnp.array([0.55, -0.7, 0.6]), jnp.array([0.0, 0.0, 0.1])).inverse()
    kw = dict(tile_capacity=2048, background=jnp.array([0.5, 0.5, 0.5]))
    target = render(g, cam, T_true, **kw)
    assert int(target.num_overflow) == 0 and float(target.alpha.mean()) > 0.5

    # 5 deg about a random axis, 3 cm along a random direction.
    rng = np.random.default_rng(0)
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    dt = rng.normal(size=3)
    dt /= np.linalg.norm(dt)
    T0 = SE3.from_rotation_translation(SO3.exp(jnp.asarray(ax * np.deg2rad(5.0), jnp.float32)),
                                       jnp.asarray(dt * 0.03, jnp.float32)) @ T_true

    def loss(T):
        out = render(g, cam, T, **kw)
        return jnp.mean((out.rgb - target.rgb) ** 2)

    steps = 80
    opt = optim.se3_optimizer(optim.adam(optim.cosine_decay(6e-3, steps, final=2e-4)))

    @jax.jit
    def step(T, state):
        value, grad = optim.se3_tangent_grad(loss, T)
        T, state = opt.update(grad, state, T)
        return T, state, value

    def errors(T):
        rel = T.inverse() @ T_true
        return float(np.rad2deg(rotation_angle(rel.rotation()))), float(jnp.linalg.norm(T.inverse().translation()
                                                                                      - T_true.inverse().translation()))

    e_rot0, e_t0 = errors(T0)
    assert 4.9 < e_rot0 < 5.1 and e_t0 > 0.02
    T, state = T0, opt.init(T0)
    t0 = time.perf_counter()
    losses = []
    for _ in range(steps):
        T, state, value = step(T, state)
        losses.append(float(value))
    e_rot, e_t = errors(T)
    print(f"pose recovery: {e_rot0:.2f} deg / {1e3 * e_t0:.1f} mm -> {e_rot:.3f} deg / {1e3 * e_t:.2f} mm "
          f"in {steps} steps, {time.perf_counter() - t0:.1f} s, loss {losses[0]:.4f} -> {losses[-1]:.6f}")
    assert e_rot < 0.5 and e_t < 0.005
