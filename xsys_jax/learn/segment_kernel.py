"""A training segment's slots as one Pallas kernel per episode, for the rollout on a GPU.

On a GPU a slot step of the learner's rollout is a chain of about a dozen small kernels, each waiting
for the one before, so a segment of ``L`` slots costs ``L`` times that chain's latency however few
episodes run (``results/bench/NOTES.md``). :func:`scan` runs the same slots as one kernel: one program
per episode (and seed, under ``vmap``) loops over the segment's slots with the episode's whole state in
the loop's carry, and writes each slot's outputs.

It computes :func:`xsys_jax.system.pipeline.step` of the learner's pipeline where that pipeline is the
policy scheduler (:func:`xsys_jax.learn.policy.policy_scheduler`, the two-branch network with the send
state), a line predictor (``linear`` or ``hold``) and the double-integrator twin (:func:`fits`). What it
computes differently:

- the policy's send uniforms (of :func:`xsys_jax.learn.rl.sample_action`) are drawn before the kernel
  from the same keys, with each slot's key of the horizon bins;
- the horizon head, its bins' Gumbel noise and their picks run only in decision slots where a joint sends
  (under ``lax.cond``); elsewhere the bins are zeros, which nothing reads. The noise is drawn there from
  the bins' key by :func:`_gumbel`, the arithmetic of ``jax.random.gumbel`` under the threefry key
  :func:`enabled` requires;
- the display (step 6) is a selection over the twin's angles at refresh slots, made after the kernel
  (:func:`_display`);
- the policy's forward pass sums broadcast products (as :mod:`xsys_jax.learn.policy_kernel` does) and
  the first-order pose error sums the Jacobian's products elementwise: they differ from XLA's matrix
  products by float32 rounding. Every other value is the same arithmetic as the step's.

The kernel's per-slot inputs (the normalised base state, the Jacobian, the uniforms and keys) are made
before it;
where a segment's would pass :data:`MAX_CHUNK_BYTES`, it runs as several calls over chunks of its slots,
the state carried from one to the next.

Triton's kernels take no slices, concatenations or gathers, so joints are padded to a power of two, each
ring of in-flight packets to one (with the two newest received samples beside it), and picks are masked
reductions. :data:`ENABLED` is None: the kernel runs on a GPU where one device is visible and the slot
scan elsewhere; True forces the kernel (through Pallas's interpreter off a GPU, as the tests run it),
False the scan. Either way the kernel runs only where JAX's keys are threefry's, split and drawn as
``jax_threefry_partitionable`` does, with the "low" Gumbel mode (JAX's defaults): the draws it makes are
theirs.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from xsys_jax.learn import policy as pol, rl
from xsys_jax.learn.policy_kernel import _pad, _pow2, on_one_gpu, padded_weights
from xsys_jax.system import kpi, network, pipeline as P, prediction, reconstruction, scheduling, twin

__all__ = ["ENABLED", "enabled", "fits", "scan"]

ENABLED: bool | None = None  # None: on one GPU (enabled); read when the rollout is traced
_WARPS = 1  # per program: the fastest of 1, 2, 4 and 8 (results/bench/segment-kernel/README.md)


def enabled() -> bool:
    """Whether :func:`scan` replaces the slot scan: :data:`ENABLED`, or where it is None, on a GPU where
    one device is visible (:func:`~xsys_jax.learn.policy_kernel.on_one_gpu`); never where the keys are
    not the threefry keys whose draws :func:`_gumbel` repeats."""
    threefry = (jax.config.jax_default_prng_impl == "threefry2x32" and jax.config.jax_threefry_partitionable
                and not getattr(jax.config, "jax_high_dynamic_range_gumbel", False))
    return threefry and (on_one_gpu() if ENABLED is None else bool(ENABLED))


def fits(learner) -> bool:
    """Whether the kernel computes this learner's slot step (see the module docstring)."""
    pipe, prog = learner.pipe, learner.program
    return (pipe.predictor.name in ("linear", "hold") and not pipe.predictor.needs_window
            and pipe.twin.name == "double_integrator" and pipe.scheduler.name == "cppo"
            and prog.two_branch and prog.send_state and len(learner.pcfg.hidden) == 2)


