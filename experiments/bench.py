"""Benchmarks, written to results/bench/ as JSON with the command, the device and the date.

    python experiments/bench.py                 # all benchmarks on the default JAX device
    python experiments/bench.py --only kinematics --batches 1 1024 65536
    python experiments/bench.py --only pipeline --slots 50000 --batches 1 64 4096 --unrolls 1 8
    python experiments/bench.py --only predictor --slots 2500 --predict-every 1 10 50
    python experiments/bench.py --only floor --batches 64

Pipeline: simulated slots per second (batch x episode slots / median seconds) of whole jitted, vmapped
episodes, for the baseline framework and for linear prediction with predictive deadband, against the
plain NumPy reference loop (xsys_jax.system.reference) run in the same process.

Floor: per slot, the FLOPs and bytes of one pipeline step as XLA counts them, and the time a
paper-scale run's rollouts would take at the device's peak rates, beside the count of slot steps that
must run in sequence.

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

from xsys_jax.system import kinematics as K  # noqa: E402
from xsys_jax.system import model as M  # noqa: E402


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


def bench_pipeline(batches, repeats: int, num_slots: int, unrolls, ref_slots: int, branchless=None) -> list[dict]:
    """Slots per second of whole episodes (vmapped over the batch) for two configurations, beside the
    NumPy reference loop on the same system."""
    from xsys_jax.system import pipeline as P, reference, scheduling as S
    from xsys_jax.config import SystemConfig
    from xsys_jax.trajectories import synthetic

    cfg = SystemConfig(episode_ms=float(num_slots))
    setups = [
        ("baseline framework (hold, every slot)", "hold", "every_slot", S.fixed_params(1), dict(horizon=1)),
        ("linear + predictive deadband", "linear", "deadband_linear", S.deadband_params(0.002, 10),
         dict(horizon=10, threshold=0.002)),
    ]
    rows = []
    q_ref = np.asarray(synthetic.generate(jax.random.key(0), max(ref_slots, cfg.w_l + 1)).q, np.float64)
    ref_cfg = SystemConfig(episode_ms=float(len(q_ref)), w_l_ms=min(cfg.w_l_ms, len(q_ref) - 1.0))
    for label, pred, sched, sp, kw in setups:
        rng = np.random.default_rng(0)
        zeta, u = rng.normal(size=(len(q_ref), 5)), rng.uniform(size=(len(q_ref), 5))
        t0 = time.perf_counter()
        reference.reference_episode(ref_cfg, q_ref, zeta, u, pred, sched, **kw)
        ref_rate = len(q_ref) / (time.perf_counter() - t0)
        rows.append(dict(op="pipeline", setup=label, backend="numpy reference (python loop)", batch=1,
                         slots_per_s=ref_rate, ratio_vs_reference=1.0))
        print(f"pipeline {label:40s} numpy reference        : {ref_rate:12.4g} slots/s", flush=True)
        for unroll in unrolls:
            pipe = P.Pipeline.build(cfg, pred, sched, num_slots=num_slots, unroll=unroll, branchless=branchless)
            ep = P.EpisodeParams(P.system_params(cfg), sp)
            run = jax.jit(jax.vmap(lambda k, q, pos, quat: P.episode(
                pipe, ep, k, q, K.ArmKinematics(pos, quat, None))[0].mean_error))
            for batch in batches:
                traj = synthetic.generate_batch(jax.random.key(batch), batch, num_slots)
                kin = K.along_trajectory(traj.q, with_jacobian=False)
                keys = jax.random.split(jax.random.key(1), batch)
                args = (keys, traj.q, kin.pos, kin.quat)
                t1 = time.perf_counter()
                jax.block_until_ready(run(*args))
                compile_s = time.perf_counter() - t1
                sec = timed(run, *args, repeats=repeats)
                rate = batch * num_slots / sec
                rows.append(dict(op="pipeline", setup=label, backend=f"jax ({K.default_backend()} FK)", unroll=unroll,
                                 branchless=pipe.branchless,
                                 batch=batch, num_slots=num_slots, seconds_median=sec, slots_per_s=rate,
                                 ratio_vs_reference=rate / ref_rate, first_call_s=compile_s))
                print(f"pipeline {label:40s} unroll {unroll} {'select' if pipe.branchless else 'cond  '} "
                      f"batch {batch:>5d}: {rate:12.4g} slots/s "
                      f"({rate / ref_rate:8.3g}x reference), median {sec:.3f} s", flush=True)
                del traj, kin, args
    return rows


def bench_predictor_pipeline(batches, repeats: int, num_slots: int, every_list, checkpoint=None) -> list[dict]:
    """Slots per second of the pipeline with the attention predictor (the shipped checkpoint) run every
    ``predict_every`` slots, beside the linear predictor on the same system and schedule."""
    from xsys_jax.system import pipeline as P, scheduling as S
    from xsys_jax.config import SystemConfig
    from xsys_jax.predictor.load import load_predictor
    from xsys_jax.trajectories import synthetic

    predictor, pparams = load_predictor(checkpoint)
    rows = []
    for every in every_list:
        cfg = SystemConfig(episode_ms=float(num_slots), predict_every=every)
        # predict_every > 1: the block scan (the default) and, beside it, one scan over slots
        scans = (True,) if every == 1 else (True, False)
        for label, pred, pp, block in [(lab, pr, pp, b) for lab, pr, pp in (("linear", "linear", ()),
                                       ("attention", predictor, pparams)) for b in scans]:
            pipe = P.Pipeline.build(cfg, pred, "deadband_linear", num_slots=num_slots, block_scan=block)
            ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.005, 20), pp)
            run = jax.jit(jax.vmap(lambda k, q, pos, quat: P.episode(
                pipe, ep, k, q, K.ArmKinematics(pos, quat, None))[0].mean_error))
            for batch in batches:
                traj = synthetic.generate_batch(jax.random.key(batch), batch, num_slots)
                kin = K.along_trajectory(traj.q, with_jacobian=False)
                args = (jax.random.split(jax.random.key(1), batch), traj.q, kin.pos, kin.quat)
                t1 = time.perf_counter()
                err = jax.block_until_ready(run(*args))
                compile_s = time.perf_counter() - t1
                sec = timed(run, *args, repeats=repeats)
                rate = batch * num_slots / sec
                scan = "blocks" if block and every > 1 else "slots"
                rows.append(dict(op="pipeline+predictor", predictor=label, predict_every=every, batch=batch,
                                 num_slots=num_slots, seconds_median=sec, slots_per_s=rate, scan=scan,
                                 branchless=pipe.branchless, mean_error=float(np.mean(err)), first_call_s=compile_s))
                print(f"pipeline {label:9s} predict_every {every:3d} scan {scan:6s} batch {batch:>5d}: {rate:12.4g} slots/s, "
                      f"mean error {float(np.mean(err)):.5f}, median {sec:.3f} s", flush=True)
    return rows


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


PEAKS = {  # dense float32 (non-tensor-core) FLOP/s and HBM bytes/s, from the vendors' data sheets (SXM parts)
    "H100": dict(flops=67e12, bytes=3.35e12),
    "H200": dict(flops=67e12, bytes=4.8e12),
}
PAPER_SLOTS = 10 * 800 * 50_000  # slot steps of the training rollouts of a paper-scale run (10 seeds x 800 x 50 s)
PAPER_SEQUENTIAL = 800 // 80 * 50_000  # of them in sequence: 10 rounds of 50,000 slots (80 episodes side by side)


def _cost(compiled) -> tuple[float, float]:
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return float(ca.get("flops", float("nan"))), float(ca.get("bytes accessed", float("nan")))


def bench_floor(batch: int, checkpoint=None) -> list[dict]:
    """Per slot, the FLOPs and the bytes accessed of one pipeline step as XLA's cost analysis counts them
    (one compiled, vmapped step over ``batch`` episodes, divided by ``batch``), for the baseline framework
    and the predictive deadband with the linear and the attention predictor (a predicting slot and a
    slot between predictions); from them the floor of a paper-scale run's rollouts on each device of
    :data:`PEAKS`, against the floor set by the slots that must run one after another."""
    from xsys_jax.system import pipeline as P, scheduling as S
    from xsys_jax.config import SystemConfig
    from xsys_jax.predictor.load import load_predictor
    from xsys_jax.trajectories import synthetic

    predictor, pparams = load_predictor(checkpoint)
    cfg = SystemConfig(episode_ms=4000.0, predict_every=10)
    traj = synthetic.generate_batch(jax.random.key(0), batch, 4000)
    kin = K.along_trajectory(traj.q, with_jacobian=False)
    rows = []
    setups = [("baseline framework (hold, every slot)", "hold", "every_slot", S.fixed_params(1), (), (None,)),
              ("linear + predictive deadband", "linear", "deadband_linear", S.deadband_params(0.005, 10), (), (None,)),
              ("attention + predictive deadband", predictor, "deadband_linear", S.deadband_params(0.005, 10), pparams,
               (True, False))]
    for label, pred, sched, sp, pp, modes in setups:
        pipe = P.Pipeline.build(cfg, pred, sched, num_slots=4000)
        ep = P.EpisodeParams(P.system_params(cfg), sp, pp)
        carry = jax.vmap(lambda q: P.init_carry(pipe, ep, q[0]))(traj.q)
        x = jax.tree_util.tree_map(lambda a: a[:, 2500], jax.vmap(lambda q, pos, quat: P.slot_inputs(
            pipe, q, K.ArmKinematics(pos, quat, None)))(traj.q, kin.pos, kin.quat))
        keys = jax.random.split(jax.random.key(1), batch)
        for mode in modes:
            fn = jax.jit(jax.vmap(lambda k, q, c, xi, m=mode: P.step(pipe, ep, k, q[0], c, xi, m)[0]))
            compiled = fn.lower(keys, traj.q, carry, x).compile()
            flops, nbytes = _cost(compiled)
            loops = "while" in compiled.as_text()
            row = dict(op="floor", setup=label, predict_now={None: "every slot", True: "yes", False: "no"}[mode],
                       batch=batch, flops_per_slot=flops / batch, bytes_per_slot=nbytes / batch,
                       has_inner_loops=loops)
            for dev, peak in PEAKS.items():
                row[f"{dev}_floor_s"] = PAPER_SLOTS * max(flops / batch / peak["flops"], nbytes / batch / peak["bytes"])
            rows.append(row)
            print(f"floor {label:34s} predict {row['predict_now']:10s}: {flops / batch:10.4g} FLOP/slot, "
                  f"{nbytes / batch:10.4g} B/slot{' (inner loops counted once)' if loops else ''}; paper-scale "
                  f"rollouts at peak: H100 {row['H100_floor_s']:.3g} s, H200 {row['H200_floor_s']:.3g} s", flush=True)
    print(f"floor: {PAPER_SEQUENTIAL} slot steps of a paper-scale run's rollouts run one after another: "
          f"{PAPER_SEQUENTIAL * 5e-6:.3g} s at 5 us per step, {PAPER_SEQUENTIAL * 50e-6:.3g} s at 50 us", flush=True)
    rows.append(dict(op="sequential floor", sequential_slot_steps=PAPER_SEQUENTIAL,
                     seconds_at_5us=PAPER_SEQUENTIAL * 5e-6, seconds_at_50us=PAPER_SEQUENTIAL * 50e-6))
    return rows


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/bench", help="output folder (default results/bench)")
    parser.add_argument("--only", choices=["kinematics", "pipeline", "predictor", "floor", "all"], default="all")
    parser.add_argument("--predict-every", type=int, nargs="+", default=[1, 10, 50])
    parser.add_argument("--slots", type=int, default=None,
                        help="episode length (default: 50000 for pipeline; 5000 GPU / 2500 CPU for predictor)")
    parser.add_argument("--unrolls", type=int, nargs="+", default=None)
    parser.add_argument("--branchless", choices=["auto", "on", "off"], default="auto",
                        help="periodic steps by select (on) or lax.cond (off); auto: select on GPU")
    parser.add_argument("--batches", type=int, nargs="+", default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--backends", nargs="+", default=list(K.BACKENDS), choices=list(K.BACKENDS))
    parser.add_argument("--tag", default="", help="suffix of the output file name")
    args = parser.parse_args(argv)

    on_gpu = jax.default_backend() == "gpu"
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    platform_tag = "gpu" if on_gpu else "cpu"
    command = " ".join(["python", "experiments/bench.py"] + (argv if argv is not None else sys.argv[1:]))

    def save(name: str, rows: list[dict], repeats: int) -> None:
        result = dict(benchmark=name, command=command, device=device_name(), jax_version=jax.__version__,
                      date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                      precision="float32", repeats=repeats, rows=rows)
        path = out_dir / f"{name}-{platform_tag}{('-' + args.tag) if args.tag else ''}.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(path)
        print(f"wrote {path}", flush=True)

    if args.only in ("kinematics", "all"):
        batches = args.batches or ([1, 64, 1024, 16384, 262144, 1048576] if on_gpu else [1, 64, 1024, 16384])
        repeats = args.repeats or (20 if on_gpu else 5)
        save("kinematics", bench_kinematics(batches, repeats, args.backends), repeats)
    if args.only in ("pipeline", "all"):
        batches = args.batches or ([1, 16, 256, 1024, 4096] if on_gpu else [1, 4, 16, 64])
        repeats = args.repeats or 3
        unrolls = args.unrolls or ([1, 8] if on_gpu else [1])
        branchless = {"auto": None, "on": True, "off": False}[args.branchless]
        save("pipeline", bench_pipeline(batches, repeats, args.slots or 50_000, unrolls, ref_slots=3000,
                                        branchless=branchless), repeats)
    if args.only in ("predictor", "all"):
        batches = args.batches or ([1, 64, 256] if on_gpu else [1, 4])
        slots = args.slots or (5000 if on_gpu else 2500)
        repeats = args.repeats or 2
        save("pipeline-predictor", bench_predictor_pipeline(batches, repeats, slots, args.predict_every), repeats)
    if args.only in ("floor", "all"):
        save("floor", bench_floor((args.batches or [64])[0]), 0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
