"""Scheduling at the arm (paper section II-A.1; docs/pipeline.md step 3): per joint and decision slot,
send the newest sample or not (``x_i``), and choose the prediction horizon ``z_i`` in 1..H.

A :class:`Scheduler` is ``init(params, q0) -> state`` and ``act(params, state, obs, key) -> (Action,
state)``, pure functions over one episode. The non-learning baselines live here; the C-PPO policy is one
more scheduler with the same interface.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Action", "Observation", "Scheduler", "FixedParams", "DeadbandParams", "every_slot", "periodic",
           "deadband", "deadband_linear", "TriggerParams", "trigger_params", "pose_weights", "task_trigger",
           "pose_error_estimate", "pose_trigger", "RandomParams", "random_params", "random_sampling", "get"]


class Action(NamedTuple):
    """Attributes: send ``[I]`` bool (x_i); horizon ``[I]`` int32 in 1..H (z_i, slots)."""

    send: jax.Array
    horizon: jax.Array


class Observation(NamedTuple):
    """What the scheduler sees at slot t. Attributes: t (slot, int32 scalar); q ``[7]`` real joint
    angles (rad); jac ``[6, 7]`` the real arm's Jacobian."""

    t: jax.Array
    q: jax.Array
    jac: jax.Array


class Scheduler(NamedTuple):
    name: str
    init: Callable[[Any, jax.Array], Any]
    act: Callable[..., tuple[Action, Any]]


class FixedParams(NamedTuple):
    """Attributes: horizon, the fixed z (slots, int32 scalar); period, k of periodic sampling (slots)."""

    horizon: jax.Array
    period: jax.Array


class DeadbandParams(NamedTuple):
    """Attributes: horizon (slots); threshold, the send-on-delta deadband delta (rad)."""

    horizon: jax.Array
    threshold: jax.Array


def fixed_params(horizon: int = 1, period: int = 1) -> FixedParams:
    return FixedParams(jnp.asarray(horizon, jnp.int32), jnp.asarray(period, jnp.int32))


def deadband_params(threshold: float, horizon: int = 1) -> DeadbandParams:
    return DeadbandParams(jnp.asarray(horizon, jnp.int32), jnp.asarray(threshold, jnp.float32))


def _horizon(params, num_joints: int) -> jax.Array:
    return jnp.full((num_joints,), params.horizon, jnp.int32)


def every_slot(num_joints: int) -> Scheduler:
    """The baseline framework: every joint, every decision slot."""

    def act(params, state, obs: Observation, key):
        return Action(jnp.ones((num_joints,), bool), _horizon(params, num_joints)), state

    return Scheduler("every_slot", lambda params, q0: (), act)


def periodic(num_joints: int) -> Scheduler:
    """Every joint at slots ``t % period == 0``."""

    def act(params, state, obs: Observation, key):
        send = jnp.broadcast_to(obs.t % params.period == 0, (num_joints,))
        return Action(send, _horizon(params, num_joints)), state

    return Scheduler("periodic", lambda params, q0: (), act)


def deadband(num_joints: int) -> Scheduler:
    """Per-joint send-on-delta: send joint i when ``|q_i(t) - last sent_i| >= threshold``."""

    def init(params, q0):
        return q0[:num_joints]

    def act(params, last, obs: Observation, key):
        q = obs.q[:num_joints]
        send = jnp.abs(q - last) >= params.threshold
        return Action(send, _horizon(params, num_joints)), jnp.where(send, q, last)

    return Scheduler("deadband", init, act)


class _Sent(NamedTuple):
    s1: jax.Array
    v1: jax.Array
    s2: jax.Array
    v2: jax.Array


def _sent_init(params, q0, num_joints: int) -> _Sent:
    minus = jnp.full((num_joints,), -1, jnp.int32)
    return _Sent(minus, q0[:num_joints], minus, q0[:num_joints])


def _sent_guess(st: _Sent, t: jax.Array) -> jax.Array:
    """The line through each joint's two newest sent samples at slot ``t`` (the newest if only one)."""
    has2 = st.s2 >= 0
    slope = jnp.where(has2, (st.v1 - st.v2) / jnp.maximum(st.s1 - st.s2, 1).astype(st.v1.dtype), 0.0)
    return st.v1 + slope * (t - jnp.maximum(st.s1, 0)).astype(st.v1.dtype)


def _sent_advance(st: _Sent, send: jax.Array, t: jax.Array, q: jax.Array) -> _Sent:
    t = jnp.broadcast_to(t.astype(jnp.int32), send.shape)
    return _Sent(jnp.where(send, t, st.s1), jnp.where(send, q, st.v1),
                 jnp.where(send, st.s1, st.s2), jnp.where(send, st.v1, st.v2))


def deadband_linear(num_joints: int) -> Scheduler:
    """Predictive send-on-delta: the arm runs the server's linear extrapolation through the two newest
    samples it has sent, and sends joint i when ``|q_i(t) - extrapolation_i(t)| >= threshold`` (a scalar,
    or ``[I]``: one deadband per joint). Unlike the plain deadband it also sends when a joint stops, which
    the server's extrapolation would overshoot."""

    def act(params, st: _Sent, obs: Observation, key):
        q = obs.q[:num_joints]
        send = jnp.abs(q - _sent_guess(st, obs.t)) >= params.threshold
        return Action(send, _horizon(params, num_joints)), _sent_advance(st, send, obs.t, q)

    return Scheduler("deadband_linear", functools.partial(_sent_init, num_joints=num_joints), act)


