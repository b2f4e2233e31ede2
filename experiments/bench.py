"""Benchmarks, written to results/bench/ as JSON with the command, the device and the date (the scaling and
training files at every row, ``complete`` false until their benchmark ends).

    python experiments/bench.py                 # floor, scaling, round and training on the default JAX device
    python experiments/bench.py --only scaling --batches 1024 4096 --predict-every 1 10 --slots 5000
    python experiments/bench.py --only round --scale paper --predictors linear:1 attention:10
    python experiments/bench.py --only round --scale cpu learn.seeds=1          # key=value overrides, anywhere
    python experiments/bench.py --only training --time-limit 600 --predictors attention:10
    python experiments/bench.py --only floor --batches 64
    python experiments/bench.py --only kinematics --batches 1 1024 65536        # not part of "all"
    python experiments/bench.py --only pipeline --slots 50000 --batches 1 64 4096 --unrolls 1 8
    python experiments/bench.py --only predictor --slots 2500 --predict-every 1 10 50

The learner's speed (``make bench``; the learner is the preset of the paper-scale runs,
experiments/cppo-held.toml, or ``--config``, with the key=value overrides):

Scaling (pipeline-scaling-<platform>.json): simulated slots per second against the number of parallel
episodes, for the baseline framework (hold, every slot) and for the policy scheduler as training runs it
(the learner's initial policy, one run's episodes rolled out by ``cppo.eval_round`` without updates),
per predictor and ``predict_every``; first call (compiling) and median apart, and the device memory.
An out-of-memory batch is recorded as such and ends its setup.

Round (round-<platform>.json): one C-PPO round at the paper layout (``--scale paper``: 10 seeds x 80
parallel episodes of 50 s; ``--scale cpu``: 2 x 8 of 4 s) split into the round's trajectories, the
rollout (the slot scan alone), the whole round, update = round - rollout, and the validation after it;
with the round's counts (slot steps in sequence, updates, minibatch steps, CVaR threshold iterations).

Training (training-<platform>.json): whole training runs (``train.train``, evaluation included) per
predictor (``--scale paper``: the held preset, 10 seeds x 800 episodes of 50 s; ``--scale cpu``: 2 x 32
of 2.4 s, 8 parallel, four rounds so that the median round is past the compiling ones): training time,
samples per second, the first (compiling) and the median round from the run's MCAP log; with
``--time-limit`` a run stopped early says so and projects its full length.

Floor: per slot, the FLOPs and bytes of one pipeline step as XLA counts them, and the time a
paper-scale run's rollouts would take at the device's peak rates, beside the count of slot steps that
must run in sequence and what each costs at least: one step of a device loop, and each dependent kernel
in it (a chain of small matrix products over the paper's 800 episodes side by side, timed).

Pipeline: simulated slots per second (batch x episode slots / median seconds) of whole jitted, vmapped
episodes, for the baseline framework and for linear prediction with predictive deadband, against the
plain NumPy reference loop (xsys_jax.system.reference) run in the same process.

Kinematics: configurations per second of FK (pose) and FK + Jacobian for the MJX, brax and chain backends
at several batch sizes, each the median of ``--repeats`` timed calls after a compiling warm-up (its time
the row's ``first_call_s``), with
``block_until_ready``; beside them, in the same run, MuJoCo's C functions (``mj_kinematics`` +
``mj_comPos`` + ``mj_jacSite``) called in a Python loop, the reference the ratios are taken against.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import gc
import json
import math
import os
import platform
import re
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from xsys_jax import kernels  # noqa: E402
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
                      f"({rate / ref[what]:8.3g}x MuJoCo C loop), median {sec * 1e3:.3f} ms, first call {compile_s:.2f} s",
                      flush=True)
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
                rows.append(dict(op="pipeline", setup=label, backend=f"jax ({K.DEFAULT_BACKEND} FK)", unroll=unroll,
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
PAPER_SIDE_BY_SIDE = 10 * 80  # episodes in one slot step of a paper-scale round (10 seeds x 80)


def _cost(compiled) -> tuple[float, float]:
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return float(ca.get("flops", float("nan"))), float(ca.get("bytes accessed", float("nan")))


def sequential_iterations(jaxpr) -> int:
    """The loop iterations a program runs one after another: a ``scan`` of length ``L`` (unrolled ``u``
    times) over a body ``B`` counts ``ceil(L / u) (1 + sequential_iterations(B))``; a ``cond`` its
    costliest branch; other calls their inner programs. On a latency-bound device each iteration costs at
    least a kernel launch and the loop's own bookkeeping, whatever the batch."""
    total = 0
    for e in jaxpr.eqns:
        name = e.primitive.name
        if name == "scan":
            unroll = e.params.get("unroll", 1)
            unroll = 1 if isinstance(unroll, bool) or not unroll else int(unroll)
            total += -(-e.params["length"] // unroll) * (1 + sequential_iterations(e.params["jaxpr"].jaxpr))
        elif name == "while":  # trip count unknown when tracing: counted once
            total += 1 + sequential_iterations(e.params["body_jaxpr"].jaxpr)
        elif name == "cond":
            total += max(sequential_iterations(b.jaxpr) for b in e.params["branches"])
        else:
            for v in e.params.values():
                for x in (v if isinstance(v, (tuple, list)) else (v,)):
                    inner = getattr(x, "jaxpr", x)
                    if hasattr(inner, "eqns"):
                        total += sequential_iterations(inner)
    return total


def bench_sequential(config: str | Path = None, overrides=()) -> list[dict]:
    """Per program of a paper-scale run (the held preset: 10 seeds x 80 episodes of 50 s), the loop
    iterations that run in sequence (:func:`sequential_iterations`, from the traced program; nothing is
    compiled), and per paper-scale training run: 10 rounds that validate beside them, the last round's
    validation on its own, the final evaluation."""
    import functools

    from xsys_jax.config import load_config
    from xsys_jax.learn import cppo, rl
    from xsys_jax.system import pipeline as P

    cfg = load_config(config or HELD, overrides)
    lc = cfg.learn
    learner, pred = cppo.make_learner(cfg)
    s_n, e_n, t_n, v_n = lc.seeds, lc.parallel_episodes, learner.pipe.num_slots, max(1, lc.select_episodes)
    n_base = learner.pcfg.state_dim - (3 * cfg.system.num_joints if lc.send_state else 0)
    bounds = rl.MinMax(jnp.zeros(n_base), jnp.ones(n_base))
    spec = lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype) if hasattr(a, "shape") else a  # noqa: E731
    st = jax.tree_util.tree_map(spec, jax.vmap(lambda k: cppo.init_state(learner, k, bounds))(
        jax.random.split(jax.random.key(0), s_n)))
    hyper = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct((s_n,), jnp.float32), cppo.hyper_of(lc))
    ep = P.EpisodeParams(P.system_params(cfg.system), (), pred)
    keys = jax.tree_util.tree_map(spec, jax.random.split(jax.random.key(0), s_n))
    q = lambda n: jax.ShapeDtypeStruct((s_n, n, t_n, 7), jnp.float32)  # noqa: E731
    programs = {
        "round": (jax.vmap(functools.partial(cppo.run_round, learner), in_axes=(0, None, 0, 0)), (hyper, ep, st, q(e_n))),
        "round validating beside it": (jax.vmap(functools.partial(cppo.run_round_validating, learner),
                                                in_axes=(0, None, 0, 0, 0, 0)), (hyper, ep, st, q(e_n), q(v_n), keys)),
        "evaluation": (jax.vmap(functools.partial(cppo.eval_round, learner), in_axes=(0, None, 0, 0, 0, 0)),
                       (hyper, ep, st, q(v_n), keys, jax.ShapeDtypeStruct((s_n,), bool))),
    }
    rows, counts = [], {}
    for name, (fn, args) in programs.items():
        print(f"sequential: tracing the {name} program ...", flush=True)
        counts[name] = sequential_iterations(jax.make_jaxpr(fn)(*args).jaxpr)
        rows.append(dict(op="sequential", program=name, slots=t_n, segments=learner.num_segments,
                         sequential_iterations=counts[name]))
        print(f"sequential: {name}: {counts[name]:,} loop iterations in sequence", flush=True)
    rounds = lc.episodes // e_n
    run = rounds * counts["round validating beside it"] + 2 * counts["evaluation"]
    rows.append(dict(op="sequential", program=f"paper-scale training ({rounds} validating rounds, the last round's "
                     "validation, the final evaluation; confirmation tries not counted)", sequential_iterations=run,
                     seconds_at_5us=run * 5e-6, seconds_at_50us=run * 50e-6))
    print(f"sequential: a paper-scale run: {run:,} iterations; {run * 5e-6:.3g} s at 5 us each, "
          f"{run * 50e-6:.3g} s at 50 us", flush=True)
    return rows


