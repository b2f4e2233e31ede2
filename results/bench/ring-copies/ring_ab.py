"""The history ring's copies: ``reconstruction.record`` as it is against a variant that reads the leaving
sample for the anchor before the scatters and ties those reads to the ring by an optimisation barrier,
so that nothing reads an older ring after the scatter writes it (``barrier``; the packets received at a
slot never hold the leaving stamp, ``d_max < W_l``), and ``record`` with its outputs tied by a barrier, so
that the anchor's reads finish before the next slot's scatter (``after``). All bit for bit the same.

    python results/bench/ring-copies/ring_ab.py --out FILE [--episodes 880] [--slots 2500] [--calls 5]

The attention predictor in the pipeline at ``predict_every = 10``, a deadband sender, episodes vmapped;
per variant: the copies of ring-sized arrays in the compiled program, the outputs' largest difference,
and whole episodes timed, the two alternated. Writes FILE (JSON).
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from xsys_jax.config import SystemConfig  # noqa: E402
from xsys_jax.predictor import load  # noqa: E402
from xsys_jax.system import kinematics as K, pipeline as P, reconstruction as R, scheduling as S  # noqa: E402
from xsys_jax.trajectories import synthetic  # noqa: E402

RECORD = R.record


def record_barrier(hist, stamps, values, mask, t0):
    num_joints, size = hist.stamp.shape
    w_l = size - 1
    leaving = t0 - w_l - 1
    entry = leaving % size
    present = (hist.stamp[:, entry] == leaving) & (leaving >= 0)
    a_stamp = jnp.where(present, leaving, hist.anchor_stamp)
    a_value = jnp.where(present, hist.value[:, entry], hist.anchor_value)
    a_stamp, a_value, old_stamp, old_value = jax.lax.optimization_barrier((a_stamp, a_value, hist.stamp, hist.value))
    rows = jnp.broadcast_to(jnp.arange(num_joints)[:, None], stamps.shape)
    cols = jnp.where(mask, stamps % size, size)
    return R.History(old_stamp.at[rows, cols].set(stamps, mode="drop"), old_value.at[rows, cols].set(values, mode="drop"),
                     a_stamp, a_value)


def record_after(hist, stamps, values, mask, t0):
    """``record``, its outputs tied by an optimisation barrier, so that the anchor's reads of this slot's
    ring finish before the next slot's scatter writes it."""
    return R.History(*jax.lax.optimization_barrier(tuple(RECORD(hist, stamps, values, mask, t0))))


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=880)
    ap.add_argument("--slots", type=int, default=2500)
    ap.add_argument("--calls", type=int, default=5)
    a = ap.parse_args(argv)
    cfg = SystemConfig(episode_ms=float(a.slots), predict_every=10)
    pred, pparams = load.load_predictor()
    keys = jax.random.split(jax.random.key(0), a.episodes)
    q = jax.jit(jax.vmap(lambda k: synthetic.generate(k, a.slots).q))(keys)
    kin = jax.jit(jax.vmap(lambda x: K.along_trajectory(x, with_jacobian=False)))(q)
    ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.003), pparams)
    pipe = P.Pipeline.build(cfg, pred, "deadband", num_slots=a.slots)
    progs, outs, copies, first = {}, {}, {}, {}
    ring = re.compile(r"\[[0-9,]*%d\]\{[0-9,]*\} copy\(" % (cfg.w_l + 1))
    for name, rec in (("record", RECORD), ("barrier", record_barrier), ("after", record_after)):
        R.record = rec
        t = time.perf_counter()
        f = jax.jit(jax.vmap(lambda k, x, kn: P.episode(pipe, ep, k, x, kn))).lower(keys, q, kin).compile()
        copies[name] = len(ring.findall(f.as_text()))
        outs[name] = jax.block_until_ready(f(keys, q, kin))
        first[name] = time.perf_counter() - t
        progs[name] = f
        print(f"{name}: compiled and called in {first[name]:.1f} s, {copies[name]} ring-sized copies", flush=True)
    R.record = RECORD
    same = all(np.array_equal(np.asarray(x), np.asarray(y)) for v in ("barrier", "after") for x, y in
               zip(jax.tree_util.tree_leaves(outs["record"]), jax.tree_util.tree_leaves(outs[v])))
    print(f"bit for bit: {same}", flush=True)
    times = {k: [] for k in progs}
    for _ in range(a.calls):
        for k, f in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(f(keys, q, kin))
            times[k].append(time.perf_counter() - t)
    rows = [dict(variant=k, median_s=statistics.median(v), first_call_s=first[k], ring_copies=copies[k], times_s=v,
                 slots_per_s=a.episodes * a.slots / statistics.median(v)) for k, v in times.items()]
    for r in rows:
        print(f"{r['variant']:>8}: {r['median_s']:.3f} s, {r['slots_per_s']:.3g} slots/s", flush=True)
    d = jax.devices()[0]
    doc = dict(command="python " + " ".join([sys.argv[0]] + argv), device=f"{d.platform} ({d.device_kind})",
               jax_version=jax.__version__, date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               episodes=a.episodes, slots=a.slots, predict_every=10, bit_for_bit=same, rows=rows)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
