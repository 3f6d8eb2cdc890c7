"""Estimate a rigid displacement from noisy 3D correspondences with outliers, batched over scenes.

    python examples/relative_pose_ransac.py
"""

import jax
import jax.numpy as jnp

from obact_jax.geometry import SE3, procrustes_ransac, rotation_angle

def main():
    key = jax.random.key(0)
    k_pose, k_pts, k_noise, k_out, k_mask, k_ransac = jax.random.split(key, 6)
    num_scenes, n = 8, 1000

    # Ground-truth displacements: up to ~30 deg and 10 cm.
    tangent = jax.random.uniform(k_pose, (num_scenes, 6), minval=-0.3, maxval=0.3)
    true = SE3.exp(tangent * jnp.array([0.3] * 3 + [1.0] * 3))
    src = jax.random.uniform(k_pts, (num_scenes, n, 3), minval=-0.1, maxval=0.1)
    dst = true[:, None] @ src + 5e-4 * jax.random.normal(k_noise, src.shape)
    outlier = jax.random.uniform(k_mask, (num_scenes, n)) < 0.4
    dst = jnp.where(outlier[..., None], jax.random.uniform(k_out, src.shape, minval=-0.2, maxval=0.2), dst)

    # One vmapped call estimates all scenes.
    estimate = jax.jit(jax.vmap(lambda k, s, d: procrustes_ransac(k, s, d, num_hypotheses=256, inlier_threshold=0.003)))
    T, inliers, counts, valid = estimate(jax.random.split(k_ransac, num_scenes), src, dst)

    err = T.inverse() @ true
    for i in range(num_scenes):
        print(f"scene {i}: valid={bool(valid[i])} inliers={int(counts[i])}/{n} "
              f"err={1e3 * float(jnp.linalg.norm(err[i].translation())):.2f} mm "
              f"{float(jnp.degrees(rotation_angle(err[i].rotation()))):.3f} deg")


if __name__ == "__main__":
    main()
