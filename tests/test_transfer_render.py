"""Relative object pose end to end on analytically rendered RGB-D images of a textured box:
SIFT matches on the object masks, lifted by depth, Procrustes in RANSAC."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.geometry import SE3, SO3, Camera, look_at, rotation_angle
from obact_jax.vision import relative_object_pose
from obact_jax.vision import SiftMatcher, match_score

CAM = Camera.d405(320, 240)
HALF = np.array([0.06, 0.045, 0.05])  # box half extents (m)


def face_atlas(seed, size=256):
    """Six face textures (6, size, size, 3): smooth colour noise plus discs and lines."""
    rng = np.random.default_rng(seed)
    faces = []
    for _ in range(6):
        img = cv2.resize(rng.random((16, 16, 3)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
        for _ in range(30):
            c = (int(rng.integers(0, size)), int(rng.integers(0, size)))
            cv2.circle(img, c, int(rng.integers(8, 30)), tuple(float(x) for x in rng.random(3)), -1)
        for _ in range(10):
            p = rng.integers(0, size, (2, 2))
            cv2.line(img, tuple(int(x) for x in p[0]), tuple(int(x) for x in p[1]),
                     tuple(float(x) for x in rng.random(3)), 3)
        # pre-filter (a poor man's mip-map): the face is drawn about 2.5x smaller than the texture
        faces.append(np.clip(cv2.GaussianBlur(img, (0, 0), 1.5), 0, 1))
    return np.stack(faces)


def render_box(T_C_obj: np.ndarray, atlas: np.ndarray):
    """Ray-cast an axis-aligned box (object frame) seen by CAM. Returns rgb (H, W, 3) float32,
    depth (H, W) float32 (0 = background) and mask (H, W) bool."""
    h, w = CAM.height, CAM.width
    fx, fy, cx, cy = (float(v) for v in (CAM.fx, CAM.fy, CAM.cx, CAM.cy))
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)  # z = 1: t along ray = depth
    R, t = T_C_obj[:3, :3], T_C_obj[:3, 3]
    o = -R.T @ t  # camera centre in the object frame
    d = d_cam @ R  # ray directions in the object frame (R^T d)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-HALF - o) / d
        t2 = (HALF - o) / d
    tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
    t_near, t_far = tmin.max(-1), tmax.min(-1)
    hit = (t_near <= t_far) & (t_near > 0)
    axis = tmin.argmax(-1)
    p = o + t_near[..., None] * d
    size = atlas.shape[1]
    rgb = np.full((h, w, 3), 0.35, np.float32)
    for k in range(3):
        a, b = [j for j in range(3) if j != k]
        for sgn in (0, 1):
            face = hit & (axis == k) & ((p[..., k] > 0) == bool(sgn))
            if not face.any():
                continue
            s = (p[..., a] / HALF[a] * 0.5 + 0.5) * (size - 1)
            r = (p[..., b] / HALF[b] * 0.5 + 0.5) * (size - 1)
            sample = cv2.remap(atlas[2 * k + sgn], s.astype(np.float32), r.astype(np.float32), cv2.INTER_LINEAR)
            rgb[face] = sample[face]
    depth = np.where(hit, t_near, 0.0).astype(np.float32)
    return rgb, depth, hit


def T_cam_obj(eye, yaw_obj, obj_pos):
    """Camera looking at the object centre from ``eye`` (world), object yawed by yaw_obj at obj_pos."""
    T_W_C = look_at(jnp.asarray(eye, jnp.float32), jnp.asarray(obj_pos, jnp.float32))
    T_W_obj = SE3.from_rotation_translation(SO3.exp(jnp.array([0.0, 0.0, yaw_obj])), jnp.asarray(obj_pos))
    return T_W_C.inverse() @ T_W_obj


@pytest.fixture(scope="module")
def rendered():
    atlas = face_atlas(0)
    # the object moves 3.6 cm and turns 20 deg; the camera moves too (the observer re-positions)
    T_d = T_cam_obj([0.15, -0.12, 0.14], 0.3, [0.0, 0.0, 0.05])
    T_t = T_cam_obj([0.13, -0.15, 0.14], 0.3 + np.radians(20.0), [0.03, 0.02, 0.05])
    img_d, dep_d, m_d = render_box(np.asarray(T_d.as_matrix(), np.float64), atlas)
    img_t, dep_t, m_t = render_box(np.asarray(T_t.as_matrix(), np.float64), atlas)
    delta = T_t @ T_d.inverse()
    return img_d, dep_d, m_d, img_t, dep_t, m_t, delta


@pytest.mark.parametrize("interpolation", ["nearest", "bilinear"])
def test_rendered_box_pose_within_1cm_2deg(rendered, interpolation):
    img_d, dep_d, m_d, img_t, dep_t, m_t, delta = rendered
    assert 0.08 < m_d.mean() < 0.6 and 0.08 < m_t.mean() < 0.6  # the object fills a fair part of the view
    matches = SiftMatcher()(img_d, img_t, m_d, m_t)
    assert matches.size >= 30, matches.size
    res = relative_object_pose(jax.random.PRNGKey(0), matches, dep_d, dep_t, CAM, CAM, num_hypotheses=256,
                               interpolation=interpolation)
    assert bool(res.valid)
    dt = float(jnp.linalg.norm(res.delta_T_cam_obj.translation() - delta.translation()))
    dr = float(jnp.degrees(rotation_angle(res.delta_T_cam_obj.rotation().inverse() @ delta.rotation())))
    assert dt < 0.01 and dr < 2.0, (dt, dr)
    assert int(res.num_inliers) >= 0.5 * int(res.num_lifted)


def test_occluded_view_scores_lower_and_still_estimates(rendered):
    img_d, dep_d, m_d, img_t, dep_t, m_t, delta = rendered
    occ_img, occ_dep, occ_mask = img_t.copy(), dep_t.copy(), m_t.copy()
    occ_img[:, 120:170] = 0.2  # an occluder covering a vertical band of the object
    occ_mask[:, 120:170] = False
    occ_dep[:, 120:170] = 0.1
    matcher = SiftMatcher()
    full, occl = matcher(img_d, img_t, m_d, m_t), matcher(img_d, occ_img, m_d, occ_mask)
    assert float(match_score(occl, m_d, occ_mask)) < 0.8 * float(match_score(full, m_d, m_t))
    res = relative_object_pose(jax.random.PRNGKey(1), occl, dep_d, occ_dep, CAM, CAM)
    assert bool(res.valid)
    dt = float(jnp.linalg.norm(res.delta_T_cam_obj.translation() - delta.translation()))
    assert dt < 0.01, dt


def test_view_similarity_and_match_score_fall_with_viewpoint_offset():
    """Both view-similarity signals of the pipeline (eq. 7's descriptor similarity on masked images and the
    SIFT match score) decrease monotonically as the camera orbits away from the reference view."""
    from obact_jax.vision import cosine_similarity, descriptor_pyramid

    atlas = face_atlas(0)
    obj = np.array([0.0, 0.0, 0.05])

    def view(az_deg, el=0.6, r=0.22):
        az = np.radians(az_deg - 40.0)
        eye = obj + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return render_box(np.asarray(T_cam_obj(eye, 0.3, obj).as_matrix(), np.float64), atlas)

    img0, _, m0 = view(0.0)
    f0 = descriptor_pyramid(jnp.asarray(img0 * m0[..., None]))
    matcher = SiftMatcher()
    sims, scores = [], []
    for d in (0.0, 2.0, 5.0, 10.0, 20.0):
        img, _, m = view(d)
        f = descriptor_pyramid(jnp.asarray(img * m[..., None]))
        sims.append(float(cosine_similarity(f, f0, m.astype(np.float32), m0.astype(np.float32))))
        scores.append(float(match_score(matcher(img0, img, m0, m), m0, m)))
    assert sims[0] == pytest.approx(1.0, abs=1e-5)
    assert all(a > b for a, b in zip(sims, sims[1:])), sims
    assert all(a > b for a, b in zip(scores, scores[1:])), scores
