"""The attention predictor in the pipeline two ways, in one process: fed the whole reconstructed window
(``prediction.from_window`` with ``informer.apply``: ``window``) or the window's block means and values
straight from the ring (``load.attention_predictor``, ``reconstruction.window_means``: ``means``), the
shipped checkpoint, ``predict_every = 10``, a deadband sender, episodes vmapped.

    python results/bench/window-tokens/pipe_ab.py --out FILE [--episodes 16] [--slots 4000] [--calls 6]

Checks the largest difference of the two rollouts' outputs, then times whole episodes, the two
alternated, every call waited for. Writes FILE (JSON: command, device, date, rows).
:func:`setup` and :func:`compare` serve ``../ring-copies/ring_ab.py`` too.
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "results" / "bench"))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import micro_common  # noqa: E402
from xsys_jax.config import SystemConfig  # noqa: E402
from xsys_jax.predictor import informer, load  # noqa: E402
from xsys_jax.system import kinematics as K, pipeline as P, prediction, scheduling as S  # noqa: E402
from xsys_jax.trajectories import synthetic  # noqa: E402


def arguments(argv, description: str, episodes: int, slots: int, calls: int):
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=episodes)
    ap.add_argument("--slots", type=int, default=slots)
    ap.add_argument("--calls", type=int, default=calls)
    return ap.parse_args(argv)


def setup(episodes: int, slots: int):
    """``(cfg, episode(predictor) -> jitted vmapped episode, args)`` for ``episodes`` synthetic
    trajectories of ``slots`` slots, the shipped checkpoint's params, a deadband sender."""
    cfg = SystemConfig(episode_ms=float(slots), predict_every=10)
    _, pparams = load.load_predictor()
    keys = jax.random.split(jax.random.key(0), episodes)
    q = jax.jit(jax.vmap(lambda k: synthetic.generate(k, slots).q))(keys)
    kin = jax.jit(jax.vmap(lambda x: K.along_trajectory(x, with_jacobian=False)))(q)
    ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.003), pparams)

    def episode(predictor):
        pipe = P.Pipeline.build(cfg, predictor, "deadband", num_slots=slots)
        return jax.jit(jax.vmap(lambda k, x, kn: P.episode(pipe, ep, k, x, kn)))

    return cfg, episode, (keys, q, kin)


def compare(progs: dict, args: tuple, a, script: str, argv, **fields) -> dict:
    """Call each compiled program once (``first_call_s``), compare every output with the first program's
    (``largest_difference``, ``bit_for_bit``), time them alternated and write ``a.out``."""
    outs, first = {}, {}
    for name, f in progs.items():
        t = time.perf_counter()
        outs[name] = jax.block_until_ready(f(*args))
        first[name] = time.perf_counter() - t
        print(f"{name}: first call {first[name]:.1f} s", flush=True)
    ref = jax.tree_util.tree_leaves(next(iter(outs.values())))
    pairs = [(np.asarray(x), np.asarray(y)) for o in outs.values() for x, y in zip(ref, jax.tree_util.tree_leaves(o))]
    diff = max(float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))) for x, y in pairs if x.dtype.kind == "f")
    same = all(np.array_equal(x, y) for x, y in pairs)
    print(f"largest difference of the outputs {diff:.3g}, bit for bit {same}", flush=True)
    times = micro_common.alternated({k: (lambda f=f: f(*args)) for k, f in progs.items()}, a.calls)
    rows = [dict(variant=k, median_s=statistics.median(v), first_call_s=first[k], times_s=v,
                 slots_per_s=a.episodes * a.slots / statistics.median(v)) for k, v in times.items()]
    for r in rows:
        print(f"{r['variant']:>8}: {r['median_s']:.3f} s, {r['slots_per_s']:.3g} slots/s", flush=True)
    return micro_common.write(a.out, script, argv, episodes=a.episodes, slots=a.slots, predict_every=10,
                              largest_difference=diff, bit_for_bit=same, **fields, rows=rows)


def main(argv) -> int:
    a = arguments(argv, __doc__.splitlines()[0], 16, 4000, 6)
    cfg, episode, args = setup(a.episodes, a.slots)
    _, mcfg, _, _ = informer.load(Path(load.__file__).parent.parent / load.DEFAULT_CHECKPOINT)
    window_pred = prediction.from_window("attention", lambda p, w: informer.apply(p[0], mcfg, p[1], w), mcfg.h)
    progs = {"window": episode(window_pred), "means": episode(load.load_predictor()[0])}
    compare(progs, args, a, sys.argv[0], argv)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
