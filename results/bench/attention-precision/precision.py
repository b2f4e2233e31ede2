"""The shipped attention predictor's forecasts with its products in TF32 or bfloat16, emulated on the CPU.

    python results/bench/attention-precision/precision.py            # writes precision-cpu.json here
    python results/bench/attention-precision/precision.py --device   # the real formats on this machine's
                                                                     # accelerator: precision-device-<platform>.json

``informer.apply`` (the shipped checkpoint ``xsys_jax/data/predictor.npz``) is traced to a jaxpr, which
:class:`Interpreter` evaluates equation by equation. For every product (``dot_general``; also
``conv_general_dilated``, absent from this model) it rounds both operands to the emulated format --
round to nearest even on the float32 bit pattern, ``lax.reduce_precision(x, 8, m)`` with m = 10 explicit
mantissa bits (TF32) or 7 (bfloat16) -- and multiplies in float32 at ``Precision.HIGHEST``, which is what
a tensor core does with float32 accumulation. "bf16 activations" also rounds each product's output to
bfloat16, as a bfloat16 store of it would. "tf32, truncated" drops the 13 low mantissa bits instead of
rounding them (round toward zero), the conversion the hardware applies when a float32 operand goes to a
TF32 ``mma`` unconverted. Everything else (normalising, softmax, layer norms, the mixture's blend) stays
float32, as it would with tensor-core products.

The interpreter recurses into the sub-jaxprs of ``jit`` (pjit), ``closed_call``, ``core_call``,
``custom_jvp_call``, ``custom_vjp_call``, ``checkpoint`` (remat, ``remat2``), ``cond``, ``while`` and ``scan``, and
raises on any other primitive that carries a jaxpr, so no product is left unrounded. Rounding to 23 bits
(the float32 row) must reproduce ``jax.jit(informer.apply)`` bit for bit; the script asserts it. Each
format's evaluation is one ``jax.jit`` of the interpreter (it is traceable), compiled once.

Data: held-out participants' windows (the checkpoint's test split, ``meta["data"]["test_ids"]``), episodes
of ``--slots`` slots from ``human.human_episodes``, reconstructed under every schedule of
``xsys_jax.predictor.data.SCHEDULES`` by ``data.build_dataset``, which also gives the true futures.
ProbSparse's selected queries are the index outputs of the two ``top_k`` equations, recorded by the
interpreter in the same evaluation as the forecast.

``--device`` runs the same comparisons with the real formats on the default device: TF32 by
``JAX_DEFAULT_MATMUL_PRECISION=tensorfloat32`` set before jax is imported, in a subprocess (and, where
the platform has it, ``lax.DotAlgorithmPreset.TF32_TF32_F32`` on every product), and bfloat16 by casting
each product's operands to bfloat16 with ``preferred_element_type=float32``; beside them the emulated
formats on the same device, so the emulation's fidelity shows.
"""

from __future__ import annotations

import os

import sys

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
if "--device" in sys.argv or "--tf32-child" in sys.argv:  # two processes share the accelerator
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import NamedTuple  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402
from jax.extend import core as jcore  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
CHECKPOINT = ROOT / "xsys_jax" / "data" / "predictor.npz"
PRODUCTS = ("dot_general", "conv_general_dilated")


# ------------------------------------------------------------------------------------------ formats


class Format(NamedTuple):
    """How the products are computed. ``mantissa``: explicit mantissa bits the operands are rounded to
    (None: untouched, the jaxpr's own product); ``truncate``: toward zero instead of to nearest even;
    ``out_mantissa``: the product's output rounded too; ``cast``: the real format instead of emulation
    (operands cast to ``cast``, float32 accumulation; ``out_cast`` the output's dtype before float32);
    ``algorithm``: a ``lax.DotAlgorithmPreset`` name put on every product."""

    label: str
    mantissa: int | None = 23
    truncate: bool = False
    out_mantissa: int | None = None
    cast: str | None = None
    out_cast: str | None = None
    algorithm: str | None = None


EMULATED = {
    "float32": Format("float32, highest (reference)", 23),
    "tf32": Format("TF32 operands (10 bits, nearest even)", 10),
    "tf32_truncated": Format("TF32 operands (10 bits, toward zero)", 10, truncate=True),
    "bf16": Format("bf16 operands (7 bits)", 7),
    "bf16_activations": Format("bf16 operands and outputs", 7, out_mantissa=7),
}

