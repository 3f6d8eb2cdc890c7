"""The handles the robot needs on one compiled scene: its wrist-camera renderer and its collision checker."""

from __future__ import annotations

import dataclasses

from obact_jax.sim import motion
from obact_jax.sim.render import SceneRenderer
from obact_jax.sim.sensor import SensorNoiseConfig
from obact_jax.sim.tasks.base import TaskScene


@dataclasses.dataclass(frozen=True, eq=False)
class SceneTools:
    """The renderer and the collision checker of one compiled scene, opened and closed together.

    scene: the ``TaskScene`` they belong to; renderer: its wrist cameras (with ``sensor``'s noise; None =
    exact renders), rendering through the GL contexts of the scene's own renderer (``ts.renderer``, so
    every robot's tools of one scene share one set); checker: robot contacts for motion planning.  Both
    hold scratch MuJoCo data and are reused across episodes of the scene; ``close()`` (also a context
    manager) leaves the shared contexts to the scene.  Not thread-safe.
    """

    scene: TaskScene
    renderer: SceneRenderer
    checker: motion.CollisionChecker

    @classmethod
    def open(cls, ts: TaskScene, sensor: SensorNoiseConfig | None = None) -> "SceneTools":
        """A renderer with ``sensor``'s camera noise (None or ``off()``: exact) and a collision checker of ``ts``."""
        return cls(ts, ts.renderer.with_sensor(sensor), motion.CollisionChecker(ts.scene))

    @property
    def sensor(self) -> SensorNoiseConfig | None:
        """The renderer's camera noise (None: exact renders)."""
        return self.renderer.sensor

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self) -> "SceneTools":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
