"""What the micro-benchmarks under ``results/bench/*/`` share: timing a call, timing several in turn,
and writing the result with its command, device and date."""

import datetime
import json
import os
import time
from pathlib import Path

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


def alternated(calls: dict, n: int) -> dict[str, list[float]]:
    """For each named zero-argument call, ``n`` wall times (s), each waited for on the device, the calls
    taken in turn so that a slow spell of the host falls on all of them."""
    times = {name: [] for name in calls}
    for _ in range(n):
        for name, call in calls.items():
            times[name] += timed_calls(call, 1)
    return times


def write(path, script: str, argv, **fields) -> dict:
    """``path`` (JSON, folders made): the command (``python script argv``), device, JAX version, date and
    ``fields``; returns what it wrote."""
    d = jax.devices()[0]
    doc = dict(command=f"python {script} " + " ".join(argv),
               device=f"{d.platform} ({getattr(d, 'device_kind', d.platform)})", jax_version=jax.__version__,
               date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), **fields)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}", flush=True)
    return doc
