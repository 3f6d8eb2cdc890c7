"""ICP (geometry.icp: colour-aware point-to-point, projective point-to-plane, multi-view registration) and the
photometric losses (splat.losses)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import convolve2d

from obact_jax.geometry import SE3
from obact_jax.geometry.icp import icp
from obact_jax.splat.losses import l1, psnr, ssim


def _textured_scene(rng, n):
    # a plane with a raised box: geometry fixes tilt and height, texture fixes in-plane sliding
    p = np.c_[rng.uniform(-0.2, 0.2, (n, 2)), np.zeros(n)]
    box = (np.abs(p[:, 0]) < 0.05) & (np.abs(p[:, 1]) < 0.05)
    p[box, 2] = 0.08
    c = np.stack([0.5 + 0.4 * np.sin(p[:, 0] * 40), 0.5 + 0.4 * np.cos(p[:, 1] * 30), 0.3 + 0.5 * box], -1)
    return p.astype(np.float32), c.astype(np.float32)


def test_colour_icp_recovers_a_small_displacement():
    rng = np.random.default_rng(0)
    dst, dc = _textured_scene(rng, 2000)
    src0, sc = _textured_scene(rng, 2000)  # a different sampling of the same surface
    T = SE3.exp(jnp.array([0.01, -0.008, 0.005, 0.03, -0.04, 0.05]))
    src = np.asarray(T.inverse() @ src0)
    r = icp(jnp.asarray(src), jnp.asarray(dst), src_colors=sc, dst_colors=dc, color_weight=0.05, max_distance=0.03,
            iterations=40)
    e = r.T_dst_src.inverse() @ T
    assert bool(r.valid) and float(r.inlier_fraction) > 0.95
    # limited by the ~9 mm spacing of two independent 2,000-point samplings
    assert float(jnp.linalg.norm(e.translation())) < 3e-3
    assert np.degrees(float(jnp.linalg.norm(e.rotation().log()))) < 0.3
    # geometry alone slides along the textured plane: colour is what fixes it
    r0 = icp(jnp.asarray(src), jnp.asarray(dst), max_distance=0.03, iterations=40)
    e0 = r0.T_dst_src.inverse() @ T
    assert float(jnp.linalg.norm(e0.translation())) > float(jnp.linalg.norm(e.translation()))


def test_icp_invalid_without_overlap_and_masks():
    rng = np.random.default_rng(1)
    dst, _ = _textured_scene(rng, 500)
    far = dst + np.array([5.0, 0.0, 0.0], np.float32)
    r = icp(jnp.asarray(far), jnp.asarray(dst), max_distance=0.02, iterations=5)
    assert not bool(r.valid)
    np.testing.assert_allclose(r.T_dst_src.as_matrix(), np.eye(4), atol=1e-6)
    with pytest.raises(ValueError, match="src_mask"):
        icp(jnp.asarray(dst), jnp.asarray(dst), src_mask=np.ones(3, bool))
    with pytest.raises(ValueError, match="src_colors"):
        icp(jnp.asarray(dst), jnp.asarray(dst), src_colors=np.zeros((500, 3)))


def _ssim_reference(a, b, size=11, sigma=1.5):
    x = np.arange(size) - (size - 1) / 2
    g = np.exp(-(x**2) / (2 * sigma**2))
    w2 = np.outer(g, g) / np.sum(g) ** 2
    c1, c2 = 0.01**2, 0.03**2
    maps = []
    for ch in range(a.shape[-1]):
        f = lambda z: convolve2d(z, w2, mode="valid")  # noqa: E731 (symmetric window: conv == corr)
        x_, y_ = a[..., ch], b[..., ch]
        mx, my = f(x_), f(y_)
        sxx, syy, sxy = f(x_ * x_) - mx**2, f(y_ * y_) - my**2, f(x_ * y_) - mx * my
        maps.append(((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2)))
    return float(np.mean(np.stack(maps, -1)))


def test_ssim_matches_reference_and_bounds(x64):
    rng = np.random.default_rng(2)
    a = rng.uniform(size=(24, 30, 3))
    b = np.clip(a + 0.1 * rng.normal(size=a.shape), 0, 1)
    np.testing.assert_allclose(float(ssim(jnp.asarray(a), jnp.asarray(b))), _ssim_reference(a, b), rtol=1e-10)
    assert float(ssim(jnp.asarray(a), jnp.asarray(a))) == pytest.approx(1.0)
    g = jax.grad(lambda x: ssim(x, jnp.asarray(b)))(jnp.asarray(a))
    assert np.all(np.isfinite(g))


def test_l1_psnr_masks():
    a = jnp.zeros((4, 4, 3))
    b = jnp.full((4, 4, 3), 0.1).at[0, 0].set(1.0)
    m = jnp.ones((4, 4)).at[0, 0].set(0.0)
    assert float(l1(a, b, m)) == pytest.approx(0.1)
    assert float(psnr(a, b, m)) == pytest.approx(20.0, abs=1e-4)
    assert float(psnr(a, a)) == pytest.approx(120.0)  # clamped at mse 1e-12, never inf


# ---- projective point-to-plane ICP and multi-view registration on ray-cast depth maps


def _raycast_depth(camera, T_world_cam):
    """z-depth (H, W) of a floor (z = 0) with a box [-5, 5] x [-5, 5] x [0, 8] cm and a ball, seen from
    T_world_cam (4x4)."""
    from obact_jax.geometry import pixel_grid
    uv = np.asarray(pixel_grid(camera), np.float64)
    d_cam = np.stack([(uv[..., 0] - float(camera.cx)) / float(camera.fx),
                      (uv[..., 1] - float(camera.cy)) / float(camera.fy), np.ones(uv.shape[:2])], -1)
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    d = d_cam @ R.T  # world ray per unit z-depth
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        lo, hi = np.array([-0.05, -0.05, 0.0]), np.array([0.05, 0.05, 0.08])
        t1, t2 = (lo - o) / d, (hi - o) / d
        t_near = np.max(np.minimum(t1, t2), -1)
        t_far = np.min(np.maximum(t1, t2), -1)
    t_box = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
    # and a ball (radius 4 cm), so that no sliding direction is left free
    c = np.array([0.09, -0.07, 0.04]) - o
    b = np.sum(d * c, -1) / np.sum(d * d, -1)
    disc = b**2 - (np.sum(c * c) - 0.04**2) / np.sum(d * d, -1)
    t_ball = np.where((disc > 0) & (b - np.sqrt(np.maximum(disc, 0)) > 0), b - np.sqrt(np.maximum(disc, 0)), np.inf)
    t = np.minimum(np.minimum(t_floor, t_box), t_ball)
    return np.where(np.isfinite(t) & (t < 2.0), t, 0.0).astype(np.float32)


def _ring_views(n=3, radius=0.4, height=0.3, step_deg=50.0):
    from obact_jax.geometry import look_at
    eyes = [(radius * np.cos(np.radians(a)), radius * np.sin(np.radians(a)), height)
            for a in np.arange(n) * step_deg]
    return np.stack([np.asarray(look_at(jnp.asarray(e, jnp.float32), jnp.asarray([0.0, 0.0, 0.03])).as_matrix(),
                                np.float64) for e in eyes])


def _perturb(T, rng, trans=0.006, rot_deg=1.0):
    d = np.r_[rng.normal(0, trans, 3), np.radians(rng.normal(0, rot_deg, 3))]
    return T @ np.asarray(SE3.exp(jnp.asarray(d, jnp.float32)).as_matrix(), np.float64)


def _relative(T):
    return [np.linalg.inv(T[0]) @ T[i] for i in range(1, len(T))]


def test_projective_icp_recovers_a_view_displacement():
    from obact_jax.geometry import Camera, depth_normals, depth_to_points, pose_error, projective_icp
    cam = Camera.d405(96, 72)
    T_true = _ring_views(2)
    depths = [_raycast_depth(cam, T) for T in T_true]
    pts, ok = depth_to_points(jnp.asarray(depths[1]), cam)
    nrm, n_ok = depth_normals(pts, ok)
    sel = np.asarray(ok & n_ok).reshape(-1)
    src_cam, src_n = np.asarray(pts).reshape(-1, 3)[sel], np.asarray(nrm).reshape(-1, 3)[sel]
    T_rep = _perturb(T_true[1], np.random.default_rng(0))
    src = src_cam @ T_rep[:3, :3].T + T_rep[:3, 3]
    p0, ok0 = depth_to_points(jnp.asarray(depths[0]), cam)
    n0, n_ok0 = depth_normals(p0, ok0)
    res = projective_icp(jnp.asarray(src, jnp.float32), jnp.asarray(src_n @ T_rep[:3, :3].T, jnp.float32), p0[None],
                         n0[None], SE3.from_matrix(jnp.asarray(T_true[:1], jnp.float32)), cam,
                         dst_mask=(ok0 & n_ok0)[None])
    assert bool(res.valid) and float(res.inlier_fraction) > 0.3
    before = pose_error(T_rep, T_true[1])
    after = pose_error(np.asarray(res.T_dst_src.as_matrix(), np.float64) @ T_rep, T_true[1])
    assert before[0] > 0.003 and before[1] > 0.5
    assert after[0] < 1e-3 and after[1] < 0.1, (before, after)  # pixel-scale depth: a bias of ~0.4 mm remains


def test_register_views_makes_relative_poses_exact_and_keeps_view_0():
    from obact_jax.geometry import Camera, pose_error, register_views
    cam = Camera.d405(320, 240)  # the wrist camera's frames; at 96 x 72 too few of 2,000 points fall on the box and ball
    T_true = _ring_views(3)
    depths = np.stack([_raycast_depth(cam, T) for T in T_true])
    rng = np.random.default_rng(1)
    T_rep = np.stack([_perturb(T, rng) for T in T_true])
    reg = register_views(jax.random.PRNGKey(0), depths, SE3.from_matrix(jnp.asarray(T_rep, jnp.float32)), cam)
    T_reg = np.asarray(reg.T_world_cam.as_matrix(), np.float64)
    assert pose_error(T_reg[0], T_rep[0])[0] < 1e-6  # the gauge: view 0 as reported
    for est, rep, true in zip(_relative(T_reg), _relative(T_rep), _relative(T_true)):
        assert pose_error(rep, true)[0] > 0.003
        err = pose_error(est, true)
        assert err[0] < 1e-3 and err[1] < 0.1, err
    assert np.all(np.asarray(reg.overlap) > 0.3) and np.all(np.isfinite(np.asarray(reg.rmse)))


def test_register_views_without_overlap_keeps_the_reported_pose_and_checks_inputs():
    from obact_jax.geometry import Camera, register_views
    cam = Camera.d405(96, 72)
    T = _ring_views(3)
    depths = np.stack([_raycast_depth(cam, t) for t in T])
    depths[2] = 0.0  # no depth reading at all: nothing to pair
    Ts = SE3.from_matrix(jnp.asarray(T, jnp.float32))
    reg = register_views(jax.random.PRNGKey(0), depths, Ts, cam)
    assert float(reg.overlap[2]) == 0.0
    np.testing.assert_allclose(np.asarray(reg.T_world_cam.wxyz_xyz[2]), np.asarray(Ts.wxyz_xyz[2]), atol=1e-6)
    with pytest.raises(ValueError, match="T_world_cam"):
        register_views(jax.random.PRNGKey(0), depths, Ts[:2], cam)
    with pytest.raises(ValueError, match="depths"):
        register_views(jax.random.PRNGKey(0), depths[..., :10], Ts, cam)
    with pytest.raises(ValueError, match="max_distances"):
        register_views(jax.random.PRNGKey(0), depths, Ts, cam, max_distances=(0.01, -1.0))
