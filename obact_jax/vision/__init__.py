"""Image matching, dense differentiable features and soft masks (stand-ins for RoMa, DINOv2, SAM2).

    matcher = SiftMatcher()
    m = matcher(img_demo, img_test, mask_demo, mask_test)     # Matches(uv_a, uv_b, confidence, valid)
    score = match_score(m, mask_demo, mask_test)              # confidence-weighted count on the object

    phi = DescriptorPyramid()                                  # FeatureExtractor, pure JAX, differentiable
    sim = cosine_similarity(phi(img * mask[..., None]), phi(img_demo * mask_demo[..., None]), mask, mask_demo)
    rel = relative_object_pose(key, m, depth_demo, depth_test, cam_demo, cam_test)  # p_test = rel.delta_T_cam_obj @ p_demo
"""

from obact_jax.vision.features import (
    DescriptorPyramid,
    FeatureExtractor,
    PyramidConfig,
    cosine_similarity,
    cosine_similarity_map,
    descriptor_pyramid,
    descriptor_pyramid_reference,
)
from obact_jax.vision.masks import (
    Centroid,
    Recentred,
    disk_mask,
    mask_area_fraction,
    mask_centroid,
    pool_mask,
    recentre,
    shift_image,
    soft_iou,
)
from obact_jax.vision.matching import (
    Matcher,
    Matches,
    SiftFeatures,
    SiftMatcher,
    match_score,
    match_scores,
    points_in_mask,
)
from obact_jax.vision.registration import RelativePose, lift_matches, relative_object_pose, sample_depth

__all__ = [
    "Matcher", "Matches", "SiftMatcher", "SiftFeatures", "match_score", "match_scores", "points_in_mask",
    "FeatureExtractor", "DescriptorPyramid", "PyramidConfig", "descriptor_pyramid", "descriptor_pyramid_reference",
    "cosine_similarity", "cosine_similarity_map",
    "soft_iou", "mask_centroid", "Centroid", "shift_image", "recentre", "Recentred", "pool_mask",
    "mask_area_fraction", "disk_mask",
    "RelativePose", "relative_object_pose", "lift_matches", "sample_depth",
]
