"""The real arm's kinematics as the rollout computes it, timed in one process for several versions of
``xsys_jax/system/kinematics.py``'s chain, JAX's caches off: the kinematics alone (``along_trajectory`` of
each episode's 401 slots, vmapped as ``cppo._segment_inputs`` does) and the rollout of
experiments/profile_round.py (the held preset, 4 s episodes). Each program is compiled once; the timed
calls alternate.

    python results/bench/around-kernel/kin_ab.py OUT.json EPISODES NAME=VERSION...

EPISODES: the episodes of one seed, or SEEDSxEPISODES (10x80: the held preset's layout). VERSION: the path
of a copy of ``kinematics.py`` (its ``_chain_backend`` replaces the package's), ``package`` (as it
runs by default), ``package:kernel`` or ``package:xla`` (the kinematics kernel forced on or off). Writes
OUT.json after each round of timed calls: compilation and first call, each call's time, the medians, and
each output's largest difference from the first version's.
"""
import functools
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

sys.path.insert(0, os.path.join(os.getcwd(), "results", "bench", "segment-kernel", "spills"))
from kernel_ab import rollout_args  # noqa: E402

from xsys_jax.learn.selection import _eval_program  # noqa: E402
from xsys_jax.system import kinematics as K, kinematics_kernel  # noqa: E402

PACKAGE = K._chain_backend


def use(spec: str) -> None:
    """Make the chain backend that of VERSION ``spec`` and drop every cached program."""
    if spec.startswith("package"):
        K._BUILDERS["chain"] = PACKAGE
        K._MODE = spec.partition(":")[2] or "xla"  # modes.patch's switch (call-modes.sh)
        kinematics_kernel.ENABLED = {"kernel": True, "xla": False}.get(spec.partition(":")[2])
    else:
        loader = importlib.util.spec_from_file_location("kinematics_" + os.path.basename(spec)[:-3], spec)
        mod = importlib.util.module_from_spec(loader)
        loader.loader.exec_module(mod)
        K._BUILDERS["chain"] = mod._chain_backend
    K._along.cache_clear()
    K._vmapped.cache_clear()
    jax.clear_caches()


def largest_difference(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0.0))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def main(out_path: str, episodes: str, versions: dict[str, str], repeats: int = 5):
    learner, n_seeds, n_ep, args = rollout_args(episodes)
    q = args[3]
    seg = q.reshape((-1,) + q.shape[-2:])[:, : learner.segment + 1]  # every episode's first segment, [S E, 401, 7]

    def kin(x):
        return jax.vmap(lambda e: K.along_trajectory(e, backend=learner.backend,
                                                     with_jacobian=learner.program.use_jacobian))(x)

    programs = {"kinematics": (kin, (seg,)), "rollout": (None, args)}
    programs = {k: v for k, v in programs.items() if k in os.environ.get("PROGRAMS", "kinematics rollout").split()}
    compiled, results, first_s = {}, {}, {}
    for name, spec in versions.items():
        use(spec)
        for prog, (fn, a) in programs.items():
            t0 = time.perf_counter()
            c = (_eval_program(learner) if fn is None else jax.jit(functools.partial(fn))).lower(*a).compile()
            compiled[name, prog] = c
            results[name, prog] = jax.block_until_ready(c(*a))
            first_s[f"{name} {prog}"] = time.perf_counter() - t0
            print(f"{name} {prog}: compiled and first call {first_s[f'{name} {prog}']:.1f} s", flush=True)
    first = next(iter(versions))
    diff = {f"{n} {p}": largest_difference(results[first, p], results[n, p]) for n, p in results}
    times = {f"{n} {p}": [] for n, p in compiled}
    for r in range(repeats):
        for (name, prog), fn in compiled.items():
            a = programs[prog][1]
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            times[f"{name} {prog}"].append(time.perf_counter() - t0)
        print("timed", r, {k: round(v[-1], 4) for k, v in times.items()}, flush=True)
        with open(out_path, "w") as f:
            json.dump(dict(device=jax.devices()[0].device_kind, jax=jax.__version__, episodes=n_ep, seeds=n_seeds,
                           slots=learner.pipe.num_slots, kinematics_configurations=int(seg.shape[0] * seg.shape[1]),
                           versions=versions, compile_and_first_call_s=first_s,
                           largest_difference_from_first=diff, times_s=times,
                           median_s={k: float(np.median(v)) for k, v in times.items()}), f, indent=1)
    print("medians", {k: round(float(np.median(v)), 4) for k, v in times.items()}, flush=True)
    print("largest difference from the first version:", diff, flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], dict(a.split("=", 1) for a in sys.argv[3:]))
