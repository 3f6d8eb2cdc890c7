"""Synthetic scene shared by the active-vision tests (imported as a module) plus its own sanity test."""

import numpy as np

from obact_jax.geometry import Camera, look_at
from obact_jax.splat import Gaussians, RenderConfig, render

CENTRE = np.array([0.0, 0.0, 0.06])
# the box packs ~1.5k Gaussians into a few 16 px tiles: render's default capacity (512) would overflow
TILE_CAPACITY = 2048
RENDER = RenderConfig(tile_capacity=TILE_CAPACITY)


def make_scene(seed: int = 0, ground: bool = True) -> Gaussians:
    """A box (12 x 8 x 12 cm) with a different texture on every face on a textured ground: about 2.6k
    Gaussians; features[:, 0] = 1 on the box (object label), 0 on the ground."""
    rng = np.random.default_rng(seed)
    half = np.array([0.06, 0.04, 0.06])
    pts, cols = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            others = [a for a in range(3) if a != axis]
            n = 260
            uv = rng.uniform(-1, 1, (n, 2))
            p = np.zeros((n, 3))
            p[:, axis] = sign * half[axis]
            p[:, others[0]] = uv[:, 0] * half[others[0]]
            p[:, others[1]] = uv[:, 1] * half[others[1]]
            face = axis * 2 + (sign > 0)
            f1, f2 = 2.0 + face, 3.0 + 0.5 * face
            c = np.stack([0.5 + 0.45 * np.sign(np.sin(f1 * np.pi * uv[:, 0])),
                          0.5 + 0.45 * np.sin(f2 * np.pi * uv[:, 1] + face),
                          0.15 + 0.12 * face * np.ones(n)], -1)
            pts.append(p + CENTRE)
            cols.append(c)
    obj_pts = np.concatenate(pts)
    obj_cols = np.concatenate(cols)
    all_pts, all_cols = [obj_pts], [obj_cols]
    if ground:
        u, v = np.meshgrid(np.linspace(-0.4, 0.4, 34), np.linspace(-0.4, 0.4, 34))
        g = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], -1)
        checker = (np.floor(g[:, 0] / 0.1) + np.floor(g[:, 1] / 0.1)) % 2
        gc = np.stack([0.3 + 0.4 * checker, 0.4 + 0.3 * np.sin(12 * g[:, 0]), 0.5 + 0.3 * np.cos(9 * g[:, 1])], -1)
        all_pts.append(g)
        all_cols.append(gc)
    p = np.concatenate(all_pts).astype(np.float32)
    c = np.clip(np.concatenate(all_cols), 0.02, 0.98).astype(np.float32)
    label = np.zeros((p.shape[0], 1), np.float32)
    label[: obj_pts.shape[0]] = 1.0
    scales = np.full((p.shape[0],), 0.008, np.float32)
    scales[obj_pts.shape[0]:] = 0.014
    return Gaussians.from_points(p, c, scales=scales, opacity=0.95, features=label)


def camera(size: int = 64) -> Camera:
    return Camera.from_fovy(60.0, size, size)


def eye_at(radius, elev_deg, azim_deg, centre=CENTRE):
    el, az = np.radians(elev_deg), np.radians(azim_deg)
    return centre + radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def demo_view(g, cam, radius=0.35, elev=39.0, azim=60.0):
    """(T_world_cam, rgb (H, W, 3), mask (H, W) bool) of the demonstration view."""
    T = look_at(eye_at(radius, elev, azim), CENTRE)
    out = render(g, cam, T.inverse(), tile_capacity=TILE_CAPACITY)
    assert int(out.num_overflow) == 0
    return T, np.clip(np.asarray(out.rgb), 0, 1), np.asarray(out.features[..., 0]) > 0.5


def test_scene_renders_object_label():
    g = make_scene()
    cam = camera(64)
    _, rgb, mask = demo_view(g, cam)
    assert 2000 <= g.num_gaussians <= 4000
    frac = mask.mean()
    assert 0.05 < frac < 0.6, f"object covers {frac:.2f} of the demo image"
    # the object is at the image centre of a look-at view
    rows, cols = np.nonzero(mask)
    assert abs(rows.mean() - 32) < 6 and abs(cols.mean() - 32) < 6
    assert rgb[mask].std() > 0.1  # textured
