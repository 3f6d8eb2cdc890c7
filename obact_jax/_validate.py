"""Boundary checks shared by public entry points.

Shape and dtype checks run at trace time too (shapes are static); value checks
(finiteness, ranges) only run on concrete arrays, because inside ``jit`` nothing may
raise: jitted code reports degenerate input through ``valid`` flags instead.
"""

from __future__ import annotations

from typing import Sequence

import jax
import numpy as np


def is_concrete(x) -> bool:
    """True when x holds values (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def check_shape(name: str, x, shape: Sequence[int | None]) -> None:
    """Raise ValueError unless x.shape matches shape (None = any size; a leading
    Ellipsis in ``shape`` allows any batch axes)."""
    xs = tuple(np.shape(x))
    shape = tuple(shape)
    if shape and shape[0] is Ellipsis:
        tail = shape[1:]
        ok = len(xs) >= len(tail) and all(s is None or s == d for s, d in zip(tail, xs[len(xs) - len(tail):]))
        want = "(..., " + ", ".join("*" if s is None else str(s) for s in tail) + ")"
    else:
        ok = len(xs) == len(shape) and all(s is None or s == d for s, d in zip(shape, xs))
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    if not ok:
        raise ValueError(f"{name} must have shape {want}, got {xs}")


def check_finite(name: str, x) -> None:
    """Raise ValueError if a concrete x has NaN or inf entries."""
    if is_concrete(x):
        a = np.asarray(x)
        if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
            bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
            raise ValueError(f"{name} has {bad} non-finite value(s)")


def check_unit_quaternion(name: str, q, tol: float = 1e-3) -> None:
    """Raise ValueError if a concrete (..., 4) array is not unit-norm within tol."""
    check_shape(name, q, (..., 4))
    check_finite(name, q)
    if is_concrete(q):
        n = np.linalg.norm(np.asarray(q, np.float64), axis=-1)
        if np.any(np.abs(n - 1.0) > tol):
            raise ValueError(f"{name} must hold unit quaternions (wxyz); norms range {n.min():.4g}..{n.max():.4g}")


def check_min_count(name: str, n: int, minimum: int, what: str = "points") -> None:
    if n < minimum:
        raise ValueError(f"{name} needs at least {minimum} {what}, got {n}")
