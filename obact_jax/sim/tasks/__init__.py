"""The five ObAct tasks in simulation (Pick Mug, Hammer Nail, Open Drawer, Retrieve Pack, Insert Coin).

``TASKS`` maps a task name to its class; ``get_task(name)`` returns an instance.  See ``base.Task``.
"""

from obact_jax.sim.tasks.base import (
    RolloutResult, Task, TaskConfig, TaskScene, TaskState, Trajectory, exploration_poses,
)
from obact_jax.sim.tasks.hammer_nail import HammerNail
from obact_jax.sim.tasks.insert_coin import InsertCoin
from obact_jax.sim.tasks.open_drawer import OpenDrawer
from obact_jax.sim.tasks.pick_mug import PickMug
from obact_jax.sim.tasks.retrieve_pack import RetrievePack

TASKS: dict[str, type[Task]] = {
    PickMug.name: PickMug,
    HammerNail.name: HammerNail,
    OpenDrawer.name: OpenDrawer,
    RetrievePack.name: RetrievePack,
    InsertCoin.name: InsertCoin,
}


def get_task(name: str) -> Task:
    """The task called ``name`` (one of ``TASKS``)."""
    if name not in TASKS:
        raise ValueError(f"name must be one of {sorted(TASKS)}, got {name!r}")
    return TASKS[name]()


__all__ = ["TASKS", "get_task", "Task", "TaskConfig", "TaskScene", "TaskState", "Trajectory", "RolloutResult",
           "exploration_poses"]
