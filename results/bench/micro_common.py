"""What the micro-benchmarks under ``results/bench/*/micro.py`` share: timing a call, and writing the
result with its command, device and date to ``$OUT`` where it is set."""

import datetime
import json
import os
import time

import jax


def timed_calls(call, n: int) -> list[float]:
    """``n`` wall times (s) of ``call()``, each waited for on the device."""
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - t0)
    return times


def save(script: str, argv, filename: str, **fields) -> None:
    """``$OUT/filename``: the command (``python script argv``), device, JAX version, date and ``fields``.
    Nothing where ``OUT`` is unset."""
    if not os.environ.get("OUT"):
        return
    d = jax.devices()[0]
    out = dict(command=f"python {script} " + " ".join(argv),
               device=f"{d.platform} ({getattr(d, 'device_kind', d.platform)})", jax_version=jax.__version__,
               date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), **fields)
    with open(os.path.join(os.environ["OUT"], filename), "w") as f:
        json.dump(out, f, indent=1)
