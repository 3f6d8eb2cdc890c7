"""Table I-shaped Markdown of evaluation results: rows = method x camera, columns = task x {no occ, occ} + Sum,
cells "k/n [lo-hi %]" with Wilson 95 % intervals, the paper's values in a row under each of ours; below it the
paired comparison of AV and static on the same scenes (AV-only / static-only successes, exact McNemar p)
and, where the records name videos (``obact eval --video``), links to a few of each cell's."""

from __future__ import annotations

import math
import os
from typing import Mapping, Sequence

from obact_jax.evaluate import paper as _paper
from obact_jax.evaluate.results import atomic_write_bytes
from obact_jax.evaluate.stats import (
    Z95, Paired, Tally, paired_outcomes, relative_gain, sum_paired, sum_tallies, tally, wilson_interval,
)

ROW_LABELS: dict[tuple[str, str], str] = {
    ("tt", "static"): "TT static (3-view)",
    ("tt", "av"): "TT AV",
    ("bc", "static"): "BC static camera",
    ("bc", "av"): "BC AV",
}
ABSENT_MARK = "†"  # our cell has no counterpart in the paper's table
VIDEOS_PER_CELL = 3  # videos linked a cell: successes and failures alike where both exist
EMPTY = "—"        # no episodes
# The occluded sum is also given without this task: most of the occluded gain of the v6 grid was its (issue 21)
SUM_EXCLUDED = "retrieve_pack"


def row_label(method: str, camera: str) -> str:
    """Display name of a (method, camera) row, e.g. ("tt", "av") -> "TT AV"."""
    return ROW_LABELS.get((method, camera), f"{method.upper()} {camera}")


def column_label(task: str, occlusion: bool) -> str:
    """e.g. ("pick_mug", True) -> "Pick Mug occ"."""
    return f"{_paper.TASK_LABELS.get(task, task)} {'occ' if occlusion else 'no occ'}"


def format_cell(t: Tally | None, z: float = Z95) -> str:
    """ "k/n [lo-hi %]" (interval rounded to whole percent), or EMPTY without episodes."""
    if t is None or t.episodes == 0:
        return EMPTY
    lo, hi = wilson_interval(t.successes, t.episodes, z)
    return f"{t.successes}/{t.episodes} [{100 * lo:.0f}-{100 * hi:.0f} %]"


def _ordered(present: set[str], canonical: Sequence[str]) -> list[str]:
    return [x for x in canonical if x in present] + sorted(present - set(canonical))


def _gain_text(g: float) -> str:
    if math.isnan(g):
        return "n/a"
    if math.isinf(g):
        return "+inf"
    return f"{100 * g:+.0f} %"


