"""The predictor's whole ``informer.apply`` (normalise, decimate, network, mixture head) by XLA for
several checkpoints, side by side in one process, float32 products.

    python results/predictor/compact/apply_gpu.py --out FILE [--windows 800 4096] [--calls 20] CKPT ...

Each checkpoint's program is compiled apart (``compile_s``), called twice, then the checkpoints are
called in turn, ``--calls`` rounds, each call waited for; a row holds the median. The windows are cut
from the shipped human recordings, as the training's windows are. Writes FILE (JSON: command, device,
date, rows) after every size.
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from xsys_jax.predictor import informer  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "bench", "informer-kernel"))
from micro_gpu import windows  # noqa: E402  (windows cut evenly from the human recordings)


def main(argv) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--windows", type=int, nargs="+", default=[800, 4096])
    ap.add_argument("--calls", type=int, default=20)
    a = ap.parse_args(argv)
    loaded = [(p, *informer.load(p)) for p in a.checkpoints]
    rows = []
    doc = dict(command="python " + " ".join(sys.argv), device=str(jax.devices()[0].device_kind),
               jax=jax.__version__, date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               precision=os.environ["JAX_DEFAULT_MATMUL_PRECISION"], rows=rows)
    for n in a.windows:
        x = jax.device_put(windows(loaded[0][2], n))
        progs = []
        for path, params, cfg, norm, _ in loaded:
            t = time.perf_counter()
            f = jax.jit(lambda p, w, cfg=cfg, norm=norm: informer.apply(p, cfg, norm, w)).lower(params, x).compile()
            compile_s = time.perf_counter() - t
            cost = f.cost_analysis()
            cost = cost[0] if isinstance(cost, list) else cost
            for _ in range(2):
                jax.block_until_ready(f(params, x))
            progs.append((path, f, params, compile_s, cost))
            print(f"{n} windows: {os.path.basename(path)} compiled in {compile_s:.1f} s", flush=True)
        times = [[] for _ in progs]
        for _ in range(a.calls):
            for i, (_, f, params, _, _) in enumerate(progs):
                t = time.perf_counter()
                jax.block_until_ready(f(params, x))
                times[i].append(time.perf_counter() - t)
        for (path, _, _, compile_s, cost), ts in zip(progs, times):
            rows.append(dict(checkpoint=os.path.basename(path), windows=n, median_ms=1e3 * statistics.median(ts),
                             times_ms=[1e3 * t for t in ts], compile_s=compile_s,
                             flop_per_window=cost.get("flops", 0) / n,
                             bytes_per_window=cost.get("bytes accessed", 0) / n))
            print(f"{n} windows: {os.path.basename(path)} {rows[-1]['median_ms']:.3f} ms", flush=True)
        with open(a.out, "w") as fh:
            json.dump(doc, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
