"""Open-loop task executions on MJX: ``rollout.execute_many(jobs, physics="mjx")``'s engine.

The jobs of one task scene (one ``MjModel``) run as one batch on that scene's MJX variant
(``sim.mjx_model``: cylinders as convex prisms, the table a plane, contact caps), ``vmap`` over episodes and
a ``scan`` over control steps inside one ``jit``, float32.  Each episode starts from its ``MjData`` (state,
warm start, mocap) with the controls ``Task.plan_execution`` planned, exactly as the C rollout does; its
end is read at its own length (shorter episodes of a batch hold their last controls past theirs).

The episode's ``MjData`` is then left as ``execute`` leaves it, the state from MJX and the derived
quantities from the C model: the last control applied, the state before the last physics step,
``mj_forward``, then the end state (as ``rollout.execute_many`` does), and scored by the task on the C
model.  An episode whose MJX run turned non-finite or may have lost a touching contact to the caps
(``contact_overflow``) is run again on C MuJoCo (``fallback`` says which and why), so no record rests on a
dropped contact or a NaN.

``execute_many_traced(physics="mjx")`` (a video's states) also takes qpos before every control step out of
the scan, in a runner of its own.  Compilation: one per (scene, batch size rounded up to a power of two,
steps rounded up to 25, traced or not); minutes on a CPU.  Equality with the C backend: ``tests/test_sim_mjx.py`` (the tolerance and its reasoning are there).
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from obact_jax.sim.mjx_model import MjxConfig, MjxModel, build_mjx_model
from obact_jax.sim.tasks.base import ExecutionPlan, RolloutResult

_S = mujoco.mjtState
_UNSUPPORTED_STATE = int(_S.mjSTATE_HISTORY | _S.mjSTATE_PLUGIN | _S.mjSTATE_PLASTIC | _S.mjSTATE_USERDATA)
STEP_BUCKET = 25  # control steps: a batch's length is rounded up to this (fewer compilations)


@dataclasses.dataclass(frozen=True, eq=False)
class MjxExecution:
    """One job's outcome: result (the ``RolloutResult``), data (its ``MjData``, advanced), fallback (None when
    MJX's run was used; 'overflow' or 'non-finite' when the job was run again on C MuJoCo)."""

    result: RolloutResult
    data: mujoco.MjData
    fallback: str | None


_CACHE: dict = {}
_LOCK = threading.Lock()


def mjx_variant(scene, config: MjxConfig, trace: bool = False) -> tuple[MjxModel, object]:
    """(MjxModel, jitted batch runner) of an ``AlohaScene``, built once per scene and config (the scene
    is held by the cache, so its id stays its own).  trace: the runner also returns qpos before every
    control step (a video's states; a runner of its own, so untraced runs carry no such output)."""
    with _LOCK:
        hit = _CACHE.get((id(scene), config))
        if hit is None:
            hit = _CACHE[(id(scene), config)] = {"scene": scene, "mm": build_mjx_model(scene, config)}
        if trace not in hit:
            hit[trace] = _runner(hit["mm"], scene.config.n_substeps, trace)
    return hit["mm"], hit[trace]


def _runner(mm: MjxModel, n_sub: int, trace: bool):
    from mujoco import mjx

    def snap(d):
        return (d.qpos, d.qvel, d.act, d.qacc_warmstart)

    def one(qpos, qvel, act, warm, mocap_pos, mocap_quat, ctrl, eq, n):
        d = mjx.make_data(mm.mx).replace(qpos=qpos, qvel=qvel, act=act, qacc_warmstart=warm,
                                         mocap_pos=mocap_pos, mocap_quat=mocap_quat)

        def physics(i, carry):
            d, before, o = carry
            # the state before the control step's last physics step (one traced mjx.step: compile time)
            before = jax.tree_util.tree_map(lambda a, b: jnp.where(i == n_sub - 1, b, a), before, snap(d))
            d, o2 = mm.step(d)
            return d, before, o | o2

        def control(carry, x):
            d, pre, end, ovf = carry
            k, c, e = x
            qpos = d.qpos  # before this control step: what a video films
            d = d.replace(ctrl=c, eq_active=e)
            d, before, o = jax.lax.fori_loop(0, n_sub, physics, (d, snap(d), jnp.zeros((), bool)))
            last = k == n - 1
            pre = jax.tree_util.tree_map(lambda a, b: jnp.where(last, b, a), pre, before)
            end = jax.tree_util.tree_map(lambda a, b: jnp.where(last, b, a), end, snap(d))
            return (d, pre, end, ovf | (o & (k < n))), (qpos if trace else None)

        z = snap(d)
        steps = jnp.arange(ctrl.shape[0])
        (_, pre, end, ovf), filmed = jax.lax.scan(control, (d, z, z, jnp.zeros((), bool)), (steps, ctrl, eq))
        return pre, end, ovf, filmed

    return jax.jit(jax.vmap(one))


