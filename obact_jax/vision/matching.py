"""Sparse feature matching: the ``Matcher`` protocol and an OpenCV SIFT matcher (RoMa's stand-in).

A matcher maps two images (and optional object masks) to a ``Matches`` record of pixel
correspondences with confidences.  ``match_score`` is the paper's view-similarity proxy
(§III-B role assignment, §III-C initialisation): the confidence-weighted count of matches
that lie on the object in both images.

Pixel coordinates follow the package convention (pixel centre of row i, col j at
uv = (j + 0.5, i + 0.5)); OpenCV keypoints (centre at j) are shifted by +0.5.

RoMa matches across large viewpoint changes; plain SIFT stops at about 30-40 deg of out-of-plane rotation.
``SiftMatcher.affine_tilts`` closes part of that gap the way ASIFT does (Morel & Yu 2009), on one side only:
image a (the demonstration) is also detected on affine-simulated copies (tilt t along x after a rotation phi,
phi in steps of 72/t deg), each copy is matched to image b on its own (ratio test and mutual check within the
copy), and the union keeps one match per keypoint of b (the original's where it has one: it is localised best).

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
    """Keypoints of one image: uv (N, 2) float32 pixels, descriptors (N, 128) float32; group: None, or (N,)
    int64, the affine-simulated copy each keypoint was detected in (keypoints of one copy are matched together,
    see ``SiftMatcher.affine_tilts``)."""

    uv: np.ndarray
    descriptors: np.ndarray
    group: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.uv.shape[0])

    def subset(self, keep: np.ndarray) -> "SiftFeatures":
        return SiftFeatures(self.uv[keep], self.descriptors[keep], None if self.group is None else self.group[keep])


def affine_views(tilts: tuple[float, ...]) -> list[tuple[float, float]]:
    """ASIFT's sampling of simulated views: (tilt, rotation deg) pairs, (1, 0) first, then for each tilt t
    the rotations 0, 72/t, 2*72/t, ... below 180 deg."""
    out = [(1.0, 0.0)]
    for t in tilts:
        out += [(float(t), float(phi)) for phi in np.arange(0.0, 180.0, 72.0 / t)]
    return out


def _affine_copy(gray: np.ndarray, mask: np.ndarray, tilt: float, phi_deg: float):
    """gray (H, W) uint8 and mask (H, W) uint8 seen through rotation phi then tilt along x.

    Returns (gray', mask', A) with A (2, 3) mapping original OpenCV pixel coordinates (centre at integer) to
    the copy's.  The tilt subsamples x by 1/t after a Gaussian blur of 0.8 sqrt(t^2 - 1) along x (ASIFT's
    anti-aliasing); pixels the copy invents (outside the rotated original) are masked out with a 4 px margin,
    so no keypoint sits on the canvas border."""
    import cv2

    h, w = gray.shape
    A = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    valid = np.full((h, w), 255, np.uint8)
    if phi_deg != 0.0:
        R = np.vstack([cv2.getRotationMatrix2D((0.0, 0.0), phi_deg, 1.0), [0.0, 0.0, 1.0]])
        corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64) @ R[:2, :2].T
        lo, hi = corners.min(0), corners.max(0)
        R[:2, 2] = -lo
        size = (int(np.ceil(hi[0] - lo[0])) + 1, int(np.ceil(hi[1] - lo[1])) + 1)
        gray = cv2.warpAffine(gray, R[:2], size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mask = cv2.warpAffine(mask, R[:2], size, flags=cv2.INTER_NEAREST, borderValue=0)
        valid = cv2.warpAffine(valid, R[:2], size, flags=cv2.INTER_NEAREST, borderValue=0)
        A = R @ A
    if tilt != 1.0:
        sigma = 0.8 * np.sqrt(tilt * tilt - 1.0)
        k = cv2.getGaussianKernel(2 * int(np.ceil(3.0 * sigma)) + 1, sigma)
        gray = cv2.sepFilter2D(gray, -1, k, np.ones((1, 1)), borderType=cv2.BORDER_REPLICATE)
        S = np.array([[1.0 / tilt, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        size = (max(1, int(np.floor((gray.shape[1] - 1) / tilt)) + 1), gray.shape[0])
        gray = cv2.warpAffine(gray, S[:2], size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mask = cv2.warpAffine(mask, S[:2], size, flags=cv2.INTER_NEAREST, borderValue=0)
        valid = cv2.warpAffine(valid, S[:2], size, flags=cv2.INTER_NEAREST, borderValue=0)
        A = S @ A
    if phi_deg != 0.0 or tilt != 1.0:
        valid = cv2.erode(valid, np.ones((9, 9), np.uint8))
        mask = np.where(valid > 0, mask, 0).astype(np.uint8)
    return gray, mask, A[:2]


# (image hash, mask hash, detector settings) -> SiftFeatures of the affine-simulated detection: the
# demonstration is matched against many images (roles, registration, transfer) and its ~10-30 copies take
# 0.3-0.6 s to detect.  A memo of a pure function of its key; bounded.
_AFFINE_CACHE: "dict[tuple, SiftFeatures]" = {}
_AFFINE_CACHE_SIZE = 8


@dataclasses.dataclass(frozen=True)
class SiftMatcher:
    """OpenCV SIFT + Lowe ratio test + mutual nearest-neighbour check.

    ratio: Lowe's threshold on d1/d2; mutual: keep only mutual nearest neighbours;
    max_features: SIFT keypoint budget per image (0 = unlimited); contrast_threshold:
    SIFT's (lower finds more keypoints on low-texture renders); root_sift: Hellinger
    normalisation of descriptors (RootSIFT, usually more robust); max_matches: keep at most
    this many (most confident) matches (None = all); affine_tilts: tilts (each > 1) simulated on
    image a besides the original (half-ASIFT, see the module docstring; () = plain SIFT).  With the default
    (sqrt 2, 2: 10 copies) the demonstration registered to some exploration view in 22 of 24 TT grid episodes
    (Retrieve Pack aside), plain SIFT in 9.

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
    affine_tilts: tuple[float, ...] = (float(np.sqrt(2.0)), 2.0)

    def __post_init__(self):
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.max_features < 0:
            raise ValueError(f"max_features must be >= 0, got {self.max_features}")
        if not self.contrast_threshold > 0:
            raise ValueError(f"contrast_threshold must be positive, got {self.contrast_threshold}")
        if self.max_matches is not None and self.max_matches < 0:
            raise ValueError(f"max_matches must be >= 0 or None, got {self.max_matches}")
        tilts = tuple(self.affine_tilts)
        if not all(isinstance(t, (int, float)) and np.isfinite(t) and 1.0 < t <= 8.0 for t in tilts):
            raise ValueError(f"affine_tilts must be finite numbers in (1, 8], got {self.affine_tilts!r}")
        object.__setattr__(self, "affine_tilts", tuple(float(t) for t in tilts))

    def detect(self, image, mask=None, *, name: str = "image", affine: bool = False) -> SiftFeatures:
        """SIFT keypoints and descriptors; with ``mask`` only keypoints inside it.

        image: (H, W, 3) uint8 or float in [0, 1]; mask: optional (H, W) bool/float; affine: also detect on
        the copies of ``affine_tilts`` (the features then carry ``group``; a no-op when affine_tilts is ()).
        Detect once and reuse with :meth:`match_features` when one image (the demonstration) is matched
        against many; as image a, detect it with ``affine=True``.
        """
        gray = _to_gray_u8(name, image)
        m = _to_mask_bool(f"mask for {name}", mask, gray.shape)
        if not (affine and self.affine_tilts):
            return self._detect_gray(gray, m)
        import hashlib

        key = (hashlib.sha1(gray.tobytes()).hexdigest(), gray.shape,
               None if m is None else hashlib.sha1(np.packbits(m).tobytes()).hexdigest(),
               self.max_features, self.contrast_threshold, self.edge_threshold, self.root_sift, self.affine_tilts)
        hit = _AFFINE_CACHE.get(key)
        if hit is not None:
            return hit
        m8 = np.full(gray.shape, 255, np.uint8) if m is None else m.astype(np.uint8) * 255
        uvs, descs, groups = [], [], []
        for g, (tilt, phi) in enumerate(affine_views(self.affine_tilts)):
            gray_c, mask_c, A = _affine_copy(gray, m8, tilt, phi)
            f = self._detect_gray(gray_c, mask_c > 0)
            if len(f) == 0:
                continue
            Ainv = np.linalg.inv(np.vstack([A, [0.0, 0.0, 1.0]]))[:2]
            uv = (f.uv - 0.5) @ Ainv[:, :2].T + Ainv[:, 2] + 0.5  # back to the original's pixels
            keep = points_in_mask(uv, m) if m is not None else np.ones(len(uv), bool)
            uvs.append(uv[keep].astype(np.float32))
            descs.append(f.descriptors[keep])
            groups.append(np.full(int(keep.sum()), g, np.int64))
        if uvs:
            out = SiftFeatures(np.concatenate(uvs), np.concatenate(descs), np.concatenate(groups))
        else:
            out = SiftFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.int64))
        if len(_AFFINE_CACHE) >= _AFFINE_CACHE_SIZE:
            _AFFINE_CACHE.pop(next(iter(_AFFINE_CACHE)))
        _AFFINE_CACHE[key] = out
        return out

    def _detect_gray(self, gray: np.ndarray, m: np.ndarray | None) -> SiftFeatures:
        import cv2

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
        """Match two keypoint sets -> Matches (host NumPy arrays, all rows valid).

        With ``fa.group`` (an affine detection) each group is matched to ``fb`` on its own; the union keeps one
        match per keypoint of b (the original image's where it matched, else the most confident copy's)."""
        if fa.group is not None and len(fa) and np.any(fa.group != fa.group[0]):
            ia_all, ib_all, conf_all = [], [], []
            for g in np.unique(fa.group):
                sel = np.flatnonzero(fa.group == g)
                ia, ib, conf = self._match_indices(fa.subset(sel), fb)
                ia_all.append(sel[ia]), ib_all.append(ib), conf_all.append(conf)
            ia, ib, conf = (np.concatenate(x) for x in (ia_all, ib_all, conf_all))
            # One match per keypoint of b: the original's (group 0) where it has one, since its keypoints are
            # localised best, else the most confident copy's.
            plain = fa.group[ia] == 0
            order = np.lexsort((-conf, ~plain))
            ia, ib, conf = ia[order], ib[order], conf[order]
            _, first = np.unique(ib, return_index=True)
            first = first[np.argsort(-conf[first], kind="stable")]
            ia, ib, conf = ia[first], ib[first], conf[first]
        else:
            ia, ib, conf = self._match_indices(fa, fb)
        if self.max_matches is not None:
            ia, ib, conf = ia[: self.max_matches], ib[: self.max_matches], conf[: self.max_matches]
        return Matches(fa.uv[ia].copy(), fb.uv[ib].copy(), conf, np.ones(len(ia), bool))

    def _match_indices(self, fa: SiftFeatures, fb: SiftFeatures):
        """(ia, ib, conf) of the ratio-tested (and mutual) matches, most confident first."""
        if len(fa) < 2 or len(fb) < 2:  # the ratio test needs two neighbours
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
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
        return ia[order], ib[order], conf[order]

    def __call__(self, img_a, img_b, mask_a=None, mask_b=None) -> Matches:
        """See ``Matcher``. Returns host NumPy Matches sorted by confidence (descending).  Image a is the
        reference (the demonstration): it is the side ``affine_tilts`` simulates."""
        return self.match_features(self.detect(img_a, mask_a, name="img_a", affine=True),
                                   self.detect(img_b, mask_b, name="img_b"))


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
    cached = (matcher.detect(ref_image, ref_mask, name="ref_image", affine=True) if isinstance(matcher, SiftMatcher)
              else None)
    for i in range(n):
        mask_i = None if masks is None else masks[i]
        if cached is not None:
            m = matcher.match_features(cached, matcher.detect(images[i], mask_i, name=f"images[{i}]"))
        else:
            m = matcher(ref_image, images[i], ref_mask, mask_i)
        # padded to a bucket of rows and jitted: run eagerly, every new match count compiled ~20 primitives
        # (about 3 s a scene's candidate scoring spent compiling, 2026-12-17 profile)
        out[i] = float(_match_score_jit(m.pad(_bucket(m.size)), _mask_or_none(ref_mask), _mask_or_none(mask_i)))
    return out


def _mask_or_none(mask):
    return None if mask is None else np.asarray(mask, np.float32)


_match_score_jit = jax.jit(match_score)
