"""Binomial statistics for success rates: Wilson score intervals, relative gains, tallies of episode records, and
paired AV-vs-static outcomes with the exact McNemar test."""

from __future__ import annotations

import math
from typing import Iterable, Mapping, NamedTuple

Z95 = 1.959964  # two-sided 95 % standard-normal quantile


class Tally(NamedTuple):
    """Successes out of episodes for one cell."""
    successes: int
    episodes: int

    @property
    def rate(self) -> float:
        return self.successes / self.episodes if self.episodes else math.nan


def wilson_interval(successes: int, episodes: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (exact closed form, no continuity correction).

    With p = k/n:  centre = (p + z^2/(2n)) / (1 + z^2/n),
                   half   = z / (1 + z^2/n) * sqrt(p (1-p) / n + z^2 / (4 n^2)).
    Returns (lo, hi) as floats in [0, 1]; at k = 0 lo is exactly 0 and at k = n hi is exactly 1.
    Raises ValueError unless 0 <= successes <= episodes and episodes >= 1, z > 0.
    """
    k, n = successes, episodes
    if isinstance(k, bool) or isinstance(n, bool) or int(k) != k or int(n) != n:
        raise ValueError(f"successes and episodes must be integers, got {successes!r}, {episodes!r}")
    k, n = int(k), int(n)
    if n < 1:
        raise ValueError(f"episodes must be >= 1, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"successes must be in [0, episodes={n}], got {k}")
    if not (z > 0 and math.isfinite(z)):
        raise ValueError(f"z must be positive and finite, got {z}")
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n))
    # Exact endpoints at the boundaries (the formula gives them up to rounding).
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


def relative_gain(base: Tally | tuple[int, int], new: Tally | tuple[int, int]) -> float:
    """(rate_new - rate_base) / rate_base, e.g. 9/50 -> 30/50 gives 2.333 (+233 %, the paper's occluded TT gain).

    inf when the base rate is 0 and the new one is not; nan when both are 0 or either has no episodes.
    """
    (kb, nb), (kn, nn) = base, new
    if nb <= 0 or nn <= 0:
        return math.nan
    rb, rn = kb / nb, kn / nn
    if rb == 0:
        return math.inf if rn > 0 else math.nan
    return (rn - rb) / rb


def tally(records: Iterable[Mapping]) -> dict[tuple[str, str, bool, str], Tally]:
    """Count successes per (method, camera, occlusion, task) over episode records (dicts as stored by
    ``EpisodeStore``; each needs those four keys and a boolean ``success``)."""
    acc: dict[tuple[str, str, bool, str], list[int]] = {}
    for r in records:
        key = (r["method"], r["camera"], bool(r["occlusion"]), r["task"])
        a = acc.setdefault(key, [0, 0])
        a[0] += bool(r["success"])
        a[1] += 1
    return {k: Tally(*v) for k, v in acc.items()}


def sum_tallies(tallies: Iterable[Tally]) -> Tally:
    """Element-wise sum of tallies (the Sum column)."""
    k = n = 0
    for t in tallies:
        k += t.successes
        n += t.episodes
    return Tally(k, n)


class Paired(NamedTuple):
    """Paired outcomes of two cameras on the same scenes (one (method, occlusion, task, episode) each):
    successes of ``av`` alone, of ``static`` alone, of both, of neither."""
    av_only: int
    static_only: int
    both: int
    neither: int

    @property
    def pairs(self) -> int:
        return self.av_only + self.static_only + self.both + self.neither

    @property
    def p_value(self) -> float:
        """Exact two-sided McNemar p-value of the discordant pairs (``mcnemar_exact``)."""
        return mcnemar_exact(self.av_only, self.static_only)


def mcnemar_exact(b: int, c: int) -> float:
    """Exact two-sided McNemar test: under H0 each of the b + c discordant pairs is b-type with probability
    1/2, so p = min(1, 2 P(X <= min(b, c))), X ~ Binomial(b + c, 1/2); 1.0 without discordant pairs.
    E.g. (3, 0) -> 0.25, (5, 1) -> 14/64, (10, 0) -> 2/1024.  Raises ValueError on a negative or
    non-integer count."""
    for name, v in (("b", b), ("c", c)):
        if isinstance(v, bool) or int(v) != v or v < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
    b, c = int(b), int(c)
    if b + c == 0:
        return 1.0
    from scipy.stats import binom
    return float(min(1.0, 2.0 * binom.cdf(min(b, c), b + c, 0.5)))


def paired_outcomes(records: Iterable[Mapping], a: str = "av", b: str = "static"
                    ) -> dict[tuple[str, bool, str], Paired]:
    """Pair camera ``a``'s and ``b``'s episode records on the same scene (same method, occlusion, task,
    episode and seed: a paired grid) and count per (method, occlusion, task) the ``Paired`` outcomes
    (``av_only`` = ``a`` alone succeeded).  Episodes without their partner (unpaired grids, missing
    episodes) are left out."""
    by: dict[tuple, dict[str, bool]] = {}
    for r in records:
        if r["camera"] not in (a, b):
            continue
        k = (r["method"], bool(r["occlusion"]), r["task"], int(r["episode"]), r["seed"])
        by.setdefault(k, {})[r["camera"]] = bool(r["success"])
    acc: dict[tuple[str, bool, str], list[int]] = {}
    for (m, o, t, _, _), v in by.items():
        if a not in v or b not in v:
            continue
        x = acc.setdefault((m, o, t), [0, 0, 0, 0])
        x[(0 if v[a] and not v[b] else 1 if v[b] and not v[a] else 2 if v[a] else 3)] += 1
    return {k: Paired(*v) for k, v in acc.items()}


def sum_paired(pairs: Iterable[Paired]) -> Paired:
    """Element-wise sum of paired counts (a Sum column's pairs)."""
    tot = [0, 0, 0, 0]
    for p in pairs:
        for i, v in enumerate(p):
            tot[i] += v
    return Paired(*tot)
