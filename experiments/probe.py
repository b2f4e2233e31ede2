"""The learner on the probe problem (``xsys_jax.learn.probe``), over seeds and learn overrides.

    python experiments/probe.py                                   # the probe learner, 3 seeds
    python experiments/probe.py --grid learn.target_kl=0,0.001,0.003 --out results/cppo-cpu-checks/probe_target_kl.md

Per point and seed: the final policy's mean reward and CVaR of Q_c (budget 1.0; the optimum's reward is
about 0.5), the share of reward steps, and the mean approximate KL of the policy on reward and on cost
steps. Seconds per point on a CPU.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from datetime import date
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from xsys_jax.errors import ArgumentParser  # noqa: E402
from xsys_jax.config import Config, ConfigError, apply_overrides  # noqa: E402
from xsys_jax.fileio import write_text_atomic  # noqa: E402


def jax_device() -> str:
    import jax

    return f"{jax.devices()[0].device_kind} ({jax.default_backend()})"


def run_point(lcfg, seeds: int, updates: int) -> list[dict]:
    import jax

    from xsys_jax.learn import cppo, probe

    learner = probe.learner(lcfg)
    hyper = cppo.hyper_of(lcfg)
    fn = jax.jit(probe.train, static_argnums=(0, 4))
    rows = []
    for seed in range(seeds):
        st = probe.initial_state(learner, jax.random.key(seed))
        st, m = fn(learner, hyper, st, jax.random.key(seed + 1000), updates)
        reward, cost_cvar = probe.measure(learner, st.policy, jax.random.key(seed + 2000))
        step, kl = np.asarray(m.reward_step) > 0.5, np.asarray(m.approx_kl)
        rows.append(dict(seed=seed, reward=reward, cost_cvar=cost_cvar, reward_share=float(step.mean()),
                         kl_reward=float(kl[step].mean()) if step.any() else float("nan"),
                         kl_cost=float(kl[~step].mean()) if (~step).any() else float("nan")))
    return rows


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


def _main(argv=None) -> int:
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", action="append", default=[], metavar="learn.FIELD=V1,V2,...",
                    help="a learn field and its values (repeat for a product)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--updates", type=int, default=300)
    ap.add_argument("--out", default=None, help="write the table here (markdown)")
    args = ap.parse_args(argv)
    from xsys_jax.learn import probe

    points: list[list[str]] = [[]]
    try:
        for item in args.grid:
            key, _, values = item.partition("=")
            if not key.startswith("learn.") or not values:
                raise ConfigError(f"--grid {item!r}: expected learn.FIELD=V1,V2,...")
            points = [p + [f"{key}={v}"] for p in points for v in values.split(",")]
        base = Config(learn=probe.PROBE)
        cfgs = [(p, apply_overrides(base, p).learn) for p in points]
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.seeds < 1 or args.updates < 1:
        print("error: --seeds and --updates must be at least 1", file=sys.stderr)
        return 2
    lines = [f"Made by `python experiments/probe.py {' '.join(argv if argv is not None else sys.argv[1:])}` on "
             f"{date.today().isoformat()} on {jax_device()}: the probe learner (`xsys_jax.learn.probe.PROBE`), {args.updates} updates "
             f"per seed; CVaR of Q_c against the budget 1.0; the optimum's reward is about 0.5.", "",
             "| point | seed | reward | CVaR of Q_c | reward steps (share) | approx. KL, reward / cost steps |",
             "|---|---|---|---|---|---|"]
    for overrides, lcfg in cfgs:
        t0 = time.perf_counter()
        rows = run_point(lcfg, args.seeds, args.updates)
        name = " ".join(overrides) or "probe"
        for r in rows:
            lines.append(f"| {name} | {r['seed']} | {r['reward']:.3f} | {r['cost_cvar']:.3f} | {r['reward_share']:.2f} | "
                         f"{r['kl_reward']:.2g} / {r['kl_cost']:.2g} |")
        print(f"{name}: {len(rows)} seeds in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        write_text_atomic(args.out, text)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
