"""Two `obact eval` stores of the same grid, paired episode by episode: did a changed default change outcomes?

    .venv/bin/python benchmarks/compare_stores.py A/episodes.jsonl B/episodes.jsonl [--out NAME]   # A: baseline

An episode of A pairs with the one of B of the same (method, camera, occlusion, task, episode, seed): the
same scene, robot and demonstration, so a discordant pair is the change's doing (or the physics' chaos,
which a pair of identical runs would show as none: the grids are deterministic).  Per (camera, occlusion)
and in all: A's and B's successes over the paired episodes, B only / A only and the exact McNemar p-value,
and how B's failure causes moved.  Episodes that only one store holds are counted and left out.
Writes ``NAME.json`` and ``NAME.md`` when ``--out`` is given; prints the table.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from harness import write_json_atomic  # noqa: E402

from obact_jax._io import atomic_write_bytes  # noqa: E402
from obact_jax.evaluate.results import EpisodeStore  # noqa: E402
from obact_jax.evaluate.stats import mcnemar_exact  # noqa: E402


def _key(r: dict) -> tuple:
    return (r["method"], r["camera"], bool(r["occlusion"]), r["task"], int(r["episode"]), r["seed"])


def compare(a: list[dict], b: list[dict]) -> dict:
    """The paired comparison of episode records ``a`` (baseline) and ``b`` (see the module docstring)."""
    ka, kb = {_key(r): r for r in a}, {_key(r): r for r in b}
    both = [k for k in ka if k in kb]
    groups: dict[str, list] = collections.defaultdict(list)
    for k in both:
        groups[f"{k[1]}, {'occluded' if k[2] else 'unoccluded'}"].append(k)
        groups["all"].append(k)
    rows = []
    for name in sorted(groups, key=lambda g: (g == "all", g)):
        ks = groups[name]
        sa = [bool(ka[k]["success"]) for k in ks]
        sb = [bool(kb[k]["success"]) for k in ks]
        b_only = sum(y and not x for x, y in zip(sa, sb))
        a_only = sum(x and not y for x, y in zip(sa, sb))
        moved = collections.Counter(f"{ka[k].get('failure') or 'success'} -> {kb[k].get('failure') or 'success'}"
                                    for k in ks if bool(ka[k]["success"]) != bool(kb[k]["success"]))
        rows.append({"group": name, "pairs": len(ks), "a": sum(sa), "b": sum(sb), "b_only": b_only,
                     "a_only": a_only, "mcnemar_p": mcnemar_exact(b_only, a_only), "discordant": dict(moved)})
    return {"paired": len(both), "only_a": len(ka) - len(both), "only_b": len(kb) - len(both), "rows": rows}


def markdown(c: dict, a_name: str, b_name: str) -> str:
    lines = [f"A = `{a_name}` (baseline), B = `{b_name}`: {c['paired']} paired episodes "
             f"(A alone {c['only_a']}, B alone {c['only_b']}, left out)", "",
             "| cells | pairs | A | B | B only / A only | McNemar p | discordant (A -> B) |",
             "|---|---:|---:|---:|---|---:|---|"]
    for r in c["rows"]:
        moved = ", ".join(f"{k} x{v}" for k, v in sorted(r["discordant"].items())) or "—"
        lines.append(f"| {r['group']} | {r['pairs']} | {r['a']} | {r['b']} | {r['b_only']} / {r['a_only']} | "
                     f"{r['mcnemar_p']:.3g} | {moved} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", help="the baseline store's episodes.jsonl")
    ap.add_argument("b", help="the other store's episodes.jsonl")
    ap.add_argument("--out", default=None, help="write NAME.json and NAME.md")
    args = ap.parse_args()
    for p in (args.a, args.b):
        if not os.path.isfile(p):
            raise SystemExit(f"no episode store at {p}")
    c = compare(EpisodeStore(args.a).records(), EpisodeStore(args.b).records())
    md = markdown(c, args.a, args.b)
    if args.out:
        write_json_atomic(args.out + ".json", {"a": args.a, "b": args.b, **c})
        atomic_write_bytes(args.out + ".md", md.encode())
    print(md, end="")


if __name__ == "__main__":
    main()
