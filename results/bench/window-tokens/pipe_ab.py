"""The attention predictor in the pipeline two ways, in one process: fed the whole reconstructed window
(``prediction.from_window`` with ``informer.apply``: ``window``) or the window's block means and values
straight from the ring (``load.attention_predictor``, ``reconstruction.window_means``: ``means``), the
shipped checkpoint, ``predict_every = 10``, a deadband sender, episodes vmapped.

    python results/bench/window-tokens/pipe_ab.py --out FILE [--episodes 16] [--slots 4000] [--calls 6]

Checks the largest difference of the two rollouts' outputs, then times whole episodes, the two
alternated, every call waited for. Writes FILE (JSON: command, device, date, rows).
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from xsys_jax.config import SystemConfig  # noqa: E402
from xsys_jax.predictor import informer, load  # noqa: E402
from xsys_jax.system import kinematics as K, pipeline as P, prediction, scheduling as S  # noqa: E402
from xsys_jax.trajectories import synthetic  # noqa: E402


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--slots", type=int, default=4000)
    ap.add_argument("--calls", type=int, default=6)
    a = ap.parse_args(argv)
    cfg = SystemConfig(episode_ms=float(a.slots), predict_every=10)
    means_pred, pparams = load.load_predictor()
    _, mcfg, _, _ = informer.load(Path(load.__file__).parent.parent / load.DEFAULT_CHECKPOINT)
    window_pred = prediction.from_window("attention", lambda p, w: informer.apply(p[0], mcfg, p[1], w), mcfg.h)
    keys = jax.random.split(jax.random.key(0), a.episodes)
    q = jax.jit(jax.vmap(lambda k: synthetic.generate(k, a.slots).q))(keys)
    kin = jax.jit(jax.vmap(lambda x: K.along_trajectory(x, with_jacobian=False)))(q)
    ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.003), pparams)
    progs, outs, first = {}, {}, {}
    for name, pred in (("window", window_pred), ("means", means_pred)):
        pipe = P.Pipeline.build(cfg, pred, "deadband", num_slots=a.slots)
        progs[name] = jax.jit(jax.vmap(lambda k, x, kn, pipe=pipe: P.episode(pipe, ep, k, x, kn)))
        t = time.perf_counter()
        outs[name] = jax.block_until_ready(progs[name](keys, q, kin))
        first[name] = time.perf_counter() - t
        print(f"{name}: first call {first[name]:.1f} s", flush=True)
    diff = max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree_util.tree_leaves(outs["window"]), jax.tree_util.tree_leaves(outs["means"]))
               if np.asarray(x).dtype.kind == "f")
    print(f"largest difference of the outputs {diff:.3g}", flush=True)
    times = {k: [] for k in progs}
    for _ in range(a.calls):
        for k, f in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(f(keys, q, kin))
            times[k].append(time.perf_counter() - t)
    rows = [dict(variant=k, median_s=statistics.median(v), first_call_s=first[k], times_s=v,
                 slots_per_s=a.episodes * a.slots / statistics.median(v)) for k, v in times.items()]
    for r in rows:
        print(f"{r['variant']:>7}: {r['median_s']:.3f} s, {r['slots_per_s']:.3g} slots/s", flush=True)
    d = jax.devices()[0]
    doc = dict(command="python " + " ".join([sys.argv[0]] + argv), device=f"{d.platform} ({d.device_kind})",
               jax_version=jax.__version__, date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               episodes=a.episodes, slots=a.slots, predict_every=10, largest_difference=diff, rows=rows)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
