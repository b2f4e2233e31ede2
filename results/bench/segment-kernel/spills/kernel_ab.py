"""The rollout of experiments/profile_round.py (the held preset, 4 s episodes) timed in one process for
several versions of the segment kernel, JAX's caches off. Each is compiled once; the timed calls
alternate; every output is compared with the first version's.

    python results/bench/segment-kernel/spills/kernel_ab.py OUT.json EPISODES NAME=VERSION...

EPISODES: the episodes of one seed, or SEEDSxEPISODES (10x80: the held preset's layout). VERSION: the path
of a copy of ``xsys_jax/learn/segment_kernel.py`` (its ``_kernel_fn`` replaces the package's), or a number:
the package's kernel with ``_H_PIECE`` set to it, where the package has ``pieces.patch`` applied. For
example ``tree=/tmp/tree_segment_kernel.py pieces32=32``. Writes OUT.json after each round of timed calls: each version's
compilation and first call, each call's time, the medians, and whether its outputs equal the first's.
"""
import importlib.util
import json
import os
import sys
import time

os.environ["XSYS_JAX_CACHE"] = "off"
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
sys.path.insert(0, os.getcwd())
import jax  # noqa: E402
import numpy as np  # noqa: E402

from xsys_jax.config import load_config  # noqa: E402
from xsys_jax.learn import cppo, segment_kernel  # noqa: E402
from xsys_jax.learn.cppo import Stream, hyper_of, make_learner, stream_keys  # noqa: E402
from xsys_jax.learn.selection import _eval_program, trajectories, trajectory_program  # noqa: E402
from xsys_jax.learn.train import run_keys  # noqa: E402
from xsys_jax.system import pipeline as P  # noqa: E402


def version(spec: str):
    """``(_kernel_fn, _H_PIECE)`` of a VERSION."""
    if spec.isdigit():
        return segment_kernel._kernel_fn, int(spec)
    loader = importlib.util.spec_from_file_location(os.path.basename(spec)[:-3], spec)
    mod = importlib.util.module_from_spec(loader)
    loader.loader.exec_module(mod)
    return mod._kernel_fn, getattr(mod, "_H_PIECE", 0)


def rollout_args(episodes: str):
    """``(learner, n_seeds, n_ep, args)``: the held preset's learner for EPISODES and the arguments of its
    rollout program (``selection._eval_program``), the episodes drawn as profile_round.py draws them."""
    n_seeds, n_ep = (int(a) for a in episodes.split("x")) if "x" in episodes else (1, int(episodes))
    cfg = load_config("experiments/cppo-held.toml", ["system.episode_ms=4000", f"learn.seeds={n_seeds}",
                                                      f"learn.parallel_episodes={n_ep}", f"learn.episodes={n_ep}"])
    learner, pred_params = make_learner(cfg)
    eparams = P.EpisodeParams(P.system_params(cfg.system), (), pred_params)
    hyper = jax.tree_util.tree_map(lambda a: jax.numpy.broadcast_to(a, (n_seeds,) + jax.numpy.shape(a)),
                                   hyper_of(cfg.learn))
    seed_keys = run_keys(cfg, list(range(n_seeds)))
    _, states = cppo.init_states(learner, trajectories(cfg, jax.random.key(0), 8), stream_keys(seed_keys, Stream.INIT))
    q = trajectory_program(cfg, n_ep)(stream_keys(seed_keys, Stream.TRAIN, 0))
    args = (hyper, eparams, states, q, stream_keys(seed_keys, Stream.EVALUATE, 0), jax.numpy.zeros((n_seeds,), bool))
    return learner, n_seeds, n_ep, args


def main(out_path: str, episodes: str, versions: dict[str, str], repeats: int = 5):
    learner, n_seeds, n_ep, args = rollout_args(episodes)
    compiled, results, first_s = {}, {}, {}
    for name, spec in versions.items():
        segment_kernel._kernel_fn, segment_kernel._H_PIECE = version(spec)
        jax.clear_caches()
        t0 = time.perf_counter()
        compiled[name] = _eval_program(learner).lower(*args).compile()
        results[name] = jax.block_until_ready(compiled[name](*args))
        first_s[name] = time.perf_counter() - t0
        print(f"{name}: compiled and first call {first_s[name]:.1f} s", flush=True)
    ref = jax.tree_util.tree_leaves(next(iter(results.values())))
    same = {k: bool(all(np.array_equal(a, b) for a, b in zip(ref, jax.tree_util.tree_leaves(v))))
            for k, v in results.items()}
    times = {k: [] for k in compiled}
    for r in range(repeats):
        for name, fn in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append(time.perf_counter() - t0)
        print("timed", r, {k: round(v[-1], 4) for k, v in times.items()}, flush=True)
        with open(out_path, "w") as f:
            json.dump(dict(device=jax.devices()[0].device_kind, jax=jax.__version__, episodes=n_ep, seeds=n_seeds,
                           slots=learner.pipe.num_slots, versions=versions, compile_and_first_call_s=first_s,
                           same_outputs_as_first=same, times_s=times,
                           median_s={k: float(np.median(v)) for k, v in times.items()}), f, indent=1)
    print("medians", {k: round(float(np.median(v)), 4) for k, v in times.items()}, "same as the first:", same, flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], dict(a.split("=", 1) for a in sys.argv[3:]))
