"""The attention predictor in the pipeline four ways, in one process: the block means and the forecast by
XLA (``xla``), the forecast by its kernel (``forecast``: ``predictor.forecast_kernel``), the block means by
theirs (``means``: ``system.window_kernel``), and both (``both``); the shipped checkpoint,
``predict_every = 10``, a deadband sender, episodes vmapped.

    python results/bench/attention-kernels/pipe_ab.py --out FILE [--episodes 16] [--slots 2500] [--calls 6]

Checks the largest difference of the rollouts' outputs from ``xla``'s, then times whole episodes, the four
alternated, every call waited for (``../window-tokens/pipe_ab.py``'s comparison). Off a GPU the kernels
run through Pallas's interpreter. Writes FILE (JSON: command, device, date, rows).
"""

import sys  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "window-tokens"))

import jax  # noqa: E402

import pipe_ab  # noqa: E402  (the arguments and the side-by-side timing)
from xsys_jax.config import SystemConfig  # noqa: E402
from xsys_jax.predictor import forecast_kernel as fk, load  # noqa: E402
from xsys_jax.system import kinematics as K, pipeline as P, scheduling as S  # noqa: E402
from xsys_jax.trajectories import synthetic  # noqa: E402

VARIANTS = {"xla": (False, False), "forecast": (True, False), "means": (False, True), "both": (True, True)}


def loaded(kernel: bool):
    """``load.load_predictor()`` with the forecast kernel on or off."""
    before, fk.ENABLED = fk.ENABLED, kernel
    try:
        return load.load_predictor()
    finally:
        fk.ENABLED = before


def main(argv) -> int:
    a = pipe_ab.arguments(argv, __doc__.splitlines()[0], 16, 2500, 6)
    cfg = SystemConfig(episode_ms=float(a.slots), predict_every=10)
    keys = jax.random.split(jax.random.key(0), a.episodes)
    q = jax.jit(jax.vmap(lambda k: synthetic.generate(k, a.slots).q))(keys)
    kin = jax.jit(jax.vmap(lambda x: K.along_trajectory(x, with_jacobian=False)))(q)
    progs = {}
    for name, (forecast, means) in VARIANTS.items():
        predictor, pparams = loaded(forecast)
        pipe = P.Pipeline.build(cfg, predictor, "deadband", num_slots=a.slots, means_kernel=means)
        ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.003), pparams)
        progs[name] = jax.jit(jax.vmap(lambda k, x, kn, pipe=pipe, ep=ep: P.episode(pipe, ep, k, x, kn)))
    pipe_ab.compare(progs, (keys, q, kin), a, sys.argv[0], argv,
                    matmul_precision=jax.config.jax_default_matmul_precision)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
