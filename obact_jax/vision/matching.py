"""Sparse feature matching: the ``Matcher`` protocol and an OpenCV SIFT matcher (RoMa's stand-in).

A matcher maps two images (and optional object masks) to a ``Matches`` record of pixel
correspondences with confidences.  ``match_score`` is the paper's view-similarity proxy
(§III-B role assignment, §III-C initialisation): the confidence-weighted count of matches
that lie on the object in both images.

Pixel coordinates follow the package convention (pixel centre of row i, col j at
uv = (j + 0.5, i + 0.5)); OpenCV keypoints (centre at j) are shifted by +0.5.

SIFT runs in OpenCV on the host (not jittable); ``Matches`` is a pytree with a ``valid``
flag per row, so ``Matches.pad`` gives it a static size for jitted consumers
(``match_score``, trajectory transfer).
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Matches:
    """Correspondences between image a and image b.

    uv_a, uv_b: (M, 2) float32 pixels; confidence: (M,) float32 in [0, 1];
    valid: (M,) bool (False rows are padding and must be ignored).
    """

    uv_a: Array
    uv_b: Array
    confidence: Array
    valid: Array

    @staticmethod
    def create(uv_a, uv_b, confidence, valid=None) -> "Matches":
        """Validated constructor (outside jit). ``valid`` defaults to all True."""
        uv_a = np.asarray(uv_a, np.float32).reshape(-1, 2) if np.size(uv_a) == 0 else np.asarray(uv_a, np.float32)
        uv_b = np.asarray(uv_b, np.float32).reshape(-1, 2) if np.size(uv_b) == 0 else np.asarray(uv_b, np.float32)
        confidence = np.asarray(confidence, np.float32).reshape(-1)
        for name, a in (("uv_a", uv_a), ("uv_b", uv_b)):
            if a.ndim != 2 or a.shape[1] != 2:
                raise ValueError(f"{name} must have shape (M, 2), got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} has non-finite values")
        m = uv_a.shape[0]
        if uv_b.shape[0] != m or confidence.shape[0] != m:
            raise ValueError(f"uv_a, uv_b and confidence must have the same length, got "
                             f"{m}, {uv_b.shape[0]}, {confidence.shape[0]}")
        if not np.all(np.isfinite(confidence)) or np.any(confidence < 0) or np.any(confidence > 1):
            raise ValueError("confidence must be finite and in [0, 1]")
        valid = np.ones((m,), bool) if valid is None else np.asarray(valid, bool).reshape(-1)
        if valid.shape[0] != m:
            raise ValueError(f"valid must have shape ({m},), got {valid.shape}")
        return Matches(uv_a, uv_b, confidence, valid)

    @staticmethod
    def empty(max_count: int = 0) -> "Matches":
        z2 = np.zeros((max_count, 2), np.float32)
        return Matches(z2, z2.copy(), np.zeros((max_count,), np.float32), np.zeros((max_count,), bool))

    @property
    def size(self) -> int:
        """Number of rows (including padding)."""
        return int(self.uv_a.shape[0])

    @property
    def count(self):
        """Number of valid rows (int or traced int32)."""
        return jnp.sum(jnp.asarray(self.valid).astype(jnp.int32))

    def pad(self, max_count: int) -> "Matches":
        """Fixed-size copy with exactly ``max_count`` rows (host side, NumPy).

        Keeps the ``max_count`` most confident valid matches, sorted by confidence
        (descending); the rest is zero padding with ``valid=False``.
        """
        if max_count < 0:
            raise ValueError(f"max_count must be >= 0, got {max_count}")
        uv_a, uv_b = np.asarray(self.uv_a, np.float32), np.asarray(self.uv_b, np.float32)
        conf, valid = np.asarray(self.confidence, np.float32), np.asarray(self.valid, bool)
        ids = np.flatnonzero(valid)
        ids = ids[np.argsort(-conf[ids], kind="stable")][:max_count]
        out = Matches.empty(max_count)
        k = len(ids)
        out.uv_a[:k], out.uv_b[:k], out.confidence[:k], out.valid[:k] = uv_a[ids], uv_b[ids], conf[ids], True
        return out

    def swap(self) -> "Matches":
        """The same correspondences seen from b to a."""
        return Matches(self.uv_b, self.uv_a, self.confidence, self.valid)


@runtime_checkable
class Matcher(Protocol):
    """``(img_a, img_b, mask_a=None, mask_b=None) -> Matches``.

    Images: (H, W, 3) uint8 or float in [0, 1] (sizes may differ between a and b);
    masks: (H, W) bool/float (> 0.5 = object); when given, only matches whose points lie
    inside the masks are returned.
    """

    def __call__(self, img_a, img_b, mask_a=None, mask_b=None) -> Matches: ...


# --------------------------------------------------------------------------- input checks
def _to_gray_u8(name: str, img) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[-1] in (3, 4):
        a = a[..., :3]
    elif a.ndim != 2:
        raise ValueError(f"{name} must have shape (H, W, 3) or (H, W), got {a.shape}")
    if a.shape[0] < 8 or a.shape[1] < 8:
        raise ValueError(f"{name} must be at least 8x8 pixels, got {a.shape[:2]}")
    if a.dtype == np.uint8:
        u8 = a
    elif np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} has non-finite values")
        lo, hi = float(a.min()), float(a.max())
        if lo < -0.05 or hi > 1.05:
            raise ValueError(f"{name} must be uint8 or float in [0, 1], got float values in [{lo:.3g}, {hi:.3g}]")
        u8 = np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
    else:
        raise ValueError(f"{name} must be uint8 or float in [0, 1], got dtype {a.dtype}")
    if u8.ndim == 3:
        import cv2

        u8 = cv2.cvtColor(np.ascontiguousarray(u8), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(u8)


def _to_mask_bool(name: str, mask, shape) -> np.ndarray | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)} (the image's H, W), got {m.shape}")
    if m.dtype == bool:
        return m
    if not np.issubdtype(m.dtype, np.number) or not np.all(np.isfinite(m)):
        raise ValueError(f"{name} must be a finite bool or numeric mask")
    return m > 0.5


def points_in_mask(uv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Host-side: bool (M,) for pixels uv (M, 2) whose pixel lies inside bool mask (H, W)."""
    h, w = mask.shape
    col = np.floor(uv[:, 0]).astype(np.int64)
    row = np.floor(uv[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.zeros(len(uv), bool)
    out[inside] = mask[row[inside], col[inside]]
    return out


# --------------------------------------------------------------------------- SIFT
def _bucket(n: int, step: int = 256) -> int:
    # descriptor arrays are padded to a multiple of ``step`` so the jitted kNN compiles a few times only
    return max(step, -(-n // step) * step)


@jax.jit
def _knn2(da: Array, db: Array, na: Array, nb: Array):
    """Two nearest neighbours each way by squared L2 distance between padded descriptor sets.

    da: (Pa, D), db: (Pb, D), of which the first na / nb rows are real.  Returns
    d_ab (Pa, 2), i_ab (Pa, 2), d_ba (Pb, 2), i_ba (Pb, 2), nearest first."""
    hi = jax.lax.Precision.HIGHEST
    d2 = jnp.sum(da * da, 1)[:, None] + jnp.sum(db * db, 1)[None, :] - 2.0 * jnp.matmul(da, db.T, precision=hi)
    d2 = jnp.maximum(d2, 0.0)
    ok = (jnp.arange(da.shape[0]) < na)[:, None] & (jnp.arange(db.shape[0]) < nb)[None, :]
    d2 = jnp.where(ok, d2, jnp.inf)
    neg_ab, i_ab = jax.lax.top_k(-d2, 2)
    neg_ba, i_ba = jax.lax.top_k(-d2.T, 2)
    return -neg_ab, i_ab, -neg_ba, i_ba


@dataclasses.dataclass(frozen=True)
class SiftFeatures:
    """Keypoints of one image: uv (N, 2) float32 pixels, descriptors (N, 128) float32."""

    uv: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return int(self.uv.shape[0])


@dataclasses.dataclass(frozen=True)
class SiftMatcher:
    """OpenCV SIFT + Lowe ratio test + mutual nearest-neighbour check.

    ratio: Lowe's threshold on d1/d2; mutual: keep only mutual nearest neighbours;
    max_features: SIFT keypoint budget per image (0 = unlimited); contrast_threshold:
    SIFT's (lower finds more keypoints on low-texture renders); root_sift: Hellinger
    normalisation of descriptors (RootSIFT, usually more robust); max_matches: keep at most
    this many (most confident) matches (None = all).

    Confidence of a match: ``1 - r / ratio`` in (0, 1], where r is its distance ratio
    (with ``mutual``, the larger of the a->b and b->a ratios, so matching is symmetric).
    """

    ratio: float = 0.8
    mutual: bool = True
    max_features: int = 2000
    contrast_threshold: float = 0.02
    edge_threshold: float = 10.0
    root_sift: bool = True
    max_matches: int | None = None

    def __post_init__(self):
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.max_features < 0:
            raise ValueError(f"max_features must be >= 0, got {self.max_features}")
        if not self.contrast_threshold > 0:
            raise ValueError(f"contrast_threshold must be positive, got {self.contrast_threshold}")
        if self.max_matches is not None and self.max_matches < 0:
            raise ValueError(f"max_matches must be >= 0 or None, got {self.max_matches}")

    def detect(self, image, mask=None, *, name: str = "image") -> SiftFeatures:
        """SIFT keypoints and descriptors; with ``mask`` only keypoints inside it.

        image: (H, W, 3) uint8 or float in [0, 1]; mask: optional (H, W) bool/float.
        Detect once and reuse with :meth:`match_features` when one image (the
        demonstration) is matched against many.
        """
        import cv2

        gray = _to_gray_u8(name, image)
        m = _to_mask_bool(f"mask for {name}", mask, gray.shape)
        sift = cv2.SIFT_create(nfeatures=self.max_features, contrastThreshold=self.contrast_threshold,
                               edgeThreshold=self.edge_threshold)
        cv_mask = None if m is None else m.astype(np.uint8) * 255
        kps, desc = sift.detectAndCompute(gray, cv_mask)
        if desc is None or len(kps) == 0:
            return SiftFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
        uv = np.array([kp.pt for kp in kps], np.float32) + 0.5
        desc = desc.astype(np.float32)
        if m is not None:  # OpenCV's mask is on the detection scale-space; enforce on the pixel
            keep = points_in_mask(uv, m)
            uv, desc = uv[keep], desc[keep]
        if self.root_sift:
            desc = desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
            desc = np.sqrt(desc)
        return SiftFeatures(np.ascontiguousarray(uv), np.ascontiguousarray(desc))

    def match_features(self, fa: SiftFeatures, fb: SiftFeatures) -> Matches:
        """Match two keypoint sets -> Matches (host NumPy arrays, all rows valid)."""
        if len(fa) < 2 or len(fb) < 2:  # the ratio test needs two neighbours
            return Matches.empty(0)
        na, nb = len(fa), len(fb)
        pa, pb = _bucket(na), _bucket(nb)
        da = np.zeros((pa, fa.descriptors.shape[1]), np.float32)
        db = np.zeros((pb, fb.descriptors.shape[1]), np.float32)
        da[:na], db[:nb] = fa.descriptors, fb.descriptors
        ab_d, ab2, ba_d, ba2 = (np.asarray(x) for x in _knn2(da, db, np.int32(na), np.int32(nb)))
        ab_d, ab2, ba_d, ba2 = ab_d[:na], ab2[:na], ba_d[:nb], ba2[:nb]
        nn_ab = ab2[:, 0]
        r_ab = np.sqrt(ab_d[:, 0] / np.maximum(ab_d[:, 1], 1e-12))
        ia = np.arange(len(fa))
        r = r_ab
        keep = r_ab < self.ratio
        if self.mutual:
            nn_ba = ba2[:, 0]
            r_ba = np.sqrt(ba_d[:, 0] / np.maximum(ba_d[:, 1], 1e-12))
            keep &= nn_ba[nn_ab] == ia
            r = np.maximum(r_ab, r_ba[nn_ab])
            keep &= r < self.ratio
        ia = ia[keep]
        ib = nn_ab[keep]
        conf = np.clip(1.0 - r[keep] / self.ratio, 0.0, 1.0).astype(np.float32)
        order = np.argsort(-conf, kind="stable")
        if self.max_matches is not None:
            order = order[: self.max_matches]
        ia, ib, conf = ia[order], ib[order], conf[order]
        return Matches(fa.uv[ia].copy(), fb.uv[ib].copy(), conf, np.ones(len(ia), bool))

    def __call__(self, img_a, img_b, mask_a=None, mask_b=None) -> Matches:
        """See ``Matcher``. Returns host NumPy Matches sorted by confidence (descending)."""
        return self.match_features(self.detect(img_a, mask_a, name="img_a"), self.detect(img_b, mask_b, name="img_b"))


# --------------------------------------------------------------------------- scoring
def _mask_lookup(uv: Array, mask: Array) -> Array:
    """Nearest-pixel mask value (> 0.5 = inside) for uv (M, 2); outside the image = False."""
    h, w = mask.shape
    col = jnp.floor(uv[:, 0]).astype(jnp.int32)
    row = jnp.floor(uv[:, 1]).astype(jnp.int32)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    val = mask[jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1)]
    return inside & (val > 0.5)


def match_score(matches: Matches, mask_a: Array | None = None, mask_b: Array | None = None) -> Array:
    """Confidence-weighted count of valid matches inside the object masks (the paper's proxy).

    matches: Matches (M rows); mask_a: optional (H_a, W_a) bool/float for image a,
    mask_b likewise for image b (> 0.5 = object).  A match counts when it is valid and
    inside every given mask.  Returns () float32 >= 0; jittable for fixed-size matches.
    """
    uv_a, uv_b = jnp.asarray(matches.uv_a), jnp.asarray(matches.uv_b)
    w = jnp.asarray(matches.confidence, jnp.float32) * jnp.asarray(matches.valid).astype(jnp.float32)
    for name, m, uv in (("mask_a", mask_a, uv_a), ("mask_b", mask_b, uv_b)):
        if m is None:
            continue
        m = jnp.asarray(m)
        if m.ndim != 2:
            raise ValueError(f"{name} must have shape (H, W), got {tuple(m.shape)}")
        if m.dtype == bool:
            m = m.astype(jnp.float32)
        w = w * _mask_lookup(uv, m).astype(jnp.float32)
    return jnp.sum(w)


def match_scores(matcher: Matcher, ref_image, ref_mask, images, masks=None) -> np.ndarray:
    """``match_score`` of one reference view (the demonstration) against many views.

    ref_image: (H, W, 3); ref_mask: (H, W) or None; images: sequence or (N, H', W', 3)
    array; masks: None or a sequence / (N, H', W') array of object masks.  The reference
    is matched as image a.  With a ``SiftMatcher`` its keypoints are detected once.
    Returns (N,) float32 (role assignment, §III-B; candidate initialisation, §III-C).
    """
    n = len(images)
    if masks is not None and len(masks) != n:
        raise ValueError(f"masks must have one entry per image ({n}), got {len(masks)}")
    out = np.zeros((n,), np.float32)
    cached = matcher.detect(ref_image, ref_mask, name="ref_image") if isinstance(matcher, SiftMatcher) else None
    for i in range(n):
        mask_i = None if masks is None else masks[i]
        if cached is not None:
            m = matcher.match_features(cached, matcher.detect(images[i], mask_i, name=f"images[{i}]"))
        else:
            m = matcher(ref_image, images[i], ref_mask, mask_i)
        out[i] = float(match_score(m, ref_mask, mask_i))
    return out
