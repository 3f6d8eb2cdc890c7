"""Batched open-loop execution (``sim.tasks.rollout.execute_many``) against ``Task.execute`` one by one: the
same final physics state, derived quantities, success and progress, across tasks with different models
(one with a weld), with encoder error, and for an episode the rollout stops on a simulator warning."""

import copy

import numpy as np
import pytest

from obact_jax.sim.tasks import TaskConfig, get_task
from obact_jax.sim.tasks.rollout import ExecutionJob, execute_many, execute_many_traced

CFG = TaskConfig(occluders=True)


def _jobs():
    """Five jobs over two tasks (two models, one with a weld), some with encoder error, some shifted so
    that they fail: (job, twin data for the one-by-one run)."""
    out = []
    rng = np.random.default_rng(0)
    for name, seeds in (("pick_mug", (0, 1, 2)), ("hammer_nail", (0, 1))):
        task = get_task(name)
        ts = task.build(CFG)
        for s in seeds:
            st = task.randomise(s, CFG)
            d = task.reset(ts, st)
            traj = task.oracle(ts, st)
            if s == 2:  # a trajectory 4 cm off: the mug is missed
                T = traj.T_base_ee.copy()
                T[:, 0, 3] += 0.04
                traj = type(traj)(traj.times, T, traj.gripper, traj.weld)
            off = rng.normal(0.0, 0.003, 6) if s == 1 else None
            out.append((ExecutionJob(task, ts, st, traj, d, off), copy.copy(d)))
    return out


@pytest.fixture(scope="module")
def runs():
    pairs = _jobs()
    one = [j.task.execute(j.ts, j.state, j.traj, data=twin, encoder_offset=j.encoder_offset)
           for j, twin in pairs]
    many = execute_many([j for j, _ in pairs], nthread=2)
    return pairs, one, many


def test_batched_matches_one_by_one(runs):
    pairs, one, many = runs
    assert len(many) == len(pairs)
    # two tasks of different model sizes: the batch spans two rollout calls
    assert len({(j.ts.model.nq, j.ts.model.nbody, j.ts.model.neq) for j, _ in pairs}) == 2
    outcomes = []
    for (job, _), (r1, d1), (r2, d2) in zip(pairs, one, many):
        assert d2 is job.data  # advanced in place, as execute does
        np.testing.assert_allclose(d2.time, d1.time, rtol=0, atol=1e-12)
        np.testing.assert_allclose(d2.qpos, d1.qpos, rtol=0, atol=1e-9)
        np.testing.assert_allclose(d2.qvel, d1.qvel, rtol=0, atol=1e-7)
        np.testing.assert_allclose(d2.xpos, d1.xpos, rtol=0, atol=1e-9)  # derived as mj_step leaves them
        assert d2.ncon == d1.ncon
        np.testing.assert_array_equal(d2.ctrl, d1.ctrl)
        np.testing.assert_array_equal(d2.eq_active, d1.eq_active)
        assert (r2.success, r2.stable) == (r1.success, r1.stable)
        assert r2.progress == pytest.approx(r1.progress, abs=1e-9)
        np.testing.assert_array_equal(r2.q, r1.q)
        outcomes.append(r1.success)
    # the comparison covers both outcomes: the oracles succeed, the shifted trajectory does not
    assert any(outcomes) and not all(outcomes)


def _sound_and_blown_up_jobs():
    """Two Pick Mug oracle jobs of one scene, the second with a velocity MuJoCo rejects (it warns and resets
    the state, and a rollout stops there), and a copy of each job's data: (task, ts, st, jobs, twins)."""
    task = get_task("pick_mug")
    ts = task.build(CFG)
    st = task.randomise(0, CFG)
    jobs, twins = [], []
    for blow_up in (False, True):
        d = task.reset(ts, st)
        if blow_up:
            d.qvel[:] = 1e30
        jobs.append(ExecutionJob(task, ts, st, task.oracle(ts, st), d))
        twins.append(copy.copy(d))
    return task, ts, st, jobs, twins


def test_an_episode_stopped_by_a_warning_is_run_one_by_one(monkeypatch):
    task, ts, st, jobs, twins = _sound_and_blown_up_jobs()
    one = [task.execute(ts, st, j.traj, data=t) for j, t in zip(jobs, twins)]
    calls = []
    run_one = task.step_plan
    monkeypatch.setattr(task, "step_plan", lambda *a, **k: calls.append(1) or run_one(*a, **k))
    many = execute_many(jobs, nthread=0)
    assert len(calls) == 1  # only the warned episode was run again one by one
    for (r1, d1), (r2, d2) in zip(one, many):
        assert (r2.success, r2.stable) == (r1.success, r1.stable)
        np.testing.assert_allclose(d2.qpos, d1.qpos, rtol=0, atol=1e-9)
    assert one[0][0].success and not one[1][0].success


