"""Cameras (projection, lifting, OpenCV/OpenGL) and point-set alignment (Umeyama, Kabsch, RANSAC)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from obact_jax.geometry import (
    SE3,
    SO3,
    Camera,
    Sim3,
    T_cv_gl,
    cv_pose_to_gl,
    depth_to_points,
    gl_pose_to_cv,
    kabsch,
    look_at,
    procrustes_ransac,
    project,
    umeyama,
    unproject,
)


def test_project_unproject_round_trip(x64):
    cam = Camera.create(300.0, 310.0, 160.5, 119.0, 320, 240)
    rng = np.random.default_rng(0)
    uv = jnp.asarray(rng.uniform([0, 0], [320, 240], size=(50, 2)))
    d = jnp.asarray(rng.uniform(0.1, 3.0, size=50))
    uv2, d2, front = project(cam, unproject(cam, uv, d))
    np.testing.assert_allclose(uv2, uv, atol=1e-10)
    np.testing.assert_allclose(d2, d, atol=1e-12)
    assert bool(front.all())
    # behind the camera: finite uv, flagged
    uvb, _, fb = project(cam, jnp.array([[0.1, 0.1, -1.0], [0.0, 0.0, 0.0]]))
    assert np.all(np.isfinite(uvb)) and not bool(fb.any())


def test_intrinsics_presets_and_scaling():
    cam = Camera.d405(320, 240)
    np.testing.assert_allclose(float(cam.fovx_deg), 87.0, atol=1e-4)
    # D405 datasheet: about 87 x 58 deg; square pixels at 16:9 give 56.2 deg vertically
    assert 55.0 < float(Camera.d405(1280, 720).fovy_deg) < 59.0
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (160, 120)
    np.testing.assert_allclose(float(half.fx), float(cam.fx) / 2, rtol=1e-6)
    f = Camera.from_fovy(90.0, 200, 100)
    np.testing.assert_allclose(float(f.fy), 50.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(f.K()), [[50, 0, 100], [0, 50, 50], [0, 0, 1]], rtol=1e-6)


def test_camera_is_a_pytree_with_static_size():
    cam = Camera.d405(64, 48)
    leaves = jax.tree_util.tree_leaves(cam)
    assert len(leaves) == 4
    out = jax.jit(lambda c: c.fx * c.width)(cam)  # width static, fx traced
    np.testing.assert_allclose(float(out), float(cam.fx) * 64, rtol=1e-6)
    g = jax.grad(lambda c: project(c, jnp.array([0.1, 0.2, 1.0]))[0][0])(cam)
    np.testing.assert_allclose(float(g.fx), 0.1, rtol=1e-6)


def test_depth_to_points(x64):
    cam = Camera.create(100.0, 100.0, 2.0, 1.5, 4, 3)
    depth = np.full((3, 4), 2.0)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    mask = np.ones((3, 4), bool)
    mask[2, 3] = False
    pts, valid = depth_to_points(jnp.asarray(depth), cam, jnp.asarray(mask))
    assert pts.shape == (3, 4, 3) and np.all(np.isfinite(pts))
    assert valid.sum() == 12 - 3 and not valid[0, 0] and not valid[1, 1] and not valid[2, 3]
    # pixel (row 2, col 3) centre is (3.5, 2.5): x = (3.5 - 2) / 100 * 2
    np.testing.assert_allclose(pts[1, 3], [(3.5 - 2.0) / 100 * 2, (1.5 - 1.5) / 100 * 2, 2.0])
    with pytest.raises(ValueError, match="depth"):
        depth_to_points(jnp.zeros((4, 4)), cam)


def test_opencv_opengl_hand_checked():
    # A MuJoCo/OpenGL camera at (0, 0, 1) with identity orientation looks down world -z, its image up is +y.
    T_world_gl = SE3.from_translation(jnp.array([0.0, 0.0, 1.0]))
    T_world_cv = gl_pose_to_cv(T_world_gl)
    r = np.asarray(T_world_cv.rotation().as_matrix())
    np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-7)  # OpenCV z forward = world -z
    np.testing.assert_allclose(r[:, 1], [0, -1, 0], atol=1e-7)  # OpenCV y down = world -y
    np.testing.assert_allclose(r[:, 0], [1, 0, 0], atol=1e-7)
    # A world point below the camera lands at the image centre, in front.
    cam = Camera.create(100.0, 100.0, 50.0, 50.0, 100, 100)
    uv, z, front = project(cam, T_world_cv.inverse() @ jnp.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(uv, [50, 50], atol=1e-5)
    assert float(z) == pytest.approx(1.0) and bool(front)
    # +y world appears towards the top of the image (smaller v)
    uv_up, _, _ = project(cam, T_world_cv.inverse() @ jnp.array([0.0, 0.1, 0.0]))
    assert float(uv_up[1]) < 50
    np.testing.assert_allclose(cv_pose_to_gl(T_world_cv).as_matrix(), T_world_gl.as_matrix(), atol=1e-6)
    np.testing.assert_allclose(T_cv_gl().as_matrix(), np.diag([1.0, -1.0, -1.0, 1.0]), atol=1e-7)


def _random_sim3(rng):
    return Sim3.from_scale_rotation_translation(
        float(rng.uniform(0.3, 3.0)), SO3.exp(jnp.asarray(rng.normal(size=3))), rng.normal(size=3)
    )


def test_umeyama_exact_and_noisy(x64):
    rng = np.random.default_rng(1)
    for _ in range(5):
        s = _random_sim3(rng)
        src = jnp.asarray(rng.normal(size=(30, 3)))
        est = umeyama(src, s @ src)
        np.testing.assert_allclose(est.as_matrix(), s.as_matrix(), atol=1e-9)
    s = _random_sim3(rng)
    src = jnp.asarray(rng.normal(size=(500, 3)))
    noisy = s @ src + 1e-3 * rng.normal(size=(500, 3))
    est = umeyama(src, noisy)
    assert abs(float(est.scale() - s.scale())) < 2e-3 * float(s.scale())
    np.testing.assert_allclose(est.translation(), s.translation(), atol=5e-3)
    # without scale
    t = SE3.exp(jnp.asarray(rng.normal(size=6)))
    est2 = umeyama(src, t @ src, with_scale=False)
    np.testing.assert_allclose(float(est2.scale()), 1.0)
    np.testing.assert_allclose(est2.rotation().as_matrix(), t.rotation().as_matrix(), atol=1e-9)


def test_umeyama_reflection_case(x64):
    # dst is a mirror image of src: the best *rotation* must still have det +1.
    rng = np.random.default_rng(2)
    src = rng.normal(size=(20, 3))
    dst = src * np.array([1.0, 1.0, -1.0])
    est = umeyama(jnp.asarray(src), jnp.asarray(dst))
    r = np.asarray(est.rotation().as_matrix())
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
    m = np.asarray(kabsch(jnp.asarray(src), jnp.asarray(dst)).rotation().as_matrix())
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-9)


def test_kabsch_weights_ignore_outliers(x64):
    rng = np.random.default_rng(3)
    t = SE3.exp(jnp.asarray(rng.normal(size=6)))
    src = rng.normal(size=(40, 3))
    dst = np.array(t @ jnp.asarray(src))
    dst[:10] += rng.normal(size=(10, 3))
    w = np.ones(40)
    w[:10] = 0
    est = kabsch(jnp.asarray(src), jnp.asarray(dst), jnp.asarray(w))
    np.testing.assert_allclose(est.as_matrix(), t.as_matrix(), atol=1e-9)


def test_ransac_recovers_pose_with_half_outliers():
    rng = np.random.default_rng(4)
    n = 400
    t = SE3.from_rotation_translation(SO3.exp(jnp.array([0.3, -0.2, 0.5])), jnp.array([0.05, -0.1, 0.2]))
    src = rng.uniform(-0.15, 0.15, size=(n, 3)).astype(np.float32)
    dst = np.array(t @ jnp.asarray(src))
    dst += rng.normal(size=dst.shape).astype(np.float32) * 2e-4
    out = rng.random(n) < 0.5
    dst[out] = rng.uniform(-0.3, 0.3, size=(out.sum(), 3))
    est, inl, count, valid = procrustes_ransac(jax.random.key(0), src, dst, num_hypotheses=256, inlier_threshold=0.005)
    assert bool(valid)
    assert abs(int(count) - int((~out).sum())) <= 5
    err = est.inverse() @ t
    assert float(jnp.linalg.norm(err.translation())) < 1e-3
    assert np.degrees(float(jnp.linalg.norm(err.rotation().log()))) < 0.1


def test_ransac_invalid_on_pure_noise_and_masks():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(100, 3)).astype(np.float32)
    dst = rng.normal(size=(100, 3)).astype(np.float32)
    est, inl, count, valid = procrustes_ransac(jax.random.key(1), src, dst, num_hypotheses=64, inlier_threshold=1e-3)
    assert not bool(valid)
    np.testing.assert_allclose(est.as_matrix(), np.eye(4), atol=1e-7)
    # mask: only 3 usable correspondences < sample size 4 -> invalid, even if they are exact
    dst2 = src.copy()
    mask = np.zeros(100, bool)
    mask[:3] = True
    _, _, _, valid2 = procrustes_ransac(jax.random.key(2), src, dst2, num_hypotheses=16, inlier_threshold=1e-3,
                                        mask=mask)
    assert not bool(valid2)
    mask[:20] = True
    _, inl3, c3, valid3 = procrustes_ransac(jax.random.key(2), src, dst2, num_hypotheses=16, inlier_threshold=1e-3,
                                            mask=mask)
    assert bool(valid3) and int(c3) == 20 and not bool(inl3[20:].any())


def test_ransac_is_jittable_and_vmappable():
    rng = np.random.default_rng(6)
    src = jnp.asarray(rng.normal(size=(3, 50, 3)).astype(np.float32))
    ts = SE3.exp(jnp.asarray(rng.normal(size=(3, 6)).astype(np.float32) * 0.3))
    dst = ts[:, None] @ src
    keys = jax.random.split(jax.random.key(0), 3)
    f = jax.vmap(lambda k, s, d: procrustes_ransac(k, s, d, num_hypotheses=32, inlier_threshold=1e-3))
    est, _, counts, valid = f(keys, src, dst)
    assert bool(valid.all()) and counts.tolist() == [50, 50, 50]
    np.testing.assert_allclose(est.as_matrix(), ts.as_matrix(), atol=1e-4)


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: umeyama(np.zeros((2, 3)), np.zeros((2, 3))), "src"),
        (lambda: umeyama(np.zeros((5, 2)), np.zeros((5, 2))), "src"),
        (lambda: umeyama(np.zeros((5, 3)), np.zeros((4, 3))), "same number"),
        (lambda: kabsch(np.full((5, 3), np.nan), np.zeros((5, 3))), "src"),
        (lambda: kabsch(np.zeros((5, 3)), np.zeros((5, 3)), np.ones(4)), "weights"),
        (lambda: procrustes_ransac(jax.random.key(0), np.zeros((5, 3)), np.zeros((5, 3)), inlier_threshold=0.0),
         "inlier_threshold"),
        (lambda: procrustes_ransac(jax.random.key(0), np.zeros((5, 3)), np.zeros((5, 3)), sample_size=2),
         "sample_size"),
        (lambda: Camera.create(-1.0, 1.0, 0.0, 0.0, 4, 4), "fx"),
        (lambda: Camera.create(1.0, 1.0, 0.0, 0.0, 0, 4), "width"),
        (lambda: Camera.create(1.0, 1.0, np.nan, 0.0, 4, 4), "cx"),
        (lambda: SO3.from_quaternion_wxyz(np.array([1.0, 1.0, 0.0, 0.0])), "wxyz"),
        (lambda: SO3.from_quaternion_wxyz(np.array([1.0, 0.0, 0.0])), "wxyz"),
        (lambda: look_at(np.array([np.nan, 0.0, 0.0]), np.zeros(3)), "eye"),
    ],
)
def test_bad_input_raises_naming_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()
