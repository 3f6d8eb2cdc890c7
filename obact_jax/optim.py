"""Pure-JAX optimisers shaped like optax: a ``GradientTransformation(init, update)``.

    opt = chain(clip_by_global_norm(1.0), adamw(1e-4, weight_decay=1e-4, mask=decay_mask))
    state = opt.init(params)
    updates, state = opt.update(grads, state, params)
    params = apply_updates(params, updates)

``update`` returns the *step to add* (already negated and scaled by the learning rate).
Learning rates may be floats or schedules ``step -> lr``.  State records are NamedTuples
with named fields, so nothing depends on the position of a transform in a chain except
``chain``'s own tuple.

SE(3) parameters (e.g. camera pose corrections) are stored as their tangent *deltas*
from a base pose, or stepped with :func:`se3_retract`, which right-multiplies
``exp(step)`` so the pose never leaves the group.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Union

import jax
import jax.numpy as jnp

from obact_jax.geometry.se3 import SE3

PyTree = Any
Schedule = Callable[[jax.Array], jax.Array]
ScalarOrSchedule = Union[float, Schedule]


class GradientTransformation(NamedTuple):
    init: Callable[[PyTree], Any]
    update: Callable[..., tuple[PyTree, Any]]


# --------------------------------------------------------------------------- schedules
def _float(x):
    # the default float dtype (float64 under x64), so schedules do not round learning rates
    return jnp.asarray(x, dtype=jnp.result_type(float))


def constant_schedule(value: float) -> Schedule:
    return lambda step: _float(value)


def linear_warmup(peak: float, warmup_steps: int, init: float = 0.0) -> Schedule:
    """Linear from ``init`` to ``peak`` over ``warmup_steps``, then constant."""

    def sched(step):
        frac = jnp.clip(_float(step) / max(warmup_steps, 1), 0.0, 1.0)
        return init + (peak - init) * frac

    return sched


def cosine_decay(peak: float, decay_steps: int, final: float = 0.0, warmup_steps: int = 0) -> Schedule:
    """Optional linear warm-up to ``peak``, then half-cosine to ``final`` at ``decay_steps``."""

    def sched(step):
        step = _float(step)
        warm = peak * jnp.clip(step / max(warmup_steps, 1), 0.0, 1.0)
        t = jnp.clip((step - warmup_steps) / max(decay_steps - warmup_steps, 1), 0.0, 1.0)
        cos = final + 0.5 * (peak - final) * (1.0 + jnp.cos(jnp.pi * t))
        return jnp.where(step < warmup_steps, warm, cos)

    return sched


def _as_schedule(lr: ScalarOrSchedule) -> Schedule:
    return lr if callable(lr) else constant_schedule(lr)


# --------------------------------------------------------------------------- helpers
def apply_updates(params: PyTree, updates: PyTree) -> PyTree:
    """params + updates, leaf by leaf, keeping each param's dtype."""
    return jax.tree_util.tree_map(lambda p, u: (p + u).astype(p.dtype), params, updates)


def global_norm(tree: PyTree) -> jax.Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in leaves))


class EmptyState(NamedTuple):
    pass


class ScaleByScheduleState(NamedTuple):
    count: jax.Array  # () int32


# --------------------------------------------------------------------------- building blocks
def clip_by_global_norm(max_norm: float) -> GradientTransformation:
    """Scale the whole update so its global L2 norm is at most ``max_norm``."""

    def init(params):
        return EmptyState()

    def update(updates, state, params=None):
        norm = global_norm(updates)
        factor = jnp.where(norm > max_norm, max_norm / jnp.where(norm > 0, norm, 1.0), 1.0)
        return jax.tree_util.tree_map(lambda u: u * factor.astype(u.dtype), updates), state

    return GradientTransformation(init, update)


