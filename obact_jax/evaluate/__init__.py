"""Evaluation machinery for Table I: a resumable grid runner over an episode function, an append-only
per-episode JSON-lines store, Wilson intervals, the Table I-shaped Markdown table and a bar chart.

Generic over the rollout: ``run_grid(episode_fn, cells, episodes, seed, store)`` with
``episode_fn(spec: EpisodeSpec) -> {"success": bool, ...}``.  ``obact eval`` is ``add_eval_arguments`` +
``eval_main`` in ``grid``.
"""

from obact_jax.evaluate.grid import (
    OCCLUSION_NAMES, OUTPUT_FILES, Cell, EpisodeSpec, add_eval_arguments, episode_seed, episode_specs,
    eval_main, expand_grid, run_grid, write_outputs,
)
from obact_jax.evaluate.paper import PAPER_SUMS, PAPER_TABLE_I, TASK_LABELS, TASKS, paper_has
from obact_jax.evaluate.plots import chart_data, write_bar_chart
from obact_jax.evaluate.results import EpisodeStore, record_key
from obact_jax.evaluate.stats import Z95, Tally, relative_gain, sum_tallies, tally, wilson_interval
from obact_jax.evaluate.tables import format_cell, row_label, table_markdown, write_table

__all__ = [
    "Cell", "EpisodeSpec", "EpisodeStore", "OCCLUSION_NAMES", "OUTPUT_FILES", "PAPER_SUMS", "PAPER_TABLE_I",
    "TASKS", "TASK_LABELS", "Tally", "Z95", "add_eval_arguments", "chart_data", "episode_seed", "episode_specs",
    "eval_main", "expand_grid", "format_cell", "paper_has", "record_key", "relative_gain", "row_label",
    "run_grid", "sum_tallies", "table_markdown", "tally", "wilson_interval", "write_bar_chart", "write_outputs",
    "write_table",
]
