"""Gradient-based optimisers as data plus two pure functions, in the manner of optax (written here so
the project needs no optax).

A :class:`GradientTransformation` is ``(init, update)``:

* ``init(params) -> state``: a pytree (NamedTuples of arrays);
* ``update(grads, state, params=None) -> (updates, new_state)``: ``updates`` has the structure of
  ``grads``; the step is applied with :func:`apply_updates` (``params + updates``), so a descent
  optimiser returns *negative* scaled gradients.

Everything is a pure function of arrays: it works under ``jax.jit`` and ``jax.vmap``. To sweep a
learning rate without recompiling, pass it as a scalar array and build the transformation inside the
vmapped / jitted function::

    def train_step(lr, params, state, grads):
        opt = adam(lr)
        updates, state = opt.update(grads, state, params)
        return apply_updates(params, updates), state

    jax.vmap(train_step)(lrs [N], params_batch, state_batch, grads_batch)

``init`` does not depend on the learning rate, so the state built by any ``adam(...)`` serves.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Union

import jax
import jax.numpy as jnp

__all__ = [
    "GradientTransformation",
    "EmptyState",
    "ScaleByAdamState",
    "ScaleByScheduleState",
    "Schedule",
    "global_norm",
    "apply_updates",
    "chain",
    "scale",
    "scale_by_schedule",
    "scale_by_adam",
    "clip_by_global_norm",
    "adam",
    "adam_with_clipping",
    "warmup_cosine_schedule",
    "per_key",
    "skip_if",
]

Params = Any  # a pytree of arrays
Updates = Any  # a pytree of arrays with the structure of Params
Schedule = Callable[[jax.Array], jax.Array]  # count (int32 []) -> value []
ScalarOrSchedule = Union[float, jax.Array, Schedule]


class GradientTransformation(NamedTuple):
    """``init(params) -> state``; ``update(grads, state, params=None) -> (updates, new_state)``."""

    init: Callable[[Params], Any]
    update: Callable[..., tuple[Updates, Any]]


class EmptyState(NamedTuple):
    """The state of a stateless transformation (no leaves)."""


class ScaleByAdamState(NamedTuple):
    """Adam's state. Attributes: ``count`` int32 ``[]``, the number of updates done so far;
    ``mu`` the first-moment estimate (structure and shapes of params); ``nu`` the second-moment
    estimate (same)."""

    count: jax.Array
    mu: Updates
    nu: Updates


class ScaleByScheduleState(NamedTuple):
    """Attributes: ``count`` int32 ``[]``, the number of updates done so far."""

    count: jax.Array


def global_norm(tree: Updates) -> jax.Array:
    """``sqrt(sum over leaves of sum(x^2))``, a scalar ``[]``."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(jnp.abs(x))) for x in leaves))


def apply_updates(params: Params, updates: Updates) -> Params:
    """``params + updates`` leaf by leaf, keeping each parameter's dtype."""
    return jax.tree_util.tree_map(
        lambda p, u: jnp.asarray(p + u).astype(jnp.asarray(p).dtype), params, updates
    )


def chain(*transforms: GradientTransformation) -> GradientTransformation:
    """Apply ``transforms`` in order; the state is the tuple of their states."""

    def init(params):
        return tuple(t.init(params) for t in transforms)

    def update(grads, state, params=None):
        if len(state) != len(transforms):
            raise ValueError(f"chain of {len(transforms)} transforms got a state of {len(state)}")
        new_state = []
        for t, s in zip(transforms, state):
            grads, s = t.update(grads, s, params)
            new_state.append(s)
        return grads, tuple(new_state)

    return GradientTransformation(init, update)


def scale(step_size: float | jax.Array) -> GradientTransformation:
    """``updates = step_size * grads`` (``step_size`` a float or a scalar array)."""

    def init(params):
        del params
        return EmptyState()

    def update(grads, state, params=None):
        del params
        s = jnp.asarray(step_size)
        return jax.tree_util.tree_map(lambda g: (s * g).astype(g.dtype), grads), state

    return GradientTransformation(init, update)


