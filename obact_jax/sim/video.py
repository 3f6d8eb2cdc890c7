"""MP4 videos of episodes: encode and decode frames (PyAV, the optional ``video`` extra: its wheels bundle
FFmpeg, so no system codec is needed) and film a recorded sequence of physics states from one camera.

An episode's film is recorded as states (``qpos`` (nq,) at a fixed rate, cheap to keep for a whole batch)
and rendered afterwards, one episode at a time, so a batch never holds more than one episode's frames.
Videos are H.264 in yuv420p (what browsers and players expect), written atomically (temp file + rename).
"""

from __future__ import annotations

import fractions
import os
from typing import Sequence

import numpy as np

from obact_jax._io import atomic_write

FILM_HZ = 10.0  # frames per second of the episode videos (a 50 Hz control loop filmed every 5th step)
CODEC = "libx264"


def _av():
    try:
        import av
    except ImportError as e:  # an optional extra: say how to get it
        raise ImportError("videos need PyAV: pip install -e '.[video]' (or '.[test]')") from e
    return av


def _check_frames(frames) -> np.ndarray:
    f = np.asarray(frames)
    if f.ndim != 4 or f.shape[-1] != 3 or f.shape[0] < 1 or f.shape[1] < 2 or f.shape[2] < 2:
        raise ValueError(f"frames must be (T, H, W, 3) with T >= 1 and H, W >= 2, got shape {f.shape}")
    if f.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {f.dtype}")
    return f


def write_mp4(path: str | os.PathLike, frames, fps: float = FILM_HZ, *, crf: int = 23) -> None:
    """Write ``frames`` (T, H, W, 3) uint8 RGB as an H.264 MP4 at ``fps`` frames per second to ``path``
    (atomically).  Odd H or W are padded by one edge row / column (yuv420p needs even sizes)."""
    f = _check_frames(frames)
    if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    t, h, w, _ = f.shape
    if h % 2 or w % 2:
        f = np.pad(f, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    av = _av()
    rate = fractions.Fraction(fps).limit_denominator(1000)

    def encode(fobj):
        with av.open(fobj, mode="w", format="mp4") as box:
            stream = box.add_stream(CODEC, rate=rate)
            stream.width, stream.height = f.shape[2], f.shape[1]
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": str(int(crf))}
            for img in f:
                for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                    box.mux(packet)
            for packet in stream.encode():  # flush the encoder's delayed frames
                box.mux(packet)

    atomic_write(path, encode)


def read_mp4(path: str | os.PathLike) -> tuple[np.ndarray, float]:
    """Decode a video: (frames (T, H, W, 3) uint8 RGB, frames per second).  Raises ValueError for a file
    with no video stream."""
    av = _av()
    with av.open(os.fspath(path)) as box:
        if not box.streams.video:
            raise ValueError(f"{os.fspath(path)!r} has no video stream")
        stream = box.streams.video[0]
        fps = float(stream.average_rate) if stream.average_rate else float("nan")
        frames = [fr.to_ndarray(format="rgb24") for fr in box.decode(stream)]
    if not frames:
        raise ValueError(f"{os.fspath(path)!r} holds no frames")
    return np.stack(frames), fps


def film_to_mp4(path: str | os.PathLike, renderer, states, arm: str, *, fps: float = FILM_HZ) -> float:
    """Film ``states`` (F, nq) from ``arm``'s wrist camera at the capture size (``aloha.CAPTURE_SIZE``) with
    ``renderer`` and write them to ``path`` at ``fps``; returns the wall seconds it took (render, encode)."""
    import time

    from obact_jax.sim import aloha
    t0 = time.perf_counter()
    w, h = aloha.CAPTURE_SIZE
    write_mp4(path, film(renderer, np.asarray(states), f"{arm}/wrist", width=w, height=h), fps)
    return time.perf_counter() - t0


def film_every() -> int:
    """Control steps per video frame: the 50 Hz control loop (``aloha.CONTROL_HZ``) filmed at ``FILM_HZ``."""
    from obact_jax.sim import aloha
    return max(1, int(round(aloha.CONTROL_HZ / FILM_HZ)))


class StateTrace:
    """Keeps the physics' qpos every ``every``-th call (a callback for ``robot.drive``'s ``on_step`` and the
    like: ``every`` = 5 films a 50 Hz control loop at ``FILM_HZ``); ``states`` is the list kept.  ``mark(data)``
    keeps one state now (the first and last frame of a motion)."""

    def __init__(self, every: int = 5):
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an int >= 1, got {every!r}")
        self.every = every
        self.states: list[np.ndarray] = []
        self._n = 0

    def __call__(self, data) -> None:
        self._n += 1
        if self._n % self.every == 0:
            self.states.append(np.array(data.qpos, np.float64))

    def mark(self, data) -> None:
        self.states.append(np.array(data.qpos, np.float64))


def film(renderer, states: Sequence[np.ndarray], camera: str, *, width: int = 320, height: int = 240) -> np.ndarray:
    """Render ``camera`` (a wrist camera name, e.g. 'left/wrist') at each of ``states`` (each a qpos (nq,))
    with ``renderer`` (a ``sim.render.SceneRenderer``; its sensor noise applies, so pass an exact one for
    clean pictures): frames (T, height, width, 3) uint8."""
    if len(states) == 0:
        raise ValueError("states must hold at least one qpos")
    out = np.empty((len(states), height, width, 3), np.uint8)
    for i, q in enumerate(states):
        out[i] = renderer.render(np.asarray(q, np.float64), camera, width=width, height=height, depth=False,
                                 seg=False).rgb
    return out


__all__ = ["CODEC", "FILM_HZ", "StateTrace", "film", "film_every", "film_to_mp4", "read_mp4", "write_mp4"]
