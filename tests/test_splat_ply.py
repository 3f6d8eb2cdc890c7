"""Inria-layout .ply: exact round trip, a hand-built spec file, corrupt files."""

import os

import jax.numpy as jnp
import numpy as np
import pytest

from obact_jax.splat import Gaussians, load_ply, save_ply


def _scene(n=37, degree=3, n_feat=0, seed=0):
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)  # noqa: E731
    return Gaussians.create(f(n, 3), f(n, 3), f(n, 4), f(n), f(n, k, 3), f(n, n_feat) if n_feat else None)


@pytest.mark.parametrize("degree,n_feat", [(0, 0), (3, 0), (1, 4)])
def test_round_trip_is_exact(tmp_path, degree, n_feat):
    g = _scene(degree=degree, n_feat=n_feat)
    path = tmp_path / "scene.ply"
    save_ply(path, g)
    h = load_ply(path)
    for field in ("means", "log_scales", "quats", "opacity_logits", "sh", "features"):
        a, b = np.asarray(getattr(g, field)), np.asarray(getattr(h, field))
        assert a.shape == b.shape, field
        np.testing.assert_array_equal(a, b, err_msg=field)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]  # temp file renamed away


def test_header_is_inria_layout(tmp_path):
    save_ply(tmp_path / "s.ply", _scene(n=3, degree=1))
    raw = (tmp_path / "s.ply").read_bytes()
    header = raw[: raw.index(b"end_header\n") + len(b"end_header\n")].decode()
    props = [ln.split()[2] for ln in header.splitlines() if ln.startswith("property")]
    assert all(ln.split()[1] == "float" for ln in header.splitlines() if ln.startswith("property"))
    expected = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(9)]
                + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    assert props == expected
    assert "format binary_little_endian 1.0" in header and "element vertex 3" in header
    assert len(raw) == len(header) + 3 * len(expected) * 4


def _inria_file(path, n, rng):
    """A file written the way the Inria 3DGS code does (PlyData of a structured array, degree 3)."""
    names = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)]
             + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    f_dc = rng.normal(size=(n, 1, 3)).astype(np.float32)  # Inria: features_dc (N, 1, 3)
    f_rest = rng.normal(size=(n, 15, 3)).astype(np.float32)  # features_rest (N, 15, 3)
    opac = rng.normal(size=(n, 1)).astype(np.float32)
    scale = rng.normal(size=(n, 3)).astype(np.float32)
    rot = rng.normal(size=(n, 4)).astype(np.float32)
    # Inria's save_ply: f_dc.transpose(1, 2).flatten(1), f_rest.transpose(1, 2).flatten(1).
    cols = [xyz, np.zeros_like(xyz), f_dc.transpose(0, 2, 1).reshape(n, -1), f_rest.transpose(0, 2, 1).reshape(n, -1),
            opac, scale, rot]
    data = np.concatenate(cols, axis=1)
    rec = np.empty(n, dtype=[(nm, "<f4") for nm in names])
    for i, nm in enumerate(names):
        rec[nm] = data[:, i]
    header = "ply\nformat binary_little_endian 1.0\ncomment written like plyfile does\nelement vertex %d\n" % n
    header += "".join(f"property float {nm}\n" for nm in names) + "end_header\n"
    path.write_bytes(header.encode() + rec.tobytes())
    return xyz, f_dc, f_rest, opac, scale, rot


def test_loads_a_file_written_to_the_inria_spec(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "inria.ply"
    xyz, f_dc, f_rest, opac, scale, rot = _inria_file(path, 11, rng)
    g = load_ply(path)
    assert g.sh_degree == 3 and g.num_gaussians == 11 and g.num_features == 0
    np.testing.assert_array_equal(np.asarray(g.means), xyz)
    np.testing.assert_array_equal(np.asarray(g.sh[:, :1]), f_dc)
    np.testing.assert_array_equal(np.asarray(g.sh[:, 1:]), f_rest)
    np.testing.assert_array_equal(np.asarray(g.opacity_logits), opac[:, 0])
    np.testing.assert_array_equal(np.asarray(g.log_scales), scale)
    np.testing.assert_array_equal(np.asarray(g.quats), rot)


def test_corrupt_files_raise_value_error(tmp_path):
    good = tmp_path / "good.ply"
    save_ply(good, _scene(n=5, degree=1))
    raw = good.read_bytes()
    cases = {
        "truncated": raw[:-7],
        "trailing": raw + b"\0\0\0\0",
        "no_magic": b"plx" + raw[3:],
        "no_end_header": raw.replace(b"end_header", b"end_headex"),
        "ascii": raw.replace(b"binary_little_endian", b"ascii"),
        "missing_prop": raw.replace(b"property float opacity\n", b"property float opacitx\n"),
        "bad_rest_count": raw.replace(b"property float f_rest_8\n", b"property float f_rest_x\n"),
        "list_prop": raw.replace(b"property float nx\n", b"property list uchar int nx\n"),
        "bad_count": raw.replace(b"element vertex 5", b"element vertex five"),
        "empty": b"",
    }
    for name, data in cases.items():
        p = tmp_path / f"{name}.ply"
        p.write_bytes(data)
        with pytest.raises(ValueError):
            load_ply(p)
    # NaN values in the body are caught by the Gaussians validation.
    arr = bytearray(raw)
    body = raw.index(b"end_header\n") + len(b"end_header\n")
    arr[body:body + 4] = np.float32(np.nan).tobytes()
    (tmp_path / "nan.ply").write_bytes(bytes(arr))
    with pytest.raises(ValueError, match="means"):
        load_ply(tmp_path / "nan.ply")