# row indices of the packed carry
_I_ROWS = ("s1", "s2", "count", "horizon", "last_slot", "sched_horizon", "prev_slot", "packets", "t1",
           "clipped", "overwrites")
_F_ROWS = ("v1", "v2", "base", "origin", "slope", "theta", "omega", "u", "target", "last_value", "prev_value",
           "init")
_OUT_I = ("send", "horizon", "count", "last_slot", "sched_horizon", "prev_slot")
_OUT_F = ("theta", "target", "forecast", "last_value", "prev_value")


def _rows(names):
    return _pow2(len(names))


def _pack(vectors: dict, names, n_pad: int, dtype) -> jax.Array:
    """``{name: [E, I] or [E]}`` -> ``[E, R, n_pad]`` (a scalar fills its row)."""
    rows = []
    for name in names:
        v = jnp.asarray(vectors[name], dtype)
        v = jnp.broadcast_to(v[:, None], (v.shape[0], n_pad)) if v.ndim == 1 else _pad(v, (v.shape[0], n_pad))
        rows.append(v)
    out = jnp.stack(rows, axis=1)
    return _pad(out, (out.shape[0], _rows(names), n_pad))


def _kernel_fn(learner, n_pad: int, cap: int, cap_pad: int, length: int, dims):
    """The kernel body for one episode: refs as :func:`scan` lays them out."""
    pipe, prog, scfg, pcfg = learner.pipe, learner.program, learner.system, learner.pcfg
    n_j, h, n_b = pcfg.num_joints, scfg.h, pcfg.num_bins
    d_base = pcfg.state_dim - 3 * n_j
    slot_s = pipe.slot_s
    linear = pipe.predictor.name == "linear"
    trigger = pcfg.trigger_index >= 0
    d_pad, h_pad = dims["d"], dims["nh"]

    def kernel(which_ref, greedy_ref, sys_ref, start_ref, base_ref, jac_ref, w_ref, q_ref, zeta_ref, uloss_ref,
               usend_ref, kbin_ref, ci_ref, cf_ref, qi_ref, qv_ref,
               w1, b1, w2, b2, ws1, bs1, wh1, bh1, ws2, bs2, wh2, bh2,
               oci_ref, ocf_ref, oqi_ref, oqv_ref, *outs):
        out_i, out_f = outs[: len(_OUT_I)], outs[len(_OUT_I):]
        lane = jnp.arange(n_pad)
        col = jnp.arange(cap_pad)[None, :]
        feat = jnp.arange(d_pad)
        which = jnp.max(which_ref[...])
        greedy = jnp.max(greedy_ref[...]) > 0
        start = jnp.max(start_ref[...])
        sysv = sys_ref[...]
        pick = lambda k: jnp.sum(jnp.where(jnp.arange(sysv.shape[0]) == k, sysv, 0.0))  # noqa: E731
        d_mean, d_std, loss_p, kp, kd = (pick(k) for k in range(5))

        def row(ref, k):
            return jnp.sum(ref[pl.ds(k, 1), :], axis=0)

        def at(ref, i):  # slot i's [n] or [n, m] input
            return jnp.sum(ref[pl.ds(i, 1)], axis=0)

        def net(ref):  # the policy's layer, of the episode's policy
            return jnp.sum(ref[pl.ds(which, 1)], axis=0)

        def dense(x, w, b):
            return jnp.sum(x[:, None] * net(w), axis=0) + net(b)

        def spread(v, offset):  # v [n_pad] into features offset .. offset + n - 1 of a [d_pad] vector
            hit = (feat[None, :] == (lane[:, None] + offset)) & (lane[:, None] < n_j)
            return jnp.sum(jnp.where(hit, v[:, None], 0.0), axis=0)

        ci = {name: row(ci_ref, k) for k, name in enumerate(_I_ROWS)}
        cf = {name: row(cf_ref, k) for k, name in enumerate(_F_ROWS)}
        init_q = cf.pop("init")
        valid = jnp.sum(qi_ref[pl.ds(0, 1)], axis=0) > 0
        stamp = jnp.sum(qi_ref[pl.ds(1, 1)], axis=0)
        arrival = jnp.sum(qi_ref[pl.ds(2, 1)], axis=0)
        value = qv_ref[...]
        state0 = (ci, cf, valid, stamp, arrival, value)

        def body(i, state):
            ci, cf, valid, stamp, arrival, value = state
            ci, cf = dict(ci), dict(cf)
            t = start + i
            # 1. delivery, and the two newest samples by stamp (pipeline.step, reconstruction.receive)
            arrived = valid & (arrival == t)
            valid = valid & ~arrived
            cand_s = jnp.where(col < cap, jnp.where(arrived, stamp, -1),
                               jnp.where(col == cap, ci["s1"][:, None], jnp.where(col == cap + 1, ci["s2"][:, None], -3)))
            cand_v = jnp.where(col < cap, value,
                               jnp.where(col == cap, cf["v1"][:, None], jnp.where(col == cap + 1, cf["v2"][:, None], 0.0)))
            i1 = jnp.argmax(cand_s, axis=1)
            first = col == i1[:, None]
            i2 = jnp.argmax(jnp.where(first, -2, cand_s), axis=1)
            second = col == i2[:, None]
            ci["s1"], ci["s2"] = (jnp.max(jnp.where(m, cand_s, -3), axis=1) for m in (first, second))
            cf["v1"], cf["v2"] = (jnp.max(jnp.where(m, cand_v, -jnp.inf), axis=1) for m in (first, second))
            ci["count"] = ci["count"] + jnp.sum(arrived.astype(jnp.int32), axis=1)
            # 2. prediction (prediction.linear / hold)
            s1, v1 = ci["s1"], cf["v1"]
            has1 = s1 >= 0
            if linear:
                slope = jnp.where(ci["s2"] >= 0, (v1 - cf["v2"]) / jnp.maximum(s1 - ci["s2"], 1).astype(jnp.float32), 0.0)
                t_abs = jnp.maximum(s1, 0)
                base = jnp.where(has1, v1 + slope * (t_abs - s1).astype(jnp.float32), init_q)
                new = (base, t_abs.astype(jnp.float32), jnp.where(has1, slope, 0.0))
            else:
                base = jnp.where(has1, v1, init_q)
                new = (base, jnp.zeros_like(base), jnp.zeros_like(base))
            now = (t % scfg.predict_every) == 0
            for name, v in zip(("base", "origin", "slope"), new):
                cf[name] = jnp.where(now, v, cf[name])
            ci["t1"] = jnp.where(now, t, ci["t1"])
            # 3. decision (policy.policy_scheduler's act)
            last_slot, last_value, prev_slot, prev_value = ci["last_slot"], cf["last_value"], ci["prev_slot"], cf["prev_value"]
            for name, v in zip(_OUT_I[3:], (last_slot, ci["sched_horizon"], prev_slot)):
                out_i[_OUT_I.index(name)][pl.ds(i, 1), :] = v[None, :]
            for name, v in zip(_OUT_F[3:], (last_value, prev_value)):
                out_f[_OUT_F.index(name)][pl.ds(i, 1), :] = v[None, :]
            q = at(q_ref, i)
            age = (t - last_slot).astype(jnp.float32) / float(h)
            age = jnp.where(last_slot < 0, 1.0, jnp.clip(age, 0.0, 1.0))
            gap = jnp.maximum(last_slot - prev_slot, 1).astype(jnp.float32)
            slope_s = jnp.where(prev_slot >= 0, (last_value - prev_value) / gap, 0.0)
            d = q - (last_value + slope_s * (t - jnp.maximum(last_slot, 0)).astype(jnp.float32))
            dev = jnp.abs(d)
            log_dev = jnp.log10((dev + pol._DEVIATION_FLOOR) / prog.deviation_scale_rad)
            share = at(w_ref, i) * dev
            dx = jnp.sum(at(jac_ref, i) * d[None, :], axis=1)  # [rows]: J d
            rows = jnp.arange(dx.shape[0])
            norm = lambda m: jnp.sqrt(jnp.sum(jnp.where(m, dx * dx, 0.0)))  # noqa: E731
            pose = scfg.omega_pos * norm(rows < 3) + 0.5 * scfg.omega_rot * norm((rows >= 3) & (rows < 6))
            u_feat = jnp.log10((jnp.minimum(pose, share / scheduling.POSE_TRIGGER_SHARE) + pol._SHARE_FLOOR)
                               / prog.init_threshold)
            x = (at(base_ref, i) + spread(age, d_base) + spread(log_dev, d_base + n_j)
                 + spread(u_feat, d_base + 2 * n_j))
            f = jnp.tanh(dense(x, w1, b1))
            f = jnp.tanh(dense(f, w2, b2))
            send_out = dense(jnp.tanh(dense(f, ws1, bs1)), ws2, bs2)
            send_logits = pcfg.sharpness * (u_feat - send_out) if trigger else send_out
            sampled = at(usend_ref, i) < jax.nn.sigmoid(send_logits)
            send = jnp.where(greedy, send_logits > 0, sampled) & (lane < n_j)

            def bins():  # a horizon is drawn only with a packet: the branch runs in slots where a joint sends
                horizon_out = dense(jnp.tanh(dense(f, wh1, bh1)), wh2, bh2)
                kb = at(kbin_ref, i)  # the bins' key in lanes 0 and 1
                k1, k2 = (jnp.sum(jnp.where(lane == k, kb, jnp.uint32(0))) for k in (0, 1))
                noisy = horizon_out + _gumbel(k1, k2, h_pad)  # lane j NB + b: joint j's bin b
                slot_h = jnp.arange(h_pad)
                b = jnp.zeros((n_pad,), jnp.int32)
                for j in range(n_j):
                    seg = (slot_h >= j * n_b) & (slot_h < (j + 1) * n_b)
                    bj = jnp.where(greedy, jnp.argmax(jnp.where(seg, horizon_out, -jnp.inf)),
                                   jnp.argmax(jnp.where(seg, noisy, -jnp.inf))).astype(jnp.int32) - j * n_b
                    b = jnp.where(lane == j, bj, b)
                return b

            sending = jnp.max(jnp.where(send & ((t % scfg.decide_every) == 0), 1, 0)) > 0
            b = jax.lax.cond(sending, bins, lambda: jnp.zeros((n_pad,), jnp.int32))
            z_new = jnp.clip(_round_half_even((b.astype(jnp.float32) + 1.0) * (float(h) / float(n_b))), 1, h)
            z_new = z_new.astype(jnp.int32)  # rl.bin_to_horizon
            z = jnp.where(send, z_new, ci["sched_horizon"])
            decide = (t % scfg.decide_every) == 0
            send = send & decide
            ci["sched_horizon"] = jnp.where(decide, z, ci["sched_horizon"])
            horizon = jnp.clip(jnp.where(decide, z, ci["horizon"]), 1, scfg.h)
            ci["last_slot"] = jnp.where(send, t, last_slot)
            cf["last_value"] = jnp.where(send, q, last_value)
            ci["prev_slot"] = jnp.where(send, last_slot, prev_slot)
            cf["prev_value"] = jnp.where(send, last_value, prev_value)
            ci["horizon"] = horizon
            # 4. network (network.delays, network.enqueue)
            raw = jnp.floor(d_mean + d_std * at(zeta_ref, i) + 0.5)
            delay = jnp.clip(raw, 1, cap - 1).astype(jnp.int32)
            clipped = raw > cap - 1
            lost = at(uloss_ref, i) < loss_p
            put = (col == t % cap) & (send & ~lost)[:, None]
            ci["overwrites"] = ci["overwrites"] + jnp.sum((put & valid).astype(jnp.int32))
            valid = valid | put
            stamp = jnp.where(put, t, stamp)
            value = jnp.where(put, q[:, None], value)
            arrival = jnp.where(put, (t + delay)[:, None], arrival)
            # 5. control (twin.control at control slots), then the outputs and 8. the twin's motion
            t_target = ci["t1"] + horizon
            forecast = cf["base"] + cf["slope"] * (t_target.astype(jnp.float32) - cf["origin"])
            vel = cf["slope"] / slot_s if linear else jnp.zeros_like(forecast)
            ctrl = (t % scfg.n_c) == 0
            theta, omega = cf["theta"], cf["omega"]
            cf["u"] = jnp.where(ctrl, kp * (forecast - theta) + kd * (vel - omega), cf["u"])
            cf["target"] = jnp.where(ctrl, forecast, cf["target"])
            for name, v in zip(_OUT_I[:3], (send.astype(jnp.int32), horizon, ci["count"])):
                out_i[_OUT_I.index(name)][pl.ds(i, 1), :] = v[None, :]
            for name, v in zip(_OUT_F[:3], (theta, cf["target"], forecast)):
                out_f[_OUT_F.index(name)][pl.ds(i, 1), :] = v[None, :]
            cf["theta"] = theta + omega * slot_s + 0.5 * cf["u"] * slot_s * slot_s
            cf["omega"] = omega + cf["u"] * slot_s
            ci["packets"] = ci["packets"] + send.astype(jnp.int32)
            ci["clipped"] = ci["clipped"] + jnp.sum((clipped & send & ~lost).astype(jnp.int32))
            return ci, cf, valid, stamp, arrival, value

        ci, cf, valid, stamp, arrival, value = jax.lax.fori_loop(0, length, body, state0)
        cf["init"] = init_q
        for k, name in enumerate(_I_ROWS):
            oci_ref[pl.ds(k, 1), :] = jnp.broadcast_to(ci[name], (n_pad,))[None, :]
        for k, name in enumerate(_F_ROWS):
            ocf_ref[pl.ds(k, 1), :] = cf[name][None, :]
        for k, v in enumerate((valid.astype(jnp.int32), stamp, arrival)):
            oqi_ref[pl.ds(k, 1)] = v[None]
        oqv_ref[...] = value

    return kernel


