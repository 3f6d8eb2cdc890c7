"""The scenes behind stored view-cache keys, for the diagnostics that replay them (check_slim_views.py,
bc_dataset_views.py): the robot found among the evaluation's population by its digest, the compiled scene
by its TaskConfig (built once per config: each holds a GL context), reset to the key's seed."""

from __future__ import annotations

from obact_jax.evaluate import tt
from obact_jax.evaluate.config import EvalConfig
from obact_jax.evaluate.plan_cache import robot_digest
from obact_jax.sim.tasks import TaskConfig, get_task


class StoredScenes:
    """``scene(key)`` -> (TTContext, EpisodeScene) of a stored key (``ViewKey`` as a dict), or a ValueError
    saying why it cannot be rebuilt; ``close()`` closes the robots' contexts."""

    def __init__(self, robots: int = EvalConfig().robots):
        cfg = EvalConfig(robots=robots)
        self.contexts = [tt.robot_context(cfg, r) for r in range(cfg.robots)]
        self._by_robot = {robot_digest(c.calib, c.sensor): c for c in self.contexts}
        self._built = {}

    def scene(self, key: dict) -> tuple[tt.TTContext, tt.EpisodeScene]:
        ctx = self._by_robot.get(key["robot"])
        if ctx is None:
            raise ValueError("its robot is not one of the population's")
        task = get_task(key["task"])
        flags = ("occluders=True" in key["scene"], "distractors=True" in key["scene"])
        if (task.name, flags) not in self._built:
            self._built[(task.name, flags)] = task.build(TaskConfig(occluders=flags[0], distractors=flags[1]))
        ts = self._built[(task.name, flags)]
        if repr(ts.config) != key["scene"]:
            raise ValueError(f"its scene is not a default TaskConfig with those flags: {key['scene']}")
        state = task.randomise(key["seed"], ts.config)
        return ctx, tt.EpisodeScene(task, ts, ctx.tools(ts), state, task.reset(ts, state), int(key["seed"]))

    def close(self) -> None:
        for c in self.contexts:
            c.close()
