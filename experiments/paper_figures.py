"""The paper's per-episode figures, regenerated from MCAP: a trained C-PPO policy and the baseline
framework on the same fresh trajectory.

    python experiments/paper_figures.py --policy runs/train/cppo/seed0_policy.npz
    python experiments/paper_figures.py --policy P --seconds 50 --out results/figures

Writes ``OUT/episodes.mcap`` (both episodes with per-slot traces and Foxglove poses), then, read back
from it:
* ``fig8_rates_horizons.png``: two joints' trajectories shaded by their packet rate and by the horizon
  z in force (the paper's Fig. 8a, 8b);
* ``fig9_cost_ccdf.png``: the CCDF of the long-term cost Q_c(t) of both, with the budget (Fig. 9);
* ``fig10_trajectories.png``: real against displayed end-effector trajectories (Fig. 10);
* ``fig11_error_ccdf.png``: the CCDF of the modelling error e(t) (Fig. 11).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from xsys_jax.errors import ArgumentParser  # noqa: E402
from xsys_jax.learn import cppo  # noqa: E402
from xsys_jax.learn.policy import acting, load_policy  # noqa: E402
from xsys_jax.learn.selection import trajectories  # noqa: E402
from xsys_jax.system import trace, kinematics, pipeline as P, scheduling as S  # noqa: E402
from xsys_jax import logs, plotting  # noqa: E402
from xsys_jax.config import ConfigError, apply_overrides, to_dict  # noqa: E402


def run(policy_path: Path, out: Path, seconds: float | None, overrides, seed: int = 7) -> dict:
    policy, cfg = load_policy(policy_path)
    if seconds is not None:
        overrides = [f"system.episode_ms={seconds * 1000.0}"] + list(overrides)
    cfg = apply_overrides(cfg, overrides)
    learner, pred_params = cppo.make_learner(cfg)
    q = trajectories(cfg, jax.random.key(seed), 1)[0]
    kin = kinematics.along_trajectory(q, backend=learner.backend, with_jacobian=cfg.learn.use_jacobian)
    base = P.Pipeline.build(cfg.system, "hold", "every_slot", backend=learner.backend)
    episodes = [("cross_system", learner.pipe, P.EpisodeParams(P.system_params(cfg.system), acting(policy), pred_params)),
                ("baseline_framework", base, P.EpisodeParams(P.system_params(cfg.system), S.fixed_params(1)))]
    out.mkdir(parents=True, exist_ok=True)
    path = out / "episodes.mcap"
    with logs.RunWriter(path, config=to_dict(cfg), metadata={"policy": str(policy_path)}) as log:
        for name, pipe, ep in episodes:
            summary, slots = trace.run_traced(pipe, ep, jax.random.key(seed + 1), q, kin)
            trace.log_episode(log, name, pipe, summary, slots, np.asarray(q), kin)
    return figures(path, out, cfg.learn.gamma, cfg.learn.gamma_c)


def figures(path: Path, out: Path, gamma: float, gamma_c: float) -> dict:
    """All four figures from the episodes' MCAP file."""
    r = logs.read_run(path)
    evals = {m["name"]: m for m in r.messages["/eval"]}
    traces = {name: trace.trace_table(r, name) for name in evals}
    budget = gamma_c / (1.0 - gamma)
    q_c = {name: np.asarray(cppo.cost_returns(tr["e"][None, :].astype(np.float32), gamma, 1,
                                              int(5 / (1 - gamma)) if len(tr["e"]) > 20 / (1 - gamma) else 0))
           for name, tr in traces.items()}
    paths = dict(
        fig8=plotting.shaded_joints_figure(traces["cross_system"], out / "fig8_rates_horizons.png",
                                           title="cross-system design: packet rate and horizon along joints 1 and 2"),
        fig9=plotting.ccdf_figure(q_c, out / "fig9_cost_ccdf.png", xlabel="long-term cost $Q_c(t)$", threshold=budget,
                                  title="CCDF of the long-term cost"),
        fig10=plotting.episodes_figure(traces, evals, out / "fig10_trajectories.png",
                                       window_s=(min(10.0, 0.4 * len(traces["cross_system"]["e"]) / 1000.0),
                                                 min(16.0, 0.8 * len(traces["cross_system"]["e"]) / 1000.0))),
        fig11=plotting.ccdf_figure({k: v["e"] for k, v in traces.items()}, out / "fig11_error_ccdf.png",
                                   xlabel="modelling error e(t)", title="CCDF of the modelling error"),
    )
    return dict(evals=evals, figures={k: str(v) for k, v in paths.items()},
                p_within={k: float(np.mean(v <= budget)) for k, v in q_c.items()})


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


def _main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="key=value")
    parser.add_argument("--policy", required=True, help="a policy checkpoint written by train")
    parser.add_argument("--seconds", type=float, default=None, help="episode length (default: the policy's config)")
    parser.add_argument("--out", default="results/figures")
    args = parser.parse_args(argv)
    try:
        res = run(Path(args.policy), Path(args.out), args.seconds, args.overrides)
    except (ConfigError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for name, m in res["evals"].items():
        print(f"  {name:>20s}: {m['packet_rate_hz']:8.1f} packets/s, mean error {m['mean_error']:.4f}, "
              f"CVaR of e(t) {m['error_cvar']:.4f}, P(Q_c <= budget) = {res['p_within'][name] * 100:.1f} %")
    for p in res["figures"].values():
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
