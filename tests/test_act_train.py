"""ACT training: compile-once step, overfitting a toy task vs a shuffled-label control,
optimiser labels, checkpoints, and the train() loop."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.imitation import act as A
from obact_jax.imitation import checkpoint as C
from obact_jax.imitation import dataset as D
from obact_jax.imitation import train as T

CFG = A.tiny_config(dec_layers=1)
TCFG = T.TrainConfig(lr=1e-3, lr_backbone=1e-3, batch_size=16, num_steps=300, eval_every=300, seed=0)
STEPS = 300
THRESHOLD = 0.25  # inference-mode (z = 0) L1 in normalised units; predicting the mean gives ~0.8


@jax.jit
def _inference_l1_jit(params, images, proprio, actions, is_pad):
    out = A.act_apply(params, CFG, images, proprio)  # z = 0, no dropout: what the policy does
    return A.masked_l1(out.actions, actions, is_pad)


def _inference_l1(params, ds):
    b = ds.get_batch(np.arange(len(ds)))
    return float(_inference_l1_jit(params, b["images"], b["proprio"], b["actions"], b["is_pad"]))


def _fit(ds, steps=STEPS):
    step = T.make_train_step(CFG, TCFG)
    state = T.init_train_state(jax.random.PRNGKey(0), CFG, TCFG)
    it = ds.batches(TCFG.batch_size, seed=0)
    for _ in range(steps):
        state, m = step(state, next(it))
    return state, m


@pytest.fixture(scope="module")
def episodes():
    return D.moving_square_episodes(8, 20, seed=0)


@pytest.fixture(scope="module")
def fitted(episodes):
    ds = D.ChunkDataset(episodes, CFG.chunk_size)
    state, m = _fit(ds)
    return ds, state, m


def test_tiny_act_overfits_moving_square(fitted):
    ds, state, m = fitted
    assert np.isfinite(float(m["loss"]))
    assert _inference_l1(state.params, ds) < THRESHOLD
    assert int(state.step) == STEPS


def test_shuffled_labels_do_not_fit(episodes, fitted):
    rng = np.random.default_rng(1)
    all_actions = np.concatenate([e.action for e in episodes])
    perm_actions = all_actions[rng.permutation(len(all_actions))]
    shuffled, start = [], 0
    for e in episodes:
        shuffled.append(D.Episode(e.images, e.proprio, perm_actions[start:start + len(e)]))
        start += len(e)
    ds = D.ChunkDataset(shuffled, CFG.chunk_size)
    state, _ = _fit(ds)
    assert _inference_l1(state.params, ds) > 2 * THRESHOLD


def test_train_step_compiles_once(fitted):
    step = T.make_train_step(CFG, TCFG)
    # Both fits above (or this one alone) ran hundreds of steps through the same function.
    ds = fitted[0]
    state = T.init_train_state(jax.random.PRNGKey(5), CFG, TCFG)
    it = ds.batches(TCFG.batch_size, seed=1)
    for _ in range(3):
        state, _ = step(state, next(it))
    assert step._cache_size() == 1
    assert T.make_train_step(CFG, dataclasses.replace(TCFG, num_steps=7)) is step


def test_optimizer_labels_backbone_lr_and_frozen_batchnorm():
    cfg = A.tiny_config(backbone="resnet18", image_height=32, image_width=32)
    # Labels depend on the tree structure only: a ResNet-18-shaped tree of tiny leaves.
    params = jax.eval_shape(lambda k: A.act_init(k, cfg), jax.random.PRNGKey(0))
    params = jax.tree_util.tree_map(lambda s: jnp.ones((2,), s.dtype), params)
    tcfg = T.TrainConfig(lr=1e-3, lr_backbone=1e-5, weight_decay=0.0, clip_norm=1e9)
    opt = T.make_optimizer(tcfg)
    grads = jax.tree_util.tree_map(jnp.ones_like, params)
    upd, _ = opt.update(grads, opt.init(params), params)
    np.testing.assert_allclose(upd["action_head"]["w"], -1e-3, rtol=1e-4)
    np.testing.assert_allclose(upd["backbone"]["conv1"]["weight"], -1e-5, rtol=1e-4)
    assert float(jnp.abs(upd["backbone"]["layer1"]["0"]["bn1"]["running_var"]).max()) == 0.0
    assert float(jnp.abs(upd["backbone"]["bn1"]["weight"]).max()) == 0.0
    labels = A.backbone_labels(params)
    flat = jax.tree_util.tree_leaves(labels)
    assert set(flat) == {"head", "backbone", "frozen"}
    assert flat.count("frozen") == 4 * 20  # 20 batch-norm layers in ResNet-18


def test_checkpoint_round_trip_and_truncation(fitted, tmp_path):
    ds, state, _ = fitted
    path = tmp_path / "ckpt.npz"
    C.save_checkpoint(path, state.params, CFG, ds.stats, {"step": 300})
    params, cfg, stats, extra = C.load_checkpoint(path)
    assert cfg == CFG and extra == {"step": 300}
    b = ds.get_batch(np.arange(4))
    raw_prop = b["proprio"] * np.asarray(ds.stats.proprio_std) + np.asarray(ds.stats.proprio_mean)
    want = A.policy_step(state.params, CFG, ds.stats, b["images"], raw_prop)
    got = A.policy_step(params, cfg, stats, b["images"], raw_prop)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    meta = json.loads((tmp_path / "ckpt.json").read_text())
    assert meta["config"]["hidden_dim"] == CFG.hidden_dim
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp_")]
    raw = path.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) * 2 // 3])
    with pytest.raises(ValueError, match="truncated"):
        C.load_checkpoint(tmp_path / "trunc.npz")
    flat = {k: np.asarray(v) for k, v in np.load(path).items()}
    flat["params/action_head/w"] = np.zeros((3, 3), np.float32)
    np.savez(tmp_path / "wrong.npz", **flat)
    with pytest.raises(ValueError, match="action_head/w"):
        C.load_checkpoint(tmp_path / "wrong.npz")


def test_train_loop_validates_and_keeps_best(episodes, tmp_path):
    train_eps, val_eps = D.split_episodes(episodes, 0.25, seed=0)
    tr = D.ChunkDataset(train_eps, CFG.chunk_size)
    va = D.ChunkDataset(val_eps, CFG.chunk_size, stats=tr.stats)
    tcfg = dataclasses.replace(TCFG, num_steps=30, eval_every=10)
    res = T.train_act(CFG, tcfg, tr, va, out_dir=tmp_path, progress=False)
    assert [h["step"] for h in res.history] == [10, 20, 30]
    # the best step is the acting policy's (z = 0) validation L1, not the posterior's
    assert res.best_loss == pytest.approx(min(h["val_l1_z0"] for h in res.history))
    best_params, _, stats, extra = C.load_checkpoint(tmp_path / "best.npz")
    assert extra["loss"] == pytest.approx(res.best_loss)
    np.testing.assert_array_equal(best_params["action_head"]["w"], res.best_params["action_head"]["w"])
    np.testing.assert_allclose(stats.action_mean, tr.stats.action_mean)
    last, _, _, extra_last = C.load_checkpoint(tmp_path / "last.npz")
    np.testing.assert_array_equal(last["action_head"]["w"], res.params["action_head"]["w"])
    assert len(extra_last["history"]) == 3
    # evaluate() is exact: padded batches of 16 (40 samples) == one batch of all 40
    ev_step = T.make_eval_step(CFG)
    ev = T.evaluate(ev_step, res.params, CFG, va, 16)
    assert len(va) % 16 != 0
    one = T.evaluate(ev_step, res.params, CFG, va, len(va))
    assert ev["l1"] == pytest.approx(one["l1"], rel=1e-5)
    assert ev["kl"] == pytest.approx(one["kl"], rel=1e-4, abs=1e-7)
    assert ev["loss"] == pytest.approx(res.history[-1]["val_loss"], rel=1e-5)
    assert ev["l1_z0"] == pytest.approx(one["l1_z0"], rel=1e-5)
    # l1_z0 is the policy as it acts: the forward pass without the target chunk, by hand
    b = va.get_batch(np.arange(len(va)))
    # act_apply under one jit (op by op it compiles ~100 small programs: 7.6 vs 3.0 CPU s); the same forward pass
    acting = jax.jit(lambda p, im, pr, cp: A.act_apply(p, CFG, im, pr, camera_pose=cp, train=False).actions)
    out_actions = acting(res.params, jnp.asarray(b["images"]), jnp.asarray(b["proprio"]), b.get("camera_pose"))
    valid = ~np.asarray(b["is_pad"])
    err = np.abs(np.asarray(out_actions) - np.asarray(b["actions"])).sum(-1)
    assert ev["l1_z0"] == pytest.approx(float((err * valid).sum() / (valid.sum() * CFG.action_dim)), rel=1e-4)
    if CFG.use_cvae:  # the posterior sees the targets: another pass (close here, 30 steps in)
        assert ev["l1_z0"] != ev["l1"]


def test_an_interrupted_train_run_resumes_to_the_uninterrupted_result(episodes, tmp_path, interrupted_during_step):
    train_eps, val_eps = D.split_episodes(episodes, 0.25, seed=0)
    tr = D.ChunkDataset(train_eps, CFG.chunk_size)
    va = D.ChunkDataset(val_eps, CFG.chunk_size, stats=tr.stats)
    tcfg = dataclasses.replace(TCFG, num_steps=24, eval_every=8)
    whole = T.train_act(CFG, tcfg, tr, va, out_dir=tmp_path / "whole", progress=False)
    assert not (tmp_path / "whole" / T.RESUME_FILE).exists()  # removed once last.npz is written

    # the same run, killed at step 19 (after the evaluations of steps 8 and 16), then run again
    with interrupted_during_step(19):
        T.train_act(CFG, tcfg, tr, va, out_dir=tmp_path / "cut", progress=False)
    assert (tmp_path / "cut" / T.RESUME_FILE).exists()
    again = T.train_act(CFG, tcfg, tr, va, out_dir=tmp_path / "cut", progress=False)
    assert again.resumed_from == 16 and whole.resumed_from == 0
    assert again.history == whole.history
    assert (again.best_step, again.best_loss) == (whole.best_step, whole.best_loss)
    for a, b in zip(jax.tree_util.tree_leaves(again.params), jax.tree_util.tree_leaves(whole.params)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree_util.tree_leaves(again.best_params), jax.tree_util.tree_leaves(whole.best_params)):
        np.testing.assert_array_equal(a, b)
    assert not (tmp_path / "cut" / T.RESUME_FILE).exists()

    # another train config, or other data, in a folder with an interrupted run: an error, nothing overwritten
    with interrupted_during_step(19):
        T.train_act(CFG, tcfg, tr, va, out_dir=tmp_path / "other", progress=False)
    with pytest.raises(T.ResumeMismatchError, match="interrupted run"):
        T.train_act(CFG, dataclasses.replace(tcfg, lr=2e-3), tr, va, out_dir=tmp_path / "other", progress=False)
    tr_less = D.ChunkDataset(train_eps[1:], CFG.chunk_size)
    with pytest.raises(T.ResumeMismatchError, match="dataset"):
        T.train_act(CFG, tcfg, tr_less, va, out_dir=tmp_path / "other", progress=False)


def test_batches_from_a_start_continue_the_stream():
    ds = D.ChunkDataset(D.moving_square_episodes(3, 12, seed=1), CFG.chunk_size)
    it = ds.batches(5, seed=3)
    stream = [next(it)["actions"] for _ in range(12)]  # several epochs (len(ds) // 5 batches each)
    assert len(ds) // 5 < 12
    for start in (0, 1, len(ds) // 5, 7):
        later = ds.batches(5, seed=3, start=start)
        for i in range(start, 12):
            np.testing.assert_array_equal(next(later)["actions"], stream[i])
    with pytest.raises(ValueError, match="start"):
        next(ds.batches(5, seed=3, start=-1))