def scale_by_learning_rate(lr: ScalarOrSchedule) -> GradientTransformation:
    """Multiply by ``-lr(step)`` (descent)."""
    sched = _as_schedule(lr)

    def init(params):
        return ScaleByScheduleState(count=jnp.zeros((), jnp.int32))

    def update(updates, state, params=None):
        lr_t = sched(state.count)
        out = jax.tree_util.tree_map(lambda u: -lr_t.astype(u.dtype) * u, updates)
        return out, ScaleByScheduleState(count=state.count + 1)

    return GradientTransformation(init, update)


class TraceState(NamedTuple):
    momentum: PyTree  # like params


def trace(decay: float, nesterov: bool = False) -> GradientTransformation:
    """Heavy-ball momentum: m = decay * m + g."""

    def init(params):
        return TraceState(momentum=jax.tree_util.tree_map(jnp.zeros_like, params))

    def update(updates, state, params=None):
        m = jax.tree_util.tree_map(lambda mm, g: decay * mm + g, state.momentum, updates)
        out = jax.tree_util.tree_map(lambda mm, g: decay * mm + g, m, updates) if nesterov else m
        return out, TraceState(momentum=m)

    return GradientTransformation(init, update)


class ScaleByAdamState(NamedTuple):
    count: jax.Array  # () int32
    mu: PyTree  # first moment, like params
    nu: PyTree  # second moment, like params


def scale_by_adam(b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8) -> GradientTransformation:
    """Adam's bias-corrected moment ratio m_hat / (sqrt(v_hat) + eps)."""

    def init(params):
        zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
        return ScaleByAdamState(count=jnp.zeros((), jnp.int32), mu=zeros, nu=zeros)

    def update(updates, state, params=None):
        mu = jax.tree_util.tree_map(lambda m, g: b1 * m + (1 - b1) * g, state.mu, updates)
        nu = jax.tree_util.tree_map(lambda v, g: b2 * v + (1 - b2) * jnp.square(g), state.nu, updates)
        count = state.count + 1
        c1 = 1 - b1 ** _float(count)
        c2 = 1 - b2 ** _float(count)
        out = jax.tree_util.tree_map(
            lambda m, v: ((m / c1) / (jnp.sqrt(v / c2) + eps)).astype(m.dtype), mu, nu
        )
        return out, ScaleByAdamState(count=count, mu=mu, nu=nu)

    return GradientTransformation(init, update)


def add_decayed_weights(weight_decay: float, mask: PyTree | Callable[[PyTree], PyTree] | None = None):
    """update += weight_decay * param, only on leaves where ``mask`` is True.

    mask: a pytree of bools with the params' structure, or a function params -> such a tree.
    """

    def init(params):
        return EmptyState()

    def update(updates, state, params=None):
        if params is None:
            raise ValueError("add_decayed_weights: update() needs params")
        m = mask(params) if callable(mask) else mask
        if m is None:
            m = jax.tree_util.tree_map(lambda _: True, params)
        out = jax.tree_util.tree_map(
            lambda u, p, on: u + weight_decay * p if on else u, updates, params, m
        )
        return out, state

    return GradientTransformation(init, update)


class ChainState(NamedTuple):
    inner: tuple


def chain(*transforms: GradientTransformation) -> GradientTransformation:
    """Apply transforms in order."""

    def init(params):
        return ChainState(inner=tuple(t.init(params) for t in transforms))

    def update(updates, state, params=None):
        new = []
        for t, s in zip(transforms, state.inner):
            updates, s = t.update(updates, s, params)
            new.append(s)
        return updates, ChainState(inner=tuple(new))

    return GradientTransformation(init, update)


# --------------------------------------------------------------------------- aliases
def sgd(learning_rate: ScalarOrSchedule, momentum: float = 0.0, nesterov: bool = False) -> GradientTransformation:
    parts = [trace(momentum, nesterov)] if momentum else []
    return chain(*parts, scale_by_learning_rate(learning_rate))


def adam(learning_rate: ScalarOrSchedule, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8):
    return chain(scale_by_adam(b1, b2, eps), scale_by_learning_rate(learning_rate))


