"""The rollout of experiments/profile_round.py (the held preset, 4 s episodes, one seed) timed in one
process for the segment kernel as the tree computes it and for the horizon head's logits in pieces of
``_H_PIECE`` columns, JAX's caches off. Each variant is compiled once; the timed calls alternate.

    git show HEAD:xsys_jax/learn/segment_kernel.py > /tmp/tree_segment_kernel.py
    patch -p1 < results/bench/segment-kernel/spills/pieces.patch
    python results/bench/segment-kernel/spills/pieces_rollout.py OUT.json /tmp/tree_segment_kernel.py 16384 32 64
    python results/bench/segment-kernel/spills/pieces_rollout.py OUT.json /tmp/tree_segment_kernel.py 10x80 32

The third argument is the episodes of one seed, or SEEDSxEPISODES (10x80: the held preset's layout). The second argument is the tree's ``xsys_jax/learn/segment_kernel.py`` (its ``_kernel_fn`` replaces the
patched module's for the ``tree`` variant); each PIECE is a ``_H_PIECE``. Writes OUT.json after each
round of timed calls: medians, each call's time, and whether each variant's outputs equal the tree's.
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

out_path, tree_path, pieces = sys.argv[1], sys.argv[2], [int(a) for a in sys.argv[4:]]
n_seeds, n_ep = (int(a) for a in sys.argv[3].split("x")) if "x" in sys.argv[3] else (1, int(sys.argv[3]))
spec = importlib.util.spec_from_file_location("tree_segment_kernel", tree_path)
tree = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tree)
cfg = load_config("experiments/cppo-held.toml", ["system.episode_ms=4000", f"learn.seeds={n_seeds}",
                                                  f"learn.parallel_episodes={n_ep}", f"learn.episodes={n_ep}"])
learner, pred_params = make_learner(cfg)
eparams = P.EpisodeParams(P.system_params(cfg.system), (), pred_params)
hyper = jax.tree_util.tree_map(lambda a: jax.numpy.broadcast_to(a, (n_seeds,) + jax.numpy.shape(a)), hyper_of(cfg.learn))
seed_keys = run_keys(cfg, list(range(n_seeds)))
_, states = cppo.init_states(learner, trajectories(cfg, jax.random.key(0), 8), stream_keys(seed_keys, Stream.INIT))
q = trajectory_program(cfg, n_ep)(stream_keys(seed_keys, Stream.TRAIN, 0))
args = (hyper, eparams, states, q, stream_keys(seed_keys, Stream.EVALUATE, 0), jax.numpy.zeros((n_seeds,), bool))
own = segment_kernel._kernel_fn
compiled, results = {}, {}
for name in ["tree"] + [f"pieces{p}" for p in pieces]:
    segment_kernel._kernel_fn = tree._kernel_fn if name == "tree" else own
    segment_kernel._H_PIECE = 0 if name == "tree" else int(name[6:])
    jax.clear_caches()
    t0 = time.perf_counter()
    compiled[name] = _eval_program(learner).lower(*args).compile()
    results[name] = jax.block_until_ready(compiled[name](*args))
    print(f"{name}: compiled and first call {time.perf_counter() - t0:.1f} s", flush=True)
same = {k: bool(all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(results["tree"]),
                                                          jax.tree_util.tree_leaves(v)))) for k, v in results.items()}
times = {k: [] for k in compiled}
for r in range(5):
    for name, fn in compiled.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times[name].append(time.perf_counter() - t0)
    print("timed", r, {k: round(v[-1], 4) for k, v in times.items()}, flush=True)
    with open(out_path, "w") as f:
        json.dump(dict(device=jax.devices()[0].device_kind, jax=jax.__version__, episodes=n_ep, seeds=n_seeds,
                       slots=learner.pipe.num_slots, same_outputs_as_tree=same, times_s=times,
                       median_s={k: float(np.median(v)) for k, v in times.items()}), f, indent=1)
print("medians", {k: round(float(np.median(v)), 4) for k, v in times.items()}, "same as tree:", same, flush=True)
