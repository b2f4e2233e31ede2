"""Reconstruction at the server (paper eq. 1; docs/pipeline.md "Reconstruction").

Two pieces of receiver state, per joint:

* :class:`Received`: the newest and second-newest sample by stamp (not by arrival), enough for the hold
  and linear predictors and for extrapolation past the newest sample;
* :class:`History`: every sample of the last ``W_l`` stamps, in a ring indexed by ``stamp % (W_l + 1)``,
  plus an *anchor*, the newest sample older than the window. It is kept only for predictors that read
  the reconstructed window (the attention model), and :func:`window` reconstructs from it:
  linear interpolation between the samples around each grid slot, linear extrapolation from the two
  newest past the newest, hold of the oldest before the first, the initial pose with none;
  :func:`window_means` gives the same window's block means and its values at a few slots without
  making it (what the attention model reads).

Ring size ``W_l + 1`` suffices: at slot ``t0`` every received stamp is in ``[t0 - W_l - 1, t0 - 1]`` or
older and already folded into the anchor, because a packet arrives within ``d_max < W_l`` slots.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Received", "History", "init_received", "receive", "init_history", "record", "window", "window_means",
           "extrapolate"]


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
    anchor = jnp.where(present, leaving, hist.anchor_stamp), jnp.where(present, value[:, entry], hist.anchor_value)
    # The barrier makes this slot's reads of the ring (the anchor's) finish before anything later writes
    # it. Without it XLA may merge the anchor updates of several unrolled slots into one fusion after all
    # their scatters, and then copies the ring before each scatter (results/bench/ring-copies/).
    return History(*jax.lax.optimization_barrier((stamp, value) + anchor))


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


def _line_sums(rec: Received, init: jax.Array, ref: jax.Array, t_lo: jax.Array, n: jax.Array) -> jax.Array:
    """Sums over ``n`` slots from absolute slot ``t_lo`` (``[I, K]``) of :func:`extrapolate`'s line, less
    ``n * ref`` (``ref [I]``); the slot offsets summed in int32, exactly."""
    c = lambda a: a[:, None]  # noqa: E731
    has1 = c(rec.s1 >= 0)
    slope = jnp.where(c(rec.s2 >= 0), c(rec.v1 - rec.v2) / c(jnp.maximum(rec.s1 - rec.s2, 1)).astype(ref.dtype), 0.0)
    slope = jnp.where(has1, slope, 0.0)
    base = jnp.where(has1, c(rec.v1), c(init)) - c(ref)
    offsets = n * (t_lo - jnp.where(has1, c(rec.s1), 0)) + n * (n - 1) // 2
    return n.astype(ref.dtype) * base + slope * offsets.astype(ref.dtype)


def _segment_sums(q, vq, b, vb, lo, hi):
    """Sums over slots ``lo .. hi`` (none if ``hi < lo``) of the line from ``(q, vq)`` to ``(b, vb)``."""
    n = jnp.maximum(hi - lo + 1, 0)
    offsets = n * (lo - q) + n * (n - 1) // 2
    return n.astype(vq.dtype) * vq + (vb - vq) * offsets.astype(vq.dtype) / jnp.maximum(b - q, 1).astype(vq.dtype)


def _in_window_order(ring: jax.Array, base: jax.Array) -> jax.Array:
    """The ring's entries ``[I, W_l + 1]`` of slots ``base .. base + W_l - 1``, oldest first ``[I, W_l]``."""
    size = ring.shape[1]
    return ring[:, (base + jnp.arange(size - 1)) % size]


