"""The CVaR threshold's steps, XLA's loop (``rl.cvar_threshold_update``) against the kernel
(``xsys_jax.learn.cvar_kernel``), side by side in one process.

    python results/bench/cvar-kernel/micro.py [SEEDS SAMPLES STEPS]     # default 10 32000 500

The paper's layout: 10 seeds, 32,000 cost-return samples each (80 episodes x 400 decisions), 500 steps,
vmapped over seeds as the update vmaps it. Prints milliseconds per call for the loop and for the kernel at
8, 16 and 32 warps, twice, in alternation, and whether each gives the loop's thresholds; writes
``$OUT/cvar-kernel-micro.json`` where ``OUT`` is set. Off a GPU the kernel runs in Pallas's interpreter, so
only the comparison of values means anything there.
"""

import datetime
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp

from xsys_jax.learn import cvar_kernel, rl

INTERPRET = jax.default_backend() != "gpu"
ALPHA, BETA = 0.05, 2e-3


def _kernel(steps: int, warps: int):
    def one(v, x, b):
        saved, cvar_kernel._warps = cvar_kernel._warps, lambda _: warps
        try:
            return cvar_kernel.threshold_update(v, x, ALPHA, b, steps, interpret=INTERPRET)
        finally:
            cvar_kernel._warps = saved
    return jax.jit(jax.vmap(one, (0, 0, None)))


def main(argv) -> int:
    seeds, n, steps = (int(a) for a in (argv[:3] if len(argv) >= 3 else (10, 32000, 500)))
    samples = jax.random.gamma(jax.random.key(0), 2.0, (seeds, n)) * 3.0
    v0 = jnp.arange(seeds, dtype=jnp.float32) * 0.5
    beta = jnp.float32(BETA)
    loop = jax.jit(jax.vmap(lambda v, x, b: rl.cvar_threshold_update(v, x, ALPHA, b, steps), (0, 0, None)))
    impls = {"loop": loop, **{f"kernel, {w} warps": _kernel(steps, w) for w in (8, 16, 32)}}
    reference = jax.block_until_ready(loop(v0, samples, beta))
    rows = []
    for _ in range(2):
        for name, f in impls.items():
            t0 = time.perf_counter()
            try:
                out = jax.block_until_ready(f(v0, samples, beta))
            except Exception as err:  # noqa: BLE001  a kernel that does not compile is a result too
                print(f"{name}: failed: {str(err).splitlines()[0][:300]}", flush=True)
                rows.append(dict(impl=name, failed=str(err).splitlines()[0][:300]))
                continue
            first = time.perf_counter() - t0
            times = []
            for _ in range(20):
                t0 = time.perf_counter()
                jax.block_until_ready(f(v0, samples, beta))
                times.append(time.perf_counter() - t0)
            diff = float(jnp.max(jnp.abs(out - reference)))
            rows.append(dict(impl=name, median_ms=statistics.median(times) * 1e3, min_ms=min(times) * 1e3,
                             first_call_s=first, max_abs_difference=diff, exact=bool(jnp.all(out == reference))))
            print(f"{name:16s} {seeds} x {n}, {steps} steps: {rows[-1]['median_ms']:8.3f} ms a call "
                  f"(min {rows[-1]['min_ms']:.3f}), first call {first:.1f} s, |difference| {diff:.3g}", flush=True)
    if os.environ.get("OUT"):
        d = jax.devices()[0]
        out = dict(command="python results/bench/cvar-kernel/micro.py " + " ".join(argv),
                   device=f"{d.platform} ({getattr(d, 'device_kind', d.platform)})", jax_version=jax.__version__,
                   date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                   seeds=seeds, samples=n, steps=steps, rows=rows)
        with open(os.path.join(os.environ["OUT"], "cvar-kernel-micro.json"), "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
