"""Two ``bench_pipeline.py`` records of the same scenes, paired scene by scene: is B as good as A, and faster?

    .venv/bin/python benchmarks/compare_pipeline.py A.json B.json [--out NAME]   # A: the baseline

Issue 24's acceptance rule for a faster default: the held-out PSNR, key-pixel gain, role and 10 cm / 20 deg
rates unchanged within their intervals on the same scenes.  Scenes pair by (seed, occluded); a scene only one
record holds is left out and named.  Per quantity:
- a rate (the ones ``bench_pipeline.summarise`` reports): each record's count with its Wilson 95 % interval,
  the discordant scenes (B only / A only) and the exact McNemar p-value;
- a number (compute and stage seconds, held-out PSNR, view errors): each record's median, the median of the
  paired differences B - A and the Wilcoxon signed-rank p-value.  Seconds leave out a process's first scene
  (its compiles) in either record.
Writes ``NAME.json`` and ``NAME.md`` (default: ``compare_<A>_<B>`` beside B) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
from scipy import stats as sps

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from harness import write_json_atomic  # noqa: E402

from obact_jax._io import atomic_write_bytes  # noqa: E402
from obact_jax.evaluate.stats import mcnemar_exact, wilson_interval  # noqa: E402

# (name, scenes it is defined on, indicator): the definitions of bench_pipeline.summarise
RATES = (
    ("valid", "all", lambda r: r["valid"]),
    ("roles: observer is the nearer arm", "all", lambda r: r["observer"] == r["nearer_arm"]),
    ("occ: key-part visibility gain", "occ", lambda r: r["vis_reached"] > r["vis_best_exploration"]),
    ("occ: key-part pixels gain", "occ", lambda r: r["key_pixels_reached"] > r["key_pixels_best_exploration"]),
    ("no occ: reached within 10 cm / 20 deg of v*_demo", "free",
     lambda r: r["demo_view_error_m"] <= 0.10 and r["demo_view_error_deg"] <= 20),
    ("refinement lowered its loss", "all", lambda r: r["refine_loss_final"] <= r["refine_loss_init"]),
    ("held-out PSNR aligned >= 20 dB", "all", lambda r: r["heldout_psnr_aligned_db"] >= 20.0),
)
# (name, unit, value, timing): timings leave out each process's first scene
NUMBERS = (
    ("compute (stages 2-7)", "s", lambda r: r["compute_s"], True),
    ("reconstruction", "s", lambda r: r["timings_s"]["reconstruction"], True),
    ("initialisation", "s", lambda r: r["timings_s"]["initialisation"], True),
    ("refinement", "s", lambda r: r["timings_s"]["refinement"], True),
    ("held-out PSNR at the reported pose", "dB", lambda r: r["heldout_psnr_reported_db"], False),
    ("held-out PSNR aligned", "dB", lambda r: r["heldout_psnr_aligned_db"], False),
    ("held-out PSNR aligned, observed surface", "dB", lambda r: r["heldout_psnr_aligned_observed_db"], False),
    ("reached view vs v*_demo", "cm", lambda r: 100 * r["demo_view_error_m"], False),
    ("reached view vs v*_demo", "deg", lambda r: r["demo_view_error_deg"], False),
)


def _value(fn, r):
    try:
        v = fn(r)
    except (KeyError, TypeError):
        return None
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return None
    return v


def pair_scenes(a: dict, b: dict) -> tuple[list[tuple[dict, dict]], list]:
    """The scenes both records hold, as (A scene, B scene) pairs in A's order, and the keys of the others."""
    key = lambda r: (int(r["seed"]), bool(r["occluders"]))  # noqa: E731
    kb = {key(r): r for r in b["scenes"]}
    pairs = [(r, kb[key(r)]) for r in a["scenes"] if key(r) in kb]
    only = sorted(set(map(key, a["scenes"])) ^ set(kb))
    return pairs, only


