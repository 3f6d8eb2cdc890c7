"""``obact train``: the CLI on a synthetic dataset in the BC contract's layout, the robot-frame conversion,
bad inputs, and the data-parallel step on two forced host devices equal to the one-device step."""

import json
import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.imitation import frames as F
from obact_jax.imitation.dataset import Episode, save_episode_npz

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
W, H, HZ = 128, 96, 10.0


def _rotation(w):
    """Rodrigues: axis-angle (..., 3) -> rotation matrices (..., 3, 3), numpy (independent of the library)."""
    th = np.linalg.norm(w, axis=-1, keepdims=True)[..., None]
    k = w / np.maximum(np.linalg.norm(w, axis=-1, keepdims=True), 1e-12)
    K = np.zeros((*w.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def _pose(rot, trans):
    T = np.zeros((*trans.shape[:-1], 4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = rot, trans, 1.0
    return T


def _vector(T, grip):
    """4x4 poses (..., 4, 4), gripper (...,) -> the contract's (..., 10): xyz, rotation columns 1 and 2, gripper."""
    return np.concatenate([T[..., :3, 3], T[..., :3, 0], T[..., :3, 1], grip[..., None]], -1).astype(np.float32)


def _synthetic_episode(rng, length):
    """A camera-frame episode made from a known actor-base trajectory, in numpy 4x4 matrices.

    Returns (Episode, robot-frame proprio (T, 10), robot-frame action (T, 10))."""
    T_A_C = _pose(_rotation(rng.normal(0, 1.0, 3)), rng.normal(0, 0.3, 3))  # the observer holds still
    s = np.linspace(0, 1, length)[:, None]
    T_A_EA = _pose(_rotation(rng.normal(0, 0.5, 3) + s * rng.normal(0, 0.3, 3)),
                   rng.normal(0, 0.2, 3) + s * rng.normal(0, 0.1, 3))
    grip = np.clip(np.linspace(1.0, 0.0, length) + rng.normal(0, 0.01, length), 0, 1)
    T_C_EA = np.linalg.inv(T_A_C) @ T_A_EA  # eq. (6)
    cam_vec, robot_vec = _vector(T_C_EA, grip), _vector(T_A_EA, grip)
    # the action is the next policy step's target (the last one repeats), as obact collect records it
    nxt = lambda v: np.concatenate([v[1:], v[-1:]])
    images = np.zeros((length, 1, H, W, 3), np.uint8)
    for t in range(length):  # a square that moves with the gripper's camera-frame x, y
        u = int(np.clip(W / 2 + 100 * cam_vec[t, 0], 4, W - 12))
        v = int(np.clip(H / 2 + 100 * cam_vec[t, 1], 4, H - 12))
        images[t, 0, v:v + 8, u:u + 8] = 255
    cam_pose = np.repeat(np.concatenate([T_A_C[:3, 3], T_A_C[:3, 0], T_A_C[:3, 1]])[None], length, 0)
    ep = Episode(images, cam_vec, nxt(cam_vec), cam_pose.astype(np.float32), ("observer",))
    return ep, robot_vec, nxt(robot_vec)


def write_dataset(root, n_episodes=3, length=30, seed=0, camera_pose=True):
    """A dataset directory in the contract's layout (dataset.json + episode_XXXX.npz)."""
    os.makedirs(root, exist_ok=True)
    rng = np.random.default_rng(seed)
    info = {"format": "obact-bc-v1", "task": "synthetic", "camera": "av", "width": W, "height": H, "stride": 5,
            "policy_hz": HZ, "seed": seed, "robots": 1, "sensor_noise": "off", "protocol": "fair-v2",
            "code": "test", "demos": n_episodes}
    with open(os.path.join(root, "dataset.json"), "w") as f:
        json.dump(info, f)
    for i in range(n_episodes):
        ep = _synthetic_episode(rng, length + 3 * i)[0]
        if not camera_pose:
            ep = Episode(ep.images, ep.proprio, ep.action, None, ep.camera_names)
        save_episode_npz(os.path.join(root, f"episode_{i:04d}.npz"), ep)
    return info


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("bc_data"))
    write_dataset(root)
    return root


# --------------------------------------------------------------------------- the CLI end to end
def test_cli_trains_small_config_and_writes_a_loadable_checkpoint(dataset_dir, tmp_path, capsys, monkeypatch):
    from obact_jax.cli import main
    from obact_jax.imitation.act import policy_step
    from obact_jax.imitation.bc_train import read_train_record
    from obact_jax.imitation.checkpoint import load_checkpoint
    from obact_jax.imitation.dataset import load_episode_npz

    monkeypatch.setenv("OBACT_JAX_CACHE", os.environ.get("OBACT_TEST_JAX_CACHE", "off"))  # not ~/.cache
    out = tmp_path / "ckpt"
    assert main(["train", "--data", dataset_dir, "--out", str(out), "--config", "small", "--steps", "30",
                 "--batch-size", "4", "--seed", "1", "--no-progress"]) == 0
    assert "trained small (camera frame) for 30 steps" in capsys.readouterr().out
    assert {"best.npz", "best.json", "last.npz", "train.json", "curves.png"} <= set(os.listdir(out))
    assert not [p for p in os.listdir(out) if p.startswith(".tmp_")]
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    rec = read_train_record(out)
    assert rec.config_name == "small" and rec.frame == "camera" and rec.dataset["format"] == "obact-bc-v1"
    assert rec.data == os.path.abspath(dataset_dir) and rec.demos is None  # every episode
    assert len(rec.train_episodes) == 2 and len(rec.val_episodes) == 1  # 3 episodes, val fraction 0.1 -> 1
    assert set(rec.train_episodes) | set(rec.val_episodes) == {f"episode_{i:04d}.npz" for i in range(3)}
    assert [h["step"] for h in rec.history] == [6, 12, 18, 24, 30]
    assert all(np.isfinite(h["val_l1"]) and np.isfinite(h["train_l1"]) for h in rec.history)
    assert rec.best_loss == pytest.approx(min(h["val_l1_z0"] for h in rec.history))
    assert rec.best_step in {h["step"] for h in rec.history}
    assert rec.train_config["num_steps"] == 30 and rec.train_config["batch_size"] == 4
    assert rec.act_config["chunk_size"] == 20 and rec.act_config["backbone"] == "small_cnn"
    assert (rec.act_config["image_height"], rec.act_config["image_width"]) == (H, W)
    assert rec.steps_per_s > 0 and rec.first_step_s > 0 and len(rec.devices) >= 1
    assert rec.history[0]["train_l1"] > rec.history[-1]["train_l1"]  # it learns something in 30 steps

    params, cfg, stats, extra = load_checkpoint(out / "best.npz")
    assert extra["step"] == rec.best_step and extra["preset"] == "small" and extra["frame"] == "camera"
    assert extra["dataset"]["policy_hz"] == HZ
    ep = load_episode_npz(os.path.join(dataset_dir, rec.val_episodes[0]))
    chunk = np.asarray(policy_step(params, cfg, stats, ep.images[:2], ep.proprio[:2]))
    assert chunk.shape == (2, 20, 10) and np.all(np.isfinite(chunk))


def test_cli_continues_an_interrupted_run_and_refuses_other_settings(dataset_dir, tmp_path, capsys, monkeypatch,
                                                                    interrupted_during_step):
    from obact_jax.cli import main
    from obact_jax.imitation.bc_train import read_train_record

    monkeypatch.setenv("OBACT_JAX_CACHE", os.environ.get("OBACT_TEST_JAX_CACHE", "off"))
    out = tmp_path / "ckpt"
    args = ["train", "--data", dataset_dir, "--out", str(out), "--steps", "30", "--batch-size", "4", "--no-progress"]
    with interrupted_during_step(14):  # after the validations of steps 6 and 12
        main(args)
    assert "resume.npz" in os.listdir(out)
    with pytest.raises(SystemExit) as e:
        main(args[:-5] + ["--steps", "40", "--batch-size", "4", "--no-progress"])
    assert e.value.code == 2 and "error: --out: " in capsys.readouterr().err
    assert main(args) == 0
    assert "continued from step 12" in capsys.readouterr().out
    rec = read_train_record(out)
    assert rec.resumed_from == 12 and [h["step"] for h in rec.history] == [6, 12, 18, 24, 30]
    assert "resume.npz" not in os.listdir(out)


def test_cli_choices_are_the_library_names():
    from obact_jax.cli import build_parser
    from obact_jax.imitation.presets import PRESETS

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["train"]
    choices = {a.dest: a.choices for a in sub._actions if a.choices}
    assert tuple(choices["config"]) == PRESETS and tuple(choices["frame"]) == F.FRAMES


# --------------------------------------------------------------------------- robot frame
def test_episode_in_frame_robot_gives_actor_base_vectors_and_round_trips():
    rng = np.random.default_rng(3)
    ep, robot_proprio, robot_action = _synthetic_episode(rng, 25)
    assert F.episode_in_frame(ep, "camera") is ep
    rob = F.episode_in_frame(ep, "robot")
    # T_A_EA = T_A_C T_C_EA equals the trajectory the episode was made from (numpy 4x4 matrices)
    np.testing.assert_allclose(rob.proprio, robot_proprio, atol=2e-6)
    np.testing.assert_allclose(rob.action, robot_action, atol=2e-6)
    np.testing.assert_array_equal(rob.camera_pose, ep.camera_pose)
    np.testing.assert_array_equal(rob.images, ep.images)
    # and back through the library's eq. (6): T_C_EA = (T_A_C)^-1 T_A_EA
    T_A_C = F.vector_to_pose(jnp.asarray(ep.camera_pose))
    for got, want in ((rob.proprio, ep.proprio), (rob.action, ep.action)):
        T, grip = F.split_pose_action(jnp.asarray(got))
        back, _ = F.encode_poses("camera", T, grip, T_A_C)
        np.testing.assert_allclose(np.asarray(back), want, atol=2e-6)
    # the conversion really moves the numbers (the camera is not at the actor base)
    assert np.abs(rob.proprio[:, :3] - ep.proprio[:, :3]).max() > 0.05
    # another episode length reuses the padded program and is converted as exactly
    ep2, robot2, _ = _synthetic_episode(rng, 40)
    np.testing.assert_allclose(F.episode_in_frame(ep2, "robot").proprio, robot2, atol=2e-6)


def test_episode_in_frame_refuses_what_it_cannot_convert():
    ep = _synthetic_episode(np.random.default_rng(4), 5)[0]
    with pytest.raises(ValueError, match="camera_pose"):
        F.episode_in_frame(Episode(ep.images, ep.proprio, ep.action), "robot")
    with pytest.raises(ValueError, match="episode.proprio has 3"):
        F.episode_in_frame(Episode(ep.images, ep.proprio[:, :3], ep.action, ep.camera_pose), "robot")
    with pytest.raises(ValueError, match="frame must be one of"):
        F.episode_in_frame(ep, "world")


def test_robot_frame_training_feeds_the_camera_pose(dataset_dir, tmp_path):
    """The robot-frame dataset and config as train_bc builds them: camera_pose enters the batch and the
    model has its input projection; one loss evaluation on them runs (no training: that is the CLI test)."""
    from obact_jax.imitation import presets
    from obact_jax.imitation.bc_train import load_dataset_dir
    from obact_jax.imitation.dataset import ChunkDataset

    ds = load_dataset_dir(dataset_dir)
    cfg = presets.act_preset("small", ds.image_hw, ds.policy_hz, "robot")
    assert cfg.camera_pose_input and cfg.chunk_size == 20
    cd = ChunkDataset([F.episode_in_frame(e, "robot") for e in ds.episodes], cfg.chunk_size)
    b = cd.get_batch(np.arange(3))
    assert b["camera_pose"].shape == (3, 9)
    np.testing.assert_allclose(b["camera_pose"][0], ds.episodes[0].camera_pose[0])


# --------------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize("case, flag, text", [
    ("missing", "--data", "does not exist"),
    ("no_json", "--data", "has no dataset.json"),
    ("empty", "--data", "has no episode_*.npz files"),
    ("wrong_format", "--data", "expected 'obact-bc-v1'"),
    ("wrong_size", "--data", "dataset.json says"),
    ("no_pose_robot", "--frame", "needs camera_pose"),
    ("batch_too_big", "--batch-size", "exceeds the"),
    ("steps_zero", "--steps", "steps must be >= 1"),
    ("val_one", "--val-fraction", "in [0, 1)"),
    ("weights_small", "--backbone-weights", "need config 'default'"),
    ("demos_zero", "--demos", "demos must be an int >= 1"),
    ("demos_too_many", "--demos", "exceeds the 2 episodes"),
])
def test_bad_inputs_name_the_argument(tmp_path, capsys, case, flag, text):
    from obact_jax.cli import main

    data = tmp_path / "data"
    extra = []
    if case == "no_json":
        data.mkdir()
    elif case != "missing":
        info = write_dataset(str(data), n_episodes=0 if case == "empty" else 2, length=6,
                             camera_pose=case != "no_pose_robot")
        if case == "wrong_format":
            (data / "dataset.json").write_text(json.dumps({**info, "format": "act-hdf5"}))
        if case == "wrong_size":
            (data / "dataset.json").write_text(json.dumps({**info, "width": 64}))
    extra = {"no_pose_robot": ["--frame", "robot"], "batch_too_big": ["--batch-size", "64"],
             "steps_zero": ["--steps", "0"], "val_one": ["--val-fraction", "1.0"],
             "weights_small": ["--backbone-weights", str(tmp_path / "r18.npz")], "demos_zero": ["--demos", "0"],
             "demos_too_many": ["--demos", "3"]}.get(case, [])
    with pytest.raises(SystemExit) as e:
        main(["train", "--data", str(data), "--out", str(tmp_path / "ckpt"), "--no-progress", *extra])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"error: {flag}: " in err and text in err, err
    assert not (tmp_path / "ckpt").exists()


def test_demos_trains_on_the_first_n_episodes_and_records_it(dataset_dir, tmp_path, monkeypatch):
    """``obact train --demos N`` (the data-efficiency ablation): the first N episodes in recording order, split
    into train and validation as N episodes would be, and N in train.json (None without it: every episode,
    test_cli_trains_small_config_and_writes_a_loadable_checkpoint)."""
    from obact_jax.cli import main
    from obact_jax.imitation.bc_train import read_train_record

    monkeypatch.setenv("OBACT_JAX_CACHE", os.environ.get("OBACT_TEST_JAX_CACHE", "off"))  # not ~/.cache
    out = tmp_path / "ckpt"
    # the first test's shapes and batch: its compiled programs are in the run's cache
    assert main(["train", "--data", dataset_dir, "--out", str(out), "--steps", "6", "--batch-size", "4", "--seed", "1",
                 "--demos", "2", "--no-progress"]) == 0
    rec = read_train_record(out)
    assert rec.demos == 2
    assert sorted(rec.train_episodes + rec.val_episodes) == ["episode_0000.npz", "episode_0001.npz"]
    assert len(rec.train_episodes) == 1 and len(rec.val_episodes) == 1


# --------------------------------------------------------------------------- data parallel
_TWO_DEVICE_SCRIPT = textwrap.dedent("""
    import concurrent.futures, dataclasses, json
    import jax, numpy as np
    from obact_jax.imitation import act as A, dataset as D, train as T
    assert len(jax.devices()) == 2, jax.devices()
    # The CVAE's reparameterisation noise (B, latent) is drawn over the split batch axis: its random bits must
    # not depend on the split.  (Dropout is off: its random bits double the step's compile time here.)
    cfg = A.tiny_config(dec_layers=1, dropout=0.0)
    tcfg = T.TrainConfig(lr=1e-3, lr_backbone=1e-3, batch_size=8, num_steps=3, eval_every=3, seed=0)
    ds = D.ChunkDataset(D.moving_square_episodes(4, 12, seed=0), cfg.chunk_size)
    init = jax.device_get(T.init_train_state(jax.random.PRNGKey(0), cfg, tcfg).params)
    runs = {}
    for name, devs in (("one", jax.devices()[:1]), ("two", jax.devices())):
        mesh = T.data_mesh(devs)
        state = jax.device_put(T.init_train_state(jax.random.PRNGKey(0), cfg, tcfg), T.replicated(mesh))
        batch = T.shard_batch(next(ds.batches(tcfg.batch_size, seed=0)), mesh)
        runs[name] = (mesh, state, T.make_train_step(cfg, tcfg, mesh).lower(state, batch))
    with concurrent.futures.ThreadPoolExecutor(2) as pool:  # XLA compiles the two programs side by side
        compiled = dict(zip(runs, pool.map(lambda r: r[2].compile(), runs.values())))
    out = {}
    for name, (mesh, state, _) in runs.items():
        devs, step = list(mesh.devices.flat), compiled[name]
        it, metrics = ds.batches(tcfg.batch_size, seed=0), []
        for _ in range(3):
            batch = T.shard_batch(next(it), mesh)
            state, m = step(state, batch)
            metrics.append(m)
        assert len(batch["images"].sharding.device_set) == len(devs)
        assert batch["images"].addressable_shards[0].data.shape[0] == 8 // len(devs)
        assert len(state.params["action_head"]["w"].sharding.device_set) == len(devs)
        flat = jax.tree_util.tree_flatten_with_path(jax.device_get(state.params))[0]
        out[name] = (jax.device_get(metrics), {jax.tree_util.keystr(k): v for k, v in flat})
    (m1, p1), (m2, p2) = out["one"], out["two"]
    for a, b in zip(m1, m2):
        for k in ("loss", "l1", "kl", "grad_norm"):
            np.testing.assert_allclose(b[k], a[k], rtol=2e-5, err_msg=k)
    # Some leaves have a zero gradient in exact arithmetic, so theirs is rounding noise that Adam's
    # normalisation blows up to lr-sized steps; they are compared through the losses above, not leaf by leaf:
    # every attention key bias (softmax ignores a constant added to a row's logits), and the first decoder
    # layer's self-attention queries and keys (its target is zero, so its values and output ignore them).
    noise = {k for k in p1 if "['k']['b']" in k or k.startswith("['decoder']['0']['self_attn']['q']")
             or k.startswith("['decoder']['0']['self_attn']['k']")}
    assert len(noise) == 4 + 3, sorted(noise)  # key biases: encoder, CVAE, decoder self + cross; decoder 0 q w, b, k w
    diff = max(float(np.abs(p2[k] - p1[k]).max()) for k in p1 if k not in noise)
    flat0 = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(init)[0]}
    moved = min(float(np.abs(p1[k] - flat0[k]).max()) for k in ("['action_head']['w']", "['input_proj']['w']"))
    for k in p1:
        if k not in noise:
            np.testing.assert_allclose(p2[k], p1[k], rtol=1e-4, atol=2e-6, err_msg=k)
    # train_act on two devices refuses a batch that does not split
    try:
        T.train_act(cfg, dataclasses.replace(tcfg, batch_size=5), ds, progress=False)
        raise SystemExit("batch 5 on 2 devices was accepted")
    except ValueError as e:
        assert "divisible by the number of devices (2" in str(e), e
    print(json.dumps({"losses": [float(m["loss"]) for m in m1], "max_param_diff": diff, "min_moved": moved}))
""")


def test_sharded_step_equals_single_device_step_on_two_host_devices(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", _TWO_DEVICE_SCRIPT], env=env, capture_output=True, text=True,
                       timeout=300, cwd=str(tmp_path))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert all(np.isfinite(res["losses"])) and res["losses"][0] > res["losses"][-1]
    assert res["min_moved"] > 100 * max(res["max_param_diff"], 1e-8)  # the steps did change the params


def test_cli_batch_not_divisible_by_two_devices(dataset_dir, tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "obact_jax.cli", "train", "--data", dataset_dir, "--out",
                        str(tmp_path / "ckpt"), "--batch-size", "3", "--no-progress"], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "error: --batch-size: batch size 3 must be divisible by the number of local devices (2" in r.stderr
