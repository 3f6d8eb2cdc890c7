"""Evaluation for Table I: trajectory-transfer episodes on the simulated robot, and the generic machinery
around them (a resumable grid runner, an append-only per-episode JSON-lines store, Wilson intervals, the
Table I-shaped Markdown table and a bar chart).

The call chain of ``obact eval --method tt ...``:

    cli.main -> cli.eval_config(args) -> EvalConfig                # the command line, parsed once
      -> tt.run_eval(config)                                      # the worker: partial(tt.TTWorker, config)
        -> grid.eval_main(config, worker=...)                     # run.json, resume, outputs
          -> grid.run_grid(...) -> config.executor.run(...)       # every (cell, episode) not yet stored, in
                                                                  # batches, here or on Ray workers
            -> TTWorker(specs): tt.tt_episode(spec, context).to_json()  # one TTContext a robot, kept
                                                                  # -> episodes.jsonl (written here only)
                 context.demo(task): tt_demo.record_tt_demo        # one demonstration per task, kept
                 roles_stage -> view_stage -> pose_stage -> transfer_stage -> execution_job   # TTRecord

One-off use in Python:

    ctx = TTContext(run_calibration(0))
    rec = tt_episode(EpisodeSpec(Cell("tt", "static", False, "pick_mug"), 0, seed=1), ctx)
    rec.success, rec.pose.delta_err_m, rec.to_json()

``run_grid(episode_fn, cells, episodes, seed, store)`` is generic over the rollout
(``episode_fn(spec: EpisodeSpec) -> {"success": bool, ...}``).  The trajectory-transfer names
(``tt_episode``, ``tt_episodes``, ``record_tt_demo``, ``TTContext``, ``TTDemo``, ``run_eval``,
``run_calibration``) load the simulator on first use.
"""

from obact_jax.evaluate.config import OCCLUSION_NAMES, RUN_SETTINGS, EvalConfig
from obact_jax.evaluate.grid import (
    OUTPUT_FILES, Cell, EpisodeSpec, episode_seed, episode_specs, eval_main, expand_grid, run_grid, write_outputs,
)
from obact_jax.evaluate.paper import PAPER_SUMS, PAPER_TABLE_I, TASK_LABELS, TASKS, paper_has
from obact_jax.evaluate.plots import chart_data, write_bar_chart
from obact_jax.evaluate.results import EpisodeStore, record_key
from obact_jax.evaluate.stats import (
    Z95, Paired, Tally, mcnemar_exact, paired_outcomes, relative_gain, sum_paired, sum_tallies, tally, wilson_interval,
)
from obact_jax.evaluate.tables import format_cell, paired_markdown, row_label, table_markdown, write_table
from obact_jax.evaluate.tt_record import (
    ExecutionStage, PoseStage, RolesStage, TransferStage, TTRecord, ViewStage, failure_label,
)

_LAZY = {  # name -> module: these import JAX, MuJoCo and the method
    "tt_episode": "tt", "tt_episodes": "tt", "run_eval": "tt", "record_tt_demo": "tt_demo", "TTDemo": "tt_demo",
    "TTContext": "tt_context", "run_calibration": "tt_context",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib
        value = getattr(importlib.import_module(f"obact_jax.evaluate.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'obact_jax.evaluate' has no attribute {name!r}")


__all__ = [
    "Cell", "EpisodeSpec", "EpisodeStore", "EvalConfig", "ExecutionStage", "OCCLUSION_NAMES", "OUTPUT_FILES",
    "PAPER_SUMS", "PAPER_TABLE_I", "PoseStage", "RUN_SETTINGS", "RolesStage", "TASKS", "TASK_LABELS", "TTContext",
    "TTDemo", "TTRecord", "Tally", "TransferStage", "ViewStage", "Z95", "chart_data", "episode_seed", "episode_specs",
    "eval_main", "expand_grid", "failure_label", "format_cell", "paper_has", "record_key", "record_tt_demo",
    "relative_gain", "row_label", "run_calibration", "run_eval", "run_grid", "sum_tallies", "table_markdown",
    "tally", "tt_episode", "tt_episodes", "wilson_interval", "write_bar_chart", "write_outputs", "write_table",
    "Paired", "mcnemar_exact", "paired_markdown", "paired_outcomes", "sum_paired",
]
