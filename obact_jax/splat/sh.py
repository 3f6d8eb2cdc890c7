"""Real spherical harmonics colour evaluation, degrees 0..3 (the 3DGS / gsplat constants)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def sh_basis(dirs: Array, degree: int) -> Array:
    """SH basis values. dirs: (..., 3) unit view directions -> (..., (degree + 1)^2)."""
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    out = [jnp.full_like(x, C0)]
    if degree > 0:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree > 1:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            C2[0] * x * y,
            C2[1] * y * z,
            C2[2] * (2.0 * zz - xx - yy),
            C2[3] * x * z,
            C2[4] * (xx - yy),
        ]
    if degree > 2:
        out += [
            C3[0] * y * (3.0 * xx - yy),
            C3[1] * x * y * z,
            C3[2] * y * (4.0 * zz - xx - yy),
            C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            C3[4] * x * (4.0 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3.0 * yy),
        ]
    return jnp.stack(out, axis=-1)


def eval_sh(sh: Array, dirs: Array, degree: int) -> Array:
    """Colour from SH: ``max(sum_k basis_k(dir) sh_k + 0.5, 0)``.

    sh: (N, K, 3) with K >= (degree + 1)^2 (extra coefficients are ignored);
    dirs: (N, 3) unit directions from the camera centre to the Gaussian -> (N, 3).
    """
    k = (degree + 1) ** 2
    basis = sh_basis(dirs, degree)  # (N, k)
    rgb = jnp.einsum("nk,nkc->nc", basis, sh[:, :k, :]) + 0.5
    return jnp.maximum(rgb, 0.0)
