"""The forward fill in ``reconstruction.window_means`` (a cumulative maximum of the sample positions over
the 2,000-slot window) four ways, side by side: ``lax.cummax`` as it is (``cummax``); a cumulative maximum
within blocks of 50 slots and one over the 40 block maxima (``blocked``); ``lax.associative_scan`` of the
maximum (``assoc``); ``blocked`` with ``associative_scan`` within the blocks (``blocked-assoc``). Each
alone (``window_means``) and followed by the forecast (``+apply``), vmapped over seeds and episodes as in
the rollout, with the shipped checkpoint, on ``bench_tokens.py``'s random rings.

    python results/bench/window-fill-scan/fill_ab.py --out FILE [--seeds 10] [--episodes 88] [--calls 20]

Checks that every variant's outputs equal ``cummax``'s bit for bit, then times them alternated.
Writes FILE (JSON: command, device, date, rows).
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "results" / "bench"))
sys.path.insert(0, str(ROOT / "results" / "bench" / "window-tokens"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import bench_tokens  # noqa: E402  (the random rings)
import micro_common  # noqa: E402

from xsys_jax.predictor import informer, load  # noqa: E402
from xsys_jax.system import reconstruction as R  # noqa: E402

CUMMAX = jax.lax.cummax


def blocked(within):
    def fill(x, axis=0, reverse=False):
        assert not reverse
        axis = axis % x.ndim
        n, b = x.shape[axis], 50
        if n % b:
            return CUMMAX(x, axis=axis)
        y = jnp.moveaxis(x, axis, -1)
        y = y.reshape(y.shape[:-1] + (n // b, b))
        inner = within(y)
        carry = CUMMAX(inner[..., -1], axis=y.ndim - 2)
        low = jnp.iinfo(x.dtype).min if jnp.issubdtype(x.dtype, jnp.integer) else -jnp.inf
        carry = jnp.concatenate([jnp.full(carry.shape[:-1] + (1,), low, x.dtype), carry[..., :-1]], axis=-1)
        out = jnp.maximum(inner, carry[..., None]).reshape(y.shape[:-2] + (n,))
        return jnp.moveaxis(out, -1, axis)
    return fill


VARIANTS = {
    "cummax": CUMMAX,
    "blocked": blocked(lambda y: CUMMAX(y, axis=y.ndim - 1)),
    "assoc": lambda x, axis=0, reverse=False: jax.lax.associative_scan(jnp.maximum, x, axis=axis),
    "blocked-assoc": blocked(lambda y: jax.lax.associative_scan(jnp.maximum, y, axis=y.ndim - 1)),
}


def arguments(argv, description: str):
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=88)
    ap.add_argument("--calls", type=int, default=20)
    return ap.parse_args(argv)


def setup(args):
    """``(params, cfg, norm, state, inputs)``: the shipped checkpoint, random rings ``[seeds, episodes, ...]``
    of its window at slot 5,000, and ``inputs(hist, rec, init)``, the block means and values of one."""
    params, cfg, norm, _ = informer.load(Path(load.__file__).parent.parent / load.DEFAULT_CHECKPOINT)
    joints, w_p, t0, s, e = cfg.num_joints, cfg.w_p, 5000, args.seeds, args.episodes
    hist, rec, init = bench_tokens.random_state(np.random.default_rng(0), s * e, joints, w_p, t0)
    state = jax.tree_util.tree_map(lambda a: a.reshape((s, e) + a.shape[1:]), (hist, rec, init))
    pts = informer.input_points(cfg)

    def inputs(h, r, q):
        return R.window_means(h, r, jnp.int32(t0), w_p, q, cfg.token_slots, pts)

    return params, cfg, norm, state, inputs


def main(argv) -> int:
    args = arguments(argv, __doc__.splitlines()[0])
    params, cfg, norm, state, inputs = setup(args)
    s, e, w_p = args.seeds, args.episodes, cfg.w_p

    progs = {}
    for name, fill in VARIANTS.items():
        jax.lax.cummax = fill  # read while the programs are traced
        try:
            for suffix, fn in (("", inputs), ("+apply", lambda h, r, q: informer.apply_inputs(params, cfg, norm, *inputs(h, r, q)))):
                progs[name + suffix] = jax.jit(jax.vmap(jax.vmap(fn))).lower(*state).compile()
        finally:
            jax.lax.cummax = CUMMAX
        print(f"compiled {name}", flush=True)
    ref = {k: jax.device_get(progs["cummax" + k](*state)) for k in ("", "+apply")}
    diff = {}
    for name in progs:
        k = "+apply" if name.endswith("+apply") else ""
        got = jax.device_get(progs[name](*state))
        diff[name] = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                         for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref[k])))
    print("largest difference to cummax:", diff, flush=True)
    times = micro_common.alternated({k: (lambda f=f: f(*state)) for k, f in progs.items()}, args.calls)
    rows = [dict(variant=k, median_ms=1e3 * statistics.median(v), times_ms=[1e3 * x for x in v], max_abs_diff=diff[k])
            for k, v in times.items()]
    for r in rows:
        print(f"{r['variant']:>20}: {r['median_ms']:.3f} ms", flush=True)
    micro_common.write(args.out, sys.argv[0], argv, seeds=s, episodes=e, window_slots=w_p, rows=rows)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
