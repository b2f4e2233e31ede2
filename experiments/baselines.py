"""The non-learning schedulers: packet rate against mean error, CVaR of error and CVaR of Q_c.

    python experiments/baselines.py                          # CPU-sized: 2 episodes of 20 s per point
    python experiments/baselines.py --episodes 16 --seconds 50   # paper scale (GPU)
    python experiments/baselines.py system.delay_std_ms=2        # any system override

The families are :data:`xsys_jax.front.FAMILIES` (scheduler + predictor at the server, a parameter grid
and the horizons z tried), each run by :func:`xsys_jax.front.sweep` with every episode its own set, so
that the spread over episodes can be given:

* the paper's baseline framework: every joint every slot, no prediction (hold);
* every slot + linear extrapolation;
* periodic sampling every k slots, with hold or with linear extrapolation;
* per-joint send-on-delta (deadband delta) with hold, and with linear extrapolation;
* the state-blind random sender (each joint with probability p per slot);
* the predictive deadband (the arm mirrors the server's linear extrapolation), with one delta for all
  joints or one per joint, the task trigger (each joint's share of the pose error against a
  threshold) and the pose trigger (all joints' first-order pose error together against it), the
  families whose best rate at each CVaR of Q_c is the front.

Per point the horizon z with the lowest CVaR of Q_c is reported. Each family writes one MCAP
(``runs/<family>.mcap``: /config, then one /eval message per value, horizon and episode); the table and
the figure are made from those files only. Finished families are skipped on a rerun.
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
import numpy as np  # noqa: E402

from xsys_jax.errors import ArgumentParser  # noqa: E402
from xsys_jax import front, logs  # noqa: E402
from xsys_jax.fileio import write_text_atomic  # noqa: E402
from xsys_jax.config import ConfigError, apply_overrides, Config, to_dict  # noqa: E402
from xsys_jax.progress import Progress  # noqa: E402
from xsys_jax.trajectories import sources  # noqa: E402

FAMILIES = front.FAMILIES


def run_family(name: str, cfg: Config, traj_q, out: Path, keys=None) -> Path:
    """Family ``name`` on episodes ``traj_q [E, T, 7]`` (network noise from ``keys [E]``, by default split
    from the config's seed) -> ``out/runs/<name>.mcap``."""
    fam = front.families(cfg.system.num_joints)[name]
    num_ep = traj_q.shape[0]
    keys = jax.random.split(jax.random.key(cfg.seed + 1), num_ep) if keys is None else keys
    t0 = time.perf_counter()
    pts = front.sweep(cfg, name, traj_q[:, None], keys[:, None])  # every episode its own set
    seconds = time.perf_counter() - t0
    path = out / "runs" / f"{name}.mcap"
    tmp = path.with_name(path.name + ".partial")
    with logs.RunWriter(tmp, config=to_dict(cfg), metadata=dict(family=name, scheduler=fam.scheduler,
                                                                  predictor=fam.predictor)) as log:
        for i, v in enumerate(pts.values):
            for j, z in enumerate(pts.horizons):
                for e in range(num_ep):
                    log.write("/eval", dict(
                        family=name, scheduler=fam.scheduler, predictor=fam.predictor, param=fam.param,
                        value=np.atleast_1d(v).tolist(), horizon=int(z), episode=e,
                        packet_rate_hz=float(pts.packet_rate_hz[e, i, j]), mean_error=float(pts.mean_error[e, i, j]),
                        error_cvar=float(pts.error_cvar[e, i, j]), cost_cvar=float(pts.statistic[e, i, j]),
                        per_joint_rate_hz=pts.joint_rate_hz[e, i, j].tolist()))
            log.flush()
        log.write("/timing", dict(seconds=seconds, slots=int(pts.statistic.size * traj_q.shape[1])))
    tmp.replace(path)
    return path


def aggregate(out: Path) -> list[dict]:
    """Per (family, value): the horizon with the lowest mean CVaR of Q_c, means and spreads over episodes."""
    rows = []
    for path in sorted((out / "runs").glob("*.mcap")):
        t = logs.read_run(path).table("/eval")
        if not len(t.get("family", [])):
            continue
        values = [tuple(v) for v in t["value"]]
        for v in dict.fromkeys(values):
            at_v = np.array([x == v for x in values])
            best = None
            for z in sorted(set(t["horizon"][at_v].tolist())):
                m = at_v & (t["horizon"] == z)
                cand = dict(family=str(t["family"][m][0]), value=v[0] if len(v) == 1 else list(v), horizon=int(z),
                            episodes=int(m.sum()), param=str(t["param"][m][0]))
                for key in ("packet_rate_hz", "mean_error", "error_cvar", "cost_cvar"):
                    cand[key], cand[key + "_sd"] = float(t[key][m].mean()), float(t[key][m].std())
                cand["per_joint_rate_hz"] = np.mean(np.stack(t["per_joint_rate_hz"][m].tolist()), axis=0).round(1).tolist()
                if best is None or cand["cost_cvar"] < best["cost_cvar"]:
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
        for key, src in (("packet_rate_hz", "packet_rate_hz"), ("mean_error", "mean_error"), ("error_cvar", "error_cvar"),
                         ("cost_cvar", "constraint_statistic")):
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
              "random": ("0.6", "v"), "predictive_deadband": ("C4", "D"), "per_joint_deadband": ("C5", "."),
              "task_trigger": ("C6", "^"), "pose_trigger": ("C7", "<")}
    for fam in styles:
        pts = sorted((r for r in rows if r["family"] == fam), key=lambda r: r["packet_rate_hz"])
        if not pts:
            continue
        color, marker = styles[fam]
        x = [r["packet_rate_hz"] for r in pts]
        scatter = fam == "per_joint_deadband"  # a search over delta vectors, not one curve
        for ax, key in zip(axes, ("mean_error", "error_cvar", "cost_cvar")):
            ax.errorbar(x, [r.get(key, np.nan) for r in pts], yerr=None if scatter else [r.get(key + "_sd", 0.0) for r in pts],
                        color=color, marker=marker, ms=6 if marker != "*" else 14, lw=0 if scatter else 1.3, capsize=2,
                        alpha=0.5 if scatter else 1.0, label=fam.replace("_", " "))
    for k, pt in enumerate(learned):
        for ax, key in zip(axes, ("mean_error", "error_cvar", "cost_cvar")):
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
            val = f"{r['param']} = " + (f"{r['value']:g}" if np.ndim(r["value"]) == 0 else
                                        "(" + ", ".join(f"{x:.3g}" for x in r["value"]) + ")")
            lines.append(f"| {fam} | {val} | {r['horizon']} | {r['packet_rate_hz']:.1f} | "
                         f"{r['mean_error']:.5f} +- {r['mean_error_sd']:.5f} | {r['error_cvar']:.5f} +- {r['error_cvar_sd']:.5f} | "
                         f"{r['cost_cvar']:.3f} | {r['per_joint_rate_hz']} |")
    write_text_atomic(path, "\n".join(lines) + "\n")


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