def table_markdown(records: Sequence[Mapping], *, methods: Sequence[str] | None = None,
                   cameras: Sequence[str] | None = None, tasks: Sequence[str] | None = None,
                   paper: Mapping | None = _paper.PAPER_TABLE_I, z: float = Z95, title: str | None = None) -> str:
    """Markdown for episode ``records`` (dicts with method, camera, occlusion, task, success).

    Rows: each (method, camera) of ``methods`` x ``cameras`` (default: those in the records, paper order),
    each followed, when ``paper`` is given, by a "↳ paper" row with the paper's k/n and its Wilson interval.
    Columns: each task of ``tasks`` x {no occ, occ}, then Sum no occ / Sum occ.  Where ``paper`` is given,
    Sum adds only the columns the paper has (so ours and the paper's add the same cells) and columns the paper
    lacks (Retrieve Pack no occ) carry the ABSENT_MARK in the header and "N/A" in paper rows.  With
    ``SUM_EXCLUDED`` (Retrieve Pack) among several tasks, a third Sum column adds the occluded cells without it.
    Below the table, the relative gain of AV over static on each Sum, ours next to the paper's, and
    (``paired_markdown``) the paired AV-only / static-only counts and McNemar p-values.
    """
    tl = tally(records)
    methods = list(methods) if methods is not None else _ordered({k[0] for k in tl}, _paper.METHODS)
    cameras = list(cameras) if cameras is not None else _ordered({k[1] for k in tl}, _paper.CAMERAS)
    tasks = list(tasks) if tasks is not None else _ordered({k[3] for k in tl}, _paper.TASKS)
    cols = [(t, o) for t in tasks for o in (False, True)]

    def has(o: bool, t: str) -> bool:
        return paper is None or _paper.paper_task_has(o, t, paper)

    header = ["Method"]
    for t, o in cols:
        header.append(column_label(t, o) + ("" if has(o, t) else f" {ABSENT_MARK}"))
    excl = SUM_EXCLUDED in tasks and len(tasks) > 1
    label_x = f"Sum occ w/o {_paper.TASK_LABELS.get(SUM_EXCLUDED, SUM_EXCLUDED)}"
    header += ["Sum no occ", "Sum occ"] + ([label_x] if excl else [])
    lines = [] if title is None else [f"### {title}", ""]
    lines += ["| " + " | ".join(header) + " |", "|" + "|".join([":---"] + [":---:"] * (len(header) - 1)) + "|"]

    sums: dict[tuple[str, str, bool], Tally] = {}
    paper_sums: dict[tuple[str, str, bool], Tally] = {}
    for m in methods:
        for c in cameras:
            row = [row_label(m, c)]
            for t, o in cols:
                row.append(format_cell(tl.get((m, c, o, t)), z))
            for o in (False, True):
                s = sum_tallies(tl[(m, c, o, t)] for t in tasks if (m, c, o, t) in tl and has(o, t))
                sums[(m, c, o)] = s
                row.append(format_cell(s, z))
            if excl:
                row.append(format_cell(sum_tallies(tl[(m, c, True, t)] for t in tasks
                                                   if (m, c, True, t) in tl and has(True, t) and t != SUM_EXCLUDED), z))
            lines.append("| " + " | ".join(row) + " |")
            if paper is None:
                continue
            prow = ["↳ paper"]
            for t, o in cols:
                v = paper.get((m, c, o, t))
                prow.append("N/A" if v is None else format_cell(Tally(*v), z))
            for o in (False, True):
                vals = [paper.get((m, c, o, t)) for t in tasks]
                s = sum_tallies(Tally(*v) for v in vals if v is not None)
                paper_sums[(m, c, o)] = s
                prow.append(format_cell(s, z) if s.episodes else "N/A")
            if excl:
                s = sum_tallies(Tally(*paper[(m, c, True, t)]) for t in tasks
                                if paper.get((m, c, True, t)) is not None and t != SUM_EXCLUDED)
                prow.append(format_cell(s, z) if s.episodes else "N/A")
            lines.append("| " + " | ".join(prow) + " |")

    notes = [f"Cells: successes/episodes [Wilson {_pct_level(z)} interval]."]
    if paper is not None:
        notes.append("↳ paper: the ObAct paper's Table I (10 real-robot rollouts a cell).")
        if any(not has(o, t) for t, o in cols):
            notes.append(f"{ABSENT_MARK} not in the paper (N/A there); left out of both Sum columns.")
    lines += [""] + notes

    if "static" in cameras and "av" in cameras:
        lines += ["", "| Relative gain AV over static | no occ | occ |", "|:---|:---:|:---:|"]
        for m in methods:
            ours = [_gain_text(relative_gain(sums[(m, "static", o)], sums[(m, "av", o)])) for o in (False, True)]
            lines.append(f"| {m.upper()} | {ours[0]} | {ours[1]} |")
            if paper is not None:
                pg = [_gain_text(relative_gain(paper_sums[(m, "static", o)], paper_sums[(m, "av", o)]))
                      for o in (False, True)]
                lines.append(f"| ↳ paper | {pg[0]} | {pg[1]} |")
        lines += ["", paired_markdown(records, methods=methods, tasks=tasks,
                                      has=has).rstrip("\n")]
    links = video_links(records, methods=methods, cameras=cameras, tasks=tasks)
    if links:
        lines += ["", links.rstrip("\n")]
    return "\n".join(lines) + "\n"


