"""Procedural surface texture for task objects, so feature matching has something to match.

The paper's objects are real (printed mugs, labelled packs); flat-shaded primitives give SIFT (our
RoMa stand-in) almost no keypoints: on plain Pick Mug views we measured 0-5 matches per view pair.
Every object geom without an explicit material gets a cube-mapped texture: a light, mostly neutral
pattern of smooth colour noise and a few large discs, deterministic in the geom name.  MuJoCo multiplies
the texture by the geom's rgba, so the object keeps its colour (a red handle stays red, in shades).  The discs are
large (3-10 mm on a 10 cm object) so they survive rendering at 320 x 240 from 30 cm.

The six cube faces differ (a 4 x 3 grid image, MuJoCo's ``gridlayout``): one image on every face would repeat
the pattern every 90 deg around an object and let matching "succeed" from the wrong side.

MuJoCo reads textures from files, so the PNG is written once to a cache folder
(``$OBACT_CACHE`` or ``~/.cache/obact_jax``) and reused.
"""

from __future__ import annotations

import hashlib
import os

import cv2
import numpy as np

from obact_jax._io import atomic_write_bytes

TEXTURE_SIZE = 256
_VERSION = 3  # bump when the pattern changes (it seeds the pattern; cached files are keyed by content)
GRID_SIZE = (3, 4)  # rows, columns of the face grid
GRID_LAYOUT = ".U..LFRB.D.."  # MuJoCo's cross layout: up, left, front, right, back, down


def cache_dir() -> str:
    return os.path.join(os.environ.get("OBACT_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "obact_jax")),
                        "textures")


def face_image(name: str, size: int = TEXTURE_SIZE) -> np.ndarray:
    """(size, size, 3) uint8 RGB pattern, a multiplier of the geom colour (mostly light grey)."""
    seed = int.from_bytes(hashlib.sha256(f"{name}|{_VERSION}".encode()).digest()[:8], "little")
    rng = np.random.default_rng(seed)
    # SIFT sees grey levels: the pattern varies in brightness at several scales (smooth noise, discs of
    # many sizes, lines), with a mild tint so colour also differs a little
    noise = cv2.resize(rng.random((12, 12, 3)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    img = 0.35 + 0.55 * (0.8 * noise.mean(-1, keepdims=True) + 0.2 * noise)
    for _ in range(28):
        centre = (int(rng.integers(0, size)), int(rng.integers(0, size)))
        shade = rng.uniform(0.05, 1.0) * (0.75 + 0.25 * rng.random(3))
        cv2.circle(img, centre, int(rng.integers(size // 40, size // 10)), tuple(float(c) for c in shade), -1)
    for _ in range(8):
        p = rng.integers(0, size, (2, 2))
        cv2.line(img, (int(p[0, 0]), int(p[0, 1])), (int(p[1, 0]), int(p[1, 1])), (float(rng.uniform(0, 1)),) * 3,
                 int(rng.integers(2, 6)))
    img = cv2.GaussianBlur(img, (0, 0), 1.0)  # a little pre-filtering against aliasing when drawn small
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def texture_image(name: str, size: int = TEXTURE_SIZE) -> np.ndarray:
    """(3 size, 4 size, 3) uint8: six different faces in ``GRID_LAYOUT`` (unused cells black)."""
    rows, cols = GRID_SIZE
    img = np.zeros((rows * size, cols * size, 3), np.uint8)
    for k, c in enumerate(GRID_LAYOUT):
        if c != ".":
            r, q = divmod(k, cols)
            img[r * size:(r + 1) * size, q * size:(q + 1) * size] = face_image(f"{name}/{c}", size)
    return img


def texture_file(name: str) -> str:
    """Path of the cached grid PNG for geom ``name``, written on first use (atomically)."""
    img = texture_image(name)
    digest = hashlib.sha256(img.tobytes()).hexdigest()[:16]
    path = os.path.join(cache_dir(), f"{digest}.png")
    if not os.path.exists(path):
        ok, png = cv2.imencode(".png", img[..., ::-1])
        if not ok:
            raise RuntimeError("could not encode a texture PNG")
        atomic_write_bytes(path, png.tobytes())
    return path
