"""Reconstruction at the server (paper eq. 1; docs/pipeline.md "Reconstruction").

Two pieces of receiver state, per joint:

* :class:`Received`: the newest and second-newest sample by stamp (not by arrival), enough for the hold
  and linear predictors and for extrapolation past the newest sample;
* :class:`History`: every sample of the last ``W_l`` stamps, in a ring indexed by ``stamp % (W_l + 1)``,
  plus an *anchor*, the newest sample older than the window. It is kept only for predictors that read
  the reconstructed window (the attention model), and :func:`window` reconstructs from it:
  linear interpolation between the samples around each grid slot, linear extrapolation from the two
  newest past the newest, hold of the oldest before the first, the initial pose with none.

Ring size ``W_l + 1`` suffices: at slot ``t0`` every received stamp is in ``[t0 - W_l - 1, t0 - 1]`` or
older and already folded into the anchor, because a packet arrives within ``d_max < W_l`` slots.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Received", "History", "init_received", "receive", "init_history", "record", "window", "extrapolate"]


class Received(NamedTuple):
    """The two newest samples per joint, by stamp; stamp -1 = none.

    Attributes:
      s1, v1: stamp ``[I]`` int32 (slot) and value ``[I]`` (rad) of the newest sample.
      s2, v2: the second newest.
      count: ``[I]`` int32, packets received so far.
    """

    s1: jax.Array
    v1: jax.Array
    s2: jax.Array
    v2: jax.Array
    count: jax.Array


def init_received(num_joints: int) -> Received:
    minus = jnp.full((num_joints,), -1, jnp.int32)
    zero = jnp.zeros((num_joints,), jnp.float32)
    return Received(minus, zero, minus, zero, jnp.zeros((num_joints,), jnp.int32))


def receive(rec: Received, stamps: jax.Array, values: jax.Array, mask: jax.Array) -> Received:
    """Merge the packets just received (``[I, C]`` stamps, values, mask) into the two newest per joint."""
    cand_s = jnp.concatenate([jnp.where(mask, stamps, -1), rec.s1[:, None], rec.s2[:, None]], axis=1)
    cand_v = jnp.concatenate([values, rec.v1[:, None], rec.v2[:, None]], axis=1)
    # the two largest stamps (distinct per joint; -1 entries are empty) by two arg-max reductions: a
    # top_k here compiles to a sort on the GPU, one kernel launch dearer per slot
    i1 = jnp.argmax(cand_s, axis=1)
    first = jnp.arange(cand_s.shape[1])[None, :] == i1[:, None]
    i2 = jnp.argmax(jnp.where(first, -2, cand_s), axis=1)
    pick = lambda a, i: jnp.take_along_axis(a, i[:, None], axis=1)[:, 0]  # noqa: E731
    return Received(pick(cand_s, i1), pick(cand_v, i1), pick(cand_s, i2), pick(cand_v, i2),
                    rec.count + jnp.sum(mask, axis=1).astype(jnp.int32))


def extrapolate(rec: Received, t_abs: jax.Array, init: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Value at absolute slots ``t_abs [I]`` of the line through the two newest samples, and its slope
    per slot. One sample: hold (slope 0); none: ``init``."""
    has1 = rec.s1 >= 0
    has2 = rec.s2 >= 0
    slope = jnp.where(has2, (rec.v1 - rec.v2) / jnp.maximum(rec.s1 - rec.s2, 1).astype(rec.v1.dtype), 0.0)
    value = jnp.where(has1, rec.v1 + slope * (t_abs - rec.s1).astype(rec.v1.dtype), init)
    return value, jnp.where(has1, slope, 0.0)


class History(NamedTuple):
    """Every sample of the last ``W_l`` stamps, per joint.

    Attributes:
      stamp: ``[I, W_l + 1]`` int32, the stamp held by each ring entry (-1 = empty); entry ``s % (W_l+1)``.
      value: ``[I, W_l + 1]`` float32.
      anchor_stamp, anchor_value: ``[I]``, the newest sample with stamp ``< t0 - W_l`` (-1 = none).
    """

    stamp: jax.Array
    value: jax.Array
    anchor_stamp: jax.Array
    anchor_value: jax.Array


