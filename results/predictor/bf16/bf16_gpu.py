"""The attention predictor's cost by precision on one device: the forecast alone and the pipeline as
training runs it, float32 (matmuls at ``highest``, as the benchmarks run, and at ``default``, TF32 on a
GPU) against bfloat16, side by side in one process.

    python results/predictor/bf16/bf16_gpu.py [--batch 4096] [--slots 2500] [--repeats 3] [--out DIR]

Writes ``DIR/bf16-<platform>.json`` (default this folder):

- ``forecast`` rows: ``informer.apply`` of the shipped checkpoint on ``batch`` windows, jitted: first call,
  median, XLA's compiled FLOP and byte counts, the largest difference from float32 at ``highest``, and
  the same with full rather than ProbSparse encoder attention (the params serve both);
- ``kernels``: the forecast's ten costliest device kernels per variant, from a ``jax.profiler`` trace
  (GPU only);
- ``pipeline`` rows: ``experiments/bench.py``'s scaling benchmark (the held preset's initial policy, one
  run's ``batch`` episodes of ``slots`` slots rolled out by ``cppo.eval_round``), the predictor every 10
  slots, per variant, and the baseline framework's row once, beside the first.

bfloat16 means :func:`bf16_accuracy.network_in`: the network's parameters and tokens in bfloat16, its
output cast back; the normalisation, the classical forecasts and the blend stay float32.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import datetime
import gzip
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT / "experiments"))

import bench  # noqa: E402
from bf16_accuracy import CHECKPOINT, network_in  # noqa: E402

from xsys_jax.config import load_config  # noqa: E402
from xsys_jax.predictor import informer  # noqa: E402
from xsys_jax.trajectories import synthetic  # noqa: E402

# short name -> (name, network dtype, matmul precision)
VARIANTS = {"highest": ("float32, highest", jnp.float32, "highest"),
            "default": ("float32, default", jnp.float32, "default"),
            "bf16": ("bfloat16, default", jnp.bfloat16, "default")}


def kernels_of(trace_dir: str, top: int = 10) -> list[list]:
    """``[name, count, device us]`` of the costliest device kernels in a perfetto trace."""
    paths = sorted(Path(trace_dir).rglob("perfetto_trace.json.gz"))
    if not paths:
        return []
    ev = json.load(gzip.open(paths[-1], "rt"))
    ev = ev["traceEvents"] if isinstance(ev, dict) else ev
    names = {e["pid"]: e["args"]["name"] for e in ev if e.get("ph") == "M" and e.get("name") == "process_name"}
    acc = collections.defaultdict(lambda: [0, 0.0])
    for e in ev:
        if e.get("ph") == "X" and "dur" in e and "GPU" in names.get(e["pid"], ""):
            r = acc[e["name"]]
            r[0] += 1
            r[1] += e["dur"]
    return sorted(([k, v[0], round(v[1], 1)] for k, v in acc.items()), key=lambda r: -r[2])[:top]


def bench_forecast(batch: int, repeats: int, on_gpu: bool, variants) -> tuple[list[dict], dict]:
    params, mcfg, norm, _ = informer.load(CHECKPOINT)
    q = synthetic.generate_batch(jax.random.key(3), batch, mcfg.w_p).q[..., :mcfg.num_joints]
    rows, kernels, ref = [], {}, {}
    for attention in (mcfg.attention, "full"):
        cfg = dataclasses.replace(mcfg, attention=attention)
        for name, dtype, precision in variants:
            with network_in(dtype), jax.default_matmul_precision(precision):
                fn = jax.jit(lambda w, c=cfg: informer.apply(params, c, norm, w))
                first, compiled, out = bench._first_call(fn, (q,))
            sec = bench._medians([lambda: compiled(q)], repeats)[0]
            flops, nbytes = bench._cost(compiled)
            out = np.asarray(out, np.float64)
            ref.setdefault(attention, out)
            row = dict(variant=name, attention=attention, batch=batch, first_call_s=first, seconds_median=sec,
                       forecasts_per_s=batch / sec, flops_per_forecast=flops / batch,
                       bytes_per_forecast=nbytes / batch,
                       max_abs_difference_rad=float(np.max(np.abs(out - ref[attention]))),
                       max_abs_difference_from_probsparse_rad=float(np.max(np.abs(out - ref[mcfg.attention]))))
            rows.append(row)
            print(f"forecast {attention:10s} {name:18s}: {sec * 1e3:8.2f} ms for {batch} "
                  f"({row['forecasts_per_s']:.3g}/s), first call {first:.1f} s, {flops / batch:.3g} FLOP "
                  f"{nbytes / batch:.3g} B a forecast, max |diff| {row['max_abs_difference_rad']:.2e} rad",
                  flush=True)
            if on_gpu:
                with tempfile.TemporaryDirectory() as tmp:
                    with jax.profiler.trace(tmp, create_perfetto_trace=True):
                        for _ in range(3):
                            jax.block_until_ready(compiled(q))
                    kernels[f"{attention}, {name}"] = kernels_of(tmp)
    return rows, kernels


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--slots", type=int, default=2500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(HERE))
    ap.add_argument("--skip-pipeline", action="store_true", help="the forecast rows only")
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS),
                    help="float32 at highest (the reference, always first), float32 at default, bfloat16")
    args = ap.parse_args(argv)
    on_gpu = jax.default_backend() == "gpu"
    t0 = time.perf_counter()
    variants = [VARIANTS[v] for v in ["highest"] + [v for v in args.variants if v != "highest"]]
    forecast, kernels = bench_forecast(args.batch, args.repeats, on_gpu, variants)
    pipeline = []
    if not args.skip_pipeline:
        base = load_config(bench.HELD, [])
        for i, (name, dtype, precision) in enumerate(variants):
            with network_in(dtype), jax.default_matmul_precision(precision):
                rows = bench.bench_scaling(base, [args.batch], args.repeats, args.slots, [("attention", 10)],
                                           attention_max_batch=args.batch, baseline=i == 0)
            pipeline += [dict(r, variant=name) for r in rows]
    out = dict(command=" ".join(["python", "results/predictor/bf16/bf16_gpu.py"] + list(argv or sys.argv[1:])),
               device=bench.device_name(), jax_version=jax.__version__,
               date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               checkpoint="xsys_jax/data/predictor.npz", wall_s=time.perf_counter() - t0,
               note="forecast: informer.apply on batch windows (synthetic motion), jitted; flops/bytes from the "
                    "compiled program's cost_analysis; max_abs_difference_rad against float32 at highest with the "
                    "same attention. pipeline: bench.py's scaling rows (predict_every 10) under each variant; "
                    "the baseline framework's row does not use the network",
               forecast=forecast, kernels=kernels, pipeline=pipeline)
    path = Path(args.out) / f"bf16-{'gpu' if on_gpu else 'cpu'}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path} ({out['wall_s']:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
