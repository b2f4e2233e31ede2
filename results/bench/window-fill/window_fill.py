"""The server's window reconstruction three ways, side by side: ``reconstruction.window`` as it is
(``window``), and candidates that find each slot's surrounding samples by a cumulative maximum and
minimum of the stamps themselves and read their values from the ring, so that two integer arrays are
materialised instead of the fills' indices, stamps and values: joint-major as the function is
(``by_stamps``) and time-major throughout (``time_major``). Each alone, feeding the attention model's
input tokens (normalise, decimate) in one fusion as XLA chooses (``+tokens``), and with the window
written out first (``|tokens``: an optimisation barrier between the two), vmapped over seeds and
episodes as in the rollout.

    python results/bench/window-fill/window_fill.py --out DIR [--seeds 10] [--episodes 88] [--calls 20]

Checks that they agree bit for bit, then times each, every call waited for, the variants alternated.
Writes ``DIR/window-fill.json``.
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "results" / "bench" / "attention-in-loop"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from xsys_jax.predictor import informer, load  # noqa: E402
from xsys_jax.system import reconstruction as R  # noqa: E402


def window_by_stamps(hist: R.History, rec: R.Received, t0, length: int, init):
    """``reconstruction.window``'s values, the surrounding samples found by their stamps."""
    num_joints, size = hist.stamp.shape
    w_l = size - 1
    grid = t0 - w_l + jnp.arange(w_l)
    entries = grid % size
    has = (hist.stamp[:, entries] == grid[None, :]) & (grid[None, :] >= 0)
    big = jnp.iinfo(jnp.int32).max
    a_raw = jax.lax.cummax(jnp.where(has, grid[None, :], -1), axis=1)  # the newest stamp at or before
    b_raw = jax.lax.cummin(jnp.where(has, grid[None, :], big), axis=1, reverse=True)  # the oldest at or after
    a_in = a_raw >= 0
    b_in = b_raw < big
    rows = jnp.arange(num_joints)[:, None]
    a_val = jnp.where(a_in, hist.value[rows, jnp.maximum(a_raw, 0) % size], hist.anchor_value[:, None])
    a_st = jnp.where(a_in, a_raw, hist.anchor_stamp[:, None])
    b_st = jnp.where(b_in, b_raw, grid[w_l - 1])
    b_val = hist.value[rows, b_st % size]
    has_a = a_st >= 0
    span = jnp.maximum(b_st - a_st, 1).astype(hist.value.dtype)
    frac = (grid[None, :] - a_st).astype(hist.value.dtype) / span
    interp = jnp.where(has_a, jnp.where(b_st == a_st, a_val, a_val + (b_val - a_val) * frac), b_val)
    grid_ij = jnp.broadcast_to(grid[:, None], (w_l, num_joints))
    past = jax.vmap(lambda tt: R.extrapolate(rec, tt, init)[0])(grid_ij)
    out = jnp.where(b_in, interp, past.T)
    return out[:, w_l - length:].T


def window_by_stamps_time_major(hist: R.History, rec: R.Received, t0, length: int, init):
    """:func:`window_by_stamps` with time the leading axis throughout (``[W_l, I]``), so that nothing is
    transposed at the end."""
    num_joints, size = hist.stamp.shape
    w_l = size - 1
    grid = t0 - w_l + jnp.arange(w_l)
    entries = grid % size
    g = grid[:, None]
    has = (hist.stamp.T[entries] == g) & (g >= 0)
    big = jnp.iinfo(jnp.int32).max
    a_raw = jax.lax.cummax(jnp.where(has, g, -1), axis=0)
    b_raw = jax.lax.cummin(jnp.where(has, g, big), axis=0, reverse=True)
    a_in = a_raw >= 0
    b_in = b_raw < big
    cols = jnp.arange(num_joints)[None, :]
    value = hist.value.T
    a_val = jnp.where(a_in, value[jnp.maximum(a_raw, 0) % size, cols], hist.anchor_value[None, :])
    a_st = jnp.where(a_in, a_raw, hist.anchor_stamp[None, :])
    b_st = jnp.where(b_in, b_raw, grid[w_l - 1])
    b_val = value[b_st % size, cols]
    has_a = a_st >= 0
    span = jnp.maximum(b_st - a_st, 1).astype(value.dtype)
    frac = (g - a_st).astype(value.dtype) / span
    interp = jnp.where(has_a, jnp.where(b_st == a_st, a_val, a_val + (b_val - a_val) * frac), b_val)
    past = jax.vmap(lambda tt: R.extrapolate(rec, tt, init)[0])(jnp.broadcast_to(g, (w_l, num_joints)))
    return jnp.where(b_in, interp, past)[w_l - length:]


