"""Render every candidate view and score it against the demonstration (§III-C "Optimal View
Initialization"): the confidence-weighted count of matches on the object, the same score as role
assignment.  The object region of a rendered view comes from the label channel of the Gaussians
(``features[..., obj_channel] > 0.5``), the stand-in for segmenting the render.

Rendering is batched (a fixed batch size, the last batch padded, so one compile); the matcher runs
on the host, one image at a time.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from obact_jax.active.candidates import Candidates
from obact_jax.geometry import SE3, Camera
from obact_jax import splat
from obact_jax.splat import Gaussians, RenderConfig
from obact_jax.vision import Matcher, SiftMatcher, match_scores

INFEASIBLE_SCORE = -1.0  # below every real score (>= 0); never NaN or inf


@dataclasses.dataclass(frozen=True)
class CandidateRenders:
    """Host arrays. rgb: (B, H, W, 3) float32 in [0, 1]; obj_mask: (B, H, W) bool; alpha: (B, H, W);
    num_overflow: (B,) int (tile-capacity overflow per view; > 0 means dropped Gaussians);
    seconds: wall time of the rendering; rendered: (B,) bool, the views actually rendered (``score_candidates``
    renders only the feasible candidates; the others' rows are zero)."""

    rgb: np.ndarray
    obj_mask: np.ndarray
    alpha: np.ndarray
    num_overflow: np.ndarray
    seconds: float
    rendered: np.ndarray

    @property
    def num_rendered(self) -> int:
        return int(np.count_nonzero(self.rendered))

    def scattered(self, index: np.ndarray, count: int) -> "CandidateRenders":
        """These renders placed at rows ``index`` (B,) of ``count`` rows, the other rows zero and not rendered."""
        def put(a):
            out = np.zeros((count,) + a.shape[1:], a.dtype)
            out[index] = a
            return out
        return CandidateRenders(put(self.rgb), put(self.obj_mask), put(self.alpha), put(self.num_overflow),
                                self.seconds, put(self.rendered))


@dataclasses.dataclass(frozen=True)
class CandidateScores:
    """scores: (B,) float32, match score per candidate, INFEASIBLE_SCORE (-1) where infeasible;
    order: (B,) candidate indices, best first; best_index: int; valid: False when no candidate is
    feasible or the best has no match on the object; reason: '' or why not valid;
    renders: the CandidateRenders; render_seconds / match_seconds: wall times; num_overflow: int, the largest
    tile overflow over the candidates' renders (0 = exact)."""

    scores: np.ndarray
    order: np.ndarray
    best_index: int
    valid: bool
    reason: str
    renders: CandidateRenders
    render_seconds: float
    match_seconds: float
    num_overflow: int

    def top_k(self, k: int) -> np.ndarray:
        """Indices of the k best feasible candidates (fewer if fewer are feasible), (k',) int."""
        feasible = self.scores[self.order] > INFEASIBLE_SCORE
        return self.order[feasible][:k]


@functools.partial(jax.jit, static_argnames=("obj_channel", "render"))
def _render_batch(gaussians, camera, T_world_cam, obj_channel, render: RenderConfig):
    # render() maps over the pose batch itself (RenderConfig.pose_batching: lax.map on CPU, which keeps
    # the compositor's per-view early exit that vmap would turn into compute-both-branches).
    out = splat.render(gaussians, camera, T_world_cam.inverse(), config=render)
    return out.rgb, out.features[..., obj_channel], out.alpha, out.num_overflow


def render_candidates(
    gaussians: Gaussians,
    camera: Camera,
    T_world_cam: SE3,
    *,
    obj_channel: int = 0,
    batch_size: int = 32,
    render: RenderConfig = RenderConfig(),
    threads: int | None = None,
) -> CandidateRenders:
    """Render B camera poses in fixed-size batches.

    gaussians: scene with ``features[:, obj_channel]`` = 1 on the object, 0 elsewhere; camera:
    intrinsics (H x W); T_world_cam: SE3 (B,) camera poses; batch_size: poses per jitted call;
    render: the render settings (``splat.RenderConfig``: tile capacity, background, ...); threads: batches
    rendered at once from host threads (default: the CPU's cores on a CPU, 1 on an accelerator).  The CPU
    compositor runs on one core, so on this 2-core machine two threads render 96 candidates 1.87x faster
    (2026-12-17); the images are the same.
    """
    if not isinstance(render, RenderConfig):
        raise ValueError(f"render must be a RenderConfig, got {type(render).__name__}")
    if not isinstance(T_world_cam, SE3) or len(T_world_cam.batch_shape) != 1:
        raise ValueError("T_world_cam must be an SE3 with one batch axis (B,)")
    if not 0 <= obj_channel < gaussians.num_features:
        raise ValueError(f"obj_channel must index gaussians.features (C={gaussians.num_features}), got {obj_channel}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if threads is None:
        threads = (os.cpu_count() or 1) if render.resolved().platform == "cpu" else 1
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an int >= 1 or None, got {threads!r}")
    b = T_world_cam.batch_shape[0]
    q = np.asarray(T_world_cam.wxyz_xyz)
    bs = min(batch_size, b)

    def one(s):
        chunk = q[s:s + bs]
        n = chunk.shape[0]
        if n < bs:  # pad with the last pose so every call has one shape (one compile)
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], bs - n, 0)])
        out = jax.device_get(_render_batch(gaussians, camera, SE3(jnp.asarray(chunk)), obj_channel, render))
        return [o[:n] for o in out]

    t0 = time.perf_counter()
    starts = list(range(0, b, bs))
    outs = [one(starts[0])]  # the first alone: it compiles, and two threads would compile it twice
    if len(starts) > 1:
        with concurrent.futures.ThreadPoolExecutor(max_workers=min(threads, len(starts) - 1)) as pool:
            outs += list(pool.map(one, starts[1:]))
    rgb, lab, alpha, ovf = (list(x) for x in zip(*outs))
    secs = time.perf_counter() - t0
    rgb = np.clip(np.concatenate(rgb), 0.0, 1.0).astype(np.float32)
    return CandidateRenders(rgb=rgb, obj_mask=np.concatenate(lab) > 0.5, alpha=np.concatenate(alpha),
                            num_overflow=np.concatenate(ovf), seconds=secs, rendered=np.ones((b,), bool))