def bench_floor(batch: int, checkpoint=None) -> list[dict]:
    """Per slot, the FLOPs and the bytes accessed of one pipeline step as XLA's cost analysis counts them
    (one compiled, vmapped step and its observation over ``batch`` episodes, divided by ``batch``; the
    observation, the display's kinematics and e(t), runs after the slot scan), for the baseline framework
    and the predictive deadband with the linear and the attention predictor (a predicting slot and a
    slot between predictions); from them the floor of a paper-scale run's rollouts on each device of
    :data:`PEAKS`, against the floor set by the slots that must run one after another."""
    from xsys_jax.system import network, pipeline as P, scheduling as S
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
        keys = jax.random.split(jax.random.key(1), batch)
        x = jax.tree_util.tree_map(lambda a: a[:, 2500], jax.vmap(lambda q, pos, quat, k: P.slot_inputs(
            pipe, q, K.ArmKinematics(pos, quat, None), k))(traj.q, kin.pos, kin.quat, keys))
        for mode in modes:
            def slot(k, q, c, xi, m=mode):  # a slot's draws, its step and its observation (display kinematics, e)
                xi = xi._replace(noise=network.noise(k, xi.t, pipe.num_joints))
                c, out = P.step(pipe, ep, q[0], c, xi, m)
                return c, P.observe(pipe, ep, xi, out).e

            fn = jax.jit(jax.vmap(slot))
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
    return rows + bench_latency(PAPER_SIDE_BY_SIDE)


def dependent_chain(k: int):
    """``(x [B, 64], w [k, 64, 64], n) -> x``: a scan of ``n`` iterations (``n`` static), each ``k``
    products ``x <- tanh(x @ w_j)`` that depend one on the next, so that the device runs at least ``k``
    kernels one after another per iteration (``k = 0``: the loop with one elementwise step)."""
    def body(x, _, w):
        if w.shape[0] == 0:
            return x * 0.999 + 0.001, None
        for j in range(w.shape[0]):
            x = jnp.tanh(x @ w[j])
        return x, None

    return jax.jit(lambda x, w, n: jax.lax.scan(lambda c, i: body(c, i, w), x, None, length=n)[0],
                   static_argnums=2)


