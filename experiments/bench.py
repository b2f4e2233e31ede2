"""Benchmarks, written to results/bench/ as JSON with the command, the device and the date.

    python experiments/bench.py                 # all benchmarks on the default JAX device
    python experiments/bench.py --only kinematics --batches 1 1024 65536

Kinematics: configurations per second of FK (pose) and FK + Jacobian for the MJX and brax backends at
several batch sizes, each the median of ``--repeats`` timed calls after a compiling warm-up, with
``block_until_ready``; beside them, in the same run, MuJoCo's C functions (``mj_kinematics`` +
``mj_comPos`` + ``mj_jacSite``) called in a Python loop, the reference the ratios are taken against.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from xsys_jax import kinematics as K  # noqa: E402
from xsys_jax import model as M  # noqa: E402


def device_name() -> str:
    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    if d.platform == "cpu":
        return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"
    return f"{d.platform} ({kind})"


def timed(fn, *args, repeats: int) -> float:
    """Median seconds of ``repeats`` calls, after one warm-up (compiling) call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def mujoco_c_rate(q: np.ndarray, with_jac: bool) -> float:
    import mujoco

    m = M.mj_model()
    d = mujoco.MjData(m)
    jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
    t0 = time.perf_counter()
    for qi in q:
        d.qpos[:] = qi
        mujoco.mj_kinematics(m, d)
        if with_jac:
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jacp, jacr, 0)
    return len(q) / (time.perf_counter() - t0)


def bench_kinematics(batches, repeats: int, backends) -> list[dict]:
    lim = M.limits()
    rng = np.random.default_rng(0)
    rows = []
    q_ref = rng.uniform(lim.q_min, lim.q_max, size=(2000, 7))
    for what, with_jac in (("fk", False), ("fk+jac", True)):
        rate = mujoco_c_rate(q_ref, with_jac)
        rows.append(dict(op=what, backend="mujoco-c (python loop)", batch=1, configs_per_s=rate, ratio_vs_mujoco_c=1.0))
        print(f"{what:7s} mujoco-c           batch {1:>8d}: {rate:12.4g} configs/s", flush=True)
    ref = {r["op"]: r["configs_per_s"] for r in rows}
    for backend in backends:
        fk = jax.jit(lambda q, b=backend: K.ee_pose(q, backend=b))
        fkj = jax.jit(lambda q, b=backend: K.ee_pose_and_jacobian(q, backend=b))
        for batch in batches:
            if backend == "mjx" and jax.default_backend() == "cpu" and batch > 64:
                continue  # MJX on XLA:CPU takes seconds per call at these sizes: not a useful number
            q = jnp.asarray(rng.uniform(lim.q_min, lim.q_max, size=(batch, 7)), jnp.float32)
            for what, fn in (("fk", fk), ("fk+jac", fkj)):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(q))
                compile_s = time.perf_counter() - t0
                sec = timed(fn, q, repeats=repeats)
                rate = batch / sec
                rows.append(
                    dict(op=what, backend=backend, batch=batch, seconds_median=sec, configs_per_s=rate,
                         ratio_vs_mujoco_c=rate / ref[what], first_call_s=compile_s)
                )
                print(f"{what:7s} {backend:18s} batch {batch:>8d}: {rate:12.4g} configs/s "
                      f"({rate / ref[what]:8.3g}x MuJoCo C loop), median {sec * 1e3:.3f} ms", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/bench", help="output folder (default results/bench)")
    parser.add_argument("--only", choices=["kinematics"], default="kinematics")
    parser.add_argument("--batches", type=int, nargs="+", default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--backends", nargs="+", default=list(K.BACKENDS), choices=list(K.BACKENDS))
    parser.add_argument("--tag", default="", help="suffix of the output file name")
    args = parser.parse_args(argv)

    on_gpu = jax.default_backend() == "gpu"
    batches = args.batches or ([1, 64, 1024, 16384, 262144, 1048576] if on_gpu else [1, 64, 1024, 16384])
    repeats = args.repeats or (20 if on_gpu else 5)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = dict(
        benchmark="kinematics",
        command=" ".join(["python", "experiments/bench.py"] + (argv if argv is not None else sys.argv[1:])),
        device=device_name(),
        jax_version=jax.__version__,
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        precision="float32",
        repeats=repeats,
        rows=bench_kinematics(batches, repeats, args.backends),
    )
    platform_tag = "gpu" if on_gpu else "cpu"
    path = out_dir / f"kinematics-{platform_tag}{('-' + args.tag) if args.tag else ''}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
