"""Many open-loop task executions in one threaded ``mujoco.rollout`` call (the batched form of ``Task.execute``).

Trajectory transfer runs the transferred trajectory open-loop, so once each episode's controls are planned
(``Task.plan_execution``: dense IK, then per control step the actuator targets and weld activations) the
physics of a whole batch of episodes is one rollout: C MuJoCo on a thread pool, the episodes' own models
(different scenes of one size signature go in one call, others in separate calls), each from its own
state and solver warm start.

The result equals ``Task.execute``'s: the same physics steps from the same inputs, and the episode's
``MjData`` is left as ``execute`` leaves it (state after the last step, positions, contacts and other
derived quantities from the start of the last step, as ``mj_step`` leaves them).  ``mujoco.rollout``
stops a rollout at the first simulator warning; such an episode (e.g. a NaN acceleration, which
``execute`` scores as unstable) is stepped again one by one (``Task.step_plan``), so it is scored the same way.

``physics="mjx"`` runs the batch on MJX instead (``rollout_mjx``: the scene's MJX variant, float32; an
episode that turned non-finite or may have lost a contact to MJX's caps runs again here on C MuJoCo).  It is
meant for large batches on a GPU (not measured there yet); on this 2-core CPU the C rollout is far faster
(benchmarks/measured/2026-12-18/README.md).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Sequence

import mujoco
import numpy as np

from obact_jax.sim.tasks.base import ExecutionPlan, RolloutResult, Task, TaskScene, TaskState, Trajectory

PHYSICS = ("mujoco", "mjx")

_S = mujoco.mjtState
FULL = int(_S.mjSTATE_FULLPHYSICS)
# Inputs set before every physics step: actuator targets and weld activations change over the trajectory;
# mocap poses (none in the task scenes today) are held at the episode's values, as execute holds them.
CONTROL_SPEC = int(_S.mjSTATE_CTRL | _S.mjSTATE_EQ_ACTIVE | _S.mjSTATE_MOCAP_POS | _S.mjSTATE_MOCAP_QUAT)


@dataclasses.dataclass(frozen=True, eq=False)
class ExecutionJob:
    """One ``Task.execute`` call, to be batched: the task, its scene, the reset state (actor, observer), the
    trajectory, the episode's ``MjData`` (advanced in place, as ``execute`` does) and the actor's encoder
    error (6,) rad or None."""

    task: Task
    ts: TaskScene
    state: TaskState
    traj: Trajectory
    data: mujoco.MjData
    encoder_offset: np.ndarray | None = None


def _signature(m: mujoco.MjModel) -> tuple:
    # what one rollout call needs to be equal across its models (mujoco.rollout uses model 0's sizes)
    return (m.nq, m.nv, m.na, m.nu, m.nbody, m.neq, m.nmocap, m.nsensordata, m.nuserdata,
            mujoco.mj_stateSize(m, FULL), float(m.opt.timestep))


def _control_rows(m: mujoco.MjModel, d: mujoco.MjData, plan: ExecutionPlan, n_sub: int, n_phys: int) -> np.ndarray:
    """(n_phys, ncontrol) rows in mj_getState's CONTROL_SPEC layout: ctrl, eq_active, mocap_pos, mocap_quat,
    each control step repeated for its n_sub physics steps, the last row repeated to n_phys."""
    k = np.minimum(np.arange(n_phys) // n_sub, plan.num_steps - 1)
    parts = [plan.ctrl[k], plan.eq_active[k].astype(np.float64),
             np.broadcast_to(d.mocap_pos.reshape(-1), (n_phys, 3 * m.nmocap)),
             np.broadcast_to(d.mocap_quat.reshape(-1), (n_phys, 4 * m.nmocap))]
    rows = np.concatenate(parts, axis=1)
    if rows.shape[1] != mujoco.mj_stateSize(m, CONTROL_SPEC):  # layout guard against a MuJoCo change
        raise RuntimeError("unexpected mjSTATE control layout")
    return rows


def _check_job(i: int, job: ExecutionJob) -> None:
    if not isinstance(job, ExecutionJob):
        raise ValueError(f"jobs[{i}] must be an ExecutionJob, got {type(job).__name__}")
    d = job.data
    if np.any(d.qfrc_applied) or np.any(d.xfrc_applied):
        # execute would apply them at every step; the rollout zeroes what CONTROL_SPEC leaves out
        raise ValueError(f"jobs[{i}].data has non-zero qfrc_applied / xfrc_applied, which execute_many does not carry")


def execute_many(jobs: Sequence[ExecutionJob], nthread: int | None = None, *, physics: str = "mujoco",
                 mjx_config=None) -> list[tuple[RolloutResult, mujoco.MjData]]:
    """Run every job as ``job.task.execute(job.ts, job.state, job.traj, data=job.data,
    encoder_offset=job.encoder_offset)`` would, the physics batched; returns [(RolloutResult, MjData)] in
    job order.  nthread: rollout threads (default: the cores this process may use; 0 or 1 runs on the calling
    thread).  physics: 'mujoco' (C MuJoCo, ``mujoco.rollout``) or 'mjx' (``execute_many_mjx``; mjx_config:
    its ``MjxConfig``, default ``MjxConfig()``)."""
    return _dispatch(jobs, nthread, 0, physics, mjx_config)[0]


def execute_many_traced(jobs: Sequence[ExecutionJob], nthread: int | None = None, *, every: int = 5,
                        physics: str = "mujoco", mjx_config=None
                        ) -> tuple[list[tuple[RolloutResult, mujoco.MjData]], list[np.ndarray]]:
    """``execute_many`` that also returns each job's trace: (F, nq) qpos before control steps 0, every,
    2 every, ... and after the last one (the states a video films; the rollout computes them anyway).  The
    results are ``execute_many``'s, on either ``physics``."""
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be an int >= 1, got {every!r}")
    return _dispatch(jobs, nthread, every, physics, mjx_config)