def bench_latency(batch: int, steps: int = 20_000, k: int = 16, repeats: int = 5) -> list[dict]:
    """What one step of a device loop costs however little it does, and what each dependent kernel adds
    (:func:`dependent_chain` with 0 and ``k`` products per iteration, ``batch`` rows, the median of
    ``repeats`` timed calls after a compiling one): the floor of the slot steps that run one after another
    in a paper-scale run (``batch``: its episodes side by side), beside the FLOP and byte floors of
    :func:`bench_floor`, measured rather than assumed."""
    x = jnp.full((batch, 64), 0.1, jnp.float32)
    per = {}
    for kk in (0, k):
        w = jax.random.normal(jax.random.key(kk), (kk, 64, 64), jnp.float32) / 8.0
        n = steps if kk == 0 else max(1, steps // k)
        fn = dependent_chain(kk)
        fn(x, w, n).block_until_ready()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(x, w, n).block_until_ready()
            times.append(time.perf_counter() - t0)
        per[kk] = float(np.median(times)) / n
    step, kernel = per[0], max(0.0, (per[k] - per[0]) / k)
    row = dict(op="sequential floor", batch=batch, loop_step_s=step, dependent_kernel_s=kernel, kernels_timed=k,
               sequential_slot_steps=PAPER_SEQUENTIAL, seconds_at_loop_step=PAPER_SEQUENTIAL * step,
               seconds_per_kernel_per_slot=PAPER_SEQUENTIAL * kernel)
    print(f"floor: a device loop's step {step * 1e6:.2f} us, each dependent kernel {kernel * 1e6:.2f} us more "
          f"(batch {batch}); a paper-scale run's {PAPER_SEQUENTIAL:,} slot steps in sequence: "
          f"{row['seconds_at_loop_step']:.3g} s of loop steps + {row['seconds_per_kernel_per_slot']:.3g} s per "
          f"dependent kernel in a slot", flush=True)
    return [row]


# ------------------------------------------------------------------------------ the learner's speed

HELD = Path(__file__).resolve().parent / "cppo-held.toml"  # the preset of the paper-scale runs
DEFAULT_EVERY = {"linear": 1, "hold": 1, "attention": 10}  # predict_every of a --predictors name without ":N"
ROW_KEYS = ("learn.predictor", "system.predict_every")  # set by --predictors, not by overrides
CHUNK = 4096  # episodes generated (and their kinematics computed) per call when building a large batch


def _is_oom(err: BaseException) -> bool:
    """An XLA out-of-memory error (``XlaRuntimeError`` / ``JaxRuntimeError`` with ``RESOURCE_EXHAUSTED``)."""
    runtime = getattr(jax.errors, "JaxRuntimeError", None)
    named = type(err).__name__ in ("XlaRuntimeError", "JaxRuntimeError")
    return (named or (runtime is not None and isinstance(err, runtime))) and "RESOURCE_EXHAUSTED" in str(err)


def _peak_bytes() -> int | None:
    """``peak_bytes_in_use`` of the first device, where the platform reports it (not on the CPU). It is the
    process's peak so far: it never goes down, so a row's value covers every earlier row too."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001  a platform without memory statistics
        return None
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


def _program_bytes(compiled) -> int | None:
    """Arguments + outputs + temporaries (less aliased) of one compiled program, as XLA plans them."""
    try:
        ma = compiled.memory_analysis()
        return int(ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
                   - ma.alias_size_in_bytes)
    except Exception:  # noqa: BLE001  not every backend plans it
        return None


def _first_call(fn, args):
    """``(first_call_s, compiled, output)`` of a jitted ``fn``: ``lower`` + ``compile`` (which fills the same
    cache as a plain call) and one call."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    out = jax.block_until_ready(compiled(*args))
    return time.perf_counter() - t0, compiled, out


def _medians(calls, repeats: int) -> list[float]:
    """The median seconds of each zero-argument callable over ``repeats`` rounds, the calls interleaved
    (so that a change in the machine's load falls on all of them alike)."""
    times = [[] for _ in calls]
    for _ in range(repeats):
        for t, call in zip(times, calls):
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            t.append(time.perf_counter() - t0)
    return [statistics.median(t) for t in times]


def _first_and_median(fn, args, repeats: int):
    """``(first_call_s, seconds_median, compiled)``: :func:`_first_call`, then the median of ``repeats``
    timed calls."""
    first, compiled, out = _first_call(fn, args)
    del out
    return first, _medians([lambda: compiled(*args)], repeats)[0], compiled


def _oom_line(err: BaseException) -> str:
    return " ".join(str(err).split("\n")[:1])[:300]


def parse_predictors(items) -> list[tuple[str, int | None]]:
    """``name[:predict_every]`` items -> ``[(name, every or None)]`` (None: the benchmark's default)."""
    from xsys_jax.errors import UsageError

    out = []
    for item in items:
        name, _, every = item.partition(":")
        if name not in DEFAULT_EVERY:
            raise UsageError(f"--predictors {item}: the predictor must be one of {', '.join(DEFAULT_EVERY)}")
        try:
            n = int(every) if every else None
        except ValueError:
            n = 0
        if n is not None and n < 1:
            raise UsageError(f"--predictors {item}: predict_every must be a positive integer "
                             "(name:N, e.g. attention:10)")
        out.append((name, n))
    return out


def row_config(base, predictor: str, every: int, **system):
    """The base config with the row's predictor, predict_every and any other system fields."""
    return base.replace(learn=dict(predictor=predictor), system=dict(predict_every=every, **system))


def segment_for(slots: int, segment: int, align: int) -> int:
    """The learner's segment (slots) for episodes of ``slots``: ``segment`` if it divides them, else the
    largest divisor of ``slots`` below it that is a multiple of ``align`` (so that prediction blocks and
    decisions start every segment afresh, as in training)."""
    from xsys_jax.errors import UsageError

    if slots % segment == 0:
        return segment
    for d in range(segment, 0, -1):
        if slots % d == 0 and d % align == 0:
            return d
    raise UsageError(f"--slots {slots}: no segment of at most {segment} slots that is a multiple of {align} "
                     "divides it; pick a multiple of the segment")


def scaling_segment(base, slots: int, setups) -> int:
    """The segment (slots) of the scaling benchmark's learners: the preset's where it divides the episode."""
    return segment_for(slots, base.system.slots(base.learn.segment_ms),
                       math.lcm(base.system.decide_every, *[e for _, e in setups]))


def scaling_config(base, predictor: str, every: int, slots: int, segment: int):
    """A scaling row's config: episodes of ``slots``, the learner's segments of ``segment`` slots."""
    cfg = row_config(base, predictor, every, episode_ms=float(slots) * base.system.slot_ms)
    return cfg.replace(learn=dict(segment_ms=segment * cfg.system.slot_ms))


def _batched(fn, batch: int):
    """``fn(n, offset)`` (n episodes) over ``batch`` in chunks of at most :data:`CHUNK`, concatenated."""
    parts, done = [], 0
    while done < batch:
        n = min(CHUNK, batch - done)
        parts.append(fn(n, done))
        done += n
    return parts[0] if len(parts) == 1 else jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *parts)