REAL = {
    "bf16_real": Format("bf16 operands cast, float32 accumulation", None, cast="bfloat16"),
    "bf16_activations_real": Format("bf16 operands cast, bf16 output", None, cast="bfloat16", out_cast="bfloat16"),
    "tf32_algorithm": Format("DotAlgorithmPreset.TF32_TF32_F32", None, algorithm="TF32_TF32_F32"),
}


def round_mantissa(x: jax.Array, bits: int, truncate: bool = False) -> jax.Array:
    """float32 ``x`` with ``bits`` explicit mantissa bits (8 exponent bits kept)."""
    if x.dtype != jnp.float32:
        raise TypeError(f"rounding emulates formats of float32 operands, got {x.dtype}")
    if bits >= 23:
        return lax.reduce_precision(x, exponent_bits=8, mantissa_bits=23)
    if not truncate:
        return lax.reduce_precision(x, exponent_bits=8, mantissa_bits=bits)
    mask = np.uint32((0xFFFFFFFF << (23 - bits)) & 0xFFFFFFFF)
    return lax.bitcast_convert_type(lax.bitcast_convert_type(x, jnp.uint32) & mask, jnp.float32)


# -------------------------------------------------------------------------------------- interpreter


def _subjaxprs(params) -> bool:
    for v in params.values():
        for u in (v if isinstance(v, (tuple, list)) else (v,)):
            if isinstance(u, (jcore.Jaxpr, jcore.ClosedJaxpr)):
                return True
    return False


class Interpreter:
    """Evaluates a jaxpr with every product in :class:`Format` ``fmt``. ``products`` counts the product
    equations evaluated (a product inside a loop body counts once); ``tops`` collects the index outputs of
    the ``top_k`` equations outside control flow, in order."""

    def __init__(self, fmt: Format):
        self.fmt = fmt
        self.products = 0
        self.tops: list[jax.Array] = []
        self._in_loop = 0

    def _operand(self, x):
        f = self.fmt
        if f.cast is not None:
            return x.astype(f.cast)
        if f.mantissa is None or not jnp.issubdtype(x.dtype, jnp.floating):
            return x
        return round_mantissa(x, f.mantissa, f.truncate)

    def product(self, eqn, a, b):
        self.products += 1
        f = self.fmt
        params = dict(eqn.params)
        a, b = self._operand(a), self._operand(b)
        if f.cast is not None:
            params["preferred_element_type"] = jnp.dtype(f.out_cast or "float32")
        elif f.algorithm is not None:
            params["precision"] = getattr(lax.DotAlgorithmPreset, f.algorithm)
        elif f.mantissa is not None:
            params["precision"] = (lax.Precision.HIGHEST, lax.Precision.HIGHEST)
        out = eqn.primitive.bind(a, b, **params)
        if f.out_cast is not None:
            out = out.astype(jnp.float32)
        elif f.out_mantissa is not None:
            out = round_mantissa(out, f.out_mantissa)
        return out

    def eval(self, jaxpr: jcore.Jaxpr, consts, args) -> list:
        env = {}

        def read(v):
            return v.val if isinstance(v, jcore.Literal) else env[v]

        def write(v, val):
            if not isinstance(v, jcore.DropVar):
                env[v] = val

        for v, val in zip(jaxpr.constvars, consts):
            write(v, val)
        for v, val in zip(jaxpr.invars, args):
            write(v, val)
        for eqn in jaxpr.eqns:
            invals = [read(v) for v in eqn.invars]
            outvals = self._eqn(eqn, invals)
            if not eqn.primitive.multiple_results:
                outvals = [outvals]
            for v, val in zip(eqn.outvars, outvals):
                write(v, val)
        return [read(v) for v in jaxpr.outvars]

    def _closed(self, closed, args):
        return self.eval(closed.jaxpr, closed.consts, args)

    def _eqn(self, eqn, invals):
        name, p = eqn.primitive.name, eqn.params
        if name in PRODUCTS:
            return self.product(eqn, *invals)
        if name in ("jit", "pjit"):
            return self._closed(p["jaxpr"], invals)
        if name in ("closed_call", "custom_jvp_call", "custom_vjp_call", "custom_vjp_call_jaxpr"):
            closed = p.get("call_jaxpr", p.get("fun_jaxpr"))
            if isinstance(closed, jcore.Jaxpr):
                return self.eval(closed, [], invals)
            return self._closed(closed, invals)
        if name == "core_call":
            return self.eval(p["call_jaxpr"], [], invals)
        if name in ("checkpoint", "remat", "remat2"):
            return self.eval(p["jaxpr"], [], invals)
        if name == "cond":
            index, ops = invals[0], invals[1:]
            self._in_loop += 1
            try:
                branches = [lambda *a, br=br: self._closed(br, a) for br in p["branches"]]
                return lax.switch(index, branches, *ops)
            finally:
                self._in_loop -= 1
        if name == "while":
            nc, nb = p["cond_nconsts"], p["body_nconsts"]
            cc, bc, init = invals[:nc], invals[nc:nc + nb], invals[nc + nb:]
            self._in_loop += 1
            try:
                out = lax.while_loop(lambda c: self._closed(p["cond_jaxpr"], [*cc, *c])[0],
                                     lambda c: tuple(self._closed(p["body_jaxpr"], [*bc, *c])), tuple(init))
            finally:
                self._in_loop -= 1
            return list(out)
        if name == "scan":
            n_consts, n_carry = p["num_consts"], p["num_carry"]
            consts, init, xs = invals[:n_consts], invals[n_consts:n_consts + n_carry], invals[n_consts + n_carry:]

            def body(carry, x):
                out = self._closed(p["jaxpr"], [*consts, *carry, *x])
                return tuple(out[:n_carry]), tuple(out[n_carry:])

            self._in_loop += 1
            try:
                carry, ys = lax.scan(body, tuple(init), tuple(xs), length=p["length"], reverse=p["reverse"],
                                     unroll=p["unroll"])
            finally:
                self._in_loop -= 1
            return [*carry, *ys]
        if _subjaxprs(p):
            raise NotImplementedError(
                f"precision interpreter: the higher-order primitive {name!r} is not handled; "
                f"products inside it would not be rounded")
        out = eqn.primitive.bind(*invals, **eqn.primitive.get_bind_params(p))
        if name == "top_k" and not self._in_loop:
            self.tops.append(out[1])
        return out


