"""The history ring's copies: ``reconstruction.record`` as it is against a variant that reads the leaving
sample for the anchor before the scatters and ties those reads to the ring by an optimisation barrier,
so that nothing reads an older ring after the scatter writes it (``barrier``; the packets received at a
slot never hold the leaving stamp, ``d_max < W_l``), and ``record`` with its outputs tied by a barrier, so
that the anchor's reads finish before the next slot's scatter (``after``). All bit for bit the same.

    python results/bench/ring-copies/ring_ab.py --out FILE [--episodes 880] [--slots 2500] [--calls 5]

The attention predictor in the pipeline at ``predict_every = 10``, a deadband sender, episodes vmapped;
per variant: the copies of ring-sized arrays in the compiled program, the outputs' largest difference,
and whole episodes timed, alternated. Writes FILE (JSON).
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import re  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "window-tokens"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import pipe_ab  # noqa: E402  (the episodes and the side-by-side timing)
from xsys_jax.predictor import load  # noqa: E402
from xsys_jax.system import reconstruction as R  # noqa: E402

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
    a = pipe_ab.arguments(argv, __doc__.splitlines()[0], 880, 2500, 5)
    cfg, episode, args = pipe_ab.setup(a.episodes, a.slots)
    pred = load.load_predictor()[0]
    ring = re.compile(r"\[[0-9,]*%d\]\{[0-9,]*\} copy\(" % (cfg.w_l + 1))
    progs, copies = {}, {}
    for name, rec in (("record", RECORD), ("barrier", record_barrier), ("after", record_after)):
        R.record = rec  # read while the program is traced
        progs[name] = episode(pred).lower(*args).compile()
        copies[name] = len(ring.findall(progs[name].as_text()))
        print(f"{name}: {copies[name]} ring-sized copies", flush=True)
    R.record = RECORD
    pipe_ab.compare(progs, args, a, sys.argv[0], argv, ring_copies=copies)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