def execute_many_mjx(jobs: Sequence[ExecutionJob], nthread: int | None = None, config=None) -> list:
    """``execute_many`` on MJX, with what happened to each job: a list of ``rollout_mjx.MjxExecution``
    (result, data, fallback: None, or why the job ran on C MuJoCo instead, with ``nthread`` threads)."""
    return _execute_mjx(jobs, nthread, config, 0)[0]


def _dispatch(jobs, nthread, every: int, physics: str, mjx_config):
    if physics not in PHYSICS:
        raise ValueError(f"physics must be one of {PHYSICS}, got {physics!r}")
    if physics == "mjx":
        runs, traces = _execute_mjx(jobs, nthread, mjx_config, every)
        return [(e.result, e.data) for e in runs], traces
    if mjx_config is not None:
        raise ValueError("mjx_config is for physics='mjx'")
    return _execute(jobs, nthread, every)


def _trace_step(every: int, trace: list):
    """A ``Task.step_plan`` before_step keeping qpos every ``every`` control steps into ``trace``."""
    def before(i, t, data, action):
        if i % every == 0:
            trace.append(np.array(data.qpos, np.float64))
    return before


def _planned(jobs) -> tuple[list, list]:
    jobs = list(jobs)
    for i, job in enumerate(jobs):
        _check_job(i, job)
    return jobs, [j.task.plan_execution(j.ts, j.state, j.traj, j.data, j.encoder_offset) for j in jobs]


def _execute(jobs, nthread, every: int):
    return _execute_planned(*_planned(jobs), nthread, every)


def _execute_mjx(jobs, nthread, config, every: int):
    """(MjxExecution per job, traces): MJX's runs, and C MuJoCo's for the jobs MJX handed back."""
    from obact_jax.sim.mjx_model import MjxConfig
    from obact_jax.sim.tasks import rollout_mjx

    config = MjxConfig() if config is None else config
    if not isinstance(config, MjxConfig):
        raise ValueError(f"mjx_config must be an MjxConfig, got {type(config).__name__}")
    jobs, plans = _planned(jobs)
    out, traces = rollout_mjx.run_mjx(jobs, plans, config, every) if jobs else ([], [])
    again = [i for i, o in enumerate(out) if isinstance(o, str)]
    if again:
        redo, redo_traces = _execute_planned([jobs[i] for i in again], [plans[i] for i in again], nthread, every)
        for i, (res, d), tr in zip(again, redo, redo_traces):
            out[i], traces[i] = rollout_mjx.MjxExecution(res, d, out[i]), tr
    return out, traces


