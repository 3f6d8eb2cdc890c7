"""The append-only episode store: round trip, torn-line recovery, validation."""

import json
import os

import numpy as np
import pytest

from obact_jax.evaluate.results import EpisodeStore, atomic_write_bytes, record_key


def rec(ep, success=True, **extra):
    return dict(method="tt", camera="av", occlusion=True, task="pick_mug", episode=ep, seed=100 + ep,
                success=success, **extra)


def test_round_trip_converts_numpy_and_nan(tmp_path):
    store = EpisodeStore(tmp_path / "sub" / "e.jsonl")
    assert store.records() == [] and store.completed_keys() == set()
    store.append(rec(0, err=np.float32(0.25), t=np.arange(3), bad=float("nan"), roles=("left", "right")))
    store.extend([rec(1, success=False), rec(2)])
    got = EpisodeStore(store.path).records()
    assert [r["episode"] for r in got] == [0, 1, 2]
    assert got[0]["err"] == 0.25 and got[0]["t"] == [0, 1, 2] and got[0]["bad"] is None
    assert got[0]["roles"] == ["left", "right"] and got[1]["success"] is False
    assert store.completed_keys() == {("tt", "av", True, "pick_mug", e) for e in range(3)}
    # Strict JSON on disk, one record a line.
    lines = open(store.path).read().splitlines()
    assert len(lines) == 3 and all(json.loads(s) for s in lines)
    assert "NaN" not in open(store.path).read()


def test_torn_last_line_is_ignored_then_truncated(tmp_path):
    store = EpisodeStore(tmp_path / "e.jsonl")
    store.extend([rec(0), rec(1)])
    whole = os.path.getsize(store.path)
    line = json.dumps(rec(2)).encode()
    with open(store.path, "ab") as f:   # a crash mid-write: part of a line, no newline
        f.write(line[: len(line) // 2])
    fresh = EpisodeStore(store.path)
    with pytest.warns(RuntimeWarning, match="torn"):
        assert [r["episode"] for r in fresh.records()] == [0, 1]
    with pytest.warns(RuntimeWarning):
        assert fresh.completed_keys() == {record_key(rec(0)), record_key(rec(1))}
    with pytest.warns(RuntimeWarning, match="truncat"):
        fresh.append(rec(2))
    assert os.path.getsize(store.path) > whole
    assert [r["episode"] for r in EpisodeStore(store.path).records()] == [0, 1, 2]  # no warning now


def test_complete_json_without_newline_counts_as_torn(tmp_path):
    store = EpisodeStore(tmp_path / "e.jsonl")
    store.append(rec(0))
    with open(store.path, "ab") as f:
        f.write(json.dumps(rec(1)).encode())  # valid JSON, but its write never finished (no newline)
    with pytest.warns(RuntimeWarning):
        assert len(EpisodeStore(store.path).records()) == 1


def test_corrupt_middle_line_raises(tmp_path):
    p = tmp_path / "e.jsonl"
    p.write_text(json.dumps(rec(0)) + "\n{oops\n" + json.dumps(rec(1)) + "\n")
    with pytest.raises(ValueError, match="line 2"):
        EpisodeStore(p).records()


def test_duplicates_keep_first(tmp_path):
    store = EpisodeStore(tmp_path / "e.jsonl")
    store.extend([rec(0, success=True), rec(0, success=False)])
    assert [r["success"] for r in store.records()] == [True]
    assert len(store.records(unique=False)) == 2


@pytest.mark.parametrize("bad", [
    {k: v for k, v in rec(0).items() if k != "success"},
    {**rec(0), "success": 1},
    {**rec(0), "occlusion": "on"},
    {**rec(0), "episode": -1},
    {**rec(0), "method": ""},
])
def test_invalid_records_rejected_before_writing(tmp_path, bad):
    store = EpisodeStore(tmp_path / "e.jsonl")
    with pytest.raises(ValueError):
        store.extend([rec(1), bad])
    assert not os.path.exists(store.path)  # nothing half-written from a bad batch


def test_unserialisable_value_rejected(tmp_path):
    with pytest.raises(ValueError, match="JSON"):
        EpisodeStore(tmp_path / "e.jsonl").append(rec(0, obj=object()))


def test_atomic_write_replaces_whole_file(tmp_path):
    p = tmp_path / "t.md"
    atomic_write_bytes(p, b"one")
    atomic_write_bytes(p, b"two")
    assert p.read_bytes() == b"two"
    assert os.listdir(tmp_path) == ["t.md"]  # no temp file left
    # the mode a plain open() gives (mkstemp's own is 0600)
    plain = tmp_path / "plain.md"
    plain.write_bytes(b"x")
    assert os.stat(p).st_mode & 0o777 == os.stat(plain).st_mode & 0o777