MAX_CHUNK_BYTES = 1 << 30  # the per-slot inputs drawn for one kernel call, at most (before the seed vmap)


def _chunk_slots(length: int, bytes_per_slot: int) -> int:
    """Slots per kernel call: the largest divisor of ``length`` whose inputs fit :data:`MAX_CHUNK_BYTES`
    (at least one slot)."""
    for n in range(length, 0, -1):
        if length % n == 0 and (n * bytes_per_slot <= MAX_CHUNK_BYTES or n == 1):
            return n
    return 1


def _round_half_even(x: jax.Array) -> jax.Array:
    """``jnp.round`` (half to even) by floors, which Triton lowers: exact for floats of integer part
    below 2**22."""
    fl = jnp.floor(x)
    frac = x - fl
    odd = (fl - 2.0 * jnp.floor(0.5 * fl)) == 1.0
    return jnp.where((frac > 0.5) | ((frac == 0.5) & odd), fl + 1.0, fl)


def _draws(keys: jax.Array, n_j: int) -> tuple[jax.Array, jax.Array]:
    """The policy's draws of :func:`rl.sample_action` from its keys ``[...]``, as the kernel is handed
    them: the send uniforms ``[..., I]`` and the key data ``uint32 [..., 2]`` of the horizon bins' draw
    (``categorical`` is the arg-max of the logits plus ``gumbel`` of that key, :func:`_gumbel`)."""
    def one(key):
        key_send, key_bin = jax.random.split(key)
        return jax.random.uniform(key_send, (n_j,), jnp.float32), jax.random.key_data(key_bin)
    flat = keys.reshape(-1)
    u, k = jax.vmap(one)(flat)
    return u.reshape(keys.shape + (n_j,)), k.reshape(keys.shape + (2,))


