"""Wilson intervals, relative gains, tallies, and the transcription of the paper's Table I."""

import math

import pytest

from obact_jax.evaluate import paper
from obact_jax.evaluate.stats import Z95, Tally, relative_gain, sum_tallies, tally, wilson_interval

# Hand-computed (roots of (p - k/n)^2 = z^2 p (1-p) / n, z = 1.959964), 5/10 also matches published tables.
HAND = {
    (0, 10): (0.0, 0.27753),
    (5, 10): (0.23659, 0.76341),
    (10, 10): (0.72247, 1.0),
    (27, 40): (0.52018, 0.79915),
    (9, 50): (0.09770, 0.30796),
    (30, 50): (0.46181, 0.72392),
}


@pytest.mark.parametrize("kn", sorted(HAND))
def test_wilson_hand_values(kn):
    lo, hi = wilson_interval(*kn)
    assert lo == pytest.approx(HAND[kn][0], abs=1e-5)
    assert hi == pytest.approx(HAND[kn][1], abs=1e-5)


def test_wilson_exact_at_bounds():
    assert wilson_interval(0, 7)[0] == 0.0
    assert wilson_interval(7, 7)[1] == 1.0


@pytest.mark.parametrize("n", [1, 2, 3, 10, 37, 100, 1000])
def test_wilson_inverts_the_score_test(n):
    # Each endpoint p strictly inside (0, 1) is where the score statistic |k/n - p| / sqrt(p(1-p)/n) equals z.
    for k in range(0, n + 1, max(1, n // 7)):
        lo, hi = wilson_interval(k, n)
        assert 0.0 <= lo <= k / n <= hi <= 1.0
        for p in (lo, hi):
            if 0.0 < p < 1.0:
                assert abs(k / n - p) / math.sqrt(p * (1 - p) / n) == pytest.approx(Z95, rel=1e-9)


def test_wilson_narrows_with_n_and_symmetric():
    w = [wilson_interval(n // 2, n) for n in (10, 40, 160, 640)]
    widths = [hi - lo for lo, hi in w]
    assert all(a > b for a, b in zip(widths, widths[1:]))
    lo, hi = wilson_interval(3, 10)
    lo2, hi2 = wilson_interval(7, 10)
    assert lo == pytest.approx(1 - hi2, abs=1e-12) and hi == pytest.approx(1 - lo2, abs=1e-12)


@pytest.mark.parametrize("k,n", [(-1, 10), (11, 10), (0, 0), (1.5, 3), (True, 3)])
def test_wilson_rejects_bad_counts(k, n):
    with pytest.raises(ValueError):
        wilson_interval(k, n)


def test_relative_gain():
    assert relative_gain((9, 50), (30, 50)) == pytest.approx(21 / 9)   # the paper's +233 %
    assert relative_gain(Tally(11, 40), Tally(27, 40)) == pytest.approx(16 / 11)
    assert relative_gain((2, 10), (1, 20)) == pytest.approx(-0.75)
    assert relative_gain((0, 10), (1, 10)) == math.inf
    assert math.isnan(relative_gain((0, 10), (0, 10)))


def test_tally_and_sum():
    recs = [dict(method="tt", camera="av", occlusion=o, task=t, success=s)
            for o, t, s in [(True, "a", True), (True, "a", False), (False, "a", True), (True, "b", True)]]
    tl = tally(recs)
    assert tl[("tt", "av", True, "a")] == Tally(1, 2)
    assert tl[("tt", "av", False, "a")] == Tally(1, 1)
    assert sum_tallies(tl.values()) == Tally(3, 4)


def test_paper_cells_add_up_to_the_paper_sums():
    for (m, c), sums in paper.PAPER_SUMS.items():
        for occ, want in zip((False, True), sums):
            cells = [paper.PAPER_TABLE_I[(m, c, occ, t)] for t in paper.TASKS]
            got = sum_tallies(Tally(*v) for v in cells if v is not None)
            assert tuple(got) == want, (m, c, occ)


def test_paper_table_shape():
    assert len(paper.PAPER_TABLE_I) == 4 * 5 * 2
    assert not paper.paper_has("tt", "av", False, "retrieve_pack")
    assert paper.paper_has("tt", "av", True, "retrieve_pack")
    assert paper.PAPER_TABLE_I[("tt", "av", True, "retrieve_pack")] == (9, 10)
    assert paper.PAPER_TABLE_I[("tt", "av", False, "hammer_nail")] == (10, 10)
    assert not paper.paper_task_has(False, "retrieve_pack") and paper.paper_task_has(True, "retrieve_pack")
    assert not paper.paper_has("act", "av", True, "pick_mug")


def test_mcnemar_exact_hand_values():
    from obact_jax.evaluate.stats import mcnemar_exact

    # p = min(1, 2 P(X <= min(b, c))), X ~ Bin(b + c, 1/2), by hand:
    assert mcnemar_exact(3, 0) == pytest.approx(2 * (1 / 8))          # 0.25
    assert mcnemar_exact(0, 3) == pytest.approx(0.25)                 # symmetric
    assert mcnemar_exact(5, 1) == pytest.approx(2 * (1 + 6) / 64)     # 0.21875
    assert mcnemar_exact(10, 0) == pytest.approx(2 / 1024)            # 0.001953125
    assert mcnemar_exact(6, 2) == pytest.approx(2 * (1 + 8 + 28) / 256)  # 0.2890625
    assert mcnemar_exact(2, 2) == 1.0 and mcnemar_exact(0, 0) == 1.0  # capped at 1; nothing discordant
    # the unoccluded v6 sum, 30 AV-only vs 23 static-only: "p about 0.4"
    assert 0.35 < mcnemar_exact(30, 23) < 0.45
    for bad in ((-1, 2), (1.5, 2), (True, 1)):
        with pytest.raises(ValueError):
            mcnemar_exact(*bad)


def test_paired_outcomes_count_only_true_pairs():
    from obact_jax.evaluate.stats import Paired, paired_outcomes, sum_paired

    def rec(cam, ep, ok, seed=None, occ=False, task="pick_mug"):
        return dict(method="tt", camera=cam, occlusion=occ, task=task, episode=ep, seed=ep if seed is None else seed,
                    success=ok)
    recs = [rec("av", 0, True), rec("static", 0, False),   # av only
            rec("av", 1, False), rec("static", 1, True),   # static only
            rec("av", 2, True), rec("static", 2, True),    # both
            rec("av", 3, False), rec("static", 3, False),  # neither
            rec("av", 4, True),                            # no partner
            rec("av", 5, True), rec("static", 5, False, seed=99),  # another scene (unpaired grid)
            rec("av", 0, True, occ=True), rec("static", 0, False, occ=True)]
    pr = paired_outcomes(recs)
    assert pr[("tt", False, "pick_mug")] == Paired(1, 1, 1, 1)
    assert pr[("tt", True, "pick_mug")] == Paired(1, 0, 0, 0)
    s = sum_paired(pr.values())
    assert s == Paired(2, 1, 1, 1) and s.pairs == 5 and s.p_value == pytest.approx(1.0)
