"""Check that a folder of slim view-cache entries (``plan_cache.export_slim``) replays on this machine: every
entry's scene is built again from its key, its robot found among the evaluation population by its digest,
and its test image rendered at the stored capture state and compared with the stored digest (``tt._full``,
what a grid does on a slim hit).  A renderer that draws other pixels (another GL stack) fails here rather
than mid-grid.

    MUJOCO_GL=egl .venv/bin/python benchmarks/check_slim_views.py DIR [--export-from FULL_DIR]

``--export-from``: first export the full cache FULL_DIR into DIR.  Writes results/check_slim_views.json
(counts, sizes, failures) and prints one line per entry that fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np  # noqa: E402
from harness import RESULTS_DIR, provenance, write_json_atomic  # noqa: E402

from obact_jax._io import load_npz  # noqa: E402
from obact_jax.evaluate import tt  # noqa: E402
from obact_jax.evaluate.config import EvalConfig  # noqa: E402
from obact_jax.evaluate.plan_cache import _unpack, export_slim  # noqa: E402
from stored_scenes import StoredScenes  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", help="folder of slim entries (<task>/<digest>.npz)")
    ap.add_argument("--export-from", default=None, help="a full view cache to export into DIR first")
    ap.add_argument("--robots", type=int, default=EvalConfig().robots, help="the population to search")
    ap.add_argument("--name", default="check_slim_views")
    args = ap.parse_args(argv)
    exported = None
    if args.export_from:
        exported = export_slim(args.export_from, args.dir)
        print(exported)
    scenes = StoredScenes(args.robots)
    sizes, failures, checked = [], [], 0
    for path in sorted(glob.glob(os.path.join(args.dir, "*", "*.npz"))):
        key, entry = _unpack(path, load_npz(path, "view cache entry"))
        if not entry.slim:
            continue
        sizes.append(os.path.getsize(path))
        try:
            ctx, scene = scenes.scene(key)
            tt._full(ctx, scene, entry)
            checked += 1
        except ValueError as e:
            failures.append({"path": path, "reason": str(e)})
            print(path, e, flush=True)
    scenes.close()
    out = {"provenance": provenance(), "dir": args.dir,
           "exported": None if exported is None else dataclasses.asdict(exported),
           "slim_entries": len(sizes), "replayed": checked, "failures": failures,
           "size_kb": {"median": float(np.median(sizes)) / 1e3, "max": float(max(sizes)) / 1e3} if sizes else None}
    path = os.path.join(RESULTS_DIR, f"{args.name}.json")
    write_json_atomic(path, out)
    print(f"{checked}/{len(sizes)} slim entries replay bit for bit; wrote {path}")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