def main(argv) -> int:
    from parts import histories

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=88)
    ap.add_argument("--calls", type=int, default=20)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    params, mcfg, norm, _ = informer.load(Path(load.__file__).parent.parent / load.DEFAULT_CHECKPOINT)
    joints, w_p, t0 = mcfg.num_joints, mcfg.w_p, 5000
    s, e = args.seeds, args.episodes
    hist, rec = histories(s * e, joints, w_p, t0)
    shape = lambda a: a.reshape((s, e) + a.shape[1:])  # noqa: E731
    hist, rec = jax.tree_util.tree_map(shape, hist), jax.tree_util.tree_map(shape, rec)
    init = jnp.zeros((s, e, joints), jnp.float32)

    def batched(fn):
        one = lambda h, r, q: fn(h, r, jnp.int32(t0), w_p, q)  # noqa: E731
        return jax.vmap(jax.vmap(one))

    def tokens(x):
        return informer.decimate((x - norm.mean) / norm.std, mcfg.token_slots)

    variants = {"window": R.window, "by_stamps": window_by_stamps, "time_major": window_by_stamps_time_major}
    progs = {}
    for name, fn in variants.items():
        progs[name] = jax.jit(batched(fn))
        progs[name + "+tokens"] = jax.jit(lambda h, r, q, f=batched(fn): tokens(f(h, r, q)))
        progs[name + "|tokens"] = jax.jit(lambda h, r, q, f=batched(fn): tokens(jax.lax.optimization_barrier(f(h, r, q))))
    args_ = (hist, rec, init)
    ref = np.asarray(progs["window"](*args_))
    same = {}
    for name in [*variants, *[v + "|tokens" for v in variants]]:
        if name.endswith("|tokens"):
            ref = np.asarray(progs["window+tokens"](*args_))
        got = np.asarray(progs[name](*args_))
        same[name] = bool(np.array_equal(ref, got))
        print(f"{name}: bit for bit {same[name]} (max abs difference {np.max(np.abs(ref - got)):.3g})", flush=True)
    compile_s = {}
    for name, f in progs.items():
        t = time.perf_counter()
        f.lower(*args_).compile()
        compile_s[name] = time.perf_counter() - t
        jax.block_until_ready(f(*args_))
    times = {name: [] for name in progs}
    for _ in range(args.calls):
        for name, f in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(f(*args_))
            times[name].append((time.perf_counter() - t) * 1e3)
    device = jax.devices()[0]
    rows = [dict(variant=k, median_ms=statistics.median(v), compile_s=compile_s[k], times_ms=v) for k, v in times.items()]
    for r in rows:
        print(f"{r['variant']:>18}: {r['median_ms']:.3f} ms", flush=True)
    doc = dict(command="python " + " ".join([sys.argv[0]] + argv), device=f"{device.platform} ({device.device_kind})",
               jax_version=jax.__version__, date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               seeds=s, episodes=e, window_slots=w_p, joints=joints, bit_for_bit=same, rows=rows)
    (out / "window-fill.json").write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out / 'window-fill.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
