"""The non-learning baselines: packet rate against mean error and CVaR of error.

    python experiments/baselines.py                          # CPU-sized: 2 episodes of 20 s per point
    python experiments/baselines.py --episodes 16 --seconds 50   # paper scale (GPU)
    python experiments/baselines.py system.delay_std_ms=2        # any system override

Families (scheduler + predictor at the server), each swept over its rate parameter and, for the linear
predictor, over the horizon z (the best z per point, by mean error, is reported):

* the paper's baseline framework: every joint every slot, no prediction (hold);
* every slot + linear extrapolation;
* periodic sampling every k slots, with hold or with linear extrapolation;
* per-joint send-on-delta (deadband delta) with hold, and with linear extrapolation;
* predictive deadband (the arm mirrors the server's linear extrapolation) with linear extrapolation.

Every family's episodes are one jitted program, vmapped over (parameter, horizon, episode). Each family
writes one MCAP (``runs/<family>.mcap``: /config, then one /eval message per episode); the table and the
figure are made from those files only. Finished families are skipped on a rerun.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from xsys_jax.system import kinematics as K  # noqa: E402
from xsys_jax import logs  # noqa: E402
from xsys_jax.system import pipeline as P, scheduling as S  # noqa: E402
from xsys_jax.learn import rl  # noqa: E402
from xsys_jax.fileio import write_text_atomic  # noqa: E402
from xsys_jax.learn.cppo import cost_returns  # noqa: E402
from xsys_jax.config import ConfigError, apply_overrides, Config, to_dict  # noqa: E402
from xsys_jax.progress import Progress  # noqa: E402
from xsys_jax.trajectories import sources  # noqa: E402

HORIZONS = [1, 5, 10, 15, 20, 30]
FAMILIES = {
    # name: (scheduler, predictor, parameter name, values)
    "baseline_framework": ("every_slot", "hold", "k", [1]),
    "every_slot_linear": ("every_slot", "linear", "k", [1]),
    "periodic_hold": ("periodic", "hold", "k", [2, 5, 10, 20, 50, 100, 200]),
    "periodic_linear": ("periodic", "linear", "k", [2, 5, 10, 20, 50, 100, 200]),
    "deadband_hold": ("deadband", "hold", "delta", [2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2]),
    "deadband_linear": ("deadband", "linear", "delta", [2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2]),
    "predictive_deadband": ("deadband_linear", "linear", "delta", [2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2]),
}


def run_family(name: str, cfg: Config, traj_q, kin, out: Path) -> Path:
    scheduler, predictor, pname, values = FAMILIES[name]
    horizons = HORIZONS if predictor == "linear" else [1]
    pipe = P.Pipeline.build(cfg.system, predictor, scheduler)
    sysp = P.system_params(cfg.system)
    num_ep = traj_q.shape[0]
    tail = int(5.0 / (1.0 - cfg.learn.gamma))
    drop = tail if pipe.num_slots // cfg.system.decide_every > 4 * tail else 0

    def one(value, z, key, q, pos, quat):
        if pname == "delta":
            sp = S.DeadbandParams(z, value.astype(jnp.float32))
        else:
            sp = S.FixedParams(z, value.astype(jnp.int32))
        summary, trace = P.episode(pipe, P.EpisodeParams(sysp, sp), key, q, K.ArmKinematics(pos, quat, None), trace=True)
        q_c = cost_returns(trace.e[None], cfg.learn.gamma, cfg.system.decide_every, drop)  # only e is kept
        return summary, rl.cvar_sorted(q_c, cfg.learn.cvar_tail), jnp.mean(q_c)

    over_eps = jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0))
    over_z = jax.vmap(over_eps, in_axes=(None, 0, None, None, None, None))
    program = jax.jit(jax.vmap(over_z, in_axes=(0, None, None, None, None, None)))
    keys = jax.random.split(jax.random.key(cfg.seed + 1), num_ep)
    vals = jnp.asarray(values, jnp.float32)
    zs = jnp.asarray(horizons, jnp.int32)
    t0 = time.perf_counter()
    summary, qc_cvar, qc_mean = jax.device_get(program(vals, zs, keys, traj_q, kin.pos, kin.quat))
    seconds = time.perf_counter() - t0
    path = out / "runs" / f"{name}.mcap"
    tmp = path.with_name(path.name + ".partial")
    with logs.RunWriter(tmp, config=to_dict(cfg), metadata=dict(family=name, scheduler=scheduler,
                                                                  predictor=predictor)) as log:
        for i, v in enumerate(values):
            for j, z in enumerate(horizons):
                for e in range(num_ep):
                    log.write("/eval", dict(
                        family=name, scheduler=scheduler, predictor=predictor, param=pname, value=float(v),
                        horizon=int(z), episode=e,
                        packet_rate_hz=float(summary.packet_rate_hz[i, j, e]),
                        mean_error=float(summary.mean_error[i, j, e]),
                        cvar=float(summary.cvar[i, j, e]),
                        cost_return_cvar=float(qc_cvar[i, j, e]), cost_return_mean=float(qc_mean[i, j, e]),
                        per_joint_rate_hz=(summary.packets_per_joint[i, j, e] / (pipe.num_slots * pipe.slot_s)).tolist(),
                        clipped_delays=int(summary.clipped_delays[i, j, e]),
                        overwrites=int(summary.overwrites[i, j, e]),
                    ))
            log.flush()
        log.write("/timing", dict(seconds=seconds, slots=int(len(values) * len(horizons) * num_ep * pipe.num_slots)))
    tmp.replace(path)
    return path


def aggregate(out: Path) -> list[dict]:
    """Per (family, value): the horizon with the lowest mean error, mean and spread over episodes."""
    rows = []
    for path in sorted((out / "runs").glob("*.mcap")):
        run = logs.read_run(path)
        t = run.table("/eval")
        if not len(t.get("family", [])):
            continue
        for v in sorted(set(t["value"].tolist())):
            best = None
            for z in sorted(set(t["horizon"].tolist())):
                m = (t["value"] == v) & (t["horizon"] == z)
                cand = dict(family=str(t["family"][m][0]), value=v, horizon=int(z), episodes=int(m.sum()),
                            packet_rate_hz=float(t["packet_rate_hz"][m].mean()),
                            mean_error=float(t["mean_error"][m].mean()),
                            mean_error_sd=float(t["mean_error"][m].std()),
                            cvar=float(t["cvar"][m].mean()), cvar_sd=float(t["cvar"][m].std()),
                            cost_return_cvar=float(t["cost_return_cvar"][m].mean()) if "cost_return_cvar" in t else float("nan"),
                            cost_return_cvar_sd=float(t["cost_return_cvar"][m].std()) if "cost_return_cvar" in t else 0.0,
                            per_joint_rate_hz=np.mean(np.stack(t["per_joint_rate_hz"][m].tolist()), axis=0).round(1).tolist(),
                            param=str(t["param"][m][0]))
                if best is None or cand["mean_error"] < best["mean_error"]:
                    best = cand
            rows.append(best)
    return rows


def learned_points(folder: Path) -> list[dict]:
    """The evaluated end points of trained schedulers (``folder/<variant>/seed*.mcap`` as written by
    ``python -m xsys_jax train`` or ``experiments/ablation.py``): per variant, the mean and sd over seeds
    of packet rate, mean error, CVaR of e(t) and the constraint statistic (CVaR or mean of Q_c)."""
    points = []
    for d in sorted(p for p in Path(folder).iterdir() if p.is_dir()):
        runs = logs.read_runs(d, "seed*.mcap") if any(d.glob("seed*.mcap")) else {}
        rows = [r.messages["/summary"][-1] for r in runs.values() if r.messages.get("/summary")]
        if not rows:
            continue
        pt = dict(name=d.name, seeds=len(rows), budget=float(rows[0]["constraint_budget"]))
        for key, src in (("packet_rate_hz", "packet_rate_hz"), ("mean_error", "mean_error"), ("cvar", "error_cvar"),
                         ("cost_return_cvar", "constraint_statistic")):
            v = np.asarray([r[src] for r in rows], float)
            pt[key], pt[key + "_sd"] = float(v.mean()), float(v.std())
        points.append(pt)
    return points


def figure(rows: list[dict], path: Path, learned: list[dict] = ()) -> None:
    """Mean error, CVaR of e(t) and CVaR of Q_c against packet rate for every family (best horizon per
    point), with the end points of trained schedulers (``learned``, from :func:`learned_points`) and
    their budget on Q_c."""
    from xsys_jax.plotting import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(19, 5.2), constrained_layout=True)
    styles = {"baseline_framework": ("k", "*"), "every_slot_linear": ("0.4", "P"), "periodic_hold": ("C0", "s"),
              "periodic_linear": ("C1", "s"), "deadband_hold": ("C2", "o"), "deadband_linear": ("C3", "o"),
              "predictive_deadband": ("C4", "D")}
    for fam in FAMILIES:
        pts = sorted((r for r in rows if r["family"] == fam), key=lambda r: r["packet_rate_hz"])
        if not pts:
            continue
        color, marker = styles[fam]
        x = [r["packet_rate_hz"] for r in pts]
        for ax, key in zip(axes, ("mean_error", "cvar", "cost_return_cvar")):
            ax.errorbar(x, [r.get(key, np.nan) for r in pts], yerr=[r.get(key + "_sd", 0.0) for r in pts], color=color,
                        marker=marker, ms=6 if marker != "*" else 14, lw=1.3, capsize=2, label=fam.replace("_", " "))
    for k, pt in enumerate(learned):
        for ax, key in zip(axes, ("mean_error", "cvar", "cost_return_cvar")):
            ax.errorbar([pt["packet_rate_hz"]], [pt[key]], xerr=[pt["packet_rate_hz_sd"]], yerr=[pt[key + "_sd"]],
                        color=f"C{(k + 5) % 10}", marker="X", ms=11, mec="k", ls="none", capsize=3,
                        label=f"{pt['name']} ({pt['seeds']} seeds)")
    if learned:
        axes[2].axhline(learned[0]["budget"], color="k", ls="--", lw=1, label="budget on Q$_c$")
    for ax, label in zip(axes, ("mean error e(t)", "CVaR$_{0.95}$ of e(t)", "CVaR$_{0.95}$ of Q$_c$(t)")):
        ax.set(xscale="log", yscale="log", xlabel="packet rate (packets/s, all joints)", ylabel=label)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_title("mean error against packet rate (best horizon per point)")
    axes[1].set_title("tail error against packet rate")
    axes[2].set_title("tail of the long-term cost (the constraint)")
    axes[2].legend(fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(rows: list[dict], path: Path, header_note: str) -> None:
    lines = [header_note, "",
             "| family | parameter | best z (slots) | packet rate (1/s) | mean error | CVaR 0.95 | CVaR 0.95 of Q_c | per-joint rate (1/s) |",
             "|---|---|---|---|---|---|---|---|"]
    for fam in FAMILIES:
        for r in sorted((r for r in rows if r["family"] == fam), key=lambda r: -r["packet_rate_hz"]):
            val = f"{r['param']} = {r['value']:g}"
            lines.append(f"| {fam} | {val} | {r['horizon']} | {r['packet_rate_hz']:.1f} | "
                         f"{r['mean_error']:.5f} +- {r['mean_error_sd']:.5f} | {r['cvar']:.5f} +- {r['cvar_sd']:.5f} | "
                         f"{r.get('cost_return_cvar', float('nan')):.3f} | {r['per_joint_rate_hz']} |")
    write_text_atomic(path, "\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="key=value")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per point (default 2)")
    parser.add_argument("--seconds", type=float, default=20.0, help="episode length (default 20 s; paper: 50)")
    parser.add_argument("--out", default="results/baselines")
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    parser.add_argument("--fresh", action="store_true", help="recompute finished families")
    parser.add_argument("--learned", default=None, metavar="DIR",
                        help="also plot the evaluated end points of trained schedulers in DIR/<variant>/seed*.mcap")
    args = parser.parse_args(argv)
    try:
        cfg = apply_overrides(Config(), args.overrides)
        cfg = cfg.replace(system=dict(episode_ms=args.seconds * 1000.0))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    todo = [f for f in args.families if args.fresh or not (out / "runs" / f"{f}.mcap").exists()]
    print(f"baselines: {len(todo)} of {len(args.families)} families to run, {args.episodes} episodes of "
          f"{args.seconds:g} s per point, JAX on {jax.default_backend()}")
    if todo:
        traj = sources.episodes(cfg, jax.random.key(cfg.seed), args.episodes)
        kin = K.along_trajectory(traj.q, with_jacobian=False)
        with Progress(len(todo), "baselines", unit="family") as bar:
            for fam in todo:
                run_family(fam, cfg, traj.q, kin, out)
                bar.update(1, family=fam)
    rows = aggregate(out)
    note = (f"Baselines on the default system ({cfg.trajectory.source} trajectories), {args.episodes} episodes of "
            f"{args.seconds:g} s per point; mean +- sd over episodes; for the linear predictor the horizon z "
            f"with the lowest mean error among {HORIZONS} is shown. CVaR of Q_c: the mean of the worst 5 % of the "
            f"long-term cost Q_c(t) = sum_k gamma^k e(t + k) (gamma = {cfg.learn.gamma}) over an episode's slots, the "
            f"statistic C-PPO holds under Gamma_c / (1 - gamma). Made by `python experiments/baselines.py "
            f"{' '.join(argv if argv is not None else sys.argv[1:])}` from the MCAP files in runs/, JAX on "
            f"{jax.default_backend()} ({jax.devices()[0].device_kind}), {time.strftime('%Y-%m-%d')}.")
    learned = []
    if args.learned:
        if not Path(args.learned).is_dir():
            print(f"error: --learned {args.learned}: not a folder", file=sys.stderr)
            return 2
        learned = learned_points(Path(args.learned))
        note += (f" Trained schedulers ({args.learned}): " + "; ".join(
            f"{p['name']} {p['packet_rate_hz']:.1f} packets/s, mean error {p['mean_error']:.4f}, CVaR of Q_c "
            f"{p['cost_return_cvar']:.2f} ({p['seeds']} seeds)" for p in learned) + ".") if learned else ""
    table(rows, out / "baselines.md", note)
    figure(rows, out / "baselines.png", learned)
    print(f"wrote {out / 'baselines.md'}\nwrote {out / 'baselines.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
