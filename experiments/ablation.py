"""C-PPO, its four ablations (paper section IV-B) and the constrained-RL peers, over seeds.

    python experiments/ablation.py                       # CPU-sized: 2 seeds, 5 s episodes, 64 episodes
    python experiments/ablation.py --scale paper         # GPU: 10 seeds x 800 episodes of 50 s
    python experiments/ablation.py --variants cppo wjm --seeds 3 learn.gamma_c=0.03
    python experiments/ablation.py --scale paper --config experiments/cppo-held.toml   # every variant on a preset

Each variant is one program vmapped over its seeds (``python -m xsys_jax train --variant ...``); every
seed writes its own MCAP (``OUT/<variant>/seed<k>.mcap``). A variant whose summary exists is skipped on a
rerun (``--fresh`` recomputes). The figure (packet rate, mean error and CVaR of the cost returns against
episodes, mean and min-max over seeds, the constraint dashed) and the table of end values with 95 %
confidence intervals over seeds are made from the MCAP files only.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from xsys_jax.errors import ArgumentParser  # noqa: E402
from xsys_jax import logs  # noqa: E402
from xsys_jax.fileio import write_text_atomic  # noqa: E402
from xsys_jax.config import ConfigError, load_config  # noqa: E402

VARIANTS = ["cppo", "w2b", "wjm", "wcvar", "wdk", "ppo_lagrangian", "ppo"]
SCALES = {
    "cpu": ["system.episode_ms=5000", "learn.segment_ms=500", "learn.parallel_episodes=4", "learn.episodes=64",
            "learn.seeds=2", "learn.predictor=linear", "learn.eval_episodes=2"],
    "paper": ["learn.predictor=linear"],
}
# two-sided 95 % Student t quantiles for n - 1 degrees of freedom
_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
        15: 2.131, 20: 2.086, 30: 2.042}


def t95(dof: int) -> float:
    if dof < 1:
        return float("nan")
    keys = sorted(_T95)
    for k in keys:
        if dof <= k:
            return _T95[k]
    return 1.96


def mean_ci(values) -> tuple[float, float]:
    """Mean and the half-width of its 95 % confidence interval (Student t over seeds)."""
    v = np.asarray(values, float)
    if v.size < 2:
        return float(v.mean()) if v.size else float("nan"), float("nan")
    return float(v.mean()), float(t95(v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))


def end_values(runs: dict, prefix: str = "") -> dict:
    """Per variant: the evaluation of the final policy of each seed (``/summary``) -> means and CIs. Runs
    stopped before their evaluation fall back to the last training round (``/train/episodes``; marked
    ``source = "training"``: the episodes the policy was trained on, its CVaR the update's estimate).
    ``prefix="last_"``: the last iterates of runs whose output was a validated snapshot (``{}`` if none);
    ``"trained_"``: their calibrated trained snapshots, where the calibrated start competed."""
    rows = [r.messages["/summary"][-1] for r in runs.values() if r.messages.get("/summary")]
    source = "evaluation"
    if prefix:
        if not rows or not all(prefix + "packet_rate_hz" in r for r in rows):
            return {}
        rows = [dict(r, **{k[len(prefix):]: v for k, v in r.items() if k.startswith(prefix)}) for r in rows]
        source = {"last_": "evaluation, last iterate",
                  "trained_": "evaluation, trained snapshot (calibrated; before the start competed)"}[prefix]
    elif rows and all("last_packet_rate_hz" in r for r in rows):
        source = "evaluation, validated output"
    if not rows:
        rows = [_from_training(r) for r in runs.values() if r.messages.get("/train/episodes")]
        source = "training"
    if not rows:
        return {}
    out = {"seeds": len(rows), "train_wall_s": float(np.mean([r["train_wall_s"] for r in rows]))}
    for key in ("packet_rate_hz", "mean_error", "error_cvar", "constraint_statistic"):
        out[key] = mean_ci([r[key] for r in rows])
    out["constraint_budget"] = rows[0]["constraint_budget"]
    out["constraint_ok"] = int(sum(bool(r["constraint_ok"]) for r in rows))
    out["p_within"] = mean_ci([r["p_cost_return_within_budget"] for r in rows])
    out["source"] = source
    out["convergence_episode"] = mean_ci([convergence_episode(r) for r in runs.values()
                                          if r.messages.get("/train/episodes")])
    out["episodes"] = int(min(r.get("episodes", r.get("episode", 0)) or 0 for r in rows))
    return out


def convergence_episode(run, tol: float = 0.1, last: int = 3) -> float:
    """The first episode from which a run's packet rate (``/train/episodes``) stays within ``tol`` of its
    final value (the mean of the ``last`` rounds): the convergence time of the paper's Fig. 7."""
    ep = run.table("/train/episodes")
    if not ep or len(ep["episode"]) < last + 1:
        return float("nan")
    rate, episode = np.asarray(ep["packet_rate_hz"], float), np.asarray(ep["episode"], float)
    final = rate[-last:].mean()
    outside = np.flatnonzero(np.abs(rate - final) > tol * abs(final))
    return float(episode[0] if outside.size == 0 else episode[min(outside[-1] + 1, len(episode) - 1)])


def _from_training(run) -> dict:
    """End values of a run stopped before its evaluation: its last round (``/train/episodes``) and that
    round's updates (the ``/train`` messages after the round before it), with the constrained statistic the
    learner acted on (the CVaR of Q_c, or its mean for the mean-constraint variants)."""
    rounds = run.messages["/train/episodes"]
    last = rounds[-1]
    start = rounds[-2]["episode"] if len(rounds) > 1 else 0.0
    updates = [m for m in run.messages.get("/train", []) if start < m["episode"] <= last["episode"]]
    return dict(train_wall_s=last["wall_s"], packet_rate_hz=last["packet_rate_hz"], mean_error=last["mean_error"],
                error_cvar=last["error_cvar"], constraint_statistic=last["statistic"], constraint_budget=last["budget"],
                constraint_ok=last["statistic"] <= last["budget"],
                p_cost_return_within_budget=(float(np.mean([m["within_budget"] for m in updates])) if updates
                                             else float("nan")),
                episode=last["episode"])


def table(groups: dict, path: Path, note: str) -> None:
    lines = [note, "",
             "| variant | seeds | episodes | end values from | packet rate (1/s) | mean error | CVaR 0.95 of e(t) | "
             "constraint statistic (budget) | constraint held | P(Q_c <= budget) * | converged by (episode) ** | "
             "training (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    fmt = lambda mc, f: f"{mc[0]:{f}} +- {mc[1]:{f}}"  # noqa: E731
    for (name, runs), prefix in ((g, p) for g in groups.items() for p in ("", "trained_", "last_")):
        e = end_values(runs, prefix)
        if not e:
            continue
        lines.append(f"| {name} | {e['seeds']} | {e['episodes']} | {e['source']} | {fmt(e['packet_rate_hz'], '.1f')} | {fmt(e['mean_error'], '.4f')} | "
                     f"{fmt(e['error_cvar'], '.4f')} | {fmt(e['constraint_statistic'], '.3f')} ({e['constraint_budget']:.3f}) | "
                     f"{e['constraint_ok']}/{e['seeds']} | {fmt(e['p_within'], '.3f')} | "
                     f"{fmt(e['convergence_episode'], '.0f')} | {e['train_wall_s']:.0f} |")
    lines += ["", "* evaluation: the fraction of the evaluation episodes' long-term costs Q_c(t) within the budget "
              "(the paper's Fig. 9 statistic); training: the fraction of the last round's updates whose constraint "
              "statistic was within the budget.",
              "** the first episode from which the training packet rate stays within 10 % of its final value (the mean "
              "of the last three rounds)."]
    write_text_atomic(path, "\n".join(lines) + "\n")


def child_command(args, out: Path) -> list[str]:
    """The command line of one ``--jobs`` child process (its ``--variants`` appended by the caller)."""
    base = [sys.executable, str(Path(__file__).resolve()), *args.overrides, "--scale", args.scale, "--out", str(out),
            "--no-report"]
    if args.config is not None:
        base += ["--config", str(args.config)]
    return base


def ablation_config(args):
    """The base config of every variant: ``--config`` (a TOML file), then the scale, then the overrides."""
    return load_config(args.config, SCALES[args.scale] + list(args.overrides))


def run_in_processes(variants: list[str], args, out: Path) -> list[str]:
    """Train ``variants`` ``args.jobs`` at a time, each in its own process of this script; returns the
    variants whose process failed."""
    import subprocess

    out.mkdir(parents=True, exist_ok=True)
    base = child_command(args, out)
    if args.seeds is not None:
        base += ["--seeds", str(args.seeds)]
    if args.time_limit is not None:
        base += ["--time-limit", str(args.time_limit)]
    if args.fresh:
        base += ["--fresh"]
    if args.resume:
        base += ["--resume"]
    pending, running, failed = list(variants), {}, []
    while pending or running:
        while pending and len(running) < args.jobs:
            v = pending.pop(0)
            log = open(out / f"{v}.log", "w")
            running[v] = (subprocess.Popen(base + ["--variants", v], stdout=log, stderr=subprocess.STDOUT), log)
            print(f"{v}: started (log {out / (v + '.log')})")
        time.sleep(2.0)
        for v, (proc, log) in list(running.items()):
            if proc.poll() is not None:
                log.close()
                del running[v]
                print(f"{v}: {'finished' if proc.returncode == 0 else f'failed (exit {proc.returncode})'}")
                if proc.returncode != 0:
                    failed.append(v)
    return failed


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="key=value")
    parser.add_argument("--scale", choices=list(SCALES), default="cpu")
    parser.add_argument("--config", default=None,
                        help="a TOML config applied to every variant before the scale and the overrides, "
                             "e.g. experiments/cppo-held.toml")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per variant (default: the scale's)")
    parser.add_argument("--variants", nargs="+", default=VARIANTS)
    parser.add_argument("--out", default="results/ablation")
    parser.add_argument("--fresh", action="store_true", help="recompute finished variants")
    parser.add_argument("--resume", action="store_true",
                        help="go on with an unfinished variant from its checkpoint (OUT/<variant>/checkpoint.npz)")
    parser.add_argument("--no-train", action="store_true", help="only redraw the figure and the table")
    parser.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                        help="per variant: stop training after the round that passes this time, then evaluate")
    parser.add_argument("--jobs", type=int, default=1,
                        help="variants trained at once, one process each; their output goes to "
                             "OUT/<variant>.log. On one H100 four at once made no more episodes/s in total than one "
                             "alone (results/bench/ablation-jobs-gpu.json): it pays only where processes do not share one GPU")
    parser.add_argument("--no-report", action="store_true", help=argparse.SUPPRESS)
    return parser


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


def _main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from xsys_jax.learn import train
    from xsys_jax.learn.variants import VARIANTS as KNOWN

    unknown = [v for v in args.variants if v not in KNOWN]
    if unknown:
        print(f"error: unknown variants {unknown}; known: {', '.join(KNOWN)}", file=sys.stderr)
        return 2
    try:
        cfg = ablation_config(args)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out)
    command = "python experiments/ablation.py " + " ".join(argv if argv is not None else sys.argv[1:])
    todo = []
    for v in args.variants:
        done = (out / f"{v}_summary.json").exists()
        if args.no_train or (done and not args.fresh):
            print(f"{v}: {'finished, skipped' if done else 'not run'}")
        else:
            todo.append(v)
    if args.jobs > 1 and len(todo) > 1:
        failed = run_in_processes(todo, args, out)
        if failed:
            print(f"error: variants {failed} failed; see {out}/<variant>.log", file=sys.stderr)
    else:
        for v in todo:
            res = train.train(cfg, out, v, seeds=args.seeds, command=command, time_limit_s=args.time_limit,
                              resume=args.resume)
            write_text_atomic(out / f"{v}_summary.json", json.dumps(res, indent=2) + "\n")
    if args.no_report:
        return 0
    groups = {v: logs.read_runs(out / v, "seed*.mcap") for v in args.variants if (out / v).is_dir()}
    groups = {k: g for k, g in groups.items() if g}
    if not groups:
        print("error: no runs to report", file=sys.stderr)
        return 2
    def device_of(run):
        return (run.messages.get("/summary", [{}])[-1].get("device")
                or run.messages.get("/train/episodes", [{}])[-1].get("device")
                or run.metadata.get("run", {}).get("device") or "a device not recorded in the log")

    by_device = {}
    for v, g in groups.items():
        by_device.setdefault(device_of(next(iter(g.values()))), []).append(v)
    device = by_device.popitem()[0] if len(by_device) == 1 else "; ".join(
        f"{', '.join(vs)} on {d}" for d, vs in by_device.items())
    meta_note = (f"Made by `{command}` from the MCAP files in {out}/<variant>/ (trained on {device}), "
                 f"{time.strftime('%Y-%m-%d')}. End values: the final policy of each seed evaluated on fresh episodes "
                 f"(or, for runs stopped before their evaluation, the last training round); "
                 f"mean +- 95 % confidence half-width over seeds (Student t).")
    table(groups, out / "ablation.md", meta_note)
    try:
        from xsys_jax import plotting

        fig = plotting.training_curves(groups, out / "ablation.png", title="C-PPO and its ablations")
        print(f"wrote {fig}")
    except ImportError as e:
        print(f"(no figure: {e})")
    print(f"wrote {out / 'ablation.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
