"""What ``obact eval --video`` / ``--save-views`` write beside an evaluation's records, so a person can
look at episodes: an MP4 per episode (the observer's wrist camera through the actor's execution) under
``OUT/videos/<cell>/<episode>.mp4``, and the viewer data of AV episodes (``viewer.data``) under
``OUT/viewer/<cell>/<episode>/``.  Each record names its files relative to OUT (``video``, ``viewer``);
``tables.video_links`` links a few of each cell's videos from table.md.

Neither changes what an episode does (films are rendered from states the physics passed through, with the
scene's exact renderer), so neither is a run setting.  Videos are rendered at the capture size (320 x 240)
at ``sim.video.FILM_HZ`` after the episode's physics ran, one episode at a time.
"""

from __future__ import annotations

import dataclasses
import os

VIDEO_DIR = "videos"
VIEWER_DIR = "viewer"


@dataclasses.dataclass(frozen=True)
class Media:
    """Where an evaluation writes its media (``out``: the evaluation's folder) and which: ``video`` (MP4s
    of the executions) and ``views`` (viewer data of the AV plans computed in this run)."""

    out: str
    video: bool = False
    views: bool = False

    def __post_init__(self):
        if not isinstance(self.out, str) or not self.out:
            raise ValueError(f"out must be a non-empty path string, got {self.out!r}")
        for k in ("video", "views"):
            if not isinstance(getattr(self, k), bool):
                raise ValueError(f"{k} must be a bool, got {getattr(self, k)!r}")


def cell_name(cell) -> str:
    """A cell's folder name, e.g. 'tt_av_pick_mug_occ' (``grid.Cell``)."""
    return f"{cell.method}_{cell.camera}_{cell.task}_{'occ' if cell.occlusion else 'noocc'}"


def video_path(spec) -> str:
    """An episode's video, relative to OUT: videos/<cell>/<episode:04d>.mp4 (``grid.EpisodeSpec``)."""
    return os.path.join(VIDEO_DIR, cell_name(spec.cell), f"{spec.episode:04d}.mp4")


def viewer_path(spec) -> str:
    """An episode's viewer folder, relative to OUT: viewer/<cell>/<episode:04d>."""
    return os.path.join(VIEWER_DIR, cell_name(spec.cell), f"{spec.episode:04d}")


def write_video(out: str, rel: str, renderer, states, observer: str, fps: float | None = None) -> float:
    """Film ``states`` (F, nq) from ``observer``'s wrist camera with ``renderer`` (the scene's exact one)
    into OUT/``rel`` at ``fps`` (default ``FILM_HZ``); returns the wall seconds it took (render, encode)."""
    from obact_jax.sim.video import FILM_HZ, film_to_mp4
    return film_to_mp4(os.path.join(out, rel), renderer, states, observer, fps=FILM_HZ if fps is None else fps)


__all__ = ["Media", "VIDEO_DIR", "VIEWER_DIR", "cell_name", "video_path", "viewer_path", "write_video"]