def _episodes(cfg, key: jax.Array, batch: int) -> jax.Array:
    """``q [batch, T, 7]`` from the config's trajectory source, generated in chunks (peak memory); the same
    episodes, from one compiled program, whatever the config's predictor and predict_every."""
    import dataclasses

    from xsys_jax.config import Config
    from xsys_jax.learn.selection import trajectory_program

    tcfg = Config(system=dataclasses.replace(cfg.system, predict_every=1), trajectory=cfg.trajectory)
    return _batched(lambda n, off: trajectory_program(tcfg, n)(jax.random.fold_in(key, off)[None])[0], batch)


class _SavedRows(list):
    """A list of benchmark rows that hands itself to ``write`` after every row appended."""

    def __init__(self, write):
        super().__init__()
        self._write = write

    def append(self, row) -> None:
        super().append(row)
        self._write(self)


def bench_scaling(base, batches, repeats: int, num_slots: int, setups, attention_max_batch: int,
                  rows: list | None = None, baseline: bool = True) -> list[dict]:
    """Simulated slots per second against the number of parallel episodes: the baseline framework (hold,
    every slot; one jitted, vmapped :func:`~xsys_jax.system.pipeline.episode` over precomputed kinematics,
    as :func:`bench_pipeline`) and the policy scheduler as training runs it (the held preset's learner,
    its initial policy, the episodes of one run rolled out by :func:`~xsys_jax.learn.cppo.eval_round`
    with ``E`` = the batch: kinematics per segment inside, no updates). ``setups``: ``[(predictor,
    predict_every)]`` of the policy rows; ``baseline`` False leaves the baseline framework's rows out. Batches
    in increasing order; an out-of-memory row is recorded as such and ends its setup."""
    from xsys_jax.learn import cppo
    from xsys_jax.learn.cppo import Stream, stream_keys
    from xsys_jax.learn.policy import fit_bounds
    from xsys_jax.learn.train import run_keys
    from xsys_jax.system import pipeline as P, scheduling as S

    batches = sorted(set(batches))
    seg = scaling_segment(base, num_slots, setups)
    rows = [] if rows is None else rows
    label0 = "baseline framework (hold, every slot)"
    plan = [(label0, "hold", 1)] * baseline + [(f"policy scheduler ({p}, predict_every {e})", p, e) for p, e in setups]
    for label, pred, every in plan:
        policy = label != label0
        cfg = scaling_config(base, pred, every, num_slots, seg)
        if policy:
            learner, pred_params = cppo.make_learner(cfg)
            key_bounds = jax.random.split(jax.random.key(cfg.seed))[0]
            bounds = fit_bounds(learner.program, cfg.system, learner.backend, _episodes(cfg, key_bounds, 8))
            state = cppo.init_state(learner, stream_keys(run_keys(cfg, [0]), Stream.INIT)[0], bounds)
            eparams = P.EpisodeParams(P.system_params(cfg.system), (), pred_params)
            fn = jax.jit(functools.partial(cppo.eval_round, learner))
            hyper = cppo.hyper_of(cfg.learn)
        else:
            pipe = P.Pipeline.build(cfg.system, "hold", "every_slot", num_slots=num_slots)
            ep = P.EpisodeParams(P.system_params(cfg.system), S.fixed_params(1))
            fn = jax.jit(jax.vmap(lambda k, q, pos, quat: P.episode(
                pipe, ep, k, q, K.ArmKinematics(pos, quat, None))[0].mean_error))
            kin_fn = jax.jit(lambda q: K.along_trajectory(q, with_jacobian=False))
        for batch in batches:
            if pred == "attention" and batch > attention_max_batch:
                print(f"scaling {label} batch {batch}: skipped (--attention-max-batch {attention_max_batch})",
                      flush=True)
                continue
            row = dict(setup=label, predictor=pred, predict_every=every, batch=batch, num_slots=num_slots)
            if policy:
                row.update(segment_slots=seg, kinematics="in the rollout (per segment)")
            else:
                row.update(kinematics="precomputed, outside the timed call")
            q = args = None
            try:
                q = _episodes(cfg, jax.random.key(batch), batch)
                if policy:
                    args = (hyper, eparams, state, q, jax.random.key(1))
                else:
                    kin = _batched(lambda n, off: kin_fn(q[off:off + n]), batch)
                    args = (jax.random.split(jax.random.key(1), batch), q, kin.pos, kin.quat)
                    del kin
                del q
                print(f"scaling {label} batch {batch}: compiling the {'rollout' if policy else 'episode'} ...",
                      flush=True)
                first, sec, compiled = _first_and_median(fn, args, repeats)
            except Exception as err:  # noqa: BLE001  out of memory ends the setup; anything else is raised
                if not _is_oom(err):
                    raise
                q = args = None
                gc.collect()
                rows.append(dict(row, oom=True, error=_oom_line(err)))
                print(f"scaling {label} batch {batch}: out of device memory; larger batches skipped", flush=True)
                break
            rate = batch * num_slots / sec
            rows.append(dict(row, seconds_median=sec, slots_per_s=rate, first_call_s=first, compile_s=first - sec,
                             program_bytes=_program_bytes(compiled), peak_bytes_in_use=_peak_bytes()))
            print(f"scaling {label} batch {batch:>6d}: {rate:12.4g} slots/s, median {sec:.3f} s, "
                  f"first call {first:.1f} s", flush=True)
            del args, compiled
    return rows


