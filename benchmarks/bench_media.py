"""What ``--video`` costs an episode (issue 28): filming a trajectory-transfer execution from the observer's
wrist camera, side by side with the execution itself.

    MUJOCO_GL=egl python benchmarks/bench_media.py [--task pick_mug] [--repeats 3] [--out-dir DIR]

One Pick Mug oracle execution is traced as ``obact eval --video`` traces it (``execute_many_traced``, qpos every
``film_every()`` control steps); then, per frame, the render at the capture size (``sim.video.film``) and the
MP4 encode (``sim.video.write_mp4``), and the read-back (``read_mp4``), are timed.  Ratios: video / execution
(what a video adds to an episode's physics) and encode / render.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("MUJOCO_GL", "egl")

from harness import Bench, time_fn  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="pick_mug")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out-dir", default=None)
    args = ap.parse_args(argv)

    from obact_jax.sim import aloha
    from obact_jax.sim.tasks import TaskConfig, get_task
    from obact_jax.sim.tasks.rollout import ExecutionJob, execute_many, execute_many_traced
    from obact_jax.sim.video import film, film_every, read_mp4, write_mp4

    task = get_task(args.task)
    ts = task.build(TaskConfig())
    st = task.randomise(0, ts.config)
    traj = task.oracle(ts, st)
    every = film_every()

    def job():
        return [ExecutionJob(task, ts, st, traj, task.reset(ts, st))]

    bench = Bench("media", config={"task": args.task, "film_every": every, "capture_size": list(aloha.CAPTURE_SIZE)},
                  out_dir=args.out_dir)
    bench.add("execute", time_fn(lambda: execute_many(job(), nthread=0), repeats=args.repeats))
    bench.add("execute_traced", time_fn(lambda: execute_many_traced(job(), nthread=0, every=every),
                                        repeats=args.repeats))
    _, (states,) = execute_many_traced(job(), nthread=0, every=every)
    w, h = aloha.CAPTURE_SIZE
    cam = f"{st.observer}/wrist"
    frames = film(ts.renderer, states, cam, width=w, height=h)
    n = len(frames)
    render = time_fn(lambda: film(ts.renderer, states, cam, width=w, height=h), repeats=args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "episode.mp4")
        encode = time_fn(lambda: write_mp4(path, frames), repeats=args.repeats)
        read = time_fn(lambda: read_mp4(path), repeats=args.repeats)
        size = os.path.getsize(path)
        back, _ = read_mp4(path)
    if back.shape != frames.shape:
        raise RuntimeError(f"read back {back.shape}, wrote {frames.shape}")
    bench.add("render_frames", render, frames=n)
    bench.add("encode_mp4", encode, frames=n, bytes=size)
    bench.add("read_mp4", read, frames=n)
    exe = next(r for r in bench.rows if r["variant"] == "execute")["median_s"]
    video = render.median_s + encode.median_s
    print(f"{n} frames {w}x{h}: render {1e3 * render.median_s / n:.1f} ms/frame, encode "
          f"{1e3 * encode.median_s / n:.1f} ms/frame, {size / 1e3:.0f} kB; video {video:.2f} s vs execution "
          f"{exe:.2f} s ({video / exe:.2f}x)")
    bench.ratio("execute_traced", "execute", label="traced / plain execution (1 = tracing is free)")
    bench.ratio("encode_mp4", "render_frames", label="encode / render")
    bench.finish(extra={"frames": n, "video_s": video, "execute_s": exe, "video_over_execute": video / exe,
                        "mp4_bytes": size})
    return 0


if __name__ == "__main__":
    sys.exit(main())