_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))  # threefry2x32's rotations, rounds of four in turn


def _threefry2x32(k1: jax.Array, k2: jax.Array, x1: jax.Array, x2: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The Threefry-2x32 hash (20 rounds) of the counts ``(x1, x2)`` under the key ``(k1, k2)``, all
    ``uint32``, as JAX's threefry computes it: by additions, rotations and exclusive ors, which Triton
    lowers."""
    u32 = lambda v: jnp.asarray(v, jnp.uint32)  # noqa: E731
    ks = (k1, k2, k1 ^ k2 ^ u32(0x1BD11BDA))
    x = (x1 + ks[0], x2 + ks[1])
    for g in range(5):
        for r in _ROTATIONS[g % 2]:
            a = x[0] + x[1]
            x = (a, a ^ ((x[1] << u32(r)) | (x[1] >> u32(32 - r))))
        x = (x[0] + ks[(g + 1) % 3], x[1] + ks[(g + 2) % 3] + u32(g + 1))
    return x


def _gumbel(k1: jax.Array, k2: jax.Array, n: int) -> jax.Array:
    """``jax.random.gumbel`` of the threefry key ``(k1, k2)`` (``uint32`` scalars), float32, flattened:
    element ``c`` of ``[n]`` is element ``c`` of the row-major draw of any shape of ``n`` elements or more.

    Its bits are the hash of the count ``(0, c)``, its two words' exclusive or; the uniform in
    ``[tiny, 1)`` takes their 23 high bits as its mantissa; the noise is ``-log(-log(u))``: JAX's
    arithmetic under ``jax_threefry_partitionable`` and the "low" Gumbel mode (both JAX's defaults)."""
    count = jnp.arange(n).astype(jnp.uint32)
    b1, b2 = _threefry2x32(k1, k2, jnp.zeros_like(count), count)
    bits = (b1 ^ b2) >> jnp.uint32(9) | jnp.uint32(np.float32(1.0).view(np.uint32))
    floats = jax.lax.bitcast_convert_type(bits, jnp.float32) - jnp.float32(1.0)
    tiny = jnp.float32(np.finfo(np.float32).tiny)
    uniform = jnp.maximum(tiny, floats * (jnp.float32(1.0) - tiny) + tiny)
    return -jnp.log(-jnp.log(uniform))


def _display(disp: twin.Display, shown_now: jax.Array, refresh: jax.Array) -> tuple[twin.Display, jax.Array]:
    """Step 6 over a segment, for one episode: ``shown_now [L, 7]`` the configuration each slot would
    capture, ``refresh [L]``. Returns the display after the segment and the configuration on screen at
    each slot (:func:`twin.capture` at the refresh slots, as a selection)."""
    length = refresh.shape[0]
    lat = disp.frames.shape[0] - 1
    count = jnp.cumsum(refresh.astype(jnp.int32))  # refreshes so far, this slot's included
    where = jnp.nonzero(refresh, size=length, fill_value=0)[0]  # slot of each refresh
    seq = jnp.concatenate([disp.frames, shown_now[where]])  # the frames, then each refresh's capture
    shown = seq[count]  # after k refreshes the screen shows frame k of that sequence
    frames = jax.lax.dynamic_slice_in_dim(seq, count[-1], lat + 1)
    return twin.Display(frames, seq[count[-1]]), shown


def scan(learner, eparams: P.EpisodeParams, acts: pol.Acting, which: Any, q0s: jax.Array, carry: P.Carry,
         inputs: P.SlotInput, interpret: bool | None = None) -> tuple[P.Carry, tuple[P.SlotOutput, pol.SchedState]]:
    """The slot scan of :func:`xsys_jax.learn.cppo.collect_groups` as one kernel: ``carry`` batched
    ``[E]``, ``inputs`` ``[L, E, ...]``, ``acts`` the groups' policies (stacked where ``which [E]`` is
    given), ``q0s [E, 7]``. Returns the carry after the segment and, ``[L, E, ...]``, each slot's
    :class:`~xsys_jax.system.pipeline.SlotOutput` (pose fields None, as :func:`pipeline.step` leaves
    them) and the scheduler's state that slot's decision read."""
    if not fits(learner):
        raise ValueError("segment_kernel: the learner's pipeline is not one the kernel computes (see fits)")
    if str(jax.random.key_impl(inputs.noise.key)) != "threefry2x32":
        raise ValueError("segment_kernel: the slots' keys are not threefry2x32 keys, whose draws the kernel makes")
    interpret = jax.default_backend() != "gpu" if interpret is None else interpret
    pipe, prog, scfg, pcfg = learner.pipe, learner.program, learner.system, learner.pcfg
    n_j, cap = pcfg.num_joints, pipe.capacity
    n_pad, cap_pad = _pow2(max(n_j, 6)), _pow2(cap + 2)  # lanes: joints, or the Jacobian's six rows
    length, n_ep = inputs.t.shape[:2]
    tree = jax.tree_util.tree_map
    swap = lambda a: jnp.swapaxes(a, 0, 1)  # noqa: E731  [L, E, ...] -> [E, L, ...]
    x = tree(swap, inputs)

    stacked = which is not None
    policy = acts.policy
    which = jnp.zeros((n_ep,), jnp.int32) if which is None else jnp.asarray(which, jnp.int32)
    greedy = (jnp.asarray(acts.greedy)[which] if stacked else jnp.broadcast_to(acts.greedy, (n_ep,)))
    bounds = tree(lambda a: a[which], policy.bounds) if stacked else tree(lambda a: jnp.broadcast_to(a, (n_ep,) + a.shape), policy.bounds)
    net = policy.net if stacked else jax.tree_util.tree_map(lambda a: a[None], policy.net)
    weights = padded_weights(net, pcfg, lead=1)  # [P, ...], the episode's policy picked in the kernel
    dims = dict(d=_pow2(pcfg.state_dim), nh=_pow2(pcfg.num_joints * pcfg.num_bins))

    sp = eparams.system
    sysv = _pad(jnp.stack([sp.delay_mean, sp.delay_std, sp.loss_prob, sp.kp, sp.kd]).astype(jnp.float32), (8,))
    fixed = [jnp.broadcast_to(which[:, None], (n_ep, n_pad)), jnp.broadcast_to(greedy.astype(jnp.int32)[:, None], (n_ep, n_pad)),
             jnp.broadcast_to(sysv, (n_ep, 8))]
    lanes = lambda a: _pad(a.astype(jnp.float32), a.shape[:2] + (n_pad,))  # noqa: E731
    chunk = _chunk_slots(length, n_ep * (dims["d"] + n_pad * (n_pad + 7)) * 4)

    def per_slot(xc):  # a chunk's inputs [E, chunk, ...] as the kernel reads them, drawn here chunk by chunk
        n = xc.t.shape[1]
        jac = xc.jac if prog.use_jacobian else jnp.broadcast_to(pol._nominal_jacobian(), (n_ep, n, 6, 7))
        raw = pol.raw_state(xc.q, xc.jac if prog.use_jacobian else None, n_j, prog.use_jacobian)
        base = jax.vmap(rl.minmax_apply)(bounds, raw)  # [E, n, D_base]
        w = jnp.broadcast_to(pol.pose_weights(prog, scfg, xc.jac if prog.use_jacobian else None), (n_ep, n, n_j))
        u_send, key_bin = _draws(xc.noise.key, n_j)
        return [jnp.broadcast_to(xc.t[:, :1], (n_ep, n_pad)),
                _pad(base, (n_ep, n, dims["d"])), _pad(jac[:, :, :, :n_j].astype(jnp.float32), (n_ep, n, n_pad, n_pad)),
                lanes(w), lanes(xc.q[..., :n_j]), lanes(xc.noise.zeta), lanes(xc.noise.u), lanes(u_send),
                _pad(key_bin, (n_ep, n, n_pad))]

    c = carry
    st = c.sched
    ci = _pack(dict(s1=c.received.s1, s2=c.received.s2, count=c.received.count, horizon=c.horizon,
                    last_slot=st.last_slot, sched_horizon=st.horizon, prev_slot=st.prev_slot, packets=c.packets,
                    t1=c.t1, clipped=c.clipped, overwrites=c.overwrites), _I_ROWS, n_pad, jnp.int32)
    cf = _pack(dict(v1=c.received.v1, v2=c.received.v2, base=c.forecast.base, origin=c.forecast.origin,
                    slope=c.forecast.slope, theta=c.twin.theta, omega=c.twin.omega, u=c.twin.u, target=c.target,
                    last_value=st.last_value, prev_value=st.prev_value, init=q0s[:, :n_j]), _F_ROWS, n_pad, jnp.float32)
    ring = lambda a: _pad(a, (n_ep, n_pad, cap_pad))  # noqa: E731
    qi = jnp.stack([ring(c.queue.valid.astype(jnp.int32)), ring(c.queue.stamp), ring(c.queue.arrival)], axis=1)
    state = (ci, cf, _pad(qi, (n_ep, 4, n_pad, cap_pad)), ring(c.queue.value))

    out_shape = ([jax.ShapeDtypeStruct(a.shape[1:], a.dtype) for a in state]
                 + [jax.ShapeDtypeStruct((chunk, n_pad), jnp.int32)] * len(_OUT_I)
                 + [jax.ShapeDtypeStruct((chunk, n_pad), jnp.float32)] * len(_OUT_F))
    kernel = _kernel_fn(learner, n_pad, cap, cap_pad, chunk, dims)
    call = pl.pallas_call(kernel, out_shape=out_shape, interpret=interpret,
                          compiler_params=pl_triton.CompilerParams(num_warps=_WARPS))
    n_per = len(fixed) + 9 + len(state)

    def part(state, xc):  # one kernel call over a chunk of the segment's slots
        res = jax.vmap(call, in_axes=(0,) * n_per + (None,) * len(weights))(*fixed, *per_slot(xc), *state, *weights)
        return tuple(res[:4]), res[4:]

    if chunk == length:
        state, outs = part(state, x)
    else:  # [E, L, ...] -> chunks [K, E, L / K, ...], and the outputs back
        xs = tree(lambda a: jnp.swapaxes(a.reshape((n_ep, length // chunk, chunk) + a.shape[2:]), 0, 1), x)
        state, outs = jax.lax.scan(part, state, xs)
        outs = [jnp.swapaxes(a, 0, 1).reshape((n_ep, length) + a.shape[3:]) for a in outs]
    oci, ocf, oqi, oqv = state
    o_i = dict(zip(_OUT_I, (swap(a[..., :n_j]) for a in outs[: len(_OUT_I)])))
    o_f = dict(zip(_OUT_F, (swap(a[..., :n_j]) for a in outs[len(_OUT_I):])))

    gi = {name: oci[:, k, :n_j] for k, name in enumerate(_I_ROWS)}
    gf = {name: ocf[:, k, :n_j] for k, name in enumerate(_F_ROWS)}
    shown_now = jnp.concatenate([swap(o_f["theta"]), x.q[..., n_j:].astype(jnp.float32)], axis=-1)  # [E, L, 7]
    display, shown = jax.vmap(_display)(c.display, shown_now, x.refresh)
    new = P.Carry(
        queue=network.Queue(oqi[:, 0, :n_j, :cap] > 0, oqi[:, 1, :n_j, :cap], oqv[:, :n_j, :cap], oqi[:, 2, :n_j, :cap]),
        received=reconstruction.Received(gi["s1"], gf["v1"], gi["s2"], gf["v2"], gi["count"]),
        history=c.history,
        forecast=prediction.LineForecast(gf["base"], gf["origin"], gf["slope"]),
        t1=oci[:, _I_ROWS.index("t1"), 0], twin=twin.IntegratorState(gf["theta"], gf["omega"], gf["u"]),
        target=gf["target"], display=display, horizon=gi["horizon"],
        sched=pol.SchedState(gi["last_slot"], gf["last_value"], gi["sched_horizon"], gi["prev_slot"], gf["prev_value"]),
        packets=gi["packets"], clipped=oci[:, _I_ROWS.index("clipped"), 0],
        overwrites=oci[:, _I_ROWS.index("overwrites"), 0])
    send = o_i["send"] > 0
    out = P.SlotOutput(None, kpi.reward(send), send, o_i["horizon"], o_f["theta"], o_f["target"], o_f["forecast"],
                       None, None, o_i["count"], swap(shown))
    scheds = pol.SchedState(o_i["last_slot"], o_f["last_value"], o_i["sched_horizon"], o_i["prev_slot"], o_f["prev_value"])
    return new, (out, scheds)