def scale_by_schedule(schedule: Schedule) -> GradientTransformation:
    """``updates = schedule(count) * grads``, ``count`` = updates done before this one (0 first)."""

    def init(params):
        del params
        return ScaleByScheduleState(count=jnp.zeros([], jnp.int32))

    def update(grads, state, params=None):
        del params
        s = jnp.asarray(schedule(state.count))
        updates = jax.tree_util.tree_map(lambda g: (s * g).astype(g.dtype), grads)
        return updates, ScaleByScheduleState(count=_increment(state.count))

    return GradientTransformation(init, update)


def _increment(count: jax.Array) -> jax.Array:
    """``count + 1``, saturating at the int32 maximum (as optax's ``safe_int32_increment``)."""
    big = jnp.iinfo(jnp.int32).max
    return jnp.where(count < big, count + 1, big).astype(jnp.int32)


def _log(b):
    """``log(b)``: in double precision for a Python number (then rounded once to the array dtype), else
    in the array's own dtype."""
    return math.log(b) if isinstance(b, (int, float)) else jnp.log(b)


def _bias_correction(b, count, dtype):
    """``1 - b^t`` as ``-expm1(t log b)`` in ``dtype``. Mathematically optax's ``1 - b**t``; but in
    float32, ``1 - float32(0.999)^1 = 0.000999987`` is off by 1.3e-5 relative (cancellation), which
    shows up as a 6.6e-6 relative error in Adam's first steps. The expm1 form with ``log b`` taken in
    double precision is accurate to a few ulp for every ``t``."""
    return -jnp.expm1(count.astype(dtype) * jnp.asarray(_log(b), dtype))


def _adam_moments(grads, state: ScaleByAdamState, b1, b2, eps, eps_root):
    """One step of Kingma & Ba (2015): returns ``(mhat / (sqrt(nhat + eps_root) + eps), new_state)``."""
    mu = jax.tree_util.tree_map(lambda g, m: (1.0 - b1) * g + b1 * m, grads, state.mu)
    nu = jax.tree_util.tree_map(lambda g, v: (1.0 - b2) * jnp.square(g) + b2 * v, grads, state.nu)
    count = _increment(state.count)  # t = count after this step (1 on the first update)

    def direction(m, v):
        m_hat = m / _bias_correction(b1, count, m.dtype)
        v_hat = v / _bias_correction(b2, count, v.dtype)
        return m_hat / (jnp.sqrt(v_hat + eps_root) + eps)

    updates = jax.tree_util.tree_map(direction, mu, nu)
    return updates, ScaleByAdamState(count=count, mu=mu, nu=nu)


def _adam_init(params) -> ScaleByAdamState:
    return ScaleByAdamState(
        count=jnp.zeros([], jnp.int32),
        mu=jax.tree_util.tree_map(jnp.zeros_like, params),
        nu=jax.tree_util.tree_map(jnp.zeros_like, params),
    )


def scale_by_adam(
    b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8, eps_root: float = 0.0
) -> GradientTransformation:
    """Adam's preconditioning without the learning rate, as optax's ``scale_by_adam``:
    ``mu <- b1 mu + (1 - b1) g``, ``nu <- b2 nu + (1 - b2) g^2``, ``t <- t + 1``,
    ``updates = mhat / (sqrt(nhat + eps_root) + eps)`` with ``mhat = mu / (1 - b1^t)``,
    ``nhat = nu / (1 - b2^t)``. State: :class:`ScaleByAdamState`."""

    def update(grads, state, params=None):
        del params
        return _adam_moments(grads, state, b1, b2, eps, eps_root)

    return GradientTransformation(_adam_init, update)


def adam(
    learning_rate: ScalarOrSchedule,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    eps_root: float = 0.0,
) -> GradientTransformation:
    """Adam (Kingma & Ba 2015): ``updates = -lr * mhat / (sqrt(nhat) + eps)``, numerically optax's
    ``chain(scale_by_adam(b1, b2, eps, eps_root), scale_by_learning_rate(learning_rate))``, but with a
    single :class:`ScaleByAdamState` as its state.

    ``learning_rate`` is a float, a scalar array (a leaf that ``vmap`` can sweep), or a schedule
    ``count -> lr`` called with the number of updates done *before* this one (0 on the first update), as
    optax's ``scale_by_schedule`` does; ``b1``, ``b2``, ``eps`` may be scalar arrays too.
    """

    def update(grads, state, params=None):
        del params
        lr = learning_rate(state.count) if callable(learning_rate) else learning_rate
        lr = jnp.asarray(lr)
        direction, new_state = _adam_moments(grads, state, b1, b2, eps, eps_root)
        updates = jax.tree_util.tree_map(lambda d: (-lr * d).astype(d.dtype), direction)
        return updates, new_state

    return GradientTransformation(_adam_init, update)


