"""SIFT matcher, Matches record and match_score."""

import cv2
import jax
import numpy as np
import pytest

from obact_jax.vision import Matcher, Matches, SiftFeatures, SiftMatcher, match_score, match_scores
from obact_jax.vision.matching import _affine_copy, affine_views

H, W = 240, 320


def textured(seed, h=H, w=W):
    """Smooth noise plus random discs: plenty of SIFT-friendly blobs and corners."""
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.random((h // 4, w // 4, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(60):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(img, c, int(rng.integers(3, 18)), tuple(float(x) for x in rng.random(3)), -1)
    for _ in range(15):
        p = rng.integers(0, [w, h], size=(2, 2))
        cv2.rectangle(img, tuple(int(x) for x in p[0]), tuple(int(x) for x in p[1]),
                      tuple(float(x) for x in rng.random(3)), 2)
    return np.clip(img, 0, 1)


HOMOG = np.array([[1.03, 0.04, 5.0], [-0.03, 0.98, -4.0], [2e-5, -1e-5, 1.0]])


def warp(img, hmat=HOMOG):
    return cv2.warpPerspective(img, hmat, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR)


def apply_h(hmat, uv):
    # package uv has pixel centres at +0.5; OpenCV's warp uses centres at integers
    p = np.c_[uv - 0.5, np.ones(len(uv))] @ hmat.T
    return p[:, :2] / p[:, 2:] + 0.5


@pytest.fixture(scope="module")
def pair():
    a = textured(0)
    return a, warp(a)


@pytest.fixture(scope="module")
def matcher():
    return SiftMatcher()


def test_protocol(matcher):
    assert isinstance(matcher, Matcher)


def test_many_confident_correct_matches_under_small_warp(pair, matcher):
    a, b = pair
    m = matcher(a, b)
    assert m.size >= 300, m.size
    assert np.all(m.valid)
    assert np.all((m.confidence > 0) & (m.confidence <= 1))
    assert np.all(np.diff(m.confidence) <= 0), "sorted by confidence"
    err = np.linalg.norm(apply_h(HOMOG, m.uv_a) - m.uv_b, axis=1)
    assert np.mean(err < 2.0) > 0.97, np.mean(err < 2.0)
    assert np.median(m.confidence) > 0.3


def test_few_matches_between_unrelated_images(pair, matcher):
    a, b = pair
    c = textured(123)
    s_same = float(match_score(matcher(a, b)))
    m_other = matcher(a, c)
    assert m_other.size < 25, m_other.size
    assert float(match_score(m_other)) < 0.02 * s_same


def test_uint8_and_float_inputs_agree(pair, matcher):
    a, b = pair
    m1 = matcher(a, b)
    m2 = matcher(np.round(a * 255).astype(np.uint8), np.round(b * 255).astype(np.uint8))
    assert m1.size == m2.size
    np.testing.assert_allclose(m1.uv_a, m2.uv_a)


def test_masks_restrict_keypoints_and_matches(pair, matcher):
    a, b = pair
    mask_a = np.zeros((H, W), bool)
    mask_a[40:200, 30:170] = True
    mask_b = np.zeros((H, W), np.float32)
    mask_b[60:240, 60:250] = 1.0  # float mask, > 0.5 = object
    full = matcher(a, b)
    m = matcher(a, b, mask_a, mask_b)
    assert 20 < m.size < full.size
    col_a, row_a = np.floor(m.uv_a).astype(int).T
    col_b, row_b = np.floor(m.uv_b).astype(int).T
    assert np.all(mask_a[row_a, col_a])
    assert np.all(mask_b[row_b, col_b] > 0.5)
    fa = matcher.detect(a, mask_a)
    cols, rows = np.floor(fa.uv).astype(int).T
    assert np.all(mask_a[rows, cols]) and len(fa) < len(matcher.detect(a))


def test_plain_sift_matching_is_symmetric(pair):
    # Plain SIFT only: the default simulates affine copies of image a (the reference) alone, by design.
    a, b = pair
    matcher = SiftMatcher(affine_tilts=())
    ab, ba = matcher(a, b), matcher(b, a)
    assert ab.size == ba.size
    assert float(match_score(ab)) == pytest.approx(float(match_score(ba)), rel=1e-5)
    key = lambda m, swap: sorted(map(tuple, np.round(np.c_[m.uv_b, m.uv_a] if swap else np.c_[m.uv_a, m.uv_b], 3)))
    assert key(ab, False) == key(ba, True)


def slow_match(fa: SiftFeatures, fb: SiftFeatures, ratio):
    """Obviously-correct reference: explicit loops over keypoints."""
    def nn2(d, pool):
        dist = [float(np.linalg.norm(d - p)) for p in pool]
        order = np.argsort(dist)
        return int(order[0]), dist[order[0]] / max(dist[order[1]], 1e-12)

    out = {}
    for i, d in enumerate(fa.descriptors):
        j, r_ab = nn2(d, fb.descriptors)
        i_back, r_ba = nn2(fb.descriptors[j], fa.descriptors)
        r = max(r_ab, r_ba)
        if i_back == i and r < ratio:
            out[(i, j)] = 1.0 - r / ratio
    return out


def test_vectorised_matching_equals_slow_reference(pair, matcher):
    a, b = pair
    fa, fb = matcher.detect(a), matcher.detect(b)
    # a subset keeps the loop quick and still leaves ambiguous neighbours
    fa = SiftFeatures(fa.uv[::6], fa.descriptors[::6])
    fb = SiftFeatures(fb.uv[::5], fb.descriptors[::5])
    ref = slow_match(fa, fb, matcher.ratio)
    m = matcher.match_features(fa, fb)
    idx_a = {tuple(u): i for i, u in enumerate(map(tuple, fa.uv))}
    idx_b = {tuple(u): j for j, u in enumerate(map(tuple, fb.uv))}
    got = {(idx_a[tuple(ua)], idx_b[tuple(ub)]): c for ua, ub, c in zip(map(tuple, m.uv_a), map(tuple, m.uv_b),
                                                                          m.confidence)}
    assert len(ref) > 10
    assert set(got) == set(ref)
    for k in ref:
        assert got[k] == pytest.approx(ref[k], abs=1e-4)


def test_ratio_and_max_matches_limit(pair):
    a, b = pair
    loose, strict = SiftMatcher(ratio=0.9)(a, b), SiftMatcher(ratio=0.6)(a, b)
    assert strict.size < loose.size
    capped = SiftMatcher(max_matches=50)(a, b)
    assert capped.size == 50
    assert np.min(capped.confidence) >= np.sort(SiftMatcher()(a, b).confidence)[-50] - 1e-6


def test_match_score_monotone_in_mask(pair, matcher):
    a, b = pair
    m = matcher(a, b)
    scores = []
    for k in range(6):  # nested, shrinking masks
        mask = np.zeros((H, W), bool)
        mask[10 * k:H - 10 * k, 20 * k:W - 20 * k] = True
        scores.append(float(match_score(m, mask, None)))
    assert scores[0] == pytest.approx(float(match_score(m)), rel=1e-6)
    assert all(s1 > s2 for s1, s2 in zip(scores, scores[1:])), scores
    empty = np.zeros((H, W), bool)
    assert float(match_score(m, empty, None)) == 0.0
    assert float(match_score(m, None, empty)) == 0.0


def test_match_score_monotone_in_confidence_and_count():
    rng = np.random.default_rng(1)
    uv = rng.uniform(0, 100, (50, 2)).astype(np.float32)
    conf = rng.uniform(0.1, 1.0, 50).astype(np.float32)
    prev = -1.0
    for k in range(0, 51, 10):
        s = float(match_score(Matches.create(uv[:k], uv[:k], conf[:k])))
        assert s > prev or k == 0
        prev = s
    assert prev == pytest.approx(conf.sum(), rel=1e-5)
    higher = Matches.create(uv, uv, np.minimum(conf * 1.2, 1.0))
    assert float(match_score(higher)) > prev


def test_match_score_degrades_with_image_corruption(pair, matcher):
    a, b = pair
    rng = np.random.default_rng(7)
    scores = []
    for sigma in (0.0, 0.08, 0.2, 0.4):
        noisy = np.clip(b + rng.normal(0, sigma, b.shape), 0, 1).astype(np.float32)
        noisy = cv2.GaussianBlur(noisy, (0, 0), 0.01 + 6 * sigma)
        scores.append(float(match_score(matcher(a, noisy))))
    assert all(s1 > s2 for s1, s2 in zip(scores, scores[1:])), scores


def test_padding_and_jitted_score(pair, matcher):
    a, b = pair
    m = matcher(a, b)
    mask = np.zeros((H, W), np.float32)
    mask[50:150, 50:250] = 1
    n = m.size + 37
    p = m.pad(n)
    assert p.size == n and int(p.count) == m.size
    assert np.all(p.confidence[~p.valid] == 0) and np.all(np.diff(p.confidence[p.valid]) <= 0)
    s_jit = jax.jit(match_score)(p, mask, mask)
    assert float(s_jit) == pytest.approx(float(match_score(m, mask, mask)), rel=1e-5)
    small = m.pad(10)
    np.testing.assert_allclose(small.confidence, m.confidence[:10])


def test_textureless_images_give_no_matches(matcher):
    flat = np.full((H, W, 3), 0.5, np.float32)
    m = matcher(flat, flat)
    assert m.size == 0 and float(match_score(m)) == 0.0
    assert m.pad(8).size == 8 and int(m.pad(8).count) == 0


def test_bad_inputs_raise_naming_argument(pair, matcher):
    a, b = pair
    with pytest.raises(ValueError, match="img_a"):
        matcher(a * 255.0, b)
    with pytest.raises(ValueError, match="img_b"):
        matcher(a, b[..., 0:2])
    bad = b.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="img_b"):
        matcher(a, bad)
    with pytest.raises(ValueError, match="mask for img_a"):
        matcher(a, b, np.ones((10, 10), bool))
    with pytest.raises(ValueError, match="img_a"):
        matcher(a.astype(np.int32), b)
    with pytest.raises(ValueError, match="ratio"):
        SiftMatcher(ratio=1.5)
    with pytest.raises(ValueError, match="mask_a"):
        match_score(matcher(a, b), np.ones((H, W, 3)))
    with pytest.raises(ValueError, match="confidence"):
        Matches.create(np.zeros((2, 2)), np.zeros((2, 2)), [0.5, 2.0])
    with pytest.raises(ValueError, match="uv_b"):
        Matches.create(np.zeros((2, 2)), np.zeros((3, 2)), [0.5, 0.5])


def test_match_scores_against_many_views_equals_individual_scores(pair, matcher):
    a, b = pair
    views = [b, textured(50), warp(a, np.array([[0.9, 0.1, 10.0], [-0.1, 0.95, 5.0], [1e-4, 0.0, 1.0]]))]
    mask = np.zeros((H, W), bool)
    mask[30:210, 40:280] = True
    masks = [mask, mask, None]
    got = match_scores(matcher, a, mask, views, masks)
    want = [float(match_score(matcher(a, v, mask, m), mask, m)) for v, m in zip(views, masks)]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[0] > got[2] > got[1]  # nearer views score higher

    class Plain:  # any Matcher (no cached detection path)
        def __call__(self, img_a, img_b, mask_a=None, mask_b=None):
            return matcher(img_a, img_b, mask_a, mask_b)

    np.testing.assert_allclose(match_scores(Plain(), a, mask, views, masks), want, rtol=1e-6)
    with pytest.raises(ValueError, match="masks"):
        match_scores(matcher, a, mask, views, [mask])


# ---- half-ASIFT (affine_tilts) -----------------------------------------------------------------------------------

def plane_tilt_homography(deg, h=H, w=W, f=300.0):
    """The image of a fronto-parallel textured plane seen after rotating the camera by ``deg`` about the
    plane's vertical axis through the image centre (OpenCV pixel convention)."""
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    t = np.radians(deg)
    R = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    d = 1.0  # plane z = d in the first camera; the second camera rotates about the point (0, 0, d)
    c = np.array([0, 0, d])
    # x2 = R (x1 - c) + c  ->  for points on the plane n.x1 = d: H = K (R + (c - R c) n^T / d) K^-1
    n = np.array([0, 0, 1.0])
    Hm = K @ (R + np.outer(c - R @ c, n) / d) @ np.linalg.inv(K)
    return Hm / Hm[2, 2]


def test_affine_views_sampling():
    v = affine_views((np.sqrt(2.0), 2.0))
    assert v[0] == (1.0, 0.0) and len(v) == 1 + 4 + 5  # ASIFT: 72/t deg steps below 180 deg
    assert affine_views(()) == [(1.0, 0.0)]


@pytest.mark.parametrize("tilt,phi", [(1.0, 37.0), (2.0, 0.0), (np.sqrt(2.0), 51.4), (2.0, 144.0)])
def test_affine_copy_maps_pixels_where_its_matrix_says(tilt, phi):
    """A bright dot at a known pixel appears in the copy where A sends it (the keypoint back-mapping)."""
    rng = np.random.default_rng(1)
    for _ in range(3):
        x, y = int(rng.integers(40, W - 40)), int(rng.integers(40, H - 40))
        img = np.zeros((H, W), np.uint8)
        cv2.circle(img, (x, y), 3, 255, -1)
        gray, mask, A = _affine_copy(img, np.full((H, W), 255, np.uint8), tilt, phi)
        assert gray.shape == mask.shape
        m = cv2.moments(gray.astype(np.float32))
        got = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
        want = A @ np.array([x, y, 1.0])
        assert np.linalg.norm(got - want) < 0.5, (got, want)
        assert mask[int(round(want[1])), int(round(want[0]))] == 255


def test_affine_matching_finds_correct_matches_past_sift_range():
    """A plane seen 65 deg apart: plain SIFT finds few correct matches; with the default affine copies of
    image a there are several times more, nearly all correct (by the true homography)."""
    a = textured(3)
    Hm = plane_tilt_homography(65.0)
    b = cv2.warpPerspective(a, Hm, (W, H), flags=cv2.INTER_LINEAR)
    inside = cv2.warpPerspective(np.ones((H, W), np.float32), Hm, (W, H), flags=cv2.INTER_NEAREST) > 0.5

    def correct(m):
        err = np.linalg.norm(apply_h(Hm, np.asarray(m.uv_a)) - np.asarray(m.uv_b), axis=1)
        return int(np.sum(err < 2.0)), float(np.mean(err < 2.0)) if len(err) else 0.0

    plain, _ = correct(SiftMatcher(affine_tilts=())(a, b, None, inside))
    m = SiftMatcher()(a, b, None, inside)
    n_ok, frac = correct(m)
    print("correct matches at 65 deg: plain", plain, "affine", n_ok, f"({frac:.2f} correct)")
    assert n_ok >= max(40, 3 * plain), (n_ok, plain)
    assert frac > 0.85, frac
    assert m.size <= len(SiftMatcher().detect(b, inside)), "at most one match per keypoint of b"
    assert np.all(np.diff(m.confidence) <= 0)


def test_affine_detection_is_cached_and_keyed_on_mask(pair):
    a, _ = pair
    matcher = SiftMatcher()
    f1 = matcher.detect(a, affine=True)
    assert f1.group is not None and len(np.unique(f1.group)) == len(affine_views(matcher.affine_tilts))
    assert matcher.detect(a, affine=True) is f1  # the memo
    half = np.zeros((H, W), bool)
    half[:, : W // 2] = True
    f2 = matcher.detect(a, half, affine=True)
    assert len(f2) < len(f1) and np.all(f2.uv[:, 0] < W // 2 + 1)
    assert len(matcher.detect(a)) < len(f1) and matcher.detect(a).group is None


@pytest.mark.parametrize("bad", [(1.0,), (0.5,), (float("nan"),), (9.0,)])
def test_bad_affine_tilts_raise(bad):
    with pytest.raises(ValueError, match="affine_tilts"):
        SiftMatcher(affine_tilts=bad)
