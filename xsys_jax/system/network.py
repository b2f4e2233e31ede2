"""The network between the arm and the server (docs/design.md section 3.3): per-packet random delay, optional
loss, out-of-order arrival, as a fixed-capacity ring of in-flight packets per joint.

A joint sends at most one packet per slot, written at ring entry ``t % C``; its delay is clipped to
``d_max = C - 1`` slots, so it is delivered before entry ``t % C`` comes round again: the ring cannot
overflow. Clipped delays are counted, and a write onto a still-valid entry (impossible by the argument
above) is counted as ``overwrites`` so that a broken invariant is reported, never silent.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from xsys_jax.config import SystemConfig

__all__ = ["Queue", "SlotNoise", "capacity", "init", "noise", "delays", "enqueue", "deliver"]


class Queue(NamedTuple):
    """In-flight packets, per joint a ring of C entries.

    Attributes:
      valid: ``[I, C]`` bool, the entry holds a packet in flight.
      stamp: ``[I, C]`` int32, the slot it was sampled and sent.
      value: ``[I, C]`` float32, the joint angle (rad).
      arrival: ``[I, C]`` int32, the slot it arrives.
    """

    valid: jax.Array
    stamp: jax.Array
    value: jax.Array
    arrival: jax.Array


class SlotNoise(NamedTuple):
    """One slot's random draws. Attributes: zeta ``[I]`` standard normal (delay), u ``[I]`` uniform
    in [0, 1) (loss), key (the scheduler's)."""

    zeta: jax.Array
    u: jax.Array
    key: jax.Array


def capacity(cfg: SystemConfig) -> int:
    """Ring entries per joint: ``queue_capacity`` if set, else ``max(2, ceil(mean + 6 std) + 1)`` slots."""
    if cfg.queue_capacity > 0:
        return cfg.queue_capacity
    mean = cfg.delay_mean_ms / cfg.slot_ms
    std = cfg.delay_std_ms / cfg.slot_ms
    return max(2, int(math.ceil(mean + 6.0 * std)) + 1)


def init(num_joints: int, cap: int) -> Queue:
    return Queue(
        valid=jnp.zeros((num_joints, cap), bool),
        stamp=jnp.full((num_joints, cap), -1, jnp.int32),
        value=jnp.zeros((num_joints, cap), jnp.float32),
        arrival=jnp.full((num_joints, cap), -1, jnp.int32),
    )


def noise(key: jax.Array, t: jax.Array, num_joints: int) -> SlotNoise:
    """The draws of slot ``t``: ``split(fold_in(key, t), 3)`` -> delay normals, loss uniforms, policy key."""
    key_delay, key_loss, key_policy = jax.random.split(jax.random.fold_in(key, t), 3)
    return SlotNoise(
        jax.random.normal(key_delay, (num_joints,)), jax.random.uniform(key_loss, (num_joints,)), key_policy
    )


def delays(mean: jax.Array, std: jax.Array, zeta: jax.Array, d_max: int) -> tuple[jax.Array, jax.Array]:
    """Delays ``[I]`` in slots, ``clip(floor(mean + std * zeta + 0.5), 1, d_max)``, and whether each was
    clipped at ``d_max``."""
    raw = jnp.floor(mean + std * zeta + 0.5)
    return jnp.clip(raw, 1, d_max).astype(jnp.int32), raw > d_max


def enqueue(queue: Queue, t: jax.Array, send: jax.Array, values: jax.Array, delay: jax.Array,
            lost: jax.Array) -> tuple[Queue, jax.Array]:
    """Queue the packets of slot ``t`` (``send [I]`` and not ``lost [I]``) at entry ``t % C``.

    Returns the queue and the number of still-valid entries overwritten (always 0; see module docs)."""
    cap = queue.valid.shape[1]
    # a select over the ring rather than a scatter into it: elementwise, so it fuses with the slot's other
    # queue work (a scatter per field is a kernel of its own on a GPU)
    put = (jnp.arange(cap) == t % cap)[None, :] & (send & ~lost)[:, None]  # [I, C]
    overwrites = jnp.sum(put & queue.valid)
    queue = Queue(
        valid=queue.valid | put,
        stamp=jnp.where(put, t, queue.stamp),
        value=jnp.where(put, values[:, None], queue.value),
        arrival=jnp.where(put, (t + delay)[:, None], queue.arrival),
    )
    return queue, overwrites


def deliver(queue: Queue, t: jax.Array) -> tuple[Queue, jax.Array]:
    """Take out the packets arriving at slot ``t``: returns the queue and the mask ``[I, C]`` of them."""
    arrived = queue.valid & (queue.arrival == t)
    return queue._replace(valid=queue.valid & ~arrived), arrived