def round_counts(learner, e_n: int) -> dict:
    """What one round of ``e_n`` episodes per run does, per run: slot steps in sequence, updates, the
    update's transitions, minibatch steps and CVaR threshold iterations (each minibatch step computes
    its gradients even after target_kl's early stop, which only holds the policy)."""
    prog = learner.program
    n = e_n * learner.decisions
    mb = min(prog.minibatch, n)
    n_mb = n // mb if prog.minibatches == 0 else min(prog.minibatches, n // mb)
    updates = learner.num_segments
    samples = e_n * (learner.decisions - learner.skipped) * max(1, prog.cvar_pool)
    return dict(sequential_slot_steps=learner.pipe.num_slots, updates=updates, transitions_per_update=n,
                minibatch_size=mb, minibatch_steps_per_update=prog.update_epochs * n_mb,
                minibatch_steps=prog.update_epochs * n_mb * updates, cvar_steps_per_update=prog.cvar_steps,
                cvar_iterations=prog.cvar_steps * updates, cvar_samples_per_iteration=samples)


def bench_round(base, setups, repeats: int) -> list[dict]:
    """One C-PPO round as training runs it (``learn.seeds`` runs vmapped, ``parallel_episodes`` episodes
    each), split: the round's trajectories; the rollout alone (the same episodes through
    :func:`~xsys_jax.learn.cppo.eval_round`, vmapped over runs: the slot scan without updates); the whole
    round (:func:`~xsys_jax.learn.train._round_program`); update = round - rollout; the validation after it
    (``select_episodes`` fresh episodes per run through :meth:`~xsys_jax.learn.selection.Runs.fresh`, as the
    last round's is run) and the round that training runs with the output rule, the validation beside it
    in its slot scan (:func:`~xsys_jax.learn.cppo.run_round_validating`). Each first call (compiling) apart
    from the median of ``repeats``."""
    from xsys_jax.learn import cppo, train
    from xsys_jax.learn.cppo import Stream, stream_keys
    from xsys_jax.learn.selection import Runs, trajectories, trajectory_program
    from xsys_jax.system import pipeline as P

    rows = []
    for pred, every in setups:
        cfg = row_config(base, pred, every)
        lcfg, what = cfg.learn, f"round {pred} (predict_every {every})"
        learner, pred_params = cppo.make_learner(cfg)
        s_n, e_n, t_n = lcfg.seeds, lcfg.parallel_episodes, learner.pipe.num_slots
        eparams = P.EpisodeParams(P.system_params(cfg.system), (), pred_params)
        key_bounds = jax.random.split(jax.random.key(cfg.seed))[0]
        seed_keys = train.run_keys(cfg, list(range(s_n)))
        _, states = cppo.init_states(learner, trajectories(cfg, key_bounds, min(8, e_n)), stream_keys(seed_keys, Stream.INIT))
        hyper = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (s_n,)), cppo.hyper_of(lcfg))
        row = dict(predictor=pred, predict_every=every, seeds=s_n, parallel_episodes=e_n,
                   episode_s=t_n * cfg.system.slot_ms / 1000.0, num_slots=t_n, segment_slots=learner.segment,
                   **round_counts(learner, e_n))

        print(f"{what}: compiling the trajectories of {s_n} x {e_n} episodes of {row['episode_s']:g} s ...", flush=True)
        traj = trajectory_program(cfg, e_n)
        t0 = time.perf_counter()
        q = jax.block_until_ready(traj(stream_keys(seed_keys, Stream.TRAIN, 0)))
        row["trajectories_first_call_s"] = time.perf_counter() - t0
        print(f"{what}: trajectories first call {row['trajectories_first_call_s']:.1f} s", flush=True)

        print(f"{what}: compiling the rollout (eval_round vmapped over {s_n} runs) ...", flush=True)
        rollout = jax.jit(jax.vmap(functools.partial(cppo.eval_round, learner), in_axes=(0, None, 0, 0, 0)))
        roll_args = (hyper, eparams, states, q, stream_keys(seed_keys, Stream.VALIDATE))
        row["rollout_first_call_s"], roll_c, _ = _first_call(rollout, roll_args)
        print(f"{what}: rollout first call {row['rollout_first_call_s']:.1f} s", flush=True)

        print(f"{what}: compiling the round (run_round vmapped over {s_n} runs) ...", flush=True)
        round_args = (hyper, eparams, states, q)
        row["round_first_call_s"], round_c, (after, _) = _first_call(train._round_program(learner), round_args)
        row["updates_run"] = int(np.asarray(after.updates)[0] - np.asarray(states.updates)[0])  # as the state counts
        del after
        print(f"{what}: round first call {row['round_first_call_s']:.1f} s", flush=True)

        calls = [lambda: traj(stream_keys(seed_keys, Stream.TRAIN, 1)), lambda: roll_c(*roll_args),
                 lambda: round_c(*round_args)]
        n_val = lcfg.select_episodes
        row["validation_episodes"] = n_val
        if n_val:
            budgets = np.full(s_n, lcfg.gamma_c / (1.0 - lcfg.gamma))
            runs = Runs(learner, cfg, eparams, hyper, seed_keys, budgets)
            print(f"{what}: compiling the validation ({n_val} fresh episodes per run, Runs.fresh) ...", flush=True)
            t0 = time.perf_counter()
            runs.fresh(states, Stream.VALIDATE, 0, n_val)
            row["validation_first_call_s"] = time.perf_counter() - t0
            print(f"{what}: validation first call {row['validation_first_call_s']:.1f} s", flush=True)
            calls.append(lambda: runs.fresh(states, Stream.VALIDATE, 1, n_val))
            print(f"{what}: compiling the round with the validation beside it (run_round_validating) ...", flush=True)
            val_args = (hyper, eparams, states, q, *runs.episodes(Stream.VALIDATE, 0, n_val))
            row["validating_round_first_call_s"], val_c, _ = _first_call(train._validating_round_program(learner),
                                                                         val_args)
            calls.append(lambda: val_c(*val_args))
        print(f"{what}: timing {repeats} calls of each, interleaved ...", flush=True)
        med = _medians(calls, repeats)
        row["trajectories_s"], row["rollout_s"], row["round_s"] = med[:3]
        for part in ("trajectories", "rollout", "round"):
            row[f"{part}_compile_s"] = row[f"{part}_first_call_s"] - row[f"{part}_s"]
        if n_val:
            row["validation_s"] = med[3]
            row["validation_compile_s"] = row["validation_first_call_s"] - row["validation_s"]
            row["validating_round_s"] = med[4]  # what training runs per round with the output rule
            row["validating_round_compile_s"] = row["validating_round_first_call_s"] - row["validating_round_s"]
            row["validation_beside_s"] = row["validating_round_s"] - row["round_s"]
        row["rollout_program_bytes"], row["round_program_bytes"] = _program_bytes(roll_c), _program_bytes(round_c)
        row["update_s"] = row["round_s"] - row["rollout_s"]
        row["update_s_per_update"] = row["update_s"] / row["updates"]
        row["samples_per_s_rollout"] = s_n * e_n * t_n / row["rollout_s"]
        row["samples_per_s_round"] = s_n * e_n * t_n / row["round_s"]
        val = (f", validation {row['validation_s']:.3f} s on its own, {row['validation_beside_s']:.3f} s beside the "
               f"round (round with it {row['validating_round_s']:.3f} s)") if n_val else ""
        print(f"{what}: trajectories {row['trajectories_s']:.3f} s, rollout {row['rollout_s']:.3f} s "
              f"({row['samples_per_s_rollout']:.4g} slots/s), round {row['round_s']:.3f} s, update = round - rollout "
              f"{row['update_s']:.3f} s ({row['update_s_per_update'] * 1e3:.2f} ms per update){val}"
              f"{' (negative: the two timings are within noise)' if row['update_s'] < 0 else ''}", flush=True)
        del roll_c, round_c, calls
        if n_val:
            del val_c
        row["peak_bytes_in_use"] = _peak_bytes()
        rows.append(row)
        del q, states
    return rows


