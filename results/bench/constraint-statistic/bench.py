"""The constraint statistic's CVaR in a fresh process: op by op (``rl.cvar_sorted``) against the compiled
program ``selection.constraint_statistic`` uses, on three shapes of cost returns (80,000, 40,000 and
8,000), each timed from the first call (compilation included), alternated over fresh processes.

    python results/bench/constraint-statistic/bench.py [REPEATS]      # writes bench-cpu.json beside it
"""

import datetime
import json
import os
import platform
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(HERE)))

CHILD = """
import os, sys, time
os.environ["JAX_DEFAULT_MATMUL_PRECISION"] = "highest"
import numpy as np, jax, jax.numpy as jnp
from xsys_jax.learn import rl, selection
x = np.random.default_rng(0).gamma(2.0, 1.0, 80000).astype(np.float32)
f = rl.cvar_sorted if sys.argv[1] == "op-by-op" else selection._cvar_sorted
t0 = time.perf_counter()
values = [float(f(jnp.asarray(x[:n]), 0.05)) for n in (80000, 40000, 8000)]
print(time.perf_counter() - t0, *values)
"""


def main(argv) -> int:
    repeats = int(argv[0]) if argv else 5
    env = {**os.environ, "XSYS_JAX_CACHE": "off", "PYTHONPATH": ROOT}
    times, values = {"op-by-op": [], "compiled": []}, {}
    for _ in range(repeats):
        for mode in times:
            out = subprocess.run([sys.executable, "-c", CHILD, mode], env=env, capture_output=True, text=True,
                                 check=True).stdout.split()
            times[mode].append(float(out[0]))
            values[mode] = [float(v) for v in out[1:]]
    result = dict(command="python results/bench/constraint-statistic/bench.py " + " ".join(argv),
                  device=f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)",
                  date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  shapes=[80000, 40000, 8000], seconds=times,
                  median_s={m: statistics.median(t) for m, t in times.items()},
                  same_values=values["op-by-op"] == values["compiled"], values=values)
    result["ratio_compiled_to_op_by_op"] = result["median_s"]["compiled"] / result["median_s"]["op-by-op"]
    with open(os.path.join(HERE, "bench-cpu.json"), "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps({k: result[k] for k in ("median_s", "ratio_compiled_to_op_by_op", "same_values")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
