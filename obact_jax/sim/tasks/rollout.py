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
episode that turned non-finite or may have lost a contact to MJX's caps runs again here on C MuJoCo).  It
pays with large batches on a GPU; on a CPU the C rollout is faster (benchmarks/bench_sim.py).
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
    if physics not in PHYSICS:
        raise ValueError(f"physics must be one of {PHYSICS}, got {physics!r}")
    if physics == "mjx":
        return [(e.result, e.data) for e in execute_many_mjx(jobs, nthread, mjx_config)]
    if mjx_config is not None:
        raise ValueError("mjx_config is for physics='mjx'")
    jobs = list(jobs)
    for i, job in enumerate(jobs):
        _check_job(i, job)
    if not jobs:
        return []
    plans = [j.task.plan_execution(j.ts, j.state, j.traj, j.data, j.encoder_offset) for j in jobs]
    return _execute_planned(jobs, plans, nthread)


def execute_many_mjx(jobs: Sequence[ExecutionJob], nthread: int | None = None, config=None) -> list:
    """``execute_many`` on MJX, with what happened to each job: a list of ``rollout_mjx.MjxExecution``
    (result, data, fallback: None, or why the job ran on C MuJoCo instead, with ``nthread`` threads)."""
    from obact_jax.sim.mjx_model import MjxConfig
    from obact_jax.sim.tasks import rollout_mjx

    config = MjxConfig() if config is None else config
    if not isinstance(config, MjxConfig):
        raise ValueError(f"mjx_config must be an MjxConfig, got {type(config).__name__}")
    jobs = list(jobs)
    for i, job in enumerate(jobs):
        _check_job(i, job)
    plans = [j.task.plan_execution(j.ts, j.state, j.traj, j.data, j.encoder_offset) for j in jobs]
    out = rollout_mjx.run_mjx(jobs, plans, config) if jobs else []
    again = [i for i, o in enumerate(out) if isinstance(o, str)]
    if again:
        redo = _execute_planned([jobs[i] for i in again], [plans[i] for i in again], nthread)
        for i, (res, d) in zip(again, redo):
            out[i] = rollout_mjx.MjxExecution(res, d, out[i])
    return out


def _execute_planned(jobs: list, plans: list, nthread: int | None) -> list:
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
                job.task.step_plan(job.ts, plan, d)  # one by one from the untouched data, the plan reused
                out[i] = (job.task.finish_execution(job.ts, plan, d), d)
                continue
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
    return out


__all__ = ["ExecutionJob", "execute_many", "execute_many_mjx", "CONTROL_SPEC", "PHYSICS"]
