"""Grouped bar chart of success rates with Wilson 95 % error bars, one group per Table I column
(task x occlusion, then the sums), one bar per (method, camera) row.  Drawn with matplotlib when it is
importable (the ``plots`` extra), else with OpenCV (a runtime dependency); written atomically as PNG."""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from obact_jax.evaluate import paper as _paper
from obact_jax.evaluate.results import atomic_write_bytes
from obact_jax.evaluate.stats import Z95, sum_tallies, tally, wilson_interval
from obact_jax.evaluate.tables import _ordered, row_label

# Bar colours as RGB (colour-blind-safe Okabe-Ito order).
_COLOURS = [(230, 159, 0), (0, 114, 178), (0, 158, 115), (213, 94, 0), (204, 121, 167), (86, 180, 233)]


def chart_data(records: Sequence[Mapping], *, methods=None, cameras=None, tasks=None, z: float = Z95,
               paper: Mapping | None = _paper.PAPER_TABLE_I):
    """(group_labels: list[str], series_labels: list[str], rate, lo, hi: (S, G) float64 arrays, NaN where a
    cell has no episodes).  Groups: task x {no occ, occ}, then "Sum no occ", "Sum occ"; as in the table, the
    sums add only the columns ``paper`` has (all columns when ``paper`` is None)."""
    tl = tally(records)
    methods = list(methods) if methods is not None else _ordered({k[0] for k in tl}, _paper.METHODS)
    cameras = list(cameras) if cameras is not None else _ordered({k[1] for k in tl}, _paper.CAMERAS)
    tasks = list(tasks) if tasks is not None else _ordered({k[3] for k in tl}, _paper.TASKS)
    cols = [(t, o) for t in tasks for o in (False, True)]
    groups = [f"{_paper.TASK_LABELS.get(t, t)}\n{'occ' if o else 'no occ'}" for t, o in cols]
    groups += ["Sum\nno occ", "Sum\nocc"]
    series = [(m, c) for m in methods for c in cameras]
    rate = np.full((len(series), len(groups)), np.nan)
    lo, hi = rate.copy(), rate.copy()
    for i, (m, c) in enumerate(series):
        ts = [tl.get((m, c, o, t)) for t, o in cols]
        ts += [sum_tallies(tl[(m, c, o, t)] for t in tasks
                           if (m, c, o, t) in tl and (paper is None or _paper.paper_task_has(o, t, paper)))
               for o in (False, True)]
        for j, t in enumerate(ts):
            if t is not None and t.episodes > 0:
                rate[i, j] = t.successes / t.episodes
                lo[i, j], hi[i, j] = wilson_interval(t.successes, t.episodes, z)
    return groups, [row_label(m, c) for m, c in series], rate, lo, hi