def clip_by_global_norm(max_norm: float | jax.Array) -> GradientTransformation:
    """Scale every leaf by ``min(1, max_norm / global_norm(grads))``, as optax's
    ``clip_by_global_norm`` (the gradients are returned unchanged when their norm is below
    ``max_norm``). Stateless (:class:`EmptyState`)."""

    def init(params):
        del params
        return EmptyState()

    def update(grads, state, params=None):
        del params
        g_norm = global_norm(grads)
        trigger = g_norm < max_norm
        # Divide only by a nonzero norm, so the unselected branch is finite too (all-zero grads).
        safe = jnp.where(g_norm > 0, g_norm, jnp.ones_like(g_norm))
        clipped = jax.tree_util.tree_map(
            lambda g: jnp.where(trigger, g, (g / safe.astype(g.dtype)) * max_norm).astype(g.dtype), grads
        )
        return clipped, state

    return GradientTransformation(init, update)


def adam_with_clipping(
    learning_rate: ScalarOrSchedule,
    max_grad_norm: float | jax.Array,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    eps_root: float = 0.0,
) -> GradientTransformation:
    """``chain(clip_by_global_norm(max_grad_norm), adam(learning_rate, ...))``, the PPO optimiser; its
    state is ``(EmptyState(), ScaleByAdamState)``."""
    return chain(clip_by_global_norm(max_grad_norm), adam(learning_rate, b1, b2, eps, eps_root))


def warmup_cosine_schedule(peak: float, total_steps: int, warmup_steps: int = 0, end_fraction: float = 0.0) -> Schedule:
    """A learning-rate schedule ``count -> lr``: a linear warm-up from 0 to ``peak`` over ``warmup_steps``
    updates, then a half cosine from ``peak`` down to ``end_fraction * peak`` at ``total_steps``, constant
    after (optax's ``warmup_cosine_decay_schedule`` with ``init_value = 0``)."""
    if total_steps < 1 or not 0 <= warmup_steps < total_steps:
        raise ValueError(f"warmup_cosine_schedule needs 0 <= warmup_steps ({warmup_steps}) < total_steps ({total_steps})")
    end = end_fraction * peak

    def schedule(count):
        c = jnp.asarray(count, jnp.float32)
        warm = peak * c / max(warmup_steps, 1)
        frac = jnp.clip((c - warmup_steps) / (total_steps - warmup_steps), 0.0, 1.0)
        decay = end + 0.5 * (peak - end) * (1.0 + jnp.cos(jnp.pi * frac))
        return jnp.where(c < warmup_steps, warm, decay)

    return schedule


def per_key(transforms: dict[str, GradientTransformation], default: GradientTransformation) -> GradientTransformation:
    """For params that are a dict: ``transforms[key]`` on the subtree ``params[key]``, ``default`` on every
    other key, each with a state of its own (optax's ``multi_transform`` with the top-level keys as labels)."""

    def pick(key):
        return transforms.get(key, default)

    def init(params):
        return {k: pick(k).init(v) for k, v in params.items()}

    def update(grads, state, params=None):
        out = {k: pick(k).update(g, state[k], None if params is None else params[k]) for k, g in grads.items()}
        return {k: u for k, (u, _) in out.items()}, {k: s_ for k, (_, s_) in out.items()}

    return GradientTransformation(init, update)


def skip_if(inner: GradientTransformation, skip: bool | jax.Array) -> GradientTransformation:
    """``inner``, except that where ``skip`` (a bool ``[]``, may be traced) the updates are zero and the state
    stays as it is: a step left out without leaving the compiled loop (early stopping, or a part of the
    network that one objective must not move)."""

    def update(grads, state, params=None):
        updates, new_state = inner.update(grads, state, params)
        updates = jax.tree_util.tree_map(lambda u: jnp.where(skip, jnp.zeros_like(u), u), updates)
        new_state = jax.tree_util.tree_map(lambda new, old: jnp.where(skip, old, new), new_state, state)
        return updates, new_state

    return GradientTransformation(inner.init, update)
