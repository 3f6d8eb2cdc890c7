"""Read and write Gaussian scenes as .ply in the Inria 3DGS layout.

One ``vertex`` element, binary little-endian, float32 properties in this order::

    x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_0 .. f_rest_{3(K-1)-1} opacity scale_0..2 rot_0..3

``f_dc`` is the degree-0 SH coefficient per channel; ``f_rest`` is channel-major (Inria's
``features_rest.transpose(1, 2).flatten()``): ``f_rest_{c (K-1) + j} = sh[:, 1 + j, c]``;
``opacity`` is the logit, ``scale_*`` the log standard deviations, ``rot_*`` the wxyz quaternion
(unnormalised, as stored by 3DGS); normals are written as zeros.  Extra feature channels, if any,
follow as ``feat_0 ..`` (viewers that read properties by name ignore them).

The reader parses the header itself (no plyfile): any property order and the usual scalar types are
accepted, properties are looked up by name, and a wrong header, missing property or a file whose
size does not match the header raises ``ValueError``.
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from obact_jax._io import atomic_write_bytes
from obact_jax.splat.gaussians import Gaussians, validate_gaussians

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}

_MAX_HEADER = 1 << 20


def inria_property_names(sh_degree: int, num_features: int = 0) -> list[str]:
    """Property names of the Inria layout for this SH degree (plus feat_* extras)."""
    k = (sh_degree + 1) ** 2
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * (k - 1))]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    names += [f"feat_{i}" for i in range(num_features)]
    return names


def save_ply(path: str | os.PathLike, gaussians: Gaussians) -> None:
    """Write ``gaussians`` (float32 on disk) to ``path`` atomically (temp file + rename)."""
    validate_gaussians(gaussians)
    g = gaussians
    n, k = g.means.shape[0], g.sh.shape[1]
    sh = np.asarray(g.sh, np.float32)
    cols = [
        np.asarray(g.means, np.float32),
        np.zeros((n, 3), np.float32),
        sh[:, 0, :],
        sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1)),
        np.asarray(g.opacity_logits, np.float32)[:, None],
        np.asarray(g.log_scales, np.float32),
        np.asarray(g.quats, np.float32),
        np.asarray(g.features, np.float32).reshape(n, -1),
    ]
    data = np.ascontiguousarray(np.concatenate(cols, axis=1), dtype="<f4")
    names = inria_property_names(g.sh_degree, g.features.shape[1])
    assert data.shape[1] == len(names)
    header = "ply\nformat binary_little_endian 1.0\n"
    header += f"element vertex {n}\n"
    header += "".join(f"property float {name}\n" for name in names)
    header += "end_header\n"
    atomic_write_bytes(path, header.encode("ascii") + data.tobytes())


def _parse_header(raw: bytes, path: str):
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    nl = raw.find(b"\n", end)
    if nl < 0:
        raise ValueError(f"{path}: truncated PLY header")
    body_offset = nl + 1
    try:
        lines = raw[:end].decode("ascii").replace("\r", "").split("\n")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: PLY header is not ASCII") from e
    fmt = None
    elements: list[list] = []  # [name, count, [(prop, dtype)]]
    for line in lines[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            if len(parts) != 3:
                raise ValueError(f"{path}: bad format line {line!r}")
            fmt = parts[1]
        elif parts[0] == "element":
            if len(parts) != 3 or not parts[2].isdigit():
                raise ValueError(f"{path}: bad element line {line!r}")
            elements.append([parts[1], int(parts[2]), []])
        elif parts[0] == "property":
            if not elements:
                raise ValueError(f"{path}: property before any element: {line!r}")
            if len(parts) != 3 or parts[1] == "list":
                raise ValueError(f"{path}: unsupported property {line!r} (only scalar properties)")
            if parts[1] not in _PLY_TYPES:
                raise ValueError(f"{path}: unknown property type {parts[1]!r}")
            elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
        else:
            raise ValueError(f"{path}: unexpected header line {line!r}")
    if fmt != "binary_little_endian":
        raise ValueError(f"{path}: only binary_little_endian PLY is supported, got format {fmt!r}")
    return elements, body_offset


def load_ply(path: str | os.PathLike) -> Gaussians:
    """Read an Inria-layout .ply into float32 ``Gaussians`` (SH degree from the f_rest count)."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        raw = f.read()
    elements, offset = _parse_header(raw[:_MAX_HEADER], path)
    # Elements are stored one after another; find the vertex block.
    start = offset
    vertex = None
    for name, count, props in elements:
        dt = np.dtype([(p, "<" + t) for p, t in props])
        if name == "vertex":
            vertex = (count, dt, start)
        start += count * dt.itemsize
    if vertex is None:
        raise ValueError(f"{path}: no 'vertex' element")
    if start != len(raw):
        kind = "truncated" if len(raw) < start else "has trailing bytes"
        raise ValueError(f"{path}: file {kind}: header implies {start} bytes, file has {len(raw)}")
    count, dt, vstart = vertex
    arr = np.frombuffer(raw, dtype=dt, count=count, offset=vstart)
    names = set(dt.names or ())
    required = inria_property_names(0)
    required.remove("nx"), required.remove("ny"), required.remove("nz")
    missing = [p for p in required if p not in names]
    if missing:
        raise ValueError(f"{path}: missing Inria properties {missing}")
    n_rest = 0
    while f"f_rest_{n_rest}" in names:
        n_rest += 1
    if n_rest % 3 or (n_rest // 3 + 1) not in (1, 4, 9, 16):
        raise ValueError(f"{path}: {n_rest} f_rest properties is not 3 * ((degree + 1)^2 - 1) for degree 0..3")
    k = n_rest // 3 + 1
    n_feat = 0
    while f"feat_{n_feat}" in names:
        n_feat += 1

    def col(*ps):
        return np.stack([np.asarray(arr[p], np.float32) for p in ps], axis=-1).reshape(count, len(ps))

    sh = np.empty((count, k, 3), np.float32)
    sh[:, 0, :] = col("f_dc_0", "f_dc_1", "f_dc_2")
    if k > 1:
        rest = col(*[f"f_rest_{i}" for i in range(n_rest)]).reshape(count, 3, k - 1)
        sh[:, 1:, :] = rest.transpose(0, 2, 1)
    feats = col(*[f"feat_{i}" for i in range(n_feat)]) if n_feat else np.zeros((count, 0), np.float32)
    try:
        return Gaussians.create(
            jnp.asarray(col("x", "y", "z")),
            jnp.asarray(col("scale_0", "scale_1", "scale_2")),
            jnp.asarray(col("rot_0", "rot_1", "rot_2", "rot_3")),
            jnp.asarray(col("opacity")[:, 0]),
            jnp.asarray(sh),
            jnp.asarray(feats),
        )
    except ValueError as e:
        raise ValueError(f"{path}: invalid Gaussian data: {e}") from e
