"""See a run: the viewer's on-disk format (``viewer.data``: views.json, the Gaussians as an Inria .ply,
images), how one is made from an active-vision plan (``viewer.plan``), what is drawn (``viewer.scene``) and
the browser viewer ``obact view`` serves (``viewer.server``, needs the optional ``viewer`` extra)."""

from obact_jax.viewer.data import (  # noqa: F401
    DATA_FILE, FORMAT, Intrinsics, RobotPose, ViewerCamera, ViewerData, find_viewer_folders, load_viewer_data,
    write_viewer_data,
)

__all__ = ["DATA_FILE", "FORMAT", "Intrinsics", "RobotPose", "ViewerCamera", "ViewerData", "find_viewer_folders",
           "load_viewer_data", "write_viewer_data"]