def forecaster(params, cfg, norm, n_windows: int, fmt: Format):
    """``(jitted fn(params, norm, x) -> (forecast [N, H, I], [top [N, heads, u] per ProbSparse layer]),
    product count)`` for ``fmt``; ``informer.apply`` traced once to a jaxpr."""
    from xsys_jax.predictor import informer

    x = jax.ShapeDtypeStruct((n_windows, cfg.w_p, cfg.num_joints), jnp.float32)
    closed = jax.make_jaxpr(lambda p, n, w: informer.apply(p, cfg, n, w))(params, norm, x)
    count = {}

    def fn(p, n, w):
        interp = Interpreter(fmt)
        flat = jax.tree_util.tree_leaves((p, n, w))
        (out,) = interp.eval(closed.jaxpr, closed.consts, flat)
        count["products"] = interp.products
        return out, interp.tops

    fn = jax.jit(fn)
    fn.lower(params, norm, x)  # traces, so the count is known
    return fn, count["products"]


def _self_test():
    """The interpreter on a function with each handled higher-order primitive around a product: the
    count, bit-for-bit at 23 bits, and rounding reaching the inner products."""

    @jax.custom_jvp
    def cj(a):
        return a @ a

    cj.defjvp(lambda pr, t: (cj(pr[0]), t[0] @ pr[0] + pr[0] @ t[0]))

    @jax.checkpoint
    def rm(a):
        return jnp.sin(a @ a)

    def f(a):  # every product's output near 1, so 7-bit operands show
        b = jax.jit(lambda u: u @ u.T * 0.25)(a)
        b = lax.cond(b[0, 0] > 0, lambda u: u @ u * 0.25, lambda u: u, b)
        b = lax.scan(lambda c, _: (c @ a * 0.25, None), b, None, length=2)[0]
        b = lax.fori_loop(0, 2, lambda i, c: c @ a * 0.25, b)
        return rm(cj(b) * 0.25)

    a = jnp.linspace(0.1, 1.0, 16, dtype=jnp.float32).reshape(4, 4) + 1.0 / 3.0
    closed = jax.make_jaxpr(f)(a)
    for m, want_same in ((23, True), (7, False)):
        interp = Interpreter(Format("test", m))
        got = jax.jit(lambda u: interp.eval(closed.jaxpr, closed.consts, [u])[0])(a)
        same = bool(jnp.array_equal(got, jax.jit(f)(a)))
        assert same == want_same, (m, same)
        assert interp.products == 6, interp.products  # jit, cond, scan, fori, custom_jvp, remat

    closed = jax.make_jaxpr(lambda u: lax.reduce(u, 0.0, lambda s, t: s + jnp.dot(s, t), (0,)))(a)
    try:
        Interpreter(Format("test", 7)).eval(closed.jaxpr, closed.consts, [a])
    except NotImplementedError:
        pass
    else:
        raise AssertionError("an unhandled higher-order primitive went through")