def adamw(
    learning_rate: ScalarOrSchedule,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    weight_decay: float = 1e-4,
    mask: PyTree | Callable[[PyTree], PyTree] | None = None,
):
    """Adam with decoupled weight decay (Loshchilov & Hutter): p -= lr * (adam + wd * p)."""
    return chain(scale_by_adam(b1, b2, eps), add_decayed_weights(weight_decay, mask), scale_by_learning_rate(learning_rate))


class MultiTransformState(NamedTuple):
    inner: dict  # label -> that transform's state


def multi_transform(transforms: dict[str, GradientTransformation], labels: PyTree | Callable[[PyTree], PyTree]):
    """Different transforms (e.g. learning rates) for different parts of a pytree.

    labels: a pytree of strings with the params' structure (or params -> such a tree);
    each leaf is updated by ``transforms[label]``.  Leaves of other labels are seen by a
    transform as zeros and their output is discarded, so every transform's state keeps
    the full structure (simple and jit-friendly; costs memory proportional to the count
    of labels).
    """

    def _labels(params):
        lab = labels(params) if callable(labels) else labels
        missing = set(jax.tree_util.tree_leaves(lab)) - set(transforms)
        if missing:
            raise ValueError(f"multi_transform: labels {sorted(missing)} have no transform")
        return lab

    def _masked(tree, lab, name):
        return jax.tree_util.tree_map(lambda x, l: x if l == name else jnp.zeros_like(x), tree, lab)

    def init(params):
        lab = _labels(params)
        return MultiTransformState(inner={k: t.init(_masked(params, lab, k)) for k, t in transforms.items()})

    def update(updates, state, params=None):
        lab = _labels(params if params is not None else updates)
        outs, new = {}, {}
        for k, t in transforms.items():
            p_k = None if params is None else _masked(params, lab, k)
            outs[k], new[k] = t.update(_masked(updates, lab, k), state.inner[k], p_k)
        merged = jax.tree_util.tree_map(
            lambda l, *xs: xs[list(transforms).index(l)], lab, *[outs[k] for k in transforms]
        )
        return merged, MultiTransformState(inner=new)

    return GradientTransformation(init, update)


# --------------------------------------------------------------------------- SE(3) manifold
def se3_retract(pose: SE3, step: jax.Array) -> SE3:
    """Move a pose by a tangent step on the right: ``pose @ exp(step)``.

    pose: SE3 (...,); step: (..., 6) in (translation, rotation) order.  The result is
    re-normalised, so any number of steps keeps the quaternion at unit norm.
    """
    return (pose @ SE3.exp(step)).normalize()


class SE3OptState(NamedTuple):
    inner: Any  # state of the Euclidean transform on the (..., 6) tangent


def se3_optimizer(inner: GradientTransformation):
    """Riemannian wrapper: optimise an SE3 with a Euclidean transform on its tangent.

    ``init(pose)``; ``update(tangent_grad (..., 6), state) -> (new_pose, state)`` where
    ``tangent_grad`` is d loss / d delta at delta = 0 for ``loss(pose @ exp(delta))``
    (see :func:`se3_tangent_grad`).  Moments live in the tangent at the current pose
    (no parallel transport: fine for the small steps of view refinement).
    """

    def init(pose: SE3):
        return SE3OptState(inner=inner.init(jnp.zeros((*pose.batch_shape, 6), pose.wxyz_xyz.dtype)))

    def update(tangent_grad, state, pose: SE3):
        step, s = inner.update(tangent_grad, state.inner, None)
        return se3_retract(pose, step), SE3OptState(inner=s)

    return GradientTransformation(init, update)


def se3_tangent_grad(loss_fn: Callable[[SE3], jax.Array], pose: SE3) -> tuple[jax.Array, jax.Array]:
    """(loss, d loss(pose @ exp(delta)) / d delta at 0) -> ((), (..., 6))."""

    def f(delta):
        return loss_fn(pose @ SE3.exp(delta))

    zero = jnp.zeros((*pose.batch_shape, 6), pose.wxyz_xyz.dtype)
    return jax.value_and_grad(f)(zero)