def _execute_planned(jobs: list, plans: list, nthread: int | None, every: int):
    """(results, traces) of ``jobs`` with their ``plans`` on C MuJoCo (``mujoco.rollout``)."""
    traces: list = [[] for _ in jobs]
    if not jobs:
        return [], []
    # the cores this process may run on (a shard pinned to one core gets one thread), not the machine's
    nthread = len(os.sched_getaffinity(0)) if nthread is None else int(nthread)
    out: list = [None] * len(jobs)
    groups: dict[tuple, list[int]] = {}
    for i, job in enumerate(jobs):
        groups.setdefault(_signature(job.ts.model) + (job.ts.scene.config.n_substeps,), []).append(i)
    import mujoco.rollout as mr

    for idx in groups.values():
        models = [jobs[i].ts.model for i in idx]
        m0 = models[0]
        n_sub = jobs[idx[0]].ts.scene.config.n_substeps
        n_phys = [plans[i].num_steps * n_sub for i in idx]  # physics steps of each job
        steps = max(n_phys)
        state0 = np.zeros((len(idx), mujoco.mj_stateSize(m0, FULL)))
        warm = np.zeros((len(idx), m0.nv))
        control = np.zeros((len(idx), steps, mujoco.mj_stateSize(m0, CONTROL_SPEC)))
        for r, i in enumerate(idx):
            d = jobs[i].data
            mujoco.mj_getState(models[r], d, state0[r], FULL)
            warm[r] = d.qacc_warmstart
            control[r] = _control_rows(models[r], d, plans[i], n_sub, steps)
        threads = nthread if nthread > 1 and len(idx) > 1 else 0  # 0: on this thread, with one MjData
        scratch = [mujoco.MjData(m0) for _ in range(max(1, threads))]
        with mr.Rollout(nthread=threads) as pool:
            states, _ = pool.rollout(models, scratch, state0, control, control_spec=CONTROL_SPEC,
                                     initial_warmstart=warm)
        for r, i in enumerate(idx):
            job, plan, n = jobs[i], plans[i], n_phys[r]
            m, d = models[r], job.data
            t_end = d.time + n * m.opt.timestep
            # a rollout stopped by a warning holds its state from then on: its time falls short
            if not np.isclose(states[r, n - 1, 0], t_end, rtol=0.0, atol=0.25 * m.opt.timestep):
                # one by one from the untouched data, the plan reused
                job.task.step_plan(job.ts, plan, d, _trace_step(every, traces[i]) if every else None)
                out[i] = (job.task.finish_execution(job.ts, plan, d), d)
                if every:
                    traces[i].append(np.array(d.qpos, np.float64))
                continue
            if every:
                traces[i] = _rollout_trace(m, state0[r], states[r], plan.num_steps, n_sub, every)
            # execute's loop leaves the last control applied and mj_step's derived quantities from the start
            # of the last step: put that pre-step state in, mj_forward, then the end state
            mujoco.mj_setState(m, d, control[r, n - 1], CONTROL_SPEC)
            if n > 1:
                mujoco.mj_setState(m, d, states[r, n - 2], FULL)
            else:
                mujoco.mj_setState(m, d, state0[r], FULL)
            mujoco.mj_forward(m, d)
            mujoco.mj_setState(m, d, states[r, n - 1], FULL)
            out[i] = (job.task.finish_execution(job.ts, plan, d), d)
    return out, [np.stack(t) if len(t) else np.zeros((0, j.ts.model.nq)) for t, j in zip(traces, jobs)]


def _rollout_trace(m: mujoco.MjModel, state0: np.ndarray, states: np.ndarray, steps: int, n_sub: int,
                   every: int) -> list[np.ndarray]:
    """qpos before control steps 0, every, ... (< steps) and after the last, from a rollout's full states
    (row k n_sub - 1: after control step k)."""
    d = mujoco.MjData(m)
    out = []
    for k in list(range(0, steps, every)) + [steps]:
        mujoco.mj_setState(m, d, state0 if k == 0 else states[k * n_sub - 1], FULL)
        out.append(d.qpos.copy())
    return out


__all__ = ["ExecutionJob", "execute_many", "execute_many_mjx", "execute_many_traced", "CONTROL_SPEC", "PHYSICS"]