# --------------------------------------------------------------------------------------------- data


def held_out_windows(participants, episodes: int, slots: int, stride: int):
    """``(Windows, episode [N], schedule [N], participant [N])``: ``episodes`` episodes of ``slots``
    slots per participant, every schedule of ``D.SCHEDULES``."""
    from xsys_jax.config import SystemConfig
    from xsys_jax.predictor import data as D
    from xsys_jax.trajectories import human

    qs, who = [], []
    for pid in participants:
        q = human.human_episodes(slots, participants=[pid], stride=slots).q[:episodes]
        qs.append(q)
        who += [pid] * q.shape[0]
    q = jnp.concatenate(qs)
    win = D.build_dataset(SystemConfig(), jax.random.key(0), q, stride=stride, schedules=D.SCHEDULES)
    per_episode = len(D.sample_slots(SystemConfig(), slots, stride))
    n_ep = q.shape[0]
    idx = np.arange(win.x.shape[0])
    episode = (idx % (n_ep * per_episode)) // per_episode
    schedule = idx // (n_ep * per_episode)
    names = [name if name == "every_slot" else f"{name}({float(sp[-1]):g})" for name, sp in D.SCHEDULES]
    return win, episode, schedule, np.asarray(who)[episode], names


# ------------------------------------------------------------------------------------------ metrics


def _bootstrap(num, den, groups=None, n_boot=10000, seed=0):
    """95 % percentile interval of ``sqrt(sum num / sum den) - 1`` over windows (or ``groups``) resampled
    with replacement."""
    rng = np.random.default_rng(seed)
    if groups is not None:
        ids = np.unique(groups)
        num = np.array([num[groups == g].sum() for g in ids])
        den = np.array([den[groups == g].sum() for g in ids])
    idx = rng.integers(0, num.size, (n_boot, num.size))
    stat = np.sqrt(num[idx].sum(1) / den[idx].sum(1)) - 1.0
    return [float(v) for v in np.percentile(stat, [2.5, 97.5])]


def _tops_change(tops, ref):
    """Per layer ``[N, heads]`` whether the selected set differs, and how many queries it swapped."""
    diff, swapped = [], []
    for t, r in zip(tops, ref):
        t, r = np.asarray(t), np.asarray(r)
        missing = ~np.any(t[..., :, None] == r[..., None, :], axis=-1)  # [N, heads, u]
        diff.append(np.any(missing, axis=-1))
        swapped.append(missing.sum(-1))
    return np.stack(diff, 1), np.stack(swapped, 1)  # [N, layers, heads]


