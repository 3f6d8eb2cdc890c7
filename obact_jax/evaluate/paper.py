"""The paper's Table I (ObAct, success rates on the five real-robot tasks) as data.

Source: /work/shared/paper/000_43ec239978e9ea03.txt, Table I ("Success Rates of Different Methods on the
Five Tasks (without and with occlusions)", label ``tab:manipulation_success_occlusion``), transcribed cell by
cell.  Every cell is out of 10 real-robot rollouts.  Retrieve Pack has no "no occ" column in the paper
("N/A"), stored here as ``None``; the paper's Sum columns add only the cells it has (hence /40 without
occlusion, /50 with).  Row names in the paper -> keys here:
  "TT (3-views)"       -> ("tt", "static")    "TT (ours with AV)" -> ("tt", "av")
  "BC (static camera)" -> ("bc", "static")    "BC (ours with AV)" -> ("bc", "av")
"""

from __future__ import annotations

# Paper column order; names match ``obact_jax.sim.tasks.TASKS``.
TASKS: tuple[str, ...] = ("pick_mug", "hammer_nail", "open_drawer", "retrieve_pack", "insert_coin")
TASK_LABELS: dict[str, str] = {
    "pick_mug": "Pick Mug",
    "hammer_nail": "Hammer Nail",
    "open_drawer": "Open Drawer",
    "retrieve_pack": "Retrieve Pack",
    "insert_coin": "Insert Coin",
}
METHODS: tuple[str, ...] = ("tt", "bc")
CAMERAS: tuple[str, ...] = ("static", "av")

_N = 10  # rollouts per paper cell

# (method, camera) -> task -> (successes without occlusion or None for N/A, successes with occlusion)
_ROWS: dict[tuple[str, str], dict[str, tuple[int | None, int]]] = {
    ("tt", "static"): {"pick_mug": (5, 3), "hammer_nail": (4, 4), "open_drawer": (2, 1),
                       "retrieve_pack": (None, 1), "insert_coin": (0, 0)},
    ("tt", "av"): {"pick_mug": (8, 8), "hammer_nail": (10, 7), "open_drawer": (6, 4),
                   "retrieve_pack": (None, 9), "insert_coin": (3, 2)},
    ("bc", "static"): {"pick_mug": (4, 4), "hammer_nail": (3, 2), "open_drawer": (1, 1),
                       "retrieve_pack": (None, 0), "insert_coin": (0, 0)},
    ("bc", "av"): {"pick_mug": (6, 5), "hammer_nail": (4, 5), "open_drawer": (3, 3),
                   "retrieve_pack": (None, 3), "insert_coin": (1, 1)},
}

# The paper's printed Sum column, (method, camera) -> ((k, n) no occ, (k, n) occ); kept to cross-check the
# per-task transcription (tests assert the per-task cells add up to these).
PAPER_SUMS: dict[tuple[str, str], tuple[tuple[int, int], tuple[int, int]]] = {
    ("tt", "static"): ((11, 40), (9, 50)),
    ("tt", "av"): ((27, 40), (30, 50)),
    ("bc", "static"): ((8, 40), (7, 50)),
    ("bc", "av"): ((14, 40), (17, 50)),
}

# (method, camera, occlusion, task) -> (successes, episodes), or None where the paper has no such cell.
PAPER_TABLE_I: dict[tuple[str, str, bool, str], tuple[int, int] | None] = {
    (m, c, occ, t): (None if v[int(occ)] is None else (v[int(occ)], _N))
    for (m, c), row in _ROWS.items()
    for t, v in row.items()
    for occ in (False, True)
}


def paper_has(method: str, camera: str, occlusion: bool, task: str, paper=None) -> bool:
    """True if the paper's Table I has a value for this cell (False for e.g. Retrieve Pack without occlusion,
    and for any method/camera/task the table does not cover)."""
    paper = PAPER_TABLE_I if paper is None else paper
    return paper.get((method, camera, bool(occlusion), task)) is not None


def paper_task_has(occlusion: bool, task: str, paper=None) -> bool:
    """True if any row of the paper's table has this (occlusion, task) column."""
    paper = PAPER_TABLE_I if paper is None else paper
    return any(v is not None for (m, c, o, t), v in paper.items() if o == bool(occlusion) and t == task)