def video_links(records: Sequence[Mapping], *, methods: Sequence[str] | None = None,
                cameras: Sequence[str] | None = None, tasks: Sequence[str] | None = None,
                per_cell: int = VIDEOS_PER_CELL) -> str:
    """Markdown linking up to ``per_cell`` videos of each cell (records' ``video``: a path relative to the
    table's folder), the first failures and successes by episode taken in turn so both are seen; '' when no
    record names a video.  Rows in the table's order."""
    with_video = [r for r in records if r.get("video")]
    if not with_video:
        return ""
    cells: dict = {}
    for r in sorted(with_video, key=lambda r: int(r["episode"])):
        cells.setdefault((r["method"], r["camera"], bool(r["occlusion"]), r["task"]), []).append(r)
    order_m = list(methods) if methods is not None else _ordered({k[0] for k in cells}, _paper.METHODS)
    order_c = list(cameras) if cameras is not None else _ordered({k[1] for k in cells}, _paper.CAMERAS)
    order_t = list(tasks) if tasks is not None else _ordered({k[3] for k in cells}, _paper.TASKS)
    lines = ["| Videos (observer's view of the execution) | episodes |", "|:---|:---|"]
    for m in order_m:
        for c in order_c:
            for t in order_t:
                for o in (False, True):
                    recs = cells.get((m, c, o, t))
                    if not recs:
                        continue
                    ok = [r for r in recs if r["success"]]
                    bad = [r for r in recs if not r["success"]]
                    pick = [x for pair in zip(bad, ok) for x in pair] + bad[len(ok):] + ok[len(bad):]
                    pick = sorted(pick[:per_cell], key=lambda r: int(r["episode"]))
                    links = ", ".join(f"[{int(r['episode'])} {'✓' if r['success'] else '✗'}]({r['video']})"
                                      for r in pick)
                    lines.append(f"| {row_label(m, c)}, {column_label(t, o)} | {links} ({len(recs)} filmed) |")
    lines += ["", "Videos: episode number, ✓ success / ✗ failure; each MP4 is the observer's wrist camera while the "
              "actor executes (TT: 10 frames per second; BC: a frame a policy step)."]
    return "\n".join(lines) + "\n"


def format_paired(p: Paired | None) -> str:
    """ "a / b, p = x" (AV-only / static-only successes, exact McNemar p to 3 significant digits), or EMPTY."""
    if p is None or p.pairs == 0:
        return EMPTY
    return f"{p.av_only} / {p.static_only}, p = {p.p_value:.3g}"


def paired_markdown(records: Sequence[Mapping], *, methods: Sequence[str] | None = None,
                    tasks: Sequence[str] | None = None, has=None) -> str:
    """Markdown of the paired comparison of AV and static on the same scenes (``stats.paired_outcomes``):
    one row per method, the columns of ``table_markdown`` (task x {no occ, occ}, Sum no occ, Sum occ and,
    with ``SUM_EXCLUDED`` among several tasks, the occluded sum without it); cells "AV-only / static-only,
    p = exact two-sided McNemar p".  ``has(occlusion, task)``: which cells the sums add (default all)."""
    pr = paired_outcomes(records)
    methods = list(methods) if methods is not None else _ordered({k[0] for k in pr}, _paper.METHODS)
    tasks = list(tasks) if tasks is not None else _ordered({k[2] for k in pr}, _paper.TASKS)
    has = (lambda o, t: True) if has is None else has  # noqa: E731
    cols = [(t, o) for t in tasks for o in (False, True)]
    excl = SUM_EXCLUDED in tasks and len(tasks) > 1
    header = (["Paired AV vs static"] + [column_label(t, o) for t, o in cols] + ["Sum no occ", "Sum occ"]
              + ([f"Sum occ w/o {_paper.TASK_LABELS.get(SUM_EXCLUDED, SUM_EXCLUDED)}"] if excl else []))
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join([":---"] + [":---:"] * (len(header) - 1)) + "|"]
    for m in methods:
        row = [m.upper()] + [format_paired(pr.get((m, o, t))) for t, o in cols]
        for o in (False, True):
            row.append(format_paired(sum_paired(pr[(m, o, t)] for t in tasks if (m, o, t) in pr and has(o, t))))
        if excl:
            row.append(format_paired(sum_paired(pr[(m, True, t)] for t in tasks
                                                if (m, True, t) in pr and has(True, t) and t != SUM_EXCLUDED)))
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Paired: successes of AV alone / of static alone on the same scenes (same episode and seed), "
              "p = exact two-sided McNemar test on those discordant pairs."]
    return "\n".join(lines) + "\n"


def _pct_level(z: float) -> str:
    level = math.erf(z / math.sqrt(2.0))
    return f"{100 * level:.0f} %"


def write_table(path: str | os.PathLike, records: Sequence[Mapping], **kwargs) -> str:
    """Write ``table_markdown(records, **kwargs)`` to ``path`` atomically (temp file + os.replace); returns it."""
    text = table_markdown(records, **kwargs)
    atomic_write_bytes(path, text.encode("utf-8"))
    return text
