"""The Table I-shaped Markdown table and the bar chart PNG."""

import os

import cv2
import numpy as np
import pytest

from obact_jax.evaluate.plots import chart_data, render_bar_chart_cv2, write_bar_chart
from obact_jax.evaluate.tables import format_cell, table_markdown, write_table
from obact_jax.evaluate.stats import Tally


def make_records(spec):
    """spec: {(camera, occlusion, task): (k, n)} -> records for method "tt"."""
    out = []
    for (cam, occ, task), (k, n) in spec.items():
        out += [dict(method="tt", camera=cam, occlusion=occ, task=task, episode=e, seed=e, success=e < k)
                for e in range(n)]
    return out


SPEC = {
    ("static", False, "pick_mug"): (1, 4), ("static", True, "pick_mug"): (0, 4),
    ("static", False, "retrieve_pack"): (2, 4), ("static", True, "retrieve_pack"): (1, 4),
    ("av", False, "pick_mug"): (3, 4), ("av", True, "pick_mug"): (4, 4),
    ("av", False, "retrieve_pack"): (4, 4), ("av", True, "retrieve_pack"): (2, 4),
}


def _rows(md):
    return [[c.strip() for c in line.strip("|").split("|")] for line in md.splitlines() if line.startswith("|")]


def test_table_cells_sums_and_paper_rows():
    md = table_markdown(make_records(SPEC))
    rows = _rows(md)
    header = rows[0]
    assert header == ["Method", "Pick Mug no occ", "Pick Mug occ", "Retrieve Pack no occ †", "Retrieve Pack occ",
                      "Sum no occ", "Sum occ", "Sum occ w/o Retrieve Pack"]
    by_label = {}
    for r in rows[2:]:
        by_label.setdefault(r[0], []).append(r)
    static, av = by_label["TT static (3-view)"][0], by_label["TT AV"][0]
    assert static[1] == "1/4 [5-70 %]" and static[2] == "0/4 [0-49 %]"
    assert static[3] == "2/4 [15-85 %]"
    # Sums leave out the column the paper lacks (Retrieve Pack no occ): no occ = Pick Mug only.
    assert static[5] == format_cell(Tally(1, 4)) and static[6] == format_cell(Tally(1, 8))
    assert av[5] == format_cell(Tally(3, 4)) and av[6] == format_cell(Tally(6, 8))
    assert static[7] == format_cell(Tally(0, 4)) and av[7] == format_cell(Tally(4, 4))  # occ, Pick Mug alone
    papers = by_label["↳ paper"]
    assert papers[0][1:] == ["5/10 [24-76 %]", "3/10 [11-60 %]", "N/A", "1/10 [2-40 %]",
                             "5/10 [24-76 %]", "4/20 [8-42 %]", "3/10 [11-60 %]"]
    assert papers[1][3] == "N/A" and papers[1][4] == "9/10 [60-98 %]"
    assert "† not in the paper" in md
    # Relative gain table: ours occ 1/8 -> 6/8 = +500 %, paper occ over these two tasks 4/20 -> 17/20.
    gain = [r for r in rows if r[0] == "TT" and len(r) == 3][0]
    assert gain == ["TT", "+200 %", "+500 %"]
    pgain = [r for r in rows if r[0] == "↳ paper" and len(r) == 3][0]
    assert pgain == ["↳ paper", "+60 %", "+325 %"]
    # Paired rows (make_records pairs episode e of both cameras, success = e < k): Pick Mug occ static 0/4,
    # AV 4/4 -> 4 AV-only, 0 static-only, p = 2/16; Retrieve Pack no occ 2/4 vs 4/4 -> 2 / 0, p = 0.5.
    paired = [r for r in rows if r[0] == "TT" and len(r) == 8][0]
    assert paired[1] == "2 / 0, p = 0.5"  # Pick Mug no occ: 1/4 vs 3/4
    assert paired[2] == "4 / 0, p = 0.125"
    assert paired[3] == "2 / 0, p = 0.5"
    assert paired[4] == "1 / 0, p = 1"  # Retrieve Pack occ: 1/4 vs 2/4
    assert paired[5] == "2 / 0, p = 0.5"  # Sum no occ: the paper's columns (Pick Mug) only
    assert paired[6] == "5 / 0, p = 0.0625"  # Sum occ, 2 / 32
    assert paired[7] == "4 / 0, p = 0.125"  # Sum occ w/o Retrieve Pack


def test_table_without_paper_and_missing_cells():
    spec = {("av", True, "pick_mug"): (1, 2)}
    md = table_markdown(make_records(spec), cameras=["static", "av"], paper=None)
    rows = _rows(md)
    assert "↳ paper" not in md and "†" not in rows[0][3]
    assert rows[2][0] == "TT static (3-view)" and set(rows[2][1:]) == {"—"}
    assert rows[3][1:] == ["—", "1/2 [9-91 %]", "—", "1/2 [9-91 %]"]


def test_write_table_atomic(tmp_path):
    p = tmp_path / "t" / "table.md"
    text = write_table(p, make_records(SPEC))
    assert p.read_text(encoding="utf-8") == text
    assert os.listdir(p.parent) == ["table.md"]


def test_chart_data_matches_tallies():
    groups, series, rate, lo, hi = chart_data(make_records(SPEC))
    assert series == ["TT static (3-view)", "TT AV"]
    assert len(groups) == 6 and groups[-1] == "Sum\nocc"
    np.testing.assert_allclose(rate[1], [3 / 4, 1.0, 1.0, 2 / 4, 3 / 4, 6 / 8])
    assert np.all(lo <= rate) and np.all(rate <= hi)


def test_png_written_and_decodes(tmp_path):
    p = tmp_path / "chart.png"
    assert write_bar_chart(p, make_records(SPEC), size=(800, 400), backend="cv2") == "cv2"
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (400, 800, 3)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 3  # something was drawn
    assert os.listdir(tmp_path) == ["chart.png"]


def test_cv2_bar_heights_follow_rates():
    # One series, two groups at 100 % and 25 %: the bars' coloured pixel columns have heights 4:1.
    rate = np.array([[1.0, 0.25]])
    img = render_bar_chart_cv2(["a", "b"], ["s"], rate, rate.copy(), rate.copy(), size=(640, 400))
    r, g, b = 230, 159, 0
    mask = np.all(img == (b, g, r), axis=-1)
    cols = np.nonzero(mask.any(0))[0]
    left, right = cols[cols < 320], cols[cols >= 320]
    h1, h2 = mask[:, left].sum(0).max(), mask[:, right].sum(0).max()
    assert h1 / h2 == pytest.approx(4.0, rel=0.05)


def test_matplotlib_backend(tmp_path):  # matplotlib is in the test extra
    p = tmp_path / "chart.png"
    assert write_bar_chart(p, make_records(SPEC), size=(800, 400), backend="matplotlib") == "matplotlib"
    assert cv2.imread(str(p)).shape == (400, 800, 3)


def test_bad_chart_arguments(tmp_path):
    with pytest.raises(ValueError, match="backend"):
        write_bar_chart(tmp_path / "x.png", make_records(SPEC), backend="svg")
    with pytest.raises(ValueError, match="size"):
        write_bar_chart(tmp_path / "x.png", make_records(SPEC), size=(10, 10))