def compare(f, tops, f0, tops0, y, episode, slot_ms=1.0):
    f, f0, y = (np.asarray(a, np.float64) for a in (f, f0, y))
    d = f - f0
    se = np.mean((f - y) ** 2, axis=(1, 2))
    se0 = np.mean((f0 - y) ** 2, axis=(1, 2))
    err, err0 = float(np.sqrt(se.mean())), float(np.sqrt(se0.mean()))
    row = dict(
        max_abs_diff_rad=float(np.max(np.abs(d))),
        rms_diff_rad=float(np.sqrt(np.mean(d ** 2))),
        p99_abs_diff_rad=float(np.percentile(np.abs(d), 99)),
        max_window_rms_diff_rad=float(np.max(np.sqrt(np.mean(d ** 2, axis=(1, 2))))),
        max_abs_diff_100ms_rad=float(np.max(np.abs(d[:, int(100 / slot_ms) - 1]))),
        rms_diff_100ms_rad=float(np.sqrt(np.mean(d[:, int(100 / slot_ms) - 1] ** 2))),
        window_rms_diff_over_rms_error=dict(  # per window: RMS difference / float32's RMS error
            median=float(np.median(np.sqrt(np.mean(d ** 2, axis=(1, 2)) / se0))),
            max=float(np.max(np.sqrt(np.mean(d ** 2, axis=(1, 2)) / se0)))),
        rms_error_rad=err,
        rms_error_100ms_rad=float(np.sqrt(np.mean((f[:, int(100 / slot_ms) - 1] - y[:, int(100 / slot_ms) - 1]) ** 2))),
        rms_error_500ms_rad=float(np.sqrt(np.mean((f[:, -1] - y[:, -1]) ** 2))),
        error_change=err / err0 - 1.0,
        error_change_ci95_windows=_bootstrap(se, se0),
        error_change_ci95_episodes=_bootstrap(se, se0, groups=episode),
        windows_worse=float(np.mean(se > se0)),
    )
    if tops is not None and tops0 is not None:
        diff, swapped = _tops_change(tops, tops0)
        row.update(
            tops_sets_changed=float(diff.mean()),
            tops_sets_changed_by_layer=[float(v) for v in diff.mean(axis=(0, 2))],
            tops_windows_changed=float(np.any(diff, axis=(1, 2)).mean()),
            tops_mean_queries_swapped_in_changed_sets=float(swapped[diff].mean()) if diff.any() else 0.0,
        )
        changed = np.any(diff, axis=(1, 2))
        for part, m in (("same", ~changed), ("changed", changed)):  # windows by whether any set changed
            row[f"rms_diff_windows_tops_{part}_rad"] = float(np.sqrt(np.mean(d[m] ** 2))) if m.any() else None
            row[f"max_abs_diff_windows_tops_{part}_rad"] = float(np.max(np.abs(d[m]))) if m.any() else None
    return row


def baselines(cfg, x, y, schedule, names):
    """The mixture's classical forecasts (hold, linear, constant acceleration): RMS error against the truth
    over all windows and per schedule."""
    from xsys_jax.predictor import informer

    ex = np.asarray(informer.experts(cfg, x), np.float64)
    y = np.asarray(y, np.float64)
    out = {}
    for k, name in enumerate(informer.EXPERTS):
        e = ex[..., k] - y
        out[name] = dict(rms_error_rad=float(np.sqrt(np.mean(e ** 2))),
                         rms_error_100ms_rad=float(np.sqrt(np.mean(e[:, 99] ** 2))),
                         rms_error_500ms_rad=float(np.sqrt(np.mean(e[:, -1] ** 2))),
                         by_schedule={n: dict(rms_error_rad=float(np.sqrt(np.mean(e[schedule == s] ** 2))),
                                              rms_error_100ms_rad=float(np.sqrt(np.mean(e[schedule == s, 99] ** 2))))
                                      for s, n in enumerate(names)})
    return out


# ----------------------------------------------------------------------------------------- main


def _date() -> str:
    return subprocess.run(["date", "-u"], capture_output=True, text=True).stdout.strip()