def _forward_fill(has: jax.Array, value: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per row, the position of the newest sample at or before each position (-1: none) and its value
    (``value``'s first entry where none)."""
    last = jax.lax.cummax(jnp.where(has, jnp.arange(has.shape[1])[None, :], -1), axis=1)
    return last, jnp.take_along_axis(value, jnp.maximum(last, 0), axis=1)


def window_means(hist: History, rec: Received, t0: jax.Array, length: int, init: jax.Array, block: int,
                 points: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    """``(means [length / block, I], values [len(points), I])``: the block means of :func:`window`'s
    reconstruction on ``t0 - length .. t0 - 1`` and its values at ``points`` (offsets from the end, -1 the
    last slot, each ``>= -length``), without making the window; equal to them but for float rounding.

    The reconstruction is linear between neighbouring samples, so a block's sum is the sums of the
    segments (predecessor, sample] that end in it plus a partial segment at each of its edges: one
    forward fill of the sample positions gives each sample its predecessor, and at a block's end the next
    sample is the first sample of a later block. Past the newest sample the sums are the extrapolated
    line's, in closed form. Every sum is taken relative to the newest value, so that float32 keeps it small.
    """
    num_joints, size = hist.stamp.shape
    w_l = size - 1
    if length % block or not 0 < length <= w_l:
        raise ValueError(f"window_means: length {length} must be a multiple of block={block} in 1..{w_l}")
    if any(not -length <= p <= -1 for p in points):
        raise ValueError(f"window_means: points {points} must lie in -{length}..-1")
    start, n_blk = w_l - length, length // block
    base = t0 - w_l  # the absolute slot of position 0
    grid = base + jnp.arange(w_l)
    val = _in_window_order(hist.value, base)
    has = (_in_window_order(hist.stamp, base) == grid[None, :]) & (grid[None, :] >= 0)
    pos = jnp.arange(w_l)
    last, last_val = _forward_fill(has, val)  # the newest sample at or before each slot, and its value
    newest = last[:, -1]
    at = lambda a, i: jnp.take_along_axis(a, jnp.maximum(i, 0), axis=1)  # noqa: E731
    ref = jnp.where(newest >= 0, last_val[:, -1], extrapolate(rec, t0 - 1, init)[0])
    rel = val - ref[:, None]
    has_anchor = hist.anchor_stamp >= 0
    anchor_q = jnp.where(has_anchor, hist.anchor_stamp - base, -1)[:, None]
    anchor_v = (hist.anchor_value - ref)[:, None]

    def start_of(a, v_a, v_b):
        """A segment's start for the newest sample ``a`` before it (-1: none): that sample, else the anchor,
        else the segment's end (a hold)."""
        q = jnp.where(a >= 0, a, anchor_q)
        return q, jnp.where(a >= 0, v_a, jnp.where(has_anchor[:, None], anchor_v, v_b))

    # every sample's segment (predecessor, sample], from `start` on, summed per block
    shift = lambda a, first: jnp.concatenate([jnp.full((num_joints, 1), first, a.dtype), a[:, :-1]], axis=1)  # noqa: E731
    prev = shift(last, -1)
    q, vq = start_of(prev, shift(last_val, 0) - ref[:, None], rel)
    seg = jnp.where(has, _segment_sums(q, vq, pos[None, :], rel, jnp.maximum(q + 1, start), pos[None, :]), 0.0)
    sums = jnp.sum(seg[:, start:].reshape(num_joints, n_blk, block), axis=-1)

    # the partial segment at each block's end e: after the newest sample at or before e, up to e
    firsts = jnp.min(jnp.where(has, pos[None, :], w_l)[:, start:].reshape(num_joints, n_blk, block), axis=-1)
    later = jax.lax.cummin(firsts, axis=1, reverse=True)  # the first sample in block j or later
    nxt = jnp.concatenate([later[:, 1:], jnp.full((num_joints, 1), w_l, jnp.int32)], axis=1)  # after e
    e = jnp.broadcast_to(start + block * (jnp.arange(n_blk) + 1) - 1, (num_joints, n_blk))
    a = at(last, e)
    q, vq = start_of(a, at(rel, a), at(rel, jnp.minimum(nxt, w_l - 1)))
    lo = jnp.maximum(a + 1, start)
    edge = jnp.where(nxt < w_l, _segment_sums(q, vq, nxt, at(rel, jnp.minimum(nxt, w_l - 1)), lo, e),
                     _line_sums(rec, init, ref, base + lo, jnp.maximum(e - lo + 1, 0)))
    edge_before = jnp.concatenate([jnp.zeros((num_joints, 1), rel.dtype), edge[:, :-1]], axis=1)
    means = (sums + edge - edge_before) / block + ref[:, None]

    # the values at the points, from the newest sample at or before and the first after (in the last slots)
    p = jnp.broadcast_to(w_l + jnp.asarray(points, jnp.int32), (num_joints, len(points)))
    tail = -min(points, default=-1)
    t_pos = pos[w_l - tail:]
    after = (t_pos[None, None, :] > p[:, :, None]) & has[:, None, w_l - tail:]
    nxt_p = jnp.min(jnp.where(after, t_pos[None, None, :], w_l), axis=-1)
    a = at(last, p)
    vb = at(rel, jnp.minimum(nxt_p, w_l - 1))
    q, vq = start_of(a, at(rel, a), vb)
    interp = vq + (vb - vq) * (p - q).astype(rel.dtype) / jnp.maximum(nxt_p - q, 1).astype(rel.dtype)
    line = _line_sums(rec, init, ref, base + p, jnp.ones_like(p))
    values = jnp.where(a == p, vq, jnp.where(nxt_p < w_l, interp, line)) + ref[:, None]
    return means.T, values.T