def _bucket_batch(b: int) -> int:
    return 1 << max(0, (b - 1).bit_length())


def run_mjx(jobs: Sequence, plans: Sequence[ExecutionPlan], config: MjxConfig, every: int = 0
            ) -> tuple[list[MjxExecution | str], list[np.ndarray]]:
    """MJX runs of ``jobs`` (``rollout.ExecutionJob``) with their ``plans``: an ``MjxExecution`` per job, or
    the reason ('non-finite', 'overflow') to run it on C MuJoCo instead (its data untouched), and per job
    its trace (every > 0: (F, nq) float64 qpos before control steps 0, every, ... and after the last, as
    ``rollout.execute_many_traced``; else (0, nq)).  Jobs of one ``AlohaScene`` run as one batch."""
    out: list = [None] * len(jobs)
    traces: list = [np.zeros((0, j.ts.model.nq)) for j in jobs]
    groups: dict[int, list[int]] = {}
    for i, job in enumerate(jobs):
        m = job.ts.model
        if mujoco.mj_stateSize(m, _UNSUPPORTED_STATE):
            raise ValueError(f"jobs[{i}]: the MJX execution carries no history, plugin, plastic or user state")
        groups.setdefault(id(job.ts.scene), []).append(i)
    for idx in groups.values():
        sc = jobs[idx[0]].ts.scene
        mm, run = mjx_variant(sc, config, trace=every > 0)
        m, n_sub = sc.model, sc.config.n_substeps
        b = _bucket_batch(len(idx))
        n = np.array([plans[i].num_steps for i in idx], np.int32)
        t = int(-(-n.max() // STEP_BUCKET) * STEP_BUCKET)
        rows = idx + [idx[0]] * (b - len(idx))  # padding: copies of the first job, discarded
        f32 = lambda a: jnp.asarray(np.asarray(a, np.float64), jnp.float32)
        datas = [jobs[i].data for i in rows]
        ctrl = np.zeros((b, t, m.nu))
        eq = np.zeros((b, t, m.neq), bool)
        for r, i in enumerate(rows):
            p = plans[i]
            k = np.minimum(np.arange(t), p.num_steps - 1)  # held at the last control past the end
            ctrl[r], eq[r] = p.ctrl[k], p.eq_active[k].astype(bool)
        args = (f32([d.qpos for d in datas]), f32([d.qvel for d in datas]), f32([d.act for d in datas]),
                f32([d.qacc_warmstart for d in datas]), f32([d.mocap_pos for d in datas]),
                f32([d.mocap_quat for d in datas]), f32(ctrl), jnp.asarray(eq),
                jnp.asarray(np.concatenate([n, np.full(b - len(idx), n[0])]), jnp.int32))
        pre, end, ovf, filmed = jax.device_get(run(*args))
        for r, i in enumerate(idx):
            job, plan = jobs[i], plans[i]
            if not all(np.isfinite(a[r]).all() for a in (*pre, *end)):
                out[i] = "non-finite"
                continue
            if bool(ovf[r]):
                out[i] = "overflow"
                continue
            d = job.data
            steps = plan.num_steps * n_sub
            t0 = d.time
            d.ctrl[:] = plan.ctrl[-1]
            d.eq_active[:] = plan.eq_active[-1]
            # execute's loop leaves mj_step's derived quantities from the start of the last step (C model)
            _set(d, pre, r, t0 + (steps - 1) * m.opt.timestep)
            mujoco.mj_forward(m, d)
            _set(d, end, r, t0 + steps * m.opt.timestep)
            out[i] = MjxExecution(job.task.finish_execution(job.ts, plan, d), d, None)
            if every:
                traces[i] = np.concatenate([filmed[r, :plan.num_steps:every], end[0][r][None]]).astype(np.float64)
    return out, traces


def _set(d: mujoco.MjData, s, r: int, time: float) -> None:
    qpos, qvel, act, warm = s
    d.time = time
    d.qpos[:], d.qvel[:], d.act[:], d.qacc_warmstart[:] = qpos[r], qvel[r], act[r], warm[r]


__all__ = ["MjxExecution", "run_mjx", "mjx_variant", "STEP_BUCKET"]
