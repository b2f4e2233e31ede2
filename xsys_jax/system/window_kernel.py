"""The window's block means and values at a few slots (:func:`reconstruction.window_means`) as one Pallas
kernel, for the attention predictor's pipeline on a GPU.

At every predicting slot the attention predictor reads, per episode and joint, the block means of the
reconstructed window and its values at the model's points. XLA computes them from the history ring as a
chain of fusions over the whole ring, one of them a ``cummax`` (``results/bench/NOTES.md``); here they are
one kernel, one program per episode and joint, reading that joint's ring once. It computes what
:func:`reconstruction.window_means` computes, by the same segment sums, to float32 rounding.

How it differs in form, not in value:

* the window is laid out in blocks, ``[NB, L]`` (block count and block length each padded to a power of
  two), and read from the ring by gathered loads, so a block's sum is a row's;
* the forward fill of sample positions (XLA's path: a ``cummax``, which Triton lacks) goes through the
  samples' ranks: a ``cumsum`` counts the samples at or before each position, each sample's position is
  stored at its rank in a scratch output, and after a barrier the newest sample at or before a position,
  a sample's predecessor and the first sample after a block's end are loads at ranks ``count``,
  ``count - 1`` and ``count + 1``; the counts at the blocks' ends and at the points are loads from a
  second scratch output;
* the previous block's edge sum is a masked reduction over an ``[NB, NB]`` tile, in place of a shift.

:data:`ENABLED` says whether :meth:`xsys_jax.system.pipeline.Pipeline.build` uses it (None: on one GPU).
On the CPU the kernel runs only through Pallas's interpreter (``interpret=True``), which the tests use to
check it. It defines no gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from xsys_jax.system import reconstruction

__all__ = ["ENABLED", "enabled", "window_means"]

ENABLED: bool | None = False  # None: the kernel on one GPU; read when a pipeline is built
_WARPS = 4  # warps a program (Triton's default; results/bench/attention-kernels/kernels_ab.py times 1-8)


def enabled() -> bool:
    """Whether :meth:`xsys_jax.system.pipeline.Pipeline.build` uses the kernel by default: :data:`ENABLED`,
    or where it is None, one GPU."""
    if ENABLED is None:
        return jax.default_backend() == "gpu" and jax.device_count() == 1
    return bool(ENABLED)


def _p2(n: int) -> int:
    return 1 << max(int(n) - 1, 0).bit_length()


def _make_kernel(w_l: int, length: int, block: int, points: tuple[int, ...], nb: int, lanes: int, n_pre: int,
                 n_out: int, n_rank: int, interpret: bool):
    size = w_l + 1
    start, n_blk = w_l - length, length // block

    def kernel(stamp_ref, value_ref, ints_ref, floats_ref, means_ref, values_ref, rank_ref, count_ref):
        j = pl.program_id(0)
        a_st, s1, s2, t0 = (ints_ref[j, c] for c in range(4))
        a_v, v1, v2, init = (floats_ref[j, c] for c in range(4))
        base = t0 - w_l  # the absolute slot of window position 0

        r0 = jax.lax.rem(base, size)
        r0 = jnp.where(r0 < 0, r0 + size, r0)  # the ring entry of window position 0

        def entry(pos):  # the ring entry of window position pos (0 <= pos < size)
            r = r0 + pos
            return jnp.where(r >= size, r - size, r)

        def value_at(pos):  # the ring's value at window position pos, pos clamped into the window
            return value_ref[j, entry(jnp.clip(pos, 0, w_l - 1))]

        def samples(pos, valid):
            return valid & (stamp_ref[j, entry(jnp.where(valid, pos, 0))] == base + pos) & (base + pos >= 0)

        # the window in blocks: row k, lane l is position start + k * block + l
        kk = jax.lax.broadcasted_iota(jnp.int32, (nb, lanes), 0)
        pos = start + kk * block + jax.lax.broadcasted_iota(jnp.int32, (nb, lanes), 1)
        valid = (kk < n_blk) & (jax.lax.broadcasted_iota(jnp.int32, (nb, lanes), 1) < block)
        has = samples(pos, valid)
        val = value_at(pos)
        pre_last = jnp.int32(-1)  # the newest sample before the window's start
        if n_pre:
            q = jax.lax.iota(jnp.int32, n_pre)
            pre_last = jnp.max(jnp.where(samples(q, q < start), q, -1))
        # each sample's rank in the window (1 the oldest), and the r-th sample's position at rank_ref[j, r - 1]
        # the samples at or before each position: along its block, plus the blocks before
        along = jnp.cumsum(has.astype(jnp.int32), axis=1)
        per_block = jnp.sum(has.astype(jnp.int32), axis=1)
        count = along + (jnp.cumsum(per_block) - per_block).reshape(nb, 1)
        flat = kk * lanes + jax.lax.broadcasted_iota(jnp.int32, (nb, lanes), 1)
        count_ref[j, flat] = count
        # the masked-off lanes aim at entries of their own past the ranks: Pallas's interpreter writes them,
        # a GPU does not (its scratch has no such entries)
        pl_triton.store(rank_ref.at[j, jnp.where(has, count - 1, n_rank + flat)], pos, mask=has)
        if not interpret:
            pl_triton.debug_barrier()  # every thread of the program sees every count and rank written

        def sample(r):  # the position of the r-th sample, the newest before the window for r < 1
            return jnp.where(r >= 1, rank_ref[j, jnp.clip(r - 1, 0, n_rank - 1)], pre_last)

        total = jnp.sum(per_block)
        last = sample(count)  # the newest sample at or before each position
        prev = sample(count - 1)  # a sample's predecessor (where has)
        newest = sample(total)

        # extrapolate's line through the two newest samples, and sums along it
        has1 = s1 >= 0
        slope = jnp.where(has1 & (s2 >= 0), (v1 - v2) / jnp.maximum(s1 - s2, 1).astype(jnp.float32), 0.0)
        line_at = lambda t: jnp.where(has1, v1 + slope * (t - s1).astype(jnp.float32), init)  # noqa: E731
        ref = jnp.where(newest >= 0, value_at(newest), line_at(t0 - 1))

        def line_sums(t_lo, n):
            offsets = n * (t_lo - jnp.where(has1, s1, 0)) + n * (n - 1) // 2
            return n.astype(jnp.float32) * (jnp.where(has1, v1, init) - ref) + slope * offsets.astype(jnp.float32)

        rel = val - ref
        has_anchor = a_st >= 0
        anchor_q = jnp.where(has_anchor, a_st - base, -1)
        anchor_v = a_v - ref

        def start_of(a, v_a, v_b):
            q = jnp.where(a >= 0, a, anchor_q)
            return q, jnp.where(a >= 0, v_a, jnp.where(has_anchor, anchor_v, v_b))

        # every sample's segment (predecessor, sample], from `start` on, summed per block
        q, vq = start_of(prev, value_at(prev) - ref, rel)
        seg = reconstruction._segment_sums(q, vq, pos, rel, jnp.maximum(q + 1, start), pos)
        sums = jnp.sum(jnp.where(has, seg, 0.0), axis=1)  # [NB]

        # the partial segment at each block's end e: after the newest sample at or before e, up to e
        at_end = count_ref[j, jax.lax.iota(jnp.int32, nb) * lanes + block - 1]  # [NB], the samples up to each block's end
        a = sample(at_end)
        nxt = jnp.where(at_end < total, sample(at_end + 1), w_l)  # the first sample after it
        e = start + block * (jax.lax.iota(jnp.int32, nb) + 1) - 1
        v_n = value_at(nxt) - ref
        q, vq = start_of(a, value_at(a) - ref, v_n)
        lo = jnp.maximum(a + 1, start)
        edge = jnp.where(nxt < w_l, reconstruction._segment_sums(q, vq, nxt, v_n, lo, e),
                         line_sums(base + lo, jnp.maximum(e - lo + 1, 0)))
        row = jax.lax.broadcasted_iota(jnp.int32, (nb, nb), 0)
        col = jax.lax.broadcasted_iota(jnp.int32, (nb, nb), 1)
        edge_before = jnp.sum(jnp.where(col == row - 1, edge.reshape(1, nb), 0.0), axis=1)
        means_ref[j, :] = (sums + edge - edge_before) / block + ref

        # the values at the points, from the newest sample at or before and the first after
        out = jnp.zeros((n_out,), jnp.float32)
        for i, point in enumerate(points):
            p = w_l + point
            at_p = count_ref[j, (p - start) // block * lanes + (p - start) % block]
            a = sample(at_p)
            nxt_p = jnp.where(at_p < total, sample(at_p + 1), w_l)
            vb = value_at(nxt_p) - ref
            q, vq = start_of(a, value_at(a) - ref, vb)
            interp = vq + (vb - vq) * (p - q).astype(jnp.float32) / jnp.maximum(nxt_p - q, 1).astype(jnp.float32)
            v = jnp.where(a == p, vq, jnp.where(nxt_p < w_l, interp, line_sums(base + p, jnp.int32(1)))) + ref
            out = jnp.where(jax.lax.iota(jnp.int32, n_out) == i, v, out)
        values_ref[j, :] = out

    return kernel


def window_means(hist: reconstruction.History, rec: reconstruction.Received, t0: jax.Array, length: int,
                 init: jax.Array, block: int, points: tuple[int, ...],
                 interpret: bool | None = None) -> tuple[jax.Array, jax.Array]:
    """:func:`reconstruction.window_means` by the kernel: ``(means [length / block, I], values
    [len(points), I])``, one program per joint (leading axes, vmapped, add programs). ``interpret``:
    through Pallas's interpreter (None: off a GPU)."""
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    num_joints, size = hist.stamp.shape
    w_l = size - 1
    if length % block or not 0 < length <= w_l:
        raise ValueError(f"window_means: length {length} must be a multiple of block={block} in 1..{w_l}")
    if not points or any(not -length <= p <= -1 for p in points):
        raise ValueError(f"window_means: points {points} must be given and lie in -{length}..-1")
    points = tuple(int(p) for p in points)
    nb, lanes, n_out = _p2(length // block), _p2(block), _p2(len(points))
    start = w_l - length
    n_pre = _p2(start) if start else 0
    t = jnp.broadcast_to(jnp.asarray(t0, jnp.int32), (num_joints,))
    ints = jnp.stack([hist.anchor_stamp, rec.s1, rec.s2, t], axis=1).astype(jnp.int32)
    floats = jnp.stack([hist.anchor_value, rec.v1, rec.v2, jnp.asarray(init, jnp.float32)], axis=1)
    n_rank = _p2(length)
    means, values, _, _ = pl.pallas_call(
        _make_kernel(w_l, length, block, points, nb, lanes, n_pre, n_out, n_rank, interpret), grid=(num_joints,),
        out_shape=[jax.ShapeDtypeStruct((num_joints, nb), jnp.float32),
                   jax.ShapeDtypeStruct((num_joints, n_out), jnp.float32),
                   # scratch: the samples' positions by rank, the counts by position
                   jax.ShapeDtypeStruct((num_joints, n_rank + (nb * lanes if interpret else 0)), jnp.int32),
                   jax.ShapeDtypeStruct((num_joints, nb * lanes), jnp.int32)],
        interpret=interpret, compiler_params=pl_triton.CompilerParams(num_warps=_WARPS))(
        hist.stamp, hist.value.astype(jnp.float32), ints, floats.astype(jnp.float32))
    return means[:, :length // block].T, values[:, :len(points)].T
