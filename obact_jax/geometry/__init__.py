"""Rigid-body geometry: Lie groups, host-side NumPy poses (``host``), pinhole cameras, point-set alignment, ICP and multi-view registration."""

from obact_jax.geometry.align import kabsch, procrustes_ransac, umeyama
from obact_jax.geometry.camera import (
    T_CV_GL_MATRIX,
    Camera,
    T_cv_gl,
    cv_pose_to_gl,
    depth_normals,
    depth_to_points,
    gl_pose_to_cv,
    pixel_grid,
    project,
    unproject,
)
from obact_jax.geometry.icp import ICPResult, ViewRegistration, icp, projective_icp, register_views
from obact_jax.geometry import host
from obact_jax.geometry.host import pose_error
from obact_jax.geometry.se3 import (SE3, SO3, Sim3, look_at, pose_distance, project_to_rotation,
                                    rotation_angle, skew)

__all__ = [
    "host", "SO3", "SE3", "Sim3", "skew", "look_at", "pose_distance", "pose_error", "rotation_angle", "project_to_rotation",
    "Camera", "project", "unproject", "pixel_grid", "depth_to_points", "depth_normals", "T_cv_gl", "T_CV_GL_MATRIX",
    "gl_pose_to_cv", "cv_pose_to_gl", "umeyama", "kabsch", "procrustes_ransac",
    "icp", "projective_icp", "register_views", "ICPResult", "ViewRegistration",
]
