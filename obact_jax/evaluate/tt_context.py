"""What the trajectory-transfer episodes of one robot share: its calibration, its wrist cameras, the
handles on every scene it works in, and the one demonstration of each task (recorded by that robot).

``run_eval`` builds one per robot of the run's population (``EvalConfig.robots``; episode i is robot
i mod K) and passes each episode its robot's; a one-off ``tt_episode(spec, calib=...)`` builds its own.  Nothing is cached at module level: dropping the context (or ``close()``)
frees its renderers.
"""

from __future__ import annotations

import dataclasses

import jax

from obact_jax import robot
from obact_jax.evaluate.tt_demo import DEFAULT_CAMERA, DEMO_MAX_TRIES, DEMO_SEED, TTDemo, record_tt_demo
from obact_jax.geometry import Camera
from obact_jax.sim import noise
from obact_jax.sim.sensor import SensorNoiseConfig, active
from obact_jax.sim.tasks import Task, TaskConfig, TaskScene, get_task


def run_calibration(seed: int, perfect: bool = False, robot: int = 0,
                    size: noise.CalibrationErrorSize | None = None) -> noise.Calibration:
    """Robot ``robot`` (0..K-1) of the population of one ``obact eval`` run with grid seed ``seed``: its
    calibration error, sampled from (seed, robot), or none with ``perfect``.  Robot 0 is the one robot of
    the runs before the population (the same draw).  ``size`` (the calibration sweep): errors of exactly
    those magnitudes instead (``noise.calibration_of_size``), in directions drawn from (seed, robot), so one
    robot keeps its directions across the sweep's sizes."""
    if isinstance(robot, bool) or not isinstance(robot, int) or robot < 0:
        raise ValueError(f"robot must be an int >= 0, got {robot!r}")
    if perfect and size is not None:
        raise ValueError("size: a calibration error size and perfect calibration exclude each other")
    if perfect:
        return noise.perfect_calibration()
    key = jax.random.fold_in(jax.random.PRNGKey(int(seed)), 7)
    key = key if robot == 0 else jax.random.fold_in(key, robot)
    if size is not None:
        return noise.calibration_of_size(jax.random.fold_in(key, 11), size)
    return noise.sample_calibration(key)


@dataclasses.dataclass(frozen=True, eq=False)
class TTContext:
    """One robot's shared state across trajectory-transfer episodes.

    calib: its calibration (the demo and every test episode: the same robot); camera: the wrist intrinsics
    of every capture; sensor: the wrist cameras' noise (``sim.sensor``; None or ``off()``: exact renders);
    robot: its index in the run's population (``run_calibration``'s ``robot``; recorded as ``robot_seed``).
    ``tools(ts)`` gives each compiled scene's renderer and collision checker (opened on first use), and
    ``demo(task)`` each task's demonstration (recorded on first use); both are kept until ``close()``.
    Not thread-safe.
    """

    calib: noise.Calibration
    camera: Camera = DEFAULT_CAMERA
    sensor: SensorNoiseConfig | None = None
    robot: int = 0
    _tools: dict = dataclasses.field(default_factory=dict, init=False, repr=False)
    _demos: dict = dataclasses.field(default_factory=dict, init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.calib, noise.Calibration):
            raise ValueError(f"calib must be a sim.noise.Calibration, got {type(self.calib).__name__}")
        if not isinstance(self.camera, Camera):
            raise ValueError(f"camera must be a geometry.Camera, got {type(self.camera).__name__}")
        if self.sensor is not None and not isinstance(self.sensor, SensorNoiseConfig):
            raise ValueError(f"sensor must be a SensorNoiseConfig or None, got {type(self.sensor).__name__}")
        if isinstance(self.robot, bool) or not isinstance(self.robot, int) or self.robot < 0:
            raise ValueError(f"robot must be an int >= 0, got {self.robot!r}")
        object.__setattr__(self, "sensor", active(self.sensor))

    def tools(self, ts: TaskScene) -> robot.SceneTools:
        """The renderer (with this context's sensor noise) and collision checker of compiled scene ``ts``."""
        if ts not in self._tools:  # TaskScene hashes by identity: one entry per compiled scene
            self._tools[ts] = robot.SceneTools.open(ts, self.sensor)
        return self._tools[ts]

    def demo(self, task: Task | str, *, seed: int = DEMO_SEED, max_tries: int = DEMO_MAX_TRIES,
             verify: bool = True) -> TTDemo:
        """The demonstration of ``task`` (``record_tt_demo`` with this context's robot, once per arguments)."""
        task = get_task(task) if isinstance(task, str) else task
        key = (task.name, int(seed), int(max_tries), bool(verify))
        if key not in self._demos:
            ts = task.build(TaskConfig())
            self._demos[key] = record_tt_demo(task, self.calib, seed=seed, camera=self.camera, max_tries=max_tries,
                                              verify=verify, sensor=self.sensor, renderer=self.tools(ts).renderer)
        return self._demos[key]

    def close(self) -> None:
        """Close every scene's renderer and forget the demos."""
        for tools in self._tools.values():
            tools.close()
        self._tools.clear()
        self._demos.clear()

    def __enter__(self) -> "TTContext":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["TTContext", "run_calibration"]
