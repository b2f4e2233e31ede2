"""The attention model's inputs straight from the server's ring, without the window: the block means of the
reconstruction (``informer.decimate`` of ``reconstruction.window``) and its values at a few slots (the
mixture's experts read four), by sums over the received samples' segments.

The reconstruction is linear between neighbouring samples, so the sum of the window over a block is the
sum of whole segments that end in it plus partial segments at its two edges. One forward fill of the
sample positions gives each sample its predecessor; the segments' sums are added per block; the edges
need the neighbours only at the block boundaries, where the next sample is the first one of a later
block. Sums are taken relative to the newest value, so that float32 keeps them small.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from xsys_jax.system import reconstruction as R


def _line(rec: R.Received, init, ref, t_lo, n):
    """Sum over ``n`` slots from absolute slot ``t_lo`` (``[I, K]``) of the extrapolated line, less
    ``n * ref``."""
    c = lambda a: a[:, None]  # noqa: E731
    has1, has2 = c(rec.s1 >= 0), c(rec.s2 >= 0)
    slope = jnp.where(has2, c(rec.v1 - rec.v2) / c(jnp.maximum(rec.s1 - rec.s2, 1)).astype(rec.v1.dtype), 0.0)
    base = jnp.where(has1, c(rec.v1), c(init)) - c(ref)
    slope = jnp.where(has1, slope, 0.0)
    off = n * (t_lo - jnp.where(has1, c(rec.s1), 0)) + n * (n - 1) // 2  # sum of (t - s1), exact in int32
    return n.astype(ref.dtype) * base + slope * off.astype(ref.dtype)


def _segment(q, vq, b, vb, lo, hi):
    """Sum over slots ``lo..hi`` (n = hi - lo + 1 >= 0) of the line from ``(q, vq)`` to ``(b, vb)``."""
    n = jnp.maximum(hi - lo + 1, 0)
    off = n * (lo - q) + n * (n - 1) // 2
    span = jnp.maximum(b - q, 1).astype(vq.dtype)
    return n.astype(vq.dtype) * vq + (vb - vq) * off.astype(vq.dtype) / span


def inputs(hist: R.History, rec: R.Received, t0, length: int, init, token_slots: int, points):
    """``(token means [length / token_slots, I], values [len(points), I])`` of the reconstruction on
    ``t0 - length .. t0 - 1``; ``points`` are offsets from its end (-1 = the last slot)."""
    num_joints, size = hist.stamp.shape
    w_l = size - 1
    start = w_l - length
    n_tok = length // token_slots
    base = t0 - w_l  # the absolute slot of position 0
    grid = base + jnp.arange(w_l)
    entries = grid % size
    st = hist.stamp[:, entries]
    val = hist.value[:, entries]
    pos = jnp.arange(w_l)
    has = (st == grid[None, :]) & (grid[None, :] >= 0)
    last = jax.lax.cummax(jnp.where(has, pos[None, :], -1), axis=1)  # [I, W]: newest sample at or before
    newest = last[:, -1]
    take = lambda a, i: jnp.take_along_axis(a, jnp.maximum(i, 0)[:, None], axis=1)[:, 0]  # noqa: E731
    ref = jnp.where(newest >= 0, take(val, newest), R.extrapolate(rec, t0 - 1, init)[0])
    rel = val - ref[:, None]
    has_anchor = hist.anchor_stamp >= 0
    anchor_q = jnp.where(has_anchor, hist.anchor_stamp - base, -1)
    anchor_v = hist.anchor_value - ref

    # each sample's segment (predecessor, sample], from `start` on
    prev = jnp.concatenate([jnp.full((num_joints, 1), -1, jnp.int32), last[:, :-1]], axis=1)
    prev_v = jnp.take_along_axis(rel, jnp.maximum(prev, 0), axis=1)
    q = jnp.where(prev >= 0, prev, anchor_q[:, None])
    vq = jnp.where(prev >= 0, prev_v, jnp.where(has_anchor[:, None], anchor_v[:, None], rel))
    seg = _segment(q, vq, pos[None, :], rel, jnp.maximum(q + 1, start), pos[None, :])
    seg = jnp.where(has, seg, 0.0)[:, start:]
    block = jnp.sum(seg.reshape(num_joints, n_tok, token_slots), axis=-1)  # [I, T]

    # the partial segment at each block's end: slots (newest sample at or before e, e], e = its last slot
    firsts = jnp.min(jnp.where(has, pos[None, :], w_l)[:, start:].reshape(num_joints, n_tok, token_slots), axis=-1)
    after = jax.lax.cummin(firsts, axis=1, reverse=True)  # [I, T]: first sample in block j or later
    e = start + (jnp.arange(n_tok) + 1) * token_slots - 1  # [T]
    nxt = jnp.concatenate([after[:, 1:], jnp.full((num_joints, 1), w_l, jnp.int32)], axis=1)  # first sample > e
    edge = _partial(rel, last, e[None, :], nxt, anchor_q, anchor_v, has_anchor, rec, init, ref, base, start)
    edge_before = jnp.concatenate([jnp.zeros((num_joints, 1), rel.dtype), edge[:, :-1]], axis=1)
    tokens = (block + edge - edge_before) / token_slots + ref[:, None]

    # values at the points: r(p) by the newest sample at or before and the first after
    p = w_l + jnp.asarray(points)  # [P]
    tail = -min(points)  # the next sample after any point lies in the last `tail` slots
    t_pos = pos[w_l - tail:]
    cand = jnp.where(has[:, None, w_l - tail:] & (t_pos[None, None, :] > p[None, :, None]), t_pos[None, None, :], w_l)
    nxt_p = jnp.min(cand, axis=-1)  # [I, P]
    vals = _value(rel, last, p[None, :], nxt_p, anchor_q, anchor_v, has_anchor, rec, init, ref, base) + ref[:, None]
    return tokens.T, vals.T


def _neighbours(rel, last, e, nxt, anchor_q, anchor_v, has_anchor):
    a = jnp.take_along_axis(last, jnp.broadcast_to(e, (last.shape[0], e.shape[-1])), axis=1)  # newest <= e
    va = jnp.take_along_axis(rel, jnp.maximum(a, 0), axis=1)
    vb = jnp.take_along_axis(rel, jnp.minimum(nxt, rel.shape[1] - 1), axis=1)
    q = jnp.where(a >= 0, a, anchor_q[:, None])
    vq = jnp.where(a >= 0, va, jnp.where(has_anchor[:, None], anchor_v[:, None], vb))
    return a, q, vq, vb


def _partial(rel, last, e, nxt, anchor_q, anchor_v, has_anchor, rec, init, ref, base, start):
    """Sum of the reconstruction over the slots after the newest sample at or before ``e`` up to ``e``
    (from ``start`` on), less ``ref`` each."""
    w_l = rel.shape[1]
    a, q, vq, vb = _neighbours(rel, last, e, nxt, anchor_q, anchor_v, has_anchor)
    lo = jnp.maximum(a + 1, start)
    interp = _segment(q, vq, nxt, vb, lo, e)
    n = jnp.maximum(e - lo + 1, 0)
    line = _line(rec, init, ref, base + lo, n)
    return jnp.where(nxt < w_l, interp, line)


def _value(rel, last, p, nxt, anchor_q, anchor_v, has_anchor, rec, init, ref, base):
    w_l = rel.shape[1]
    a, q, vq, vb = _neighbours(rel, last, p, nxt, anchor_q, anchor_v, has_anchor)
    at = a == p
    interp = vq + (vb - vq) * (p - q).astype(rel.dtype) / jnp.maximum(nxt - q, 1).astype(rel.dtype)
    line = _line(rec, init, ref, base + jnp.broadcast_to(p, a.shape), jnp.ones(a.shape, jnp.int32))
    return jnp.where(at, vq, jnp.where(nxt < w_l, interp, line))