def _main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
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
    if args.episodes < 1 or not args.seconds > 0:
        print("error: --episodes must be at least 1 and --seconds positive", file=sys.stderr)
        return 2
    out = Path(args.out)
    todo = [f for f in args.families if args.fresh or not (out / "runs" / f"{f}.mcap").exists()]
    print(f"baselines: {len(todo)} of {len(args.families)} families to run, {args.episodes} episodes of "
          f"{args.seconds:g} s per point, JAX on {jax.default_backend()}")
    if todo:
        traj = sources.episodes(cfg, jax.random.key(cfg.seed), args.episodes)
        (out / "runs").mkdir(parents=True, exist_ok=True)
        with Progress(len(todo), "baselines", unit="family") as bar:
            for fam in todo:
                run_family(fam, cfg, traj.q, out)
                bar.update(1, family=fam)
    rows = aggregate(out)
    note = (f"Baselines on the default system ({cfg.trajectory.source} trajectories), {args.episodes} episodes of "
            f"{args.seconds:g} s per point; mean +- sd over episodes; for the linear predictor the horizon z "
            f"with the lowest CVaR of Q_c is shown. CVaR of Q_c: the mean of the worst 5 % of the "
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
            f"{p['cost_cvar']:.2f} ({p['seeds']} seeds)" for p in learned) + ".") if learned else ""
    table(rows, out / "baselines.md", note)
    figure(rows, out / "baselines.png", learned)
    print(f"wrote {out / 'baselines.md'}\nwrote {out / 'baselines.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
