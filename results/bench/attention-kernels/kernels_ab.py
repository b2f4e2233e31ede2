"""Each attention-pipeline kernel alone against XLA, on a batch of windows, in one process:

* ``forecast``: the model's forecast, ``informer.apply_inputs`` vmapped (``xla``) against
  ``predictor.forecast_kernel.forecast`` (``kernel-wN``), on block means and values of synthetic motion;
* ``means``: the window's block means and values, ``reconstruction.window_means`` vmapped (``xla``) against
  ``system.window_kernel.window_means`` (``kernel-wN``), on random history rings of the pipeline's layout
  (2,000 slots, blocks of 50, the shipped model's points);

each kernel with 1, 2, 4 and 8 warps a program (the package's: each module's ``_WARPS``). The shipped checkpoint.

    python results/bench/attention-kernels/kernels_ab.py --out FILE [--windows 880] [--calls 20] [--warps 1,2,4,8]

Checks every variant's outputs against XLA's, then times the calls alternated, every call waited for. Off
a GPU the kernels run through Pallas's interpreter (one warp count only). Writes FILE (JSON).
"""

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from importlib import resources  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "results" / "bench"))
sys.path.insert(0, str(ROOT / "tests"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import micro_common  # noqa: E402
from test_pipeline import _random_rings  # noqa: E402  (rings of every packet rate)
from xsys_jax.predictor import forecast_kernel as fk, informer, load  # noqa: E402
from xsys_jax.system import reconstruction as R, window_kernel as WK  # noqa: E402
from xsys_jax.trajectories import synthetic  # noqa: E402


def warped(module, warps: int, fn):
    """``fn`` traced with ``module``'s kernel compiled for ``warps`` warps a program (its ``_WARPS``)."""
    def call(*args):
        before, module._WARPS = module._WARPS, warps
        try:  # read while the call is traced
            return fn(*args)
        finally:
            module._WARPS = before
    return call


def side_by_side(progs: dict, args: tuple, calls: int) -> list[dict]:
    outs, first = {}, {}
    for name, f in progs.items():
        t = time.perf_counter()
        outs[name] = [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.block_until_ready(f(*args)))]
        first[name] = time.perf_counter() - t
        print(f"{name}: first call {first[name]:.2f} s", flush=True)
    diffs = {k: max(float(np.max(np.abs(x - y))) for x, y in zip(v, outs["xla"])) for k, v in outs.items()}
    print("largest difference from xla: " + ", ".join(f"{k} {v:.3g}" for k, v in diffs.items()), flush=True)
    times = micro_common.alternated({k: (lambda f=f: f(*args)) for k, f in progs.items()}, calls)
    rows = [dict(variant=k, median_ms=1e3 * statistics.median(v), first_call_s=first[k],
                 largest_difference=diffs[k], times_ms=[1e3 * t for t in v]) for k, v in times.items()]
    for r in rows:
        print(f"{r['variant']:>10}: {r['median_ms']:.3f} ms", flush=True)
    return rows


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--windows", type=int, default=880)
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--warps", default="1,2,4,8")
    a = ap.parse_args(argv)
    warps = [int(w) for w in a.warps.split(",")] if jax.default_backend() == "gpu" else [4]
    params, cfg, norm, _ = informer.load(str(resources.files("xsys_jax").joinpath(load.DEFAULT_CHECKPOINT)))
    n = a.windows

    print("forecast", flush=True)
    x = jax.jit(jax.vmap(lambda k: synthetic.generate(k, cfg.w_p).q[:, :cfg.num_joints]))(jax.random.split(jax.random.key(0), n))
    means, values = jax.jit(lambda x: informer.window_inputs(cfg, x))(x)
    ops = fk.operands(params, cfg, norm)
    progs = {"xla": jax.jit(lambda m, v: informer.apply_inputs(params, cfg, norm, m, v))}
    for w in warps:
        progs[f"kernel-w{w}"] = jax.jit(warped(fk, w, lambda m, v: fk.forecast(ops, cfg, m, v)))
    forecast_rows = side_by_side(progs, (means, values), a.calls)

    print("means", flush=True)
    w_l, t0, points = cfg.w_p, 2 * cfg.w_p + 500, informer.input_points(cfg)
    hist, rec, init = _random_rings(np.random.default_rng(0), n, cfg.num_joints, w_l, t0)
    block = cfg.token_slots

    def of(fn):
        return jax.vmap(lambda h, r, q: fn(h, r, jnp.int32(t0), w_l, q, block, points))

    progs = {"xla": jax.jit(of(R.window_means))}
    for w in warps:
        progs[f"kernel-w{w}"] = jax.jit(warped(WK, w, of(WK.window_means)))
    means_rows = side_by_side(progs, (hist, rec, init), a.calls)

    micro_common.write(a.out, sys.argv[0], argv, windows=n, matmul_precision=jax.config.jax_default_matmul_precision,
                       forecast=forecast_rows, means=means_rows)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
