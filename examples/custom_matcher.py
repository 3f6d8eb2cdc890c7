"""Plug your own matcher in: an ORB matcher (OpenCV) scores candidate views (III-C) and assigns roles (III-B).

Any ``__call__(img_a, img_b, mask_a=None, mask_b=None) -> vision.Matches`` is a ``vision.Matcher`` (RoMa, ...).
``plan_view`` takes it through ``PipelineConfig(matcher=m, role_matcher=m)`` (renders / real captures vs the demo).
    python examples/custom_matcher.py
"""

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from obact_jax.active import CandidateConfig, PipelineConfig, assign_roles, hemisphere_candidates, score_candidates
from obact_jax.geometry import Camera, look_at
from obact_jax.splat import Gaussians, render
from obact_jax.vision import Matcher, Matches


class OrbMatcher:
    """ORB keypoints + cross-checked Hamming matching; confidence falls with the descriptor distance."""
    def __init__(self, n_features: int = 500, max_distance: float = 64.0):  # hashable by identity, as configs need
        self.orb = cv2.ORB_create(n_features, edgeThreshold=8, patchSize=8)
        self.bf, self.max_distance = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True), max_distance

    def _detect(self, img, mask):
        u8 = np.asarray(img if np.asarray(img).dtype == np.uint8 else np.clip(img, 0, 1) * 255, np.uint8)
        return self.orb.detectAndCompute(cv2.cvtColor(u8, cv2.COLOR_RGB2GRAY),
                                         None if mask is None else (np.asarray(mask) > 0.5).astype(np.uint8))

    def __call__(self, img_a, img_b, mask_a=None, mask_b=None) -> Matches:
        (ka, da), (kb, db) = self._detect(img_a, mask_a), self._detect(img_b, mask_b)
        ms = [] if da is None or db is None else [m for m in self.bf.match(da, db) if m.distance < self.max_distance]
        uv_a = np.array([ka[m.queryIdx].pt for m in ms], np.float32).reshape(-1, 2)
        uv_b = np.array([kb[m.trainIdx].pt for m in ms], np.float32).reshape(-1, 2)
        return Matches.create(uv_a, uv_b, np.array([1 - m.distance / self.max_distance for m in ms], np.float32))


def main():
    matcher, cam = OrbMatcher(), Camera.d405(96, 72)
    assert isinstance(matcher, Matcher)  # the protocol is runtime-checkable
    config = PipelineConfig(matcher=matcher, role_matcher=matcher)  # what plan_view would use (too slow to run here)
    k1, k2 = jax.random.split(jax.random.key(0))  # a textured cube; feature channel 0 = 1 labels it "object"
    gaussians = Gaussians.from_points(jax.random.uniform(k1, (3000, 3), minval=-0.05, maxval=0.05),
                                      jax.random.uniform(k2, (3000, 3)), scales=0.003, features=jnp.ones((3000, 1)))
    demo = render(gaussians, cam, look_at(jnp.array([0.3, 0.0, 0.2]), jnp.zeros(3)).inverse(), config=config.render)
    demo_rgb, demo_mask = np.asarray(demo.rgb), np.asarray(demo.features[..., 0]) > 0.5
    cands = hemisphere_candidates(np.zeros(3), CandidateConfig(radii=(0.36,), elevations_deg=(33.7,)))
    sc = score_candidates(gaussians, cam, cands, demo_rgb, demo_mask, matcher=config.matcher, render=config.render)
    print(f"best of {cands.count} candidates: azimuth {np.degrees(np.asarray(cands.azimuth)[sc.best_index]):.0f} "
          f"deg (the demo's is 0), score {sc.scores[sc.best_index]:.2f}")

    arms = {"left": [11, 0, 1], "right": [5, 6, 7]}  # exploration views: renders near / opposite the demo view
    roles = assign_roles(demo_rgb, demo_mask, {a: list(sc.renders.rgb[i]) for a, i in arms.items()},
                         {a: list(sc.renders.obj_mask[i]) for a, i in arms.items()}, matcher=config.role_matcher)
    print(f"roles with ORB: observer {roles.observer}, actor {roles.actor}, scores {roles.aggregate}")


if __name__ == "__main__":
    main()