def init_history(num_joints: int, w_l: int) -> History:
    return History(
        jnp.full((num_joints, w_l + 1), -1, jnp.int32),
        jnp.zeros((num_joints, w_l + 1), jnp.float32),
        jnp.full((num_joints,), -1, jnp.int32),
        jnp.zeros((num_joints,), jnp.float32),
    )


def record(hist: History, stamps: jax.Array, values: jax.Array, mask: jax.Array, t0: jax.Array) -> History:
    """Write the packets just received (``[I, C]``) into the ring, then move the sample with stamp
    ``t0 - W_l - 1``, which leaves the window at slot ``t0``, into the anchor."""
    num_joints, size = hist.stamp.shape
    w_l = size - 1
    rows = jnp.broadcast_to(jnp.arange(num_joints)[:, None], stamps.shape)
    cols = jnp.where(mask, stamps % size, size)  # out-of-range index: dropped
    stamp = hist.stamp.at[rows, cols].set(stamps, mode="drop")
    value = hist.value.at[rows, cols].set(values, mode="drop")
    leaving = t0 - w_l - 1
    entry = leaving % size
    present = (stamp[:, entry] == leaving) & (leaving >= 0)
    return History(
        stamp,
        value,
        jnp.where(present, leaving, hist.anchor_stamp),
        jnp.where(present, value[:, entry], hist.anchor_value),
    )


def window(hist: History, rec: Received, t0: jax.Array, length: int, init: jax.Array) -> jax.Array:
    """The reconstruction ``[length, I]`` on the grid ``t0 - length .. t0 - 1`` (``length <= W_l``)."""
    num_joints, size = hist.stamp.shape
    w_l = size - 1
    grid = t0 - w_l + jnp.arange(w_l)  # [W_l], the whole window, oldest first
    entries = grid % size
    st = hist.stamp[:, entries]  # [I, W_l]
    val = hist.value[:, entries]
    has = (st == grid[None, :]) & (grid[None, :] >= 0)  # -1 marks an empty entry
    pos = jnp.arange(w_l)
    # a: the newest sample at or before each grid slot (forward fill), the anchor before the first.
    last_idx = jax.lax.cummax(jnp.where(has, pos[None, :], -1), axis=1)
    a_in = last_idx >= 0
    a_val = jnp.where(a_in, jnp.take_along_axis(val, jnp.maximum(last_idx, 0), axis=1), hist.anchor_value[:, None])
    a_st = jnp.where(a_in, grid[jnp.maximum(last_idx, 0)], hist.anchor_stamp[:, None])
    # b: the oldest sample at or after each grid slot (backward fill).
    next_idx = jax.lax.cummin(jnp.where(has, pos[None, :], w_l), axis=1, reverse=True)
    b_in = next_idx < w_l
    b_val = jnp.take_along_axis(val, jnp.minimum(next_idx, w_l - 1), axis=1)
    b_st = grid[jnp.minimum(next_idx, w_l - 1)]
    has_a = a_st >= 0
    span = jnp.maximum(b_st - a_st, 1).astype(val.dtype)
    frac = (grid[None, :] - a_st).astype(val.dtype) / span
    interp = jnp.where(has_a, jnp.where(b_st == a_st, a_val, a_val + (b_val - a_val) * frac), b_val)
    grid_ij = jnp.broadcast_to(grid[:, None], (w_l, num_joints))
    past = jax.vmap(lambda tt: extrapolate(rec, tt, init)[0])(grid_ij)  # [W_l, I]
    out = jnp.where(b_in, interp, past.T)  # past the newest sample (or none at all): extrapolate
    return out[:, w_l - length :].T
