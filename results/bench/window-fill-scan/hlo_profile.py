"""Where ``reconstruction.window_means`` and the forecast after it spend their device time: the optimised
HLO of the block means' program, and a ``jax.profiler`` trace of each program, summarised per kernel;
with two ways of putting the ring in window order (the package's gather, ``gather``; a dynamic slice of
the ring written twice, ``doubled``) and two forward fills (the package's cumulative maximum of the
positions then a gather of their values; the positions and values filled together by one
``associative_scan``, ``pair``), timed side by side.

    python results/bench/window-fill-scan/hlo_profile.py --out FOLDER [--seeds 10] [--episodes 88] [--calls 20]

On ``bench_tokens.py``'s random rings, vmapped over seeds and episodes, the shipped checkpoint. Writes
FOLDER/window-means-hlo.txt, FOLDER/apply-inputs-hlo.txt (the forecast from the inputs), FOLDER/kernels.json (per program: kernels a call, device us a call, the top
kernels) and FOLDER/order-ab.json (the variants' times and largest differences).
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT / "results" / "bench"))
sys.path.insert(0, str(ROOT / "results" / "bench" / "window-tokens"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fill_ab  # noqa: E402  (the arguments and the random rings)
import micro_common  # noqa: E402
import profile_round  # noqa: E402

from xsys_jax.predictor import informer  # noqa: E402
from xsys_jax.system import reconstruction as R  # noqa: E402

GATHER, FILL = R._in_window_order, R._forward_fill


def doubled(ring, base):
    size = ring.shape[1]
    return jax.lax.dynamic_slice_in_dim(jnp.concatenate([ring, ring], axis=1), base % size, size - 1, axis=1)


def pair_fill(has, value):
    """The positions and their values forward-filled together by one ``associative_scan``, no gather."""
    pos = jnp.where(has, jnp.arange(has.shape[1])[None, :], -1)

    def combine(a, b):
        return jnp.maximum(a[0], b[0]), jnp.where(b[0] > a[0], b[1], a[1])

    return jax.lax.associative_scan(combine, (pos, jnp.broadcast_to(value, pos.shape)), axis=1)


VARIANTS = {"gather": (GATHER, FILL), "doubled": (doubled, FILL), "pair": (GATHER, pair_fill),
            "doubled-pair": (doubled, pair_fill)}


def main(argv) -> int:
    args = fill_ab.arguments(argv, __doc__.splitlines()[0])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    params, cfg, norm, state, inputs = fill_ab.setup(args)
    s, e, w_p = args.seeds, args.episodes, cfg.w_p

    def compiled(fn, *a):
        return jax.jit(jax.vmap(jax.vmap(fn))).lower(*a).compile()

    progs = {}
    for name, (order, fill) in VARIANTS.items():
        R._in_window_order, R._forward_fill = order, fill  # read while the programs are traced
        try:
            progs[name] = compiled(inputs, *state)
            progs[name + "+apply"] = compiled(lambda h, r, q: informer.apply_inputs(params, cfg, norm, *inputs(h, r, q)),
                                              *state)
        finally:
            R._in_window_order, R._forward_fill = GATHER, FILL
        print(f"compiled {name}", flush=True)
    (out / "window-means-hlo.txt").write_text(progs["gather"].as_text())
    means = progs["gather"](*state)
    progs["apply_inputs"] = compiled(lambda m, v: informer.apply_inputs(params, cfg, norm, m, v), *means)
    (out / "apply-inputs-hlo.txt").write_text(progs["apply_inputs"].as_text())
    args_of = {k: (means if k == "apply_inputs" else state) for k in progs}
    def largest(k):
        ref = "gather+apply" if k.endswith("+apply") else "gather"
        return float(max(np.max(np.abs(np.asarray(a) - np.asarray(b))) for a, b in zip(
            jax.tree_util.tree_leaves(progs[k](*state)), jax.tree_util.tree_leaves(progs[ref](*state)))))

    diff = {k: largest(k) for k in progs if k != "apply_inputs"}
    print("largest difference to gather:", diff, flush=True)
    times = micro_common.alternated({k: (lambda k=k: progs[k](*args_of[k])) for k in progs}, args.calls)
    rows = [dict(variant=k, median_ms=1e3 * statistics.median(v), times_ms=[1e3 * x for x in v]) for k, v in times.items()]
    for r in rows:
        print(f"{r['variant']:>16}: {r['median_ms']:.3f} ms", flush=True)
    micro_common.write(out / "order-ab.json", sys.argv[0], argv, seeds=s, episodes=e, difference=diff, rows=rows)
    kernels = {}
    for k in ("gather", "apply_inputs", "gather+apply"):
        with tempfile.TemporaryDirectory() as tmp:
            jax.block_until_ready(progs[k](*args_of[k]))
            with jax.profiler.trace(tmp):
                for _ in range(10):
                    jax.block_until_ready(progs[k](*args_of[k]))
            summary = profile_round.summarise_trace(Path(tmp), top=40)
        if not summary["devices"]:
            print(f"{k}: the trace has no device kernels (a CPU)", flush=True)
            continue
        dev = next(iter(summary["devices"].values()))
        kernels[k] = dict(kernels_per_call=dev["kernels"] / 10, busy_us_per_call=dev["busy_us"] / 10,
                          top=[dict(name=t["name"], us_per_call=t["us"] / 10, per_call=t["count"] / 10) for t in dev["top"]])
        print(f"{k}: {kernels[k]['kernels_per_call']:.0f} kernels, {kernels[k]['busy_us_per_call']:.0f} us a call", flush=True)
        for t in kernels[k]["top"][:12]:
            print(f"   {t['us_per_call']:8.1f} us  x{t['per_call']:.0f}  {t['name'][:90]}", flush=True)
    micro_common.write(out / "kernels.json", sys.argv[0], argv, seeds=s, episodes=e, programs=kernels)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