def machine_uptime_s() -> float | None:
    """Seconds since the machine booted (the first field of ``/proc/uptime``), or None where it cannot be read."""
    try:
        return float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def bench_training(base, setups, time_limit_s: float | None, command: str, rows: list | None = None) -> list[dict]:
    """Whole training runs (:func:`xsys_jax.learn.train.train`, evaluation included) of the held preset,
    one per setup: the summary's training time, the per-round times read back from the first run's MCAP
    (``/train/episodes`` ``wall_s``, cumulative from the first round's start; a round's time there includes
    the validation and the checkpoint after the round before it), samples per second; outside_training_s:
    the rest of the command (the bounds and the initial states before, confirmation and evaluation after);
    compilation_cache: the persistent cache's folder (or "off") and the programs it held before the run,
    so that a run that read its programs from it is told from one that compiled them; machine_uptime_s:
    how long the machine had been up when the run began (``/proc/uptime``; None where there is none), so
    that a fresh machine's first run is told from one after others (a GPU machine's driver and compiler
    caches outlive the process, so a later process may compile faster with JAX's own cache off)."""
    import tempfile

    from xsys_jax import compile_cache, logs
    from xsys_jax.learn import train

    rows = [] if rows is None else rows
    for pred, every in setups:
        cfg = row_config(base, pred, every)
        lcfg = cfg.learn
        slots = cfg.system.episode_slots
        rounds_asked = lcfg.episodes // lcfg.parallel_episodes
        print(f"training {pred} (predict_every {every}): compiling and running {lcfg.seeds} seeds x {lcfg.episodes} "
              f"episodes of {slots * cfg.system.slot_ms / 1000:g} s ({lcfg.parallel_episodes} in parallel)"
              f"{f', time limit {time_limit_s:g} s' if time_limit_s else ''} ...", flush=True)
        folder = compile_cache.folder()
        cached = len(list(folder.iterdir())) if folder is not None and folder.is_dir() else 0
        uptime = machine_uptime_s()
        with tempfile.TemporaryDirectory(prefix="bench-training-") as tmp:
            t0 = time.perf_counter()
            res = train.train(cfg, out=tmp, progress=True, command=command, time_limit_s=time_limit_s)
            whole = time.perf_counter() - t0
            run = logs.read_run(Path(tmp) / res["variant"] / "seed0.mcap")
        walls = np.asarray(run.table("/train/episodes")["wall_s"], float)
        per_round = np.diff(walls)
        median = float(np.median(per_round)) if per_round.size else None
        train_s, episodes = float(res["train_wall_s"]), int(res["episodes"])
        row = dict(predictor=pred, predict_every=every, seeds=int(res["seeds"]), episodes=episodes,
                   episodes_asked=int(res["episodes_asked"]), parallel_episodes=lcfg.parallel_episodes,
                   episode_s=slots * cfg.system.slot_ms / 1000.0, num_slots=slots, rounds=int(walls.size),
                   rounds_asked=rounds_asked, train_s=train_s,
                   samples_per_s=int(res["seeds"]) * episodes * slots / train_s,
                   first_round_s=float(walls[0]), round_s_median=median,
                   compile_s=float(walls[0]) - median if median is not None else None,
                   round_s=[float(walls[0])] + per_round.tolist(), whole_command_s=whole,
                   outside_training_s=whole - train_s, peak_bytes_in_use=_peak_bytes(),
                   compilation_cache=dict(folder=str(folder) if folder is not None else "off", programs_before=cached),
                   machine_uptime_s=uptime)
        if median is not None:
            row["samples_per_s_steady"] = int(res["seeds"]) * lcfg.parallel_episodes * slots / median
        if episodes < int(res["episodes_asked"]):
            row["stopped_by_time_limit"] = True
            row["projected_train_s"] = (rounds_asked * median + row["compile_s"]) if median is not None else None
        rows.append(row)
        steady = f", round {median:.2f} s" if median is not None else ""
        print(f"training {pred} (predict_every {every}): {row['samples_per_s']:.4g} samples/s over {train_s:.1f} s "
              f"of training ({episodes}/{row['episodes_asked']} episodes per seed; first round {walls[0]:.1f} s"
              f"{steady}); whole command {whole:.1f} s", flush=True)
    return rows