def _table(rows: dict) -> str:
    lines = ["| format | products | max \\|diff\\| (rad) | RMS diff (rad) | RMS error (rad) | error change "
             "[95 % CI, windows] | top-u sets changed |", "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lo, hi = r["error_change_ci95_windows"]
        tops = f"{100 * r['tops_sets_changed']:.2f} %" if "tops_sets_changed" in r else "-"
        lines.append(f"| {name} | {r.get('label', '')} | {r['max_abs_diff_rad']:.2e} | {r['rms_diff_rad']:.2e} | "
                     f"{r['rms_error_rad']:.5f} | {100 * r['error_change']:+.4f} % [{100 * lo:+.4f}, {100 * hi:+.4f}] | "
                     f"{tops} |")
    return "\n".join(lines)


def _schedule_table(results: dict, base: dict, names) -> str:
    keys = [k for k in ("tf32", "bf16") if k in results]
    lines = ["| schedule | RMS error (rad): model / linear | at 100 ms: model / linear | "
             + " | ".join(f"{k}: max / RMS diff (rad)" for k in keys) + " |", "|---" * (3 + len(keys)) + "|"]
    for name in names:
        m, lin = results["float32"]["by_schedule"][name], base["linear"]["by_schedule"][name]
        lines.append(f"| {name} | {m['rms_error_rad']:.4f} / {lin['rms_error_rad']:.4f} | "
                     f"{m['rms_error_100ms_rad']:.4f} / {lin['rms_error_100ms_rad']:.4f} | "
                     + " | ".join(f"{results[k]['by_schedule'][name]['max_abs_diff_rad']:.1e} / "
                                  f"{results[k]['by_schedule'][name]['rms_diff_rad']:.1e}" for k in keys) + " |")
    return "\n".join(lines)


def _data(args, meta):
    participants = args.participants or meta["data"]["test_ids"]
    t0 = time.perf_counter()
    win, episode, schedule, who, names = held_out_windows(participants, args.episodes, args.slots, args.stride)
    jax.block_until_ready(win.x)
    info = dict(participants=list(participants), episodes_per_participant=args.episodes, slots=args.slots,
                stride=args.stride, schedules=names, windows=int(win.x.shape[0]),
                build_s=round(time.perf_counter() - t0, 1))
    print(f"{info['windows']} windows ({len(participants)} participants x {args.episodes} episodes x "
          f"{len(names)} schedules) built in {info['build_s']} s", flush=True)
    return win, episode, schedule, who, names, info


def _per_schedule(f, f0, y, schedule, names):
    """Per schedule: the difference from float32 and the error, over the whole horizon and at 100 ms."""
    f, f0, y = (np.asarray(a, np.float64) for a in (f, f0, y))
    out = {}
    for s, name in enumerate(names):
        m = schedule == s
        d, e, e0 = f[m] - f0[m], f[m] - y[m], f0[m] - y[m]
        rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
        out[name] = dict(max_abs_diff_rad=float(np.abs(d).max()), rms_diff_rad=rms(d),
                         max_abs_diff_100ms_rad=float(np.abs(d[:, 99]).max()), rms_diff_100ms_rad=rms(d[:, 99]),
                         rms_error_rad=rms(e), rms_error_100ms_rad=rms(e[:, 99]),
                         error_change=rms(e) / rms(e0) - 1.0)
    return out


def main_cpu(args) -> int:
    from xsys_jax.predictor import informer

    t_start = time.perf_counter()
    _self_test()
    params, cfg, norm, meta = informer.load(CHECKPOINT)
    win, episode, schedule, who, names, info = _data(args, meta)
    n = int(win.x.shape[0])

    want = jax.jit(lambda p, nm, w: informer.apply(p, cfg, nm, w))(params, norm, win.x)
    eager = informer.apply(params, cfg, norm, win.x)
    results, counts, seconds, ref, tops0 = {}, {}, {}, None, None
    for key, fmt in EMULATED.items():
        t0 = time.perf_counter()
        fn, counts[key] = forecaster(params, cfg, norm, n, fmt)
        f, tops = jax.block_until_ready(fn(params, norm, win.x))
        seconds[key] = round(time.perf_counter() - t0, 1)
        if key == "float32":
            assert bool(jnp.array_equal(f, want)), \
                f"23-bit rounding differs from jax.jit(informer.apply) by {float(jnp.max(jnp.abs(f - want))):.3g}"
            ref, tops0 = f, tops
            bit_for_bit_eager = bool(jnp.array_equal(f, eager))  # eager: op by op, other fusions
            eager_diff = float(jnp.max(jnp.abs(f - eager)))
            # the project's own helper selects the same queries as the interpreter's top_k
            sys.path.insert(0, str(HERE.parent / "informer-kernel"))
            import kernel as K

            xn = (win.x - norm.mean[None, None, :]) / norm.std[None, None, :]
            tokens = informer.decimate(xn, cfg.token_slots)
            k_tops = jax.jit(lambda p, t: K.xla_tops(p, cfg, t))(params, tokens)
            assert not _tops_change(k_tops, tops0)[0].any(), "interpreter's tops differ from kernel.xla_tops"
        results[key] = dict(label=fmt.label, **compare(f, tops, ref, tops0, win.y, episode),
                            by_schedule=_per_schedule(f, ref, win.y, schedule, names))
        r = results[key]
        print(f"{key:17s} {counts[key]} products rounded; max |diff| {r['max_abs_diff_rad']:.3e} rad, RMS diff "
              f"{r['rms_diff_rad']:.3e}; RMS error {r['rms_error_rad']:.6f} rad ({100 * r['error_change']:+.4f} %, "
              f"CI {[round(100 * v, 4) for v in r['error_change_ci95_windows']]}); top-u sets changed "
              f"{100 * r['tops_sets_changed']:.2f} %  [{seconds[key]} s]", flush=True)
    assert len(set(counts.values())) == 1
    base = baselines(cfg, win.x, win.y, schedule, names)
    print(f"linear extrapolation RMS error {base['linear']['rms_error_rad']:.5f} rad, hold "
          f"{base['hold']['rms_error_rad']:.5f}; the model {results['float32']['rms_error_rad']:.5f}", flush=True)
    out = dict(
        command="python results/bench/attention-precision/precision.py" + "".join(f" {a}" for a in sys.argv[1:]),
        device="2-core CPU (emulated rounding)", date=_date(), jax_version=jax.__version__,
        checkpoint="xsys_jax/data/predictor.npz", data=info,
        products_rounded=counts["float32"],
        bit_for_bit=dict(jit_informer_apply=True, eager_informer_apply=bit_for_bit_eager,
                         eager_max_abs_diff_rad=eager_diff),
        note=("diff: forecast minus the float32 forecast over all windows x 500 slots x 5 joints (rad); "
              "rms_error: against the true future; error_change: rms_error / float32's - 1, 95 % percentile "
              "bootstrap (10,000 resamples) over windows and over episodes (all schedules of one episode "
              "together); tops_sets_changed: fraction of windows x ProbSparse layers x heads whose selected "
              "query set differs from float32's"),
        results=results, baselines=base, seconds=dict(per_format=seconds, total=round(time.perf_counter() - t_start, 1)))
    path = Path(args.out or HERE / "precision-cpu.json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(_table(results))
    print(_schedule_table(results, base, names))
    print(f"wrote {path} in {out['seconds']['total']} s")
    return 0


def main_tf32_child(inp: str, outp: str) -> int:
    """Under ``JAX_DEFAULT_MATMUL_PRECISION`` as the parent set it: the forecast and tops of the jaxpr as
    traced, products untouched."""
    from xsys_jax.predictor import informer

    params, cfg, norm, _ = informer.load(CHECKPOINT)
    x = jnp.asarray(np.load(inp)["x"])
    fn, count = forecaster(params, cfg, norm, int(x.shape[0]), Format("as traced", None))
    closed = jax.make_jaxpr(lambda p, n, w: informer.apply(p, cfg, n, w))(params, norm, x)
    precisions = sorted({str(e.params["precision"]) for e in _all_eqns(closed.jaxpr)
                         if e.primitive.name == "dot_general"})
    f, tops = jax.block_until_ready(fn(params, norm, x))
    np.savez(outp, f=np.asarray(f), **{f"top{i}": np.asarray(t) for i, t in enumerate(tops)},
             precisions=np.array(json.dumps(precisions)), products=count,
             env=np.array(os.environ.get("JAX_DEFAULT_MATMUL_PRECISION", "")))
    return 0


def _all_eqns(jaxpr):
    for e in jaxpr.eqns:
        yield e
        for v in e.params.values():
            for u in (v if isinstance(v, (tuple, list)) else (v,)):
                if isinstance(u, jcore.ClosedJaxpr):
                    yield from _all_eqns(u.jaxpr)
                elif isinstance(u, jcore.Jaxpr):
                    yield from _all_eqns(u)


def main_device(args) -> int:
    from xsys_jax.predictor import informer

    dev = jax.devices()[0]
    params, cfg, norm, meta = informer.load(CHECKPOINT)
    win, episode, schedule, who, names, info = _data(args, meta)
    n = int(win.x.shape[0])
    ref = jax.jit(lambda p, nm, w: informer.apply(p, cfg, nm, w))(params, norm, win.x)
    f23, tops0 = forecaster(params, cfg, norm, n, EMULATED["float32"])[0](params, norm, win.x)
    bit_for_bit = dict(jit_informer_apply=bool(jnp.array_equal(f23, ref)),
                       max_abs_diff_rad=float(jnp.max(jnp.abs(f23 - ref))))
    print(f"23-bit rounding against jax.jit(informer.apply): {bit_for_bit}", flush=True)
    results, forecasts, skipped = {}, {}, {}
    for key, fmt in {**EMULATED, **REAL}.items():
        try:
            f, tops = jax.block_until_ready(forecaster(params, cfg, norm, n, fmt)[0](params, norm, win.x))
        except Exception as e:  # e.g. a dot algorithm the platform lacks
            skipped[key] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
            print(f"{key}: skipped ({skipped[key]})", flush=True)
            continue
        forecasts[key] = f
        results[key] = dict(label=fmt.label, **compare(f, tops, ref, tops0, win.y, episode),
                            by_schedule=_per_schedule(f, ref, win.y, schedule, names))
    with tempfile.TemporaryDirectory() as tmp:
        np.savez(Path(tmp) / "x.npz", x=np.asarray(win.x))
        env = {**os.environ, "JAX_DEFAULT_MATMUL_PRECISION": "tensorfloat32"}
        subprocess.run([sys.executable, __file__, "--tf32-child", str(Path(tmp) / "x.npz"), str(Path(tmp) / "f.npz")],
                       env=env, check=True)
        child = np.load(Path(tmp) / "f.npz")
        f = jnp.asarray(child["f"])
        tops = [child[f"top{i}"] for i in range(len(tops0))]
        forecasts["tf32_env"] = f
        results["tf32_env"] = dict(label="JAX_DEFAULT_MATMUL_PRECISION=tensorfloat32 (subprocess), jaxpr precision "
                                         + ", ".join(json.loads(str(child["precisions"]))),
                                   **compare(f, tops, ref, tops0, win.y, episode),
                                   by_schedule=_per_schedule(f, ref, win.y, schedule, names))
    fidelity = {}
    for real, emu in (("tf32_env", "tf32"), ("tf32_env", "tf32_truncated"), ("tf32_algorithm", "tf32"),
                      ("tf32_algorithm", "tf32_truncated"), ("bf16_real", "bf16"),
                      ("bf16_activations_real", "bf16_activations")):
        if real in forecasts and emu in forecasts:
            d = np.asarray(forecasts[real], np.float64) - np.asarray(forecasts[emu], np.float64)
            fidelity[f"{real} - {emu}"] = dict(max=float(np.abs(d).max()), rms=float(np.sqrt(np.mean(d ** 2))))
    out = dict(command="python results/bench/attention-precision/precision.py" + "".join(f" {a}" for a in sys.argv[1:]),
               device=f"{dev.platform}: {dev.device_kind}", date=_date(), jax_version=jax.__version__,
               checkpoint="xsys_jax/data/predictor.npz", data=info, bit_for_bit=bit_for_bit,
               note="reference: jax.jit(informer.apply) at highest on this device; tops: the interpreter's "
                    "at 23 bits", results=results, skipped=skipped,
               emulation_vs_real_diff_rad=fidelity, baselines=baselines(cfg, win.x, win.y, schedule, names))
    path = Path(args.out or HERE / f"precision-device-{dev.platform}.json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(_table(results))
    print("real minus emulated, max and RMS (rad):", json.dumps(fidelity, indent=1))
    print(f"wrote {path}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", action="store_true", help="the real formats on the default device")
    ap.add_argument("--participants", nargs="*", help="default: the checkpoint's held-out participants")
    ap.add_argument("--episodes", type=int, default=3, help="episodes per participant")
    ap.add_argument("--slots", type=int, default=6000, help="slots per episode")
    ap.add_argument("--stride", type=int, default=500, help="slots between windows of an episode")
    ap.add_argument("--out", help="the JSON to write")
    ap.add_argument("--tf32-child", nargs=2, metavar=("IN", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.tf32_child:
        return main_tf32_child(*args.tf32_child)
    return main_device(args) if args.device else main_cpu(args)


if __name__ == "__main__":
    raise SystemExit(main())
