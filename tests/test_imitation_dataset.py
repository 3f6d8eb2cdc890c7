"""Episodes, normalisation statistics, chunk sampling, frame filtering and file formats."""

import numpy as np
import pytest

from obact_jax.imitation import dataset as D


def _episode(t, seed, n_cam=1, camera_pose=False, hw=(6, 8)):
    rng = np.random.default_rng(seed)
    return D.Episode(
        images=rng.integers(0, 256, (t, n_cam, *hw, 3), dtype=np.uint8),
        proprio=rng.normal(size=(t, 3)).astype(np.float32),
        action=(100.0 * seed + np.arange(t)[:, None] + np.array([0.0, 0.5])).astype(np.float32),
        camera_pose=rng.normal(size=(t, 9)).astype(np.float32) if camera_pose else None,
        camera_names=tuple(f"cam{i}" for i in range(n_cam)),
    )


def test_norm_stats_match_numpy_and_clip_std():
    eps = [_episode(5, 1), _episode(7, 2)]
    eps.append(D.Episode(eps[0].images, eps[0].proprio, eps[0].action))
    st = D.compute_norm_stats(eps)
    prop = np.concatenate([e.proprio for e in eps])
    np.testing.assert_allclose(st.proprio_mean, prop.mean(0), rtol=1e-5)
    np.testing.assert_allclose(st.proprio_std, prop.std(0), rtol=1e-5)
    const = D.Episode(eps[0].images, np.ones((5, 3), np.float32), np.ones((5, 2), np.float32))
    st_c = D.compute_norm_stats([const])
    np.testing.assert_allclose(st_c.proprio_std, 1e-2)
    np.testing.assert_allclose(st_c.action_std, 1e-2)
    assert D.NormStats.from_dict(st.to_dict()).to_dict().keys() == st.to_dict().keys()


def test_chunks_are_padded_past_the_episode_end():
    eps = [_episode(5, 1), _episode(3, 2)]
    ds = D.ChunkDataset(eps, chunk_size=4)
    assert len(ds) == 8
    b = ds.get_batch(np.array([0, 3, 5, 7]))  # ep0 t0, ep0 t3, ep1 t0, ep1 t2
    np.testing.assert_array_equal(b["is_pad"], [[0, 0, 0, 0], [0, 0, 1, 1], [0, 0, 0, 1], [0, 1, 1, 1]])
    raw = b["actions"] * np.asarray(ds.stats.action_std) + np.asarray(ds.stats.action_mean)
    np.testing.assert_allclose(raw[1, :2, 0], [103.0, 104.0], rtol=1e-5)
    np.testing.assert_allclose(raw[3, 0, 0], 202.0, rtol=1e-5)
    assert np.all(b["actions"][b["is_pad"]] == 0.0)
    np.testing.assert_array_equal(b["images"][2], eps[1].images[0])
    np.testing.assert_allclose(b["proprio"][1], (eps[0].proprio[3] - ds.stats.proprio_mean) / ds.stats.proprio_std,
                               rtol=1e-5)
    assert b["images"].dtype == np.uint8 and b["actions"].shape == (4, 4, 2)


def test_frame_filter_drops_sample_starts_but_keeps_chunks_contiguous():
    eps = [_episode(6, 1)]
    ds = D.ChunkDataset(eps, chunk_size=3, frame_filter=lambda e: np.arange(len(e)) % 2 == 1)
    assert len(ds) == 3
    b = ds.get_batch(np.arange(3))
    raw = b["actions"][..., 0] * float(ds.stats.action_std[0]) + float(ds.stats.action_mean[0])
    np.testing.assert_allclose(raw[0], [101.0, 102.0, 103.0], rtol=1e-5)  # frame 1 then 2, 3 (2 was filtered)
    with pytest.raises(ValueError, match="every frame"):
        D.ChunkDataset(eps, 3, frame_filter=lambda e: np.zeros(len(e), bool))
    with pytest.raises(ValueError, match="frame_filter"):
        D.ChunkDataset(eps, 3, frame_filter=lambda e: np.ones(2, bool))


def test_seeded_order_and_batches():
    ds = D.ChunkDataset([_episode(9, 1), _episode(8, 2)], chunk_size=2)
    o1, o2 = ds.epoch_order(0, 0), ds.epoch_order(0, 0)
    np.testing.assert_array_equal(o1, o2)
    assert sorted(o1.tolist()) == list(range(len(ds)))
    assert not np.array_equal(o1, ds.epoch_order(0, 1)) and not np.array_equal(o1, ds.epoch_order(1, 0))
    it1, it2 = ds.batches(4, seed=3), ds.batches(4, seed=3)
    for _ in range(6):  # crosses an epoch boundary (17 samples -> 4 batches an epoch)
        b1, b2 = next(it1), next(it2)
        np.testing.assert_array_equal(b1["actions"], b2["actions"])
        assert b1["actions"].shape == (4, 2, 2)


def test_episode_validation():
    e = _episode(4, 1)
    with pytest.raises(ValueError, match="uint8"):
        D.Episode(e.images.astype(np.float32), e.proprio, e.action)
    with pytest.raises(ValueError, match="proprio"):
        D.Episode(e.images, e.proprio[:3], e.action)
    with pytest.raises(ValueError, match="action"):
        D.Episode(e.images, e.proprio, np.full((4, 2), np.nan))
    with pytest.raises(ValueError, match="differs"):
        D.ChunkDataset([e, _episode(4, 2, hw=(4, 4))], 2)


def test_split_is_seeded_and_disjoint():
    eps = [_episode(2, i) for i in range(10)]
    tr, va = D.split_episodes(eps, 0.2, seed=0)
    assert len(tr) == 8 and len(va) == 2
    ids = {id(e) for e in tr} | {id(e) for e in va}
    assert len(ids) == 10
    tr2, va2 = D.split_episodes(eps, 0.2, seed=0)
    assert [id(e) for e in va2] == [id(e) for e in va]


def test_npz_round_trip_and_truncation(tmp_path):
    e = _episode(5, 1, n_cam=2, camera_pose=True)
    p = tmp_path / "ep.npz"
    D.save_episode_npz(p, e)
    e2 = D.load_episode_npz(p)
    for k in ("images", "proprio", "action", "camera_pose"):
        np.testing.assert_array_equal(getattr(e2, k), getattr(e, k))
    assert e2.camera_names == ("cam0", "cam1")
    raw = p.read_bytes()
    (tmp_path / "bad.npz").write_bytes(raw[:100])
    with pytest.raises(ValueError, match="truncated"):
        D.load_episode_npz(tmp_path / "bad.npz")


def test_act_hdf5_layout_round_trip(tmp_path):
    import h5py  # in the test extra

    e = _episode(5, 1, n_cam=2)
    p = tmp_path / "episode_0.hdf5"
    D.save_episode_hdf5(p, e)
    with h5py.File(p, "r") as f:  # ACT's layout
        assert f["observations/images/cam0"].shape == (5, 6, 8, 3)
        assert f["observations/qpos"].shape == (5, 3)
        assert f["action"].shape == (5, 2)
        assert bool(f.attrs["sim"])
    e2 = D.load_episode_hdf5(p)
    np.testing.assert_array_equal(e2.images, e.images)
    np.testing.assert_array_equal(e2.action, e.action)
    one = D.load_episode_hdf5(p, camera_names=["cam1"])
    np.testing.assert_array_equal(one.images[:, 0], e.images[:, 1])
    with pytest.raises(ValueError, match="camera"):
        D.load_episode_hdf5(p, camera_names=["top"])
