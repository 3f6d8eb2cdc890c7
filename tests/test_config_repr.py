"""The reprs that stored keys are made of (view cache, run.json) stay as they were when configs grow."""

import dataclasses
import json
import os

from obact_jax._repr import added, stable_repr

HERE = os.path.dirname(os.path.abspath(__file__))
RECORD = os.path.join(HERE, "..", "benchmarks", "measured", "2026-12-17", "pipeline_fair_12x2_ik.json")


def test_an_added_field_shows_only_when_set():
    @dataclasses.dataclass(frozen=True)
    class Before:
        a: int = 1
        b: tuple = (0.5, "x")

    @dataclasses.dataclass(frozen=True)
    class After:
        a: int = 1
        b: tuple = (0.5, "x")
        c: str = added("auto")
        __repr__ = stable_repr

    Before.__qualname__ = After.__qualname__ = "Cfg"
    assert repr(After()) == repr(Before()) == "Cfg(a=1, b=(0.5, 'x'))"
    assert repr(After(a=2)) == repr(Before(a=2))
    assert repr(After(c="sort")) == "Cfg(a=1, b=(0.5, 'x'), c='sort')"
    assert After(c="sort") != After() and hash(After()) == hash(After(c="auto"))


def test_default_pipeline_and_scene_configs_keep_the_reprs_stored_keys_hold():
    from obact_jax.active.pipeline import PipelineConfig
    from obact_jax.sim.tasks import TaskConfig

    # the view cache and run.json of the fair grids (2026-12-17 on) hold these strings: a changed repr
    # would miss every stored plan and refuse to resume every grid.  The one deliberate change since that
    # record: the fit's 18 steps (30 before 2026-12-18, session 21), which a grid has to start again for
    default = PipelineConfig()
    assert default.fit.steps == 18
    with open(RECORD) as f:
        assert repr(dataclasses.replace(default, fit=dataclasses.replace(default.fit, steps=30))) == (
            json.load(f)["config"]["config"])
    scene = ("scene=SceneConfig(timestep=0.002, n_substeps=10, solver_iterations=100, ls_iterations=50, table=True, "
             "offscreen=(1280, 960), robot_self_collision=False, cone='elliptic', textured=True)")
    assert repr(TaskConfig(occluders=True, distractors=True)) == (
        "TaskConfig(occluders=True, distractors=True, max_yaw_deg=180.0, x_range=(-0.08, 0.08), "
        "y_range=(0.42, 0.58), actor=None, n_occluded_views=2, actor_rule='random', " + scene + ")")