class TriggerParams(NamedTuple):
    """Attributes: horizon (slots); threshold (units of e(t)); omega_pos, omega_rot: the KPI's weights."""

    horizon: jax.Array
    threshold: jax.Array
    omega_pos: jax.Array
    omega_rot: jax.Array


def trigger_params(threshold: float, horizon: int = 1, omega_pos: float = 0.5, omega_rot: float = 0.5) -> TriggerParams:
    return TriggerParams(jnp.asarray(horizon, jnp.int32), *(jnp.asarray(x, jnp.float32)
                                                            for x in (threshold, omega_pos, omega_rot)))


def pose_weights(jac: jax.Array, num_joints: int, omega_pos, omega_rot) -> jax.Array:
    """``[..., I]``: how much e(t) grows per radian of each joint's error at the pose whose geometric
    Jacobian is ``jac [..., 6, 7]`` (rows: linear, then angular velocity), to first order:
    ``omega_pos ||J_v[:, i]|| + omega_rot ||J_w[:, i]|| / 2`` (a rotation by a small angle a moves the unit
    quaternion by a / 2)."""
    j = jac[..., :, :num_joints]
    return omega_pos * jnp.linalg.norm(j[..., :3, :], axis=-2) + 0.5 * omega_rot * jnp.linalg.norm(j[..., 3:, :], axis=-2)


def task_trigger(num_joints: int) -> Scheduler:
    """The task-oriented trigger: the predictive deadband on each joint's first-order contribution to the
    pose error, ``pose_weights(J(q))_i |q_i(t) - extrapolation_i(t)| >= threshold``: a joint whose error
    barely moves the end-effector waits longer. Needs the Jacobian in the observation."""

    def act(params, st: _Sent, obs: Observation, key):
        q = obs.q[:num_joints]
        w = pose_weights(obs.jac, num_joints, params.omega_pos, params.omega_rot)
        send = w * jnp.abs(q - _sent_guess(st, obs.t)) >= params.threshold
        return Action(send, _horizon(params, num_joints)), _sent_advance(st, send, obs.t, q)

    return Scheduler("task_trigger", functools.partial(_sent_init, num_joints=num_joints), act)


def pose_error_estimate(jac: jax.Array, d: jax.Array, omega_pos, omega_rot) -> jax.Array:
    """The pose error, to first order, of the joints' deviations ``d [..., I]`` taken together at the pose
    whose geometric Jacobian is ``jac [..., 6, 7]``: ``omega_pos ||J_v d|| + omega_rot ||J_w d|| / 2``.
    At most the sum of the joints' shares ``pose_weights_i |d_i|``, less where their motions cancel."""
    dx = jnp.einsum("...ki,...i->...k", jac[..., :, : d.shape[-1]], d)
    return omega_pos * jnp.linalg.norm(dx[..., :3], axis=-1) + 0.5 * omega_rot * jnp.linalg.norm(dx[..., 3:], axis=-1)


POSE_TRIGGER_SHARE = 0.5
"""The pose trigger sends the joints whose own share is at least this fraction of its threshold."""


def pose_trigger(num_joints: int) -> Scheduler:
    """The task trigger on the whole pose: when the first-order pose error of all joints' deviations from
    the server's linear extrapolation together (:func:`pose_error_estimate`) reaches the threshold, send
    each joint whose own share ``pose_weights_i |d_i|`` is at least :data:`POSE_TRIGGER_SHARE` of it.
    Joints whose errors cancel at the end-effector wait. Needs the Jacobian in the observation."""

    def act(params, st: _Sent, obs: Observation, key):
        q = obs.q[:num_joints]
        d = q - _sent_guess(st, obs.t)
        share = pose_weights(obs.jac, num_joints, params.omega_pos, params.omega_rot) * jnp.abs(d)
        e = pose_error_estimate(obs.jac, d, params.omega_pos, params.omega_rot)
        send = (e >= params.threshold) & (share >= POSE_TRIGGER_SHARE * params.threshold)
        return Action(send, _horizon(params, num_joints)), _sent_advance(st, send, obs.t, q)

    return Scheduler("pose_trigger", functools.partial(_sent_init, num_joints=num_joints), act)


class RandomParams(NamedTuple):
    """Attributes: horizon (slots); prob, the per-joint, per-slot probability of sending."""

    horizon: jax.Array
    prob: jax.Array


def random_params(prob: float, horizon: int = 1) -> RandomParams:
    return RandomParams(jnp.asarray(horizon, jnp.int32), jnp.asarray(prob, jnp.float32))


def random_sampling(num_joints: int) -> Scheduler:
    """Each joint independently with probability ``prob`` per decision slot (uses the slot's policy key)."""

    def act(params, state, obs: Observation, key):
        send = jax.random.bernoulli(key, params.prob, (num_joints,))
        return Action(send, _horizon(params, num_joints)), state

    return Scheduler("random", lambda params, q0: (), act)


def get(name: str, num_joints: int) -> Scheduler:
    table = {"every_slot": every_slot, "periodic": periodic, "deadband": deadband, "deadband_linear": deadband_linear,
             "task_trigger": task_trigger, "pose_trigger": pose_trigger, "random": random_sampling}
    if name not in table:
        raise ValueError(f"unknown scheduler {name!r}; known: {', '.join(table)}")
    return table[name](num_joints)
