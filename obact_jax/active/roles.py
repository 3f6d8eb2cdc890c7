"""Role assignment (§III-B): the arm whose exploration views match the demonstration best becomes
the observer, the other the actor.  The score per view is ``match_score`` (confidence-weighted
matches on the object) against the demonstration image; an arm's aggregate is the sum over its
views (or the max, which favours one very good view)."""

from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np

from obact_jax.vision import Matcher, SiftMatcher, match_scores


@dataclasses.dataclass(frozen=True)
class RoleAssignment:
    """observer, actor: arm names; view_scores: arm -> (V,) float32 match score per exploration view;
    aggregate: arm -> float; valid: False when no view of either arm has a match on the object
    (the observer is then the first arm, arbitrarily); reason: '' or why not valid."""

    observer: str
    actor: str
    view_scores: dict
    aggregate: dict
    valid: bool
    reason: str


def assign_roles(
    demo_image,
    demo_mask,
    arm_images: Mapping[str, Sequence],
    arm_masks: Mapping[str, Sequence] | None = None,
    *,
    matcher: Matcher | None = None,
    aggregate: str = "sum",
) -> RoleAssignment:
    """Pick the observer among exactly two arms.

    demo_image: (H, W, 3) float in [0, 1] or uint8; demo_mask: (H, W) object mask or None;
    arm_images: {arm: V images (H', W', 3)} in a fixed order (ties go to the first arm);
    arm_masks: {arm: V object masks (H', W')} or None (whole images); matcher: default SiftMatcher();
    aggregate: "sum" or "max" over an arm's views.
    """
    if aggregate not in ("sum", "max"):
        raise ValueError(f"aggregate must be 'sum' or 'max', got {aggregate!r}")
    arms = list(arm_images)
    if len(arms) != 2:
        raise ValueError(f"arm_images must name exactly two arms, got {arms}")
    if arm_masks is not None and set(arm_masks) != set(arms):
        raise ValueError(f"arm_masks must have the same arms as arm_images ({arms}), got {list(arm_masks)}")
    matcher = SiftMatcher() if matcher is None else matcher
    ref_mask = None if demo_mask is None else np.asarray(demo_mask) > 0.5
    view_scores, agg = {}, {}
    for arm in arms:
        imgs = arm_images[arm]
        if len(imgs) == 0:
            raise ValueError(f"arm_images[{arm!r}] must hold at least one image")
        masks = None if arm_masks is None else [np.asarray(m) > 0.5 for m in arm_masks[arm]]
        s = match_scores(matcher, demo_image, ref_mask, imgs, masks)
        view_scores[arm] = s
        agg[arm] = float(s.sum() if aggregate == "sum" else s.max())
    # strict '>' so ties keep the first arm
    observer = arms[1] if agg[arms[1]] > agg[arms[0]] else arms[0]
    actor = arms[0] if observer == arms[1] else arms[1]
    valid = max(agg.values()) > 0.0
    return RoleAssignment(observer=observer, actor=actor, view_scores=view_scores, aggregate=agg, valid=valid,
                          reason="" if valid else "no exploration view has a match on the object")