SCALES = {  # the learner's layout for --only round / training; paper: the held preset as it is
    "paper": dict(round=[], training=[]),
    "cpu": dict(round=["system.episode_ms=4000", "learn.parallel_episodes=8", "learn.seeds=2"],
                training=["system.episode_ms=2400", "learn.parallel_episodes=8", "learn.seeds=2",
                          "learn.episodes=32", "learn.eval_episodes=8"]),
}


_OVERRIDE = re.compile(r"[A-Za-z_][\w.]*=")


def _overrides_first(argv: list[str]) -> list[str]:
    """The ``key=value`` overrides moved ahead of the flags, so that one after a many-valued flag
    (``--predictors linear:1 learn.seeds=1``) is still an override, not a value of the flag; the value of
    ``--kernel`` (``NAME=on``) stays where it is."""
    stays = [(i > 0 and argv[i - 1] == "--kernel") or not _OVERRIDE.match(a) for i, a in enumerate(argv)]
    return [a for a, st in zip(argv, stays) if not st] + [a for a, st in zip(argv, stays) if st]


def _main(argv=None) -> int:
    from xsys_jax.config import load_config
    from xsys_jax.errors import UsageError

    from xsys_jax.errors import ArgumentParser

    parser = ArgumentParser(prog="experiments/bench.py", description=__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides of the learner benchmarks (scaling, round, training)")
    parser.add_argument("--out", default="results/bench", help="output folder (default results/bench)")
    parser.add_argument("--only", choices=["kinematics", "pipeline", "predictor", "floor", "scaling", "round",
                                           "training", "all"], default="all",
                        help="one benchmark (default all: floor, scaling, round, training)")
    parser.add_argument("--predict-every", type=int, nargs="+", default=None,
                        help="predictor runs every N slots (default 1 10 50; scaling on the CPU: 1 10)")
    parser.add_argument("--slots", type=int, default=None,
                        help="episode length (default: 50000 for pipeline; 5000 GPU / 2500 CPU for predictor; "
                             "5000 GPU / 3000 CPU for scaling)")
    parser.add_argument("--unrolls", type=int, nargs="+", default=None)
    parser.add_argument("--branchless", choices=["auto", "on", "off"], default="auto",
                        help="periodic steps by select (on) or lax.cond (off); auto: select on GPU")
    parser.add_argument("--batches", type=int, nargs="+", default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--backends", nargs="+", default=list(K.BACKENDS), choices=list(K.BACKENDS))
    parser.add_argument("--config", default=str(HELD),
                        help="the learner's preset (default experiments/cppo-held.toml)")
    parser.add_argument("--predictors", nargs="+", default=None, metavar="NAME[:N]",
                        help="the learner's predictors, each with its predict_every N (scaling: a bare name runs "
                             "every --predict-every; default linear attention; round, training: a bare name takes "
                             "linear 1, attention 10; default linear:1 attention:10)")
    parser.add_argument("--attention-max-batch", type=int, default=None,
                        help="scaling: the attention predictor's largest batch (default 16384 GPU, 4 CPU)")
    parser.add_argument("--scale", choices=list(SCALES), default=None,
                        help="round, training: paper (the held preset: 10 seeds x 80 parallel episodes of 50 s, "
                             "800 per seed) or cpu (round: 2 seeds x 8 parallel episodes of 4 s; training: 2 seeds x "
                             "32 episodes of 2.4 s, 8 parallel, 8 to evaluate); default by platform")
    parser.add_argument("--time-limit", type=float, default=None, metavar="S",
                        help="training: stop each run after the first round that ends past S seconds (default at "
                             "paper scale: 300, its full length then projected from the rounds done; else none)")
    parser.add_argument("--tag", default="", help="suffix of the output file name")
    parser.add_argument("--kernel", action="append", default=[], metavar="NAME=on|off",
                        help="run a Pallas kernel (" + ", ".join(kernels.NAMES) + ") or not, whatever its module's "
                             "ENABLED says; repeatable (each file records which kernels ran)")
    given = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(_overrides_first(given))

    on_gpu = jax.default_backend() == "gpu"
    platform_tag = "gpu" if on_gpu else "cpu"
    command = " ".join(["python", "experiments/bench.py"] + given)
    todo = {"all": ["floor", "scaling", "round", "training"]}.get(args.only, [args.only])

    # every argument checked before anything runs
    for name in ("batches", "predict_every", "unrolls"):
        bad = [v for v in (getattr(args, name) or []) if v < 1]
        if bad:
            raise UsageError(f"--{name.replace('_', '-')} {bad[0]}: must be at least 1")
    for name in ("repeats", "slots", "attention_max_batch"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise UsageError(f"--{name.replace('_', '-')} {v}: must be at least 1")
    if args.time_limit is not None and args.time_limit <= 0:
        raise UsageError(f"--time-limit {args.time_limit:g}: must be positive")
    kernels.set_from(args.kernel)  # before anything is traced
    for item in args.overrides:
        if item.split("=", 1)[0].strip() in ROW_KEYS:
            raise UsageError(f"override {item}: the predictor and predict_every are set by --predictors")
    learner_todo = [t for t in todo if t in ("scaling", "round", "training")]
    if args.overrides and not learner_todo:
        raise UsageError(f"config overrides apply to the scaling, round and training benchmarks, "
                         f"not --only {args.only}")
    scale = args.scale or ("paper" if on_gpu else "cpu")
    plans = {}
    if "scaling" in todo:
        base = load_config(args.config, args.overrides)
        named = parse_predictors(args.predictors or ["linear", "attention"])
        every = args.predict_every or ([1, 10, 50] if on_gpu else [1, 10])
        setups = [(p, e) for p, n in named for e in ([n] if n else every)]
        slots = args.slots or (5000 if on_gpu else 3000)
        if slots <= base.system.w_l:
            raise UsageError(f"--slots {slots}: an episode must be longer than the reconstruction window "
                             f"({base.system.w_l} slots)")
        seg = scaling_segment(base, slots, setups)
        for p, e in setups:  # the learner's own checks (segments, horizon bins) before any row runs
            scaling_config(base, p, e, slots, seg).check_learner()
        plans["scaling"] = (base, setups, slots)
    for name in ("round", "training"):
        if name in todo:
            base = load_config(args.config, SCALES[scale][name] + list(args.overrides))
            named = parse_predictors(args.predictors or ["linear:1", "attention:10"])
            setups = [(p, n or DEFAULT_EVERY[p]) for p, n in named]
            for p, e in setups:
                row_config(base, p, e).check_learner()
            plans[name] = (base, setups)

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    root = Path(__file__).resolve().parents[1]
    config_name = args.config  # as the repository names it, where it is inside
    if Path(args.config).resolve().is_relative_to(root):
        config_name = str(Path(args.config).resolve().relative_to(root))

    def save(name: str, rows: list[dict], repeats: int, complete: bool = True, **extra) -> None:
        """``OUT/<name>-<platform>.json``; ``complete`` False: the rows so far of a benchmark still running
        (a call cut short by its time limit keeps them)."""
        result = dict(benchmark=name, command=command, device=device_name(), jax_version=jax.__version__,
                      date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                      precision="float32", matmul_precision=jax.config.jax_default_matmul_precision,
                      kernels=kernels.states(),
                      repeats=repeats, **extra, complete=complete, rows=list(rows))
        path = out_dir / f"{name}-{platform_tag}{('-' + args.tag) if args.tag else ''}.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(path)
        if complete:
            print(f"wrote {path}", flush=True)

    def saved_rows(name: str, repeats: int, **extra) -> list:
        """A row list that writes the benchmark's file, marked incomplete, at every row appended."""
        return _SavedRows(lambda rows: save(name, rows, repeats, complete=False, **extra))

    peak_note = ("peak_bytes_in_use: the device's peak so far in this process (never reset: a row's value covers "
                 "every earlier row; run one benchmark alone for a clean figure), None where the platform does not "
                 "report it (the CPU); program_bytes: arguments + outputs + temporaries of the compiled program")
    if "kinematics" in todo:
        batches = args.batches or ([1, 64, 1024, 16384, 262144, 1048576] if on_gpu else [1, 64, 1024, 16384])
        repeats = args.repeats or (20 if on_gpu else 5)
        save("kinematics", bench_kinematics(batches, repeats, args.backends), repeats)
    if "pipeline" in todo:
        batches = args.batches or ([1, 16, 256, 1024, 4096] if on_gpu else [1, 4, 16, 64])
        repeats = args.repeats or 3
        unrolls = args.unrolls or ([1, 8] if on_gpu else [1])
        branchless = {"auto": None, "on": True, "off": False}[args.branchless]
        save("pipeline", bench_pipeline(batches, repeats, args.slots or 50_000, unrolls, ref_slots=3000,
                                        branchless=branchless), repeats)
    if "predictor" in todo:
        batches = args.batches or ([1, 64, 256] if on_gpu else [1, 4])
        slots = args.slots or (5000 if on_gpu else 2500)
        repeats = args.repeats or 2
        every = args.predict_every or [1, 10, 50]
        save("pipeline-predictor", bench_predictor_pipeline(batches, repeats, slots, every), repeats)
    if "floor" in todo:
        save("floor", bench_floor((args.batches or [64])[0]) + bench_sequential(), 0)
    if "scaling" in todo:
        base, setups, slots = plans["scaling"]
        batches = args.batches or ([1024, 4096, 16384, 65536] if on_gpu else [4, 16])
        repeats = args.repeats or (3 if on_gpu else 2)
        cap = args.attention_max_batch or (16384 if on_gpu else 4)
        extra = dict(config=config_name, overrides=list(args.overrides), attention_max_batch=cap, note=peak_note)
        save("pipeline-scaling", bench_scaling(base, batches, repeats, slots, setups, cap,
                                               rows=saved_rows("pipeline-scaling", repeats, **extra)), repeats, **extra)
    if "round" in todo:
        base, setups = plans["round"]
        repeats = args.repeats or (2 if on_gpu else 1)
        save("round", bench_round(base, setups, repeats), repeats, scale=scale, config=config_name,
             overrides=SCALES[scale]["round"] + list(args.overrides), note=peak_note)
    if "training" in todo:
        base, setups = plans["training"]
        if args.time_limit is None and scale == "paper":
            args.time_limit = 300.0  # an attention run at paper scale may take far longer: projected instead
        extra = dict(scale=scale, config=config_name, overrides=SCALES[scale]["training"] + list(args.overrides),
                     time_limit_s=args.time_limit,
                     note="round_s: the first round (compiling), then the time between rounds, which includes the "
                          "validation and the checkpoint after the round before; samples_per_s: seeds x episodes x "
                          "slots / train_s (compilation and validation included), samples_per_s_steady: per median "
                          "round. " + peak_note)
        save("training", bench_training(base, setups, args.time_limit, command,
                                        rows=saved_rows("training", 1, **extra)), 1, **extra)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
