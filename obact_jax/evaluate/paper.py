"""The paper's numbers as data: Table I (success rates on the five real-robot tasks), and the ablations'
Table II (action frame), Table III (time breakdown) and what the text says of Fig. 4 and Fig. 5 (below).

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


# ---- the ablations (section IV-B/C/D of the paper; ``evaluate.ablate``) ------------------------------------
# Table II ("Impact of action representation on success rates", label ``tab:camera_frame_ablation``, paper text
# lines 274-285): BC with AV, 10 rollouts a cell, on Mug and Hammer.  The paper does not say whether occluded;
# its camera-frame row (6/10 Mug, 4/10 Hammer) equals Table I's unoccluded BC-AV cells, so it is read as the
# unoccluded setting.  Rows: "Camera pose as input, action in robot frame" -> "robot", "Action in camera
# frame (ours)" -> "camera".
PAPER_TABLE_II: dict[tuple[str, str], tuple[int, int]] = {
    ("robot", "pick_mug"): (1, _N), ("robot", "hammer_nail"): (0, _N),
    ("camera", "pick_mug"): (6, _N), ("camera", "hammer_nail"): (4, _N),
}
TABLE_II_TASKS: tuple[str, ...] = ("pick_mug", "hammer_nail")
TABLE_II_OCCLUSION = False

# Table III ("Time breakdown for each component of our AV pipeline, measured with a RTX 4080Ti GPU", label
# ``tab:time_breakdown``, paper text lines 301-317; the section's text says RTX 4080), seconds.  Keys are
# the paper's rows in its order; ``TABLE_III_STAGES`` maps each to the stages of ours that do its work.
PAPER_TABLE_III_S: dict[str, float] = {
    "Six-view Exploration": 18.0,
    "InstantSplat Geometric Initialization": 20.0,
    "InstantSplat 3DGS Training": 23.0,
    "Optimal View Initialization": 3.0,
    "Differential Rendering": 12.0,
}
PAPER_TABLE_III_TOTAL_S = 76.0
TABLE_III_GPU = "RTX 4080 (Ti in the caption)"

# Fig. 4 (label ``fig:scale``, paper text lines 233-238 and 257): BC with AV vs static camera at 30, 50 and 70
# demonstrations on Pick Mug, Retrieve Pack and Open Drawer.  The figure is an image and the paper's text
# gives no point of it, so no number is transcribed; what the text states is kept as claims to check.
FIG4_DEMOS: tuple[int, ...] = (30, 50, 70)
FIG4_TASKS: tuple[str, ...] = ("pick_mug", "retrieve_pack", "open_drawer")
FIG4_CLAIMS: tuple[str, ...] = (
    "given the same number of demonstrations, BC with AV outperforms the static camera on all three tasks",
    "on Retrieve Pack, BC with a static camera fails completely (0 successes) at every count",
)

# Fig. 5 (label ``fig:number_of_views``, paper text lines 290-301): 2 to 5 exploration views per arm, BC with
# AV on Pick Mug with occlusion.  An image without numbers in the text, as Fig. 4; the text's claims:
FIG5_VIEWS: tuple[int, ...] = (2, 3, 4, 5)
FIG5_TASK, FIG5_OCCLUSION = "pick_mug", True
FIG5_CLAIMS: tuple[str, ...] = (
    "three views per arm strike a good balance between success and execution time",
    "two views cannot be frame-aligned (alignment needs three): the fit falls back to the reported poses, "
    "with higher variance in success",
)
