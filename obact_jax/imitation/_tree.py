"""Nested parameter dicts <-> flat {'a/b/c': array} maps (checkpoints, torchvision state dicts)."""

from __future__ import annotations


def unflatten_params(flat: dict, sep: str = "/") -> dict:
    """{'a<sep>b': x} -> {'a': {'b': x}}."""
    out: dict = {}
    for name, arr in flat.items():
        node = out
        *parents, leaf = name.split(sep)
        for k in parents:
            node = node.setdefault(k, {})
        node[leaf] = arr
    return out
