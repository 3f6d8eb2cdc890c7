"""Sparse-view fit: initialisation from RGB-D, the joint optimisation loop, frame alignment."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry import SE3, SO3, Camera, Sim3, look_at
from obact_jax.splat import Gaussians, RenderConfig, render
from obact_jax.splat.fit import FitConfig, align_to_robot, fit_gaussians, init_from_rgbd
from obact_jax.splat.losses import psnr


def textured_floor(seed: int, n: int, half: float, freq: tuple[float, float], blue: float, scale: float):
    """n Gaussians on the plane z = 0 within +-half (m), coloured by sin / cos stripes of the given frequencies."""
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-half, half, (n, 2)), np.zeros(n)].astype(np.float32)
    c = np.stack([0.5 + 0.4 * np.sin(p[:, 0] * freq[0]), 0.5 + 0.4 * np.cos(p[:, 1] * freq[1]),
                  blue * np.ones(n)], -1)
    return Gaussians.from_points(jnp.asarray(p), jnp.asarray(c.astype(np.float32)), scales=scale, opacity=0.95)


@pytest.fixture(scope="module")
def views():
    g = textured_floor(0, 1500, 0.15, (40.0, 30.0), 0.3, 0.008)
    cam = Camera.d405(48, 36)
    eyes = [(0.3 * np.cos(a), 0.3 * np.sin(a), 0.3) for a in np.radians([0, 60, 120])]
    T = SE3(jnp.stack([look_at(jnp.array(e, jnp.float32), jnp.zeros(3)).wxyz_xyz for e in eyes]))
    out = render(g, cam, T.inverse(), tile_capacity=2048)
    assert int(out.num_overflow.max()) == 0
    return cam, T, out.rgb, out.depth


def test_init_from_rgbd_reproduces_the_views(views):
    cam, T, imgs, deps = views
    g0 = init_from_rgbd(jax.random.key(0), imgs, deps, T, cam, num_gaussians=1200)
    assert g0.num_gaussians == 1200 and bool(jnp.all(jnp.isfinite(g0.means)))
    re = render(g0, cam, T[0].inverse(), tile_capacity=2048)
    assert float(psnr(re.rgb, imgs[0])) > 18.0
    # more Gaussians requested than valid pixels: the surplus is invisible, shapes stay fixed
    sparse = deps.at[:, 4:].set(0.0)
    g1 = init_from_rgbd(jax.random.key(1), imgs, sparse, T, cam, num_gaussians=600)
    valid_pixels = int(jnp.sum(sparse > 0))
    assert valid_pixels < 600
    assert int(jnp.sum(g1.opacities > 0.01)) == valid_pixels


def test_surfel_init_lies_in_the_surface_and_closes_a_grazing_view_seen_face_on():
    # a textured floor (z = 0) seen at 15 deg elevation; the novel view looks straight down on it
    floor = textured_floor(1, 6000, 0.4, (25.0, 20.0), 0.4, 0.012)
    cam = Camera.d405(64, 48)
    e = np.radians(15.0)
    T_train = SE3(look_at(jnp.array([0.0, -0.35 * np.cos(e), 0.35 * np.sin(e)], jnp.float32), jnp.zeros(3)).wxyz_xyz[None])
    T_top = look_at(jnp.array([0.0, -0.02, 0.3], jnp.float32), jnp.zeros(3))
    train = render(floor, cam, T_train.inverse(), tile_capacity=4096)
    truth = render(floor, cam, T_top.inverse(), tile_capacity=4096)
    res = {}
    for surfels in (False, True):
        g = init_from_rgbd(jax.random.key(0), train.rgb, train.depth, T_train, cam, num_gaussians=1500,
                           surfels=surfels)
        top = render(g, cam, T_top.inverse(), tile_capacity=4096)
        seen = np.asarray(truth.alpha) > 0.9
        res[surfels] = (float(np.asarray(top.alpha)[seen].mean()), g)
    # discs: the thin axis (local z) along the floor's normal for nearly every visible Gaussian
    g = res[True][1]
    R = SO3(g.quats / jnp.linalg.norm(g.quats, axis=-1, keepdims=True)).as_matrix()
    nz = np.abs(np.asarray(R[:, 2, 2]))
    vis = np.asarray(g.opacities) > 0.01
    assert np.mean(nz[vis] > 0.95) > 0.9
    sc = np.exp(np.asarray(g.log_scales))[vis]
    assert np.all(sc[:, 0] == sc[:, 1]) and np.mean(sc[:, 2] < 0.5 * sc[:, 0]) > 0.9  # border pixels: spheres
    # seen face-on, the grazing view's isotropic footprints leave gaps the widened discs close
    assert res[True][0] > res[False][0] + 0.1, (res[True][0], res[False][0])


def test_fit_lowers_the_loss_and_aligns_to_the_robot_frame(views):
    cam, T, imgs, deps = views
    init = render(init_from_rgbd(jax.random.key(0), imgs, deps, T, cam, num_gaussians=1200), cam, T[1].inverse(),
                  tile_capacity=2048)
    res = fit_gaussians(jax.random.key(0), imgs, deps, T, cam,
                        config=FitConfig(num_gaussians=1200, steps=25, render=RenderConfig(tile_capacity=2048)))
    assert bool(res.valid) and int(res.num_overflow) == 0
    losses = np.asarray(res.losses)
    assert np.all(np.isfinite(losses)) and losses[-1] < 0.7 * losses[0]
    # default: poses are trusted; the alignment from camera centres is then the identity
    np.testing.assert_allclose(res.T_world_cam.as_matrix(), T.as_matrix(), atol=1e-6)
    np.testing.assert_allclose(res.T_robot_recon.as_matrix(), np.eye(4), atol=1e-4)
    fitted = render(res.gaussians, cam, T[1].inverse(), tile_capacity=2048)
    assert float(psnr(fitted.rgb, imgs[1])) > float(psnr(init.rgb, imgs[1])) + 1.0


def test_fit_reports_the_largest_tile_overflow_of_its_renders(views):
    cam, T, imgs, deps = views
    tiny = RenderConfig(tile_capacity=4)
    res = fit_gaussians(jax.random.key(0), imgs, deps, T, cam, config=FitConfig(num_gaussians=1200, steps=2, render=tiny))
    assert isinstance(res.num_overflow, int)
    # step 0 renders the initial Gaussians at every view: the fit's maximum is at least theirs
    g0 = init_from_rgbd(jax.random.key(0), imgs, deps, T, cam, num_gaussians=1200, scale_factor=1.0)
    first = int(np.max(np.asarray(render(g0, cam, T.inverse(), config=tiny).num_overflow)))
    assert first > 0 and res.num_overflow >= first


def test_masked_pixels_lift_nothing_and_do_not_pull_the_fit(views):
    """A transient thing in one view (a red square 10 cm in front of the floor, like an arm passing through)
    is left out by ``masks``: no Gaussian is lifted from it and the fit renders the floor behind it."""
    cam, T, imgs, deps = views
    imgs, deps = np.array(imgs), np.array(deps)
    clean = imgs[0].copy()
    sq = (slice(10, 22), slice(16, 30))
    imgs[0][sq] = (1.0, 0.0, 0.0)
    deps[0][sq] -= 0.1
    masks = np.ones(deps.shape, bool)
    masks[0][sq] = False
    config = FitConfig(num_gaussians=1200, steps=25, render=RenderConfig(tile_capacity=2048))
    # lifted floor pixels lie within 3.5 cm of z = 0 (blended depth at the disc edges); the square at ~7 cm
    above = lambda res: int(np.sum(np.asarray(res.gaussians.means)[:, 2] > 0.05))  # noqa: E731
    unmasked = fit_gaussians(jax.random.key(0), imgs, deps, T, cam, config=config)
    assert above(unmasked) > 20, "the control: without masks the square is lifted"
    res = fit_gaussians(jax.random.key(0), imgs, deps, T, cam, config=config, masks=masks)
    assert bool(res.valid) and above(res) == 0
    out = render(res.gaussians, cam, T[0].inverse(), tile_capacity=2048)
    ctrl = render(unmasked.gaussians, cam, T[0].inverse(), tile_capacity=2048)
    m = jnp.asarray(~masks[0])
    p_masked, p_ctrl = float(psnr(out.rgb, clean, m)), float(psnr(ctrl.rgb, clean, m))
    # measured: 17.8 dB masked, 7.3 dB unmasked (red)
    assert p_masked > 15.0 and p_masked > p_ctrl + 5.0, (p_masked, p_ctrl)
    assert float(jnp.mean(out.rgb[sq][..., 0] - out.rgb[sq][..., 1])) < 0.2, "no red where the square was"
    with pytest.raises(ValueError, match="masks"):
        fit_gaussians(jax.random.key(0), imgs, deps, T, cam, config=config, masks=masks[:2])


def test_align_to_robot_recovers_a_similarity_and_flags_collinear(x64):
    rng = np.random.default_rng(3)
    s = Sim3.from_scale_rotation_translation(1.3, SO3.exp(jnp.asarray(rng.normal(size=3))), rng.normal(size=3))
    recon = SE3.exp(jnp.asarray(rng.normal(size=(3, 6))))
    robot = s.transform_pose(recon)
    est, ok = align_to_robot(recon, robot)
    assert bool(ok)
    np.testing.assert_allclose(est.as_matrix(), s.as_matrix(), atol=1e-9)
    line = SE3.from_translation(jnp.asarray([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]))
    _, ok2 = align_to_robot(line, line)
    assert not bool(ok2)


def test_align_scene_to_robot_recovers_a_rigid_offset_and_flags_missing_depth():
    from obact_jax.splat.fit import align_scene_to_robot
    rng = np.random.default_rng(4)
    cam = Camera.d405(64, 48)
    G = SE3.exp(jnp.asarray(np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.03, 3)], jnp.float32))
    reported = SE3.exp(jnp.asarray(rng.normal(0, 0.3, (3, 6)), jnp.float32))
    recon = G.inverse() @ reported  # the same cameras, expressed in a frame offset by G
    depths = jnp.asarray(rng.uniform(0.3, 0.6, (3, 48, 64)), jnp.float32)
    est, ok = align_scene_to_robot(recon, reported, depths, cam)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(est.as_matrix()), np.asarray(G.as_matrix()), atol=2e-4)
    _, ok0 = align_scene_to_robot(recon, reported, jnp.zeros_like(depths), cam)
    assert not bool(ok0)


def test_align_heldout_pose_recovers_a_perturbed_view_with_the_scene_frozen():
    from test_active_scene import CENTRE, RENDER, TILE_CAPACITY, eye_at, make_scene

    from obact_jax.splat.fit import FitResult, align_heldout_pose, heldout_psnr

    g = make_scene()
    cam = Camera.from_fovy(60.0, 64, 64)
    T_true = look_at(eye_at(0.35, 40.0, 50.0), CENTRE)
    out = render(g, cam, T_true.inverse(), tile_capacity=TILE_CAPACITY)
    img = np.clip(np.asarray(out.rgb), 0, 1)
    dep = np.where(np.asarray(out.alpha) > 0.5, np.asarray(out.depth), 0.0).astype(np.float32)
    # a reconstruction frame that is not the robot frame, so both conversions are exercised (the scene's
    # Gaussians are isotropic with view-independent colour, so moving the means moves the scene)
    T_robot_recon = Sim3.from_scale_rotation_translation(jnp.float32(1.0), SO3.exp(jnp.array([0.0, 0.0, 0.3])),
                                                         jnp.array([0.1, -0.2, 0.0]))
    g_recon = g.replace(means=T_robot_recon.inverse().apply(g.means))
    fit = FitResult(g_recon, T_true[None], T_true[None], T_robot_recon, jnp.zeros(1), 0, jnp.bool_(True))
    T_noisy = T_true @ SE3.exp(jnp.array([0.008, -0.006, 0.004, 0.012, -0.01, 0.008]))
    al = align_heldout_pose(fit, cam, img, dep, T_noisy, steps=80, learning_rate=1e-3, render=RENDER)
    T_al, losses = al.pose, al.losses
    assert al.num_overflow == 0 and losses.shape == (80,)
    err = lambda T: np.linalg.norm(np.asarray(T.translation() - T_true.translation()))  # noqa: E731
    assert err(T_noisy) > 0.009 and err(T_al) < 0.003, (err(T_noisy), err(T_al))
    assert float(losses[-1]) < 0.5 * float(losses[0])
    p0 = float(heldout_psnr(fit, cam, img, T_noisy, render=RENDER))
    p1 = float(heldout_psnr(fit, cam, img, T_al, render=RENDER))
    assert p1 > p0 + 5.0 and np.isfinite(p1)
    # a thing the scene does not hold (an arm passing in front) covers a quarter of the image: left out by
    # ``mask``, the alignment still lands on the truth
    bad_img, bad_dep = img.copy(), dep.copy()
    bad_img[:32, :32], bad_dep[:32, :32] = (0.05, 0.05, 0.05), 0.1
    keep = np.ones(dep.shape, bool)
    keep[:32, :32] = False
    T_m = align_heldout_pose(fit, cam, bad_img, bad_dep, T_noisy, steps=80, learning_rate=1e-3, render=RENDER,
                             mask=keep).pose
    assert err(T_m) < 0.003, err(T_m)
    with pytest.raises(ValueError, match="depth"):
        align_heldout_pose(fit, cam, img, dep[:10], T_noisy)
    with pytest.raises(ValueError, match="mask"):
        align_heldout_pose(fit, cam, img, dep, T_noisy, mask=keep[:10])