def test_bad_jobs_are_refused():
    with pytest.raises(ValueError, match=r"jobs\[0\] must be an ExecutionJob"):
        execute_many([object()])
    task = get_task("pick_mug")
    ts = task.build(CFG)
    st = task.randomise(0, CFG)
    d = task.reset(ts, st)
    d.xfrc_applied[1, 2] = 1.0
    with pytest.raises(ValueError, match=r"jobs\[0\].data has non-zero"):
        execute_many([ExecutionJob(task, ts, st, task.oracle(ts, st), d)])
    assert execute_many([]) == [] and execute_many([], physics="mjx") == []
    with pytest.raises(ValueError, match="physics"):
        execute_many([], physics="warp")
    with pytest.raises(ValueError, match="mjx_config"):
        execute_many([], mjx_config=object())
    with pytest.raises(ValueError, match="mjx_config"):
        execute_many([], physics="mjx", mjx_config=object())
    # a batch of one on a thread pool (it runs on the calling thread)
    d.xfrc_applied[:] = 0.0
    (res, d_out), = execute_many([ExecutionJob(task, ts, st, task.oracle(ts, st), d)], nthread=2)
    assert d_out is d and res.stable and res.success


def test_traced_rollout_films_what_execute_steps_through():
    """The trace of a batched execution (qpos every 5th control step and at the end, what a video films)
    equals the states ``Task.execute`` passes through, also for an episode the rollout stops on a warning
    (run again one by one)."""
    task, ts, st, jobs, twins = _sound_and_blown_up_jobs()
    every = 5
    one = []
    for j, d in zip(jobs, twins):
        trace = []

        def before(i, t, data, action, trace=trace):
            if i % every == 0:
                trace.append(data.qpos.copy())
        res, d_out = task.execute(ts, st, j.traj, data=d, before_step=before)
        one.append((res, np.stack(trace + [d_out.qpos.copy()])))
    many, traces = execute_many_traced(jobs, nthread=0, every=every)
    for (r1, t1), (r2, _), t2 in zip(one, many, traces):
        assert (r2.success, r2.stable) == (r1.success, r1.stable)
        assert t2.shape == t1.shape and t2.shape[1] == ts.model.nq
        np.testing.assert_allclose(t2, t1, rtol=0, atol=1e-9)
    steps = task.plan_execution(ts, jobs[0].state, jobs[0].traj, task.reset(ts, jobs[0].state)).num_steps
    assert len(traces[0]) == len(range(0, steps, 5)) + 1
    # the arm moved: the frames differ
    assert np.abs(traces[0][-1] - traces[0][0]).max() > 0.1
    with pytest.raises(ValueError, match="every"):
        execute_many_traced(jobs, every=0)


def test_jobs_mjx_hands_back_run_on_c_with_their_traces(monkeypatch):
    """``physics='mjx'``: a job the MJX run hands back (here all of them: 'overflow', as a full contact cap
    would) runs on C MuJoCo, with the C run's result, data and trace, and says why (``fallback``).  MJX
    itself is in tests/test_sim_mjx.py (its compilation takes minutes)."""
    from obact_jax.sim.tasks import rollout_mjx
    from obact_jax.sim.tasks.rollout import execute_many_mjx

    task, ts, st, jobs, twins = _sound_and_blown_up_jobs()
    ref, ref_traces = execute_many_traced([ExecutionJob(task, ts, st, j.traj, t) for j, t in zip(jobs, twins)],
                                          nthread=0, every=5)
    handed_back = []

    def run_mjx(jobs, plans, config, every=0):
        handed_back.append(len(jobs))
        return ["overflow"] * len(jobs), [np.zeros((0, j.ts.model.nq)) for j in jobs]

    monkeypatch.setattr(rollout_mjx, "run_mjx", run_mjx)
    many, traces = execute_many_traced(jobs, nthread=0, every=5, physics="mjx")
    assert handed_back == [2]
    for (r1, d1), (r2, d2), t1, t2 in zip(ref, many, ref_traces, traces):
        assert (r2.success, r2.stable, r2.progress) == (r1.success, r1.stable, r1.progress)
        np.testing.assert_allclose(d2.qpos, d1.qpos, rtol=0, atol=1e-9)
        assert t2.shape == t1.shape and len(t2) > 2
        np.testing.assert_allclose(t2, t1, rtol=0, atol=1e-9)
    _, _, _, jobs, _ = _sound_and_blown_up_jobs()
    assert [e.fallback for e in execute_many_mjx(jobs, nthread=0)] == ["overflow", "overflow"]