def compare(a: dict, b: dict) -> dict:
    """The paired comparison of records ``a`` (baseline) and ``b`` (see the module docstring)."""
    pairs, only = pair_scenes(a, b)
    if not pairs:
        raise ValueError("the two records share no scene (seed, occluders)")
    subsets = {"all": pairs, "occ": [p for p in pairs if p[0]["occluders"]],
               "free": [p for p in pairs if not p[0]["occluders"]]}
    rates = []
    for name, where, fn in RATES:
        xs = [(_value(fn, ra), _value(fn, rb)) for ra, rb in subsets[where]]
        xs = [(bool(x), bool(y)) for x, y in xs if x is not None and y is not None]
        n = len(xs)
        if not n:
            continue
        ka, kb = sum(x for x, _ in xs), sum(y for _, y in xs)
        b_only, a_only = sum(y and not x for x, y in xs), sum(x and not y for x, y in xs)
        rates.append({"name": name, "scenes": n, "a": ka, "b": kb, "a_wilson": wilson_interval(ka, n),
                      "b_wilson": wilson_interval(kb, n), "b_only": b_only, "a_only": a_only,
                      "mcnemar_p": mcnemar_exact(b_only, a_only)})
    numbers = []
    for name, unit, fn, timing in NUMBERS:
        xs = [(_value(fn, ra), _value(fn, rb)) for ra, rb in pairs
              if not (timing and (ra.get("first_in_process") or rb.get("first_in_process")))]
        xs = np.array([(x, y) for x, y in xs if x is not None and y is not None], np.float64).reshape(-1, 2)
        if not len(xs):
            continue
        d = xs[:, 1] - xs[:, 0]
        p = float(sps.wilcoxon(d).pvalue) if np.any(d != 0) else 1.0
        numbers.append({"name": name, "unit": unit, "scenes": len(xs), "a_median": float(np.median(xs[:, 0])),
                        "b_median": float(np.median(xs[:, 1])), "b_over_a_of_medians":
                        float(np.median(xs[:, 1]) / np.median(xs[:, 0])) if np.median(xs[:, 0]) else None,
                        "median_difference": float(np.median(d)), "wilcoxon_p": p})
    return {"a": a["benchmark"], "b": b["benchmark"],
            "a_config": a["config"]["config"], "b_config": b["config"]["config"],
            "a_commit": a.get("provenance", {}).get("commit"), "b_commit": b.get("provenance", {}).get("commit"),
            "paired_scenes": len(pairs), "unpaired_scenes": [list(k) for k in only],
            "rates": rates, "numbers": numbers}


def markdown(c: dict) -> str:
    pct = lambda lo, hi: f"[{100 * lo:.0f}, {100 * hi:.0f} %]"  # noqa: E731
    lines = [f"A = `{c['a']}` (baseline), B = `{c['b']}`: {c['paired_scenes']} paired scenes"
             + (f"; unpaired, left out: {c['unpaired_scenes']}" if c["unpaired_scenes"] else ""), "",
             "| rate | A | B | B only / A only | McNemar p |", "|---|---|---|---|---:|"]
    for r in c["rates"]:
        lines.append(f"| {r['name']} | {r['a']}/{r['scenes']} {pct(*r['a_wilson'])} | {r['b']}/{r['scenes']} "
                     f"{pct(*r['b_wilson'])} | {r['b_only']} / {r['a_only']} | {r['mcnemar_p']:.3g} |")
    lines += ["", "| quantity (median) | A | B | B / A | median of B - A | Wilcoxon p | scenes |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for r in c["numbers"]:
        ratio = f"{r['b_over_a_of_medians']:.2f}" if r["b_over_a_of_medians"] is not None else "—"
        lines.append(f"| {r['name']} ({r['unit']}) | {r['a_median']:.2f} | {r['b_median']:.2f} | {ratio} | "
                     f"{r['median_difference']:+.3g} | {r['wilcoxon_p']:.3g} | {r['scenes']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", help="the baseline's bench_pipeline JSON")
    ap.add_argument("b", help="the candidate's bench_pipeline JSON")
    ap.add_argument("--out", default=None, help="output path without extension (default: compare_<A>_<B> beside B)")
    args = ap.parse_args()
    with open(args.a) as f:
        a = json.load(f)
    with open(args.b) as f:
        b = json.load(f)
    c = compare(a, b)
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.b)), f"compare_{a['benchmark']}_{b['benchmark']}")
    write_json_atomic(out + ".json", c)
    md = markdown(c)
    atomic_write_bytes(out + ".md", md.encode())
    print(md, end="")
    print(f"wrote {out}.json and {out}.md")


if __name__ == "__main__":
    main()