def score_candidates(
    gaussians: Gaussians,
    camera: Camera,
    candidates: Candidates,
    demo_image,
    demo_mask,
    *,
    matcher: Matcher | None = None,
    obj_channel: int = 0,
    batch_size: int = 32,
    min_mask_pixels: int = 4,
    render: RenderConfig = RenderConfig(),
) -> CandidateScores:
    """Render the feasible candidates and score each by ``match_score`` against the demonstration image.

    demo_image: (H', W', 3) float in [0, 1] or uint8; demo_mask: (H', W') object mask of the demo;
    matcher: default ``SiftMatcher()``; a candidate whose rendered object mask has fewer than
    ``min_mask_pixels`` pixels scores 0 (nothing of the object to match); infeasible candidates are
    not matched and score INFEASIBLE_SCORE; render: the render settings.  Returns CandidateScores.
    """
    demo_image = np.asarray(demo_image)
    demo_mask = np.asarray(demo_mask)
    if demo_image.ndim != 3 or demo_image.shape[-1] != 3:
        raise ValueError(f"demo_image must have shape (H, W, 3), got {demo_image.shape}")
    if demo_mask.shape != demo_image.shape[:2]:
        raise ValueError(f"demo_mask must have shape {demo_image.shape[:2]}, got {demo_mask.shape}")
    matcher = SiftMatcher() if matcher is None else matcher
    feasible = np.asarray(candidates.feasible, bool)
    todo = np.nonzero(feasible)[0]
    # only the feasible candidates are rendered (about half of the hemisphere): the others cannot be chosen
    if todo.size:
        T = SE3(jnp.asarray(np.asarray(candidates.T_world_cam.wxyz_xyz)[todo]))
        renders = render_candidates(gaussians, camera, T, obj_channel=obj_channel, batch_size=batch_size,
                                    render=render).scattered(todo, candidates.count)
    else:
        h, w = camera.height, camera.width
        renders = CandidateRenders(np.zeros((0, h, w, 3), np.float32), np.zeros((0, h, w), bool),
                                   np.zeros((0, h, w), np.float32), np.zeros((0,), np.int32), 0.0,
                                   np.zeros((0,), bool)).scattered(todo, candidates.count)
    scores = np.full((candidates.count,), INFEASIBLE_SCORE, np.float32)
    t0 = time.perf_counter()
    has_obj = renders.obj_mask[todo].sum(axis=(1, 2)) >= min_mask_pixels
    scores[todo[~has_obj]] = 0.0
    idx = todo[has_obj]
    if idx.size:
        scores[idx] = match_scores(matcher, demo_image, demo_mask > 0.5, renders.rgb[idx], renders.obj_mask[idx])
    match_secs = time.perf_counter() - t0
    order = np.argsort(-scores, kind="stable")
    best = int(order[0])
    if not feasible.any():
        valid, reason = False, "no feasible candidate"
    elif scores[best] <= 0.0:
        valid, reason = False, "no candidate has a match on the object"
    else:
        valid, reason = True, ""
    return CandidateScores(scores=scores, order=order, best_index=best, valid=valid, reason=reason,
                           renders=renders, render_seconds=renders.seconds, match_seconds=match_secs,
                           num_overflow=int(np.max(renders.num_overflow, initial=0)))