def render_bar_chart_cv2(groups, series, rate, lo, hi, size=(1280, 560), title="Success rate (Wilson 95 %)"):
    """The chart as an (H, W, 3) uint8 BGR image drawn with OpenCV; ``size`` is (width, height) in pixels."""
    import cv2

    W, H = int(size[0]), int(size[1])
    img = np.full((H, W, 3), 255, np.uint8)
    font, fs = cv2.FONT_HERSHEY_SIMPLEX, max(0.35, min(W, H) / 1400)
    th = 1
    left, right, top, bottom = int(0.06 * W), int(0.02 * W), int(0.14 * H), int(0.16 * H)
    x0, x1, y0, y1 = left, W - right, top, H - bottom  # plot area, y0 at 100 %

    def ypix(v):
        return int(round(y1 - (y1 - y0) * float(v)))

    for v in (0.0, 0.25, 0.5, 0.75, 1.0):  # grid and y ticks
        y = ypix(v)
        cv2.line(img, (x0, y), (x1, y), (225, 225, 225) if v > 0 else (0, 0, 0), 1)
        txt = f"{int(100 * v)}%"
        (tw, tht), _ = cv2.getTextSize(txt, font, fs, th)
        cv2.putText(img, txt, (x0 - tw - 6, y + tht // 2), font, fs, (0, 0, 0), th, cv2.LINE_AA)
    cv2.line(img, (x0, y0), (x0, y1), (0, 0, 0), 1)
    S, G = rate.shape
    gw = (x1 - x0) / max(G, 1)
    bw = 0.8 * gw / max(S, 1)
    for j in range(G):
        gx = x0 + j * gw + 0.1 * gw
        for i in range(S):
            if not np.isfinite(rate[i, j]):
                continue
            r, g, b = _COLOURS[i % len(_COLOURS)]
            bx0, bx1 = int(round(gx + i * bw)), int(round(gx + (i + 1) * bw)) - 1
            cv2.rectangle(img, (bx0, ypix(rate[i, j])), (max(bx0, bx1), y1), (b, g, r), -1)
            cx = (bx0 + bx1) // 2
            cap = max(2, int(bw / 4))
            ylo, yhi = ypix(lo[i, j]), ypix(hi[i, j])
            cv2.line(img, (cx, ylo), (cx, yhi), (0, 0, 0), 1, cv2.LINE_AA)
            cv2.line(img, (cx - cap, ylo), (cx + cap, ylo), (0, 0, 0), 1)
            cv2.line(img, (cx - cap, yhi), (cx + cap, yhi), (0, 0, 0), 1)
        for k, part in enumerate(groups[j].split("\n")):  # group label, one line per part
            (tw, tht), _ = cv2.getTextSize(part, font, fs, th)
            cx = int(x0 + (j + 0.5) * gw)
            cv2.putText(img, part, (cx - tw // 2, y1 + 8 + (k + 1) * (tht + 6)), font, fs, (0, 0, 0), th,
                        cv2.LINE_AA)
    (tw, tht), _ = cv2.getTextSize(title, font, fs * 1.2, th)
    cv2.putText(img, title, (x0, 8 + tht), font, fs * 1.2, (0, 0, 0), th, cv2.LINE_AA)
    lx = x0
    ly = 8 + tht + 14
    for i, name in enumerate(series):  # legend, one row under the title
        r, g, b = _COLOURS[i % len(_COLOURS)]
        (tw, tht2), _ = cv2.getTextSize(name, font, fs, th)
        cv2.rectangle(img, (lx, ly), (lx + 14, ly + 14), (b, g, r), -1)
        cv2.putText(img, name, (lx + 20, ly + 12), font, fs, (0, 0, 0), th, cv2.LINE_AA)
        lx += 20 + tw + 24
    return img


def _render_matplotlib(groups, series, rate, lo, hi, size, title) -> bytes:
    import io

    # Figure + Agg canvas, not pyplot: no global backend switch or figure registry in the caller's process.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    S, G = rate.shape
    x = np.arange(G)
    bw = 0.8 / max(S, 1)
    for i in range(S):
        ok = np.isfinite(rate[i])
        err = np.vstack([rate[i] - lo[i], hi[i] - rate[i]])[:, ok]
        ax.bar(x[ok] - 0.4 + (i + 0.5) * bw, rate[i][ok], bw, yerr=err, capsize=2, label=series[i],
               color=np.array(_COLOURS[i % len(_COLOURS)]) / 255.0)
    ax.set_xticks(x, groups, fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.set_title(title)
    ax.legend(fontsize=8, ncol=max(1, S))
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)  # no bbox_inches: keep the requested pixel size
    return buf.getvalue()


def write_bar_chart(path: str | os.PathLike, records: Sequence[Mapping], *, methods=None, cameras=None,
                    tasks=None, size: tuple[int, int] = (1280, 560), backend: str = "auto", z: float = Z95,
                    title: str = "Success rate (Wilson 95 %)", paper: Mapping | None = _paper.PAPER_TABLE_I) -> str:
    """Write the grouped bar chart of ``records`` to ``path`` (PNG, atomically); returns the backend used.

    ``size``: (width, height) pixels, at least (320, 200).  ``backend``: "auto" (matplotlib if importable,
    else "cv2"), "matplotlib" or "cv2".
    """
    if backend not in ("auto", "cv2", "matplotlib"):
        raise ValueError(f"backend must be 'auto', 'cv2' or 'matplotlib', got {backend!r}")
    if len(size) != 2 or int(size[0]) < 320 or int(size[1]) < 200:
        raise ValueError(f"size must be (width >= 320, height >= 200), got {size!r}")
    data = chart_data(records, methods=methods, cameras=cameras, tasks=tasks, z=z, paper=paper)
    if backend == "auto":
        try:
            import matplotlib  # noqa: F401
            backend = "matplotlib"
        except ImportError:
            backend = "cv2"
    if backend == "matplotlib":
        png = _render_matplotlib(*data, size=size, title=title)
    else:
        import cv2
        ok, enc = cv2.imencode(".png", render_bar_chart_cv2(*data, size=size, title=title))
        if not ok:
            raise RuntimeError("cv2.imencode failed to encode the chart")
        png = enc.tobytes()
    atomic_write_bytes(path, png)
    return backend
