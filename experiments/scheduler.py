"""The learned scheduler against the simplest things that could do as well, on the same episodes.

    python experiments/scheduler.py                          # CPU protocol: 4 seeds x 64 episodes of 10 s
    python experiments/scheduler.py --scale paper            # GPU: 10 seeds x 800 episodes of 50 s, 16 to evaluate
    python experiments/scheduler.py --scale paper --policies results/scheduler --out runs/scheduler-human \
        trajectory.source=human                               # the same outputs on the human recordings

Trains each variant (``python -m xsys_jax train``, one program vmapped over seeds) on ``--config`` (default:
the held preset), or with ``--policies DIR`` loads the output policies a previous run left in
``DIR/<variant>/seed<k>_policy.npz``. Each seed's output is evaluated sampled and greedy on its
``learn.eval_episodes`` fresh episodes; the random sender, periodic sampling and the front's triggers
(``--families``, any of :mod:`xsys_jax.front`'s) run on those same episodes, with the same network noise.
Per seed the summary gives the policy's packet rate and CVaR of Q_c, the state-blind random sender's
rate at that CVaR and the front's (the best hand-made trigger's), in all and per joint. Where the
calibrated start competed with the trained snapshot for the output (training saved the snapshot as
``seed<k>_trained_policy.npz``), the same comparison is made for that trained snapshot too (``trained``,
sampled; with ``--recalibrate`` it is calibrated again too).
For the variants that constrain the mean of Q_c (``wcvar``, ``wdk``) the statistic and the front are the
mean's: ``summary.json`` says which in ``statistic``, and its per-seed ``cvar_qc`` then holds the mean.
Writes ``OUT/front.mcap`` (every family point per seed), ``OUT/summary.json``,
``OUT/scheduler.md`` and ``OUT/scheduler.png``; the table and the figure are made from the MCAP files.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from xsys_jax.errors import ArgumentParser  # noqa: E402
from xsys_jax import front, logs  # noqa: E402
from xsys_jax.config import ConfigError, load_config, to_dict  # noqa: E402
from xsys_jax.fileio import write_text_atomic  # noqa: E402
from xsys_jax.learn import cppo  # noqa: E402
from xsys_jax.learn.cppo import Stream, hyper_of, make_learner  # noqa: E402
from xsys_jax.learn.policy import PolicyError, check_policy, load_policy, policy_meta, shift_threshold  # noqa: E402
from xsys_jax.learn.selection import Runs, calibrate, episode_keys  # noqa: E402
from xsys_jax.learn.train import run_keys, train  # noqa: E402
from xsys_jax.learn.variants import variant_config  # noqa: E402
from xsys_jax.progress import Progress  # noqa: E402
from xsys_jax.system import pipeline as P  # noqa: E402
from ablation import t95  # noqa: E402

SCALES = {
    "cpu": ["system.episode_ms=10000", "learn.segment_ms=1000", "learn.parallel_episodes=8", "learn.episodes=64",
            "learn.seeds=4", "learn.eval_episodes=8", "learn.cvar_pool=10", "learn.predictor=linear"],
    "paper": ["learn.predictor=linear"],
}
HELD = Path(__file__).resolve().parent / "cppo-held.toml"


def mean_ci(values) -> tuple[float, float]:
    """Mean and the half-width of its 95 % confidence interval (Student t), over the finite values."""
    v = np.asarray([x for x in values if np.isfinite(x)], float)
    if v.size < 2:
        return (float(v.mean()) if v.size else float("nan")), float("nan")
    return float(v.mean()), float(t95(v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))


def _stack(trees):
    return jax.tree_util.tree_map(lambda *a: np.stack(a), *trees)


def output_states(cfg, learner, folder: Path, seeds: int, kind: str = "policy"):
    """A batch ``[S]`` of training states whose policies are those saved in ``folder/seed<k>_<kind>.npz``
    (``kind``: ``policy``, the outputs, or ``trained_policy``, the calibrated trained snapshots)."""
    policies = []
    for s in range(seeds):
        policy, pcfg = load_policy(folder / f"seed{s}_{kind}.npz")
        check_policy(folder / f"seed{s}_{kind}.npz", pcfg, cfg)
        policies.append(policy)
    bounds = jax.tree_util.tree_map(lambda a: a[0], _stack([p.bounds for p in policies]))
    states = jax.vmap(lambda k: cppo.init_state(learner, k, bounds))(jax.random.split(jax.random.key(0), seeds))
    return states._replace(policy=_stack(policies))


class _Tries:
    """A log writer that keeps one seed's ``/calibrate`` messages, for its ``calibration`` in summary.json."""

    def __init__(self):
        self.messages: list[dict] = []

    def write(self, topic: str, message: dict) -> None:
        self.messages.append(dict(message))


def evaluate_outputs(cfg, variant: str, folder: Path, seeds: int, recalibrate: bool = False) -> tuple[list[dict], Runs]:
    """Each seed's saved output on its evaluation episodes, sampled and greedy (``greedy_*`` keys), and the
    calibrated trained snapshots sampled where ``folder`` has them (``trained_*``, from
    ``seed<k>_trained_policy.npz``).
    ``recalibrate``: first undo each output's ``threshold_offset`` and calibrate it again
    (:func:`xsys_jax.learn.selection.calibrate`, ``learn.calibrate_episodes`` per set) on this config's
    trajectories; each row's ``threshold_offset`` is the one it was evaluated with, and its ``calibration``
    the tries that chose it (the ``/calibrate`` messages; empty without ``recalibrate``)."""
    learner, pred = make_learner(cfg)
    eparams = P.EpisodeParams(P.system_params(cfg.system), (), pred)
    hyper = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (seeds,)), hyper_of(cfg.learn))
    budgets = np.asarray(hyper.gamma_c, float) / (1.0 - cfg.learn.gamma)
    runs = Runs(learner, cfg, eparams, hyper, run_keys(cfg, list(range(seeds))), budgets)
    kinds = ["policy"] + (["trained_policy"] if all((folder / f"seed{s}_trained_policy.npz").exists()
                                                     for s in range(seeds)) else [])
    loaded = []
    for kind in kinds:
        states = output_states(cfg, learner, folder, seeds, kind)
        offsets = np.array([float(policy_meta(folder / f"seed{s}_{kind}.npz").get("threshold_offset", 0.0))
                            for s in range(seeds)])
        tries = [_Tries() for _ in range(seeds)]
        if recalibrate:
            states = states._replace(policy=shift_threshold(states.policy, -offsets.astype(np.float32),
                                                            cfg.system.num_joints))
            what = "policies'" if kind == "policy" else "trained snapshots'"
            print(f"calibrating the {what} thresholds again on {cfg.learn.calibrate_episodes} fresh episodes per "
                  f"try ({cfg.trajectory.source} trajectories)", flush=True)
            states, offsets = calibrate(runs, states, tries, cfg.learn.calibrate_episodes, cfg.learn.select_confidence)
        loaded.append((states, offsets, tries))
    (states, offsets, tries) = loaded[0]
    n = cfg.learn.eval_episodes
    done = runs.fresh_many([(states, False), (states, True)] + [(st, False) for st, _, _ in loaded[1:]],
                           Stream.EVALUATE, 0, n)
    (m, q_c), (m_g, q_c_g) = done[:2]
    rows = [dict(runs.result(m, q_c, s), threshold_offset=float(offsets[s]), calibration=tries[s].messages)
            for s in range(seeds)]
    for s in range(seeds):
        rows[s].update({f"greedy_{k}": v for k, v in runs.result(m_g, q_c_g, s).items() if k != "constraint_budget"})
        if len(loaded) > 1:
            rows[s].update({f"trained_{k}": v for k, v in runs.result(*done[2], s).items() if k != "constraint_budget"})
            rows[s]["trained_threshold_offset"] = float(loaded[1][1][s])
    return rows, runs


def run_front(cfg, runs: Runs, out: Path, families: list[str]) -> dict[str, front.Points]:
    """Every family on each seed's evaluation episodes; ``OUT/front.mcap`` (one /point per seed, value and z)."""
    n = cfg.learn.eval_episodes
    q, noise = runs.episodes(Stream.EVALUATE, 0, n)
    keys = episode_keys(noise, n)
    points = {}
    fams = front.families(cfg.system.num_joints)
    total = sum(len(fams[f].values) for f in families)
    path = out / "front.mcap"
    tmp = path.with_name(path.name + ".partial")
    t0 = time.perf_counter()
    with Progress(total, "front", unit="point") as bar, logs.RunWriter(tmp, config=to_dict(cfg)) as log:
        for name in families:
            done = [0]

            def tick(k, name=name):
                bar.update(k - done[0], family=name)
                done[0] = k

            pts = points[name] = front.sweep(cfg, name, q, keys, chunk=None if jax.default_backend() != "cpu" else 16,
                                             on_chunk=tick)
            for s in range(pts.statistic.shape[0]):
                for i, v in enumerate(pts.values):
                    for j, z in enumerate(pts.horizons):
                        log.write("/point", dict(family=name, seed=s, value=np.atleast_1d(v).tolist(), horizon=int(z),
                                                 param=fams[name].param, packet_rate_hz=float(pts.packet_rate_hz[s, i, j]),
                                                 mean_error=float(pts.mean_error[s, i, j]),
                                                 error_cvar=float(pts.error_cvar[s, i, j]),
                                                 cvar_qc=float(pts.statistic[s, i, j]),
                                                 joint_rate_hz=pts.joint_rate_hz[s, i, j].tolist()))
            log.flush()
        log.write("/timing", dict(seconds=time.perf_counter() - t0))
    tmp.replace(path)
    return points


def read_front(path: Path) -> dict[str, front.Points]:
    """:func:`run_front`'s points back from ``front.mcap``."""
    t = logs.read_run(path).table("/point")
    points = {}
    for name in dict.fromkeys(t["family"].tolist()):
        m = t["family"] == name
        seeds = sorted(set(t["seed"][m].tolist()))
        zs = sorted(set(t["horizon"][m].tolist()))
        vals = list(dict.fromkeys(tuple(v) for v in t["value"][m]))
        arr = {k: np.full((len(seeds), len(vals), len(zs)), np.nan) for k in ("packet_rate_hz", "mean_error",
                                                                                "error_cvar", "cvar_qc")}
        joints = np.full((len(seeds), len(vals), len(zs), len(t["joint_rate_hz"][np.flatnonzero(m)[0]])), np.nan)
        for idx in np.flatnonzero(m):
            s, i, j = seeds.index(t["seed"][idx]), vals.index(tuple(t["value"][idx])), zs.index(t["horizon"][idx])
            for k in arr:
                arr[k][s, i, j] = t[k][idx]
            joints[s, i, j] = t["joint_rate_hz"][idx]
        points[name] = front.Points(name, np.asarray(vals).squeeze(), np.asarray(zs), arr["packet_rate_hz"],
                                    arr["mean_error"], arr["error_cvar"], arr["cvar_qc"], joints)
    return points


FRONT_KEYS = (("system", None), ("trajectory", None), ("seed", None), ("learn", "seeds"), ("learn", "eval_episodes"),
              ("learn", "gamma"), ("learn", "cvar_level"), ("learn", "constraint"))


def check_front(path: Path, cfg) -> None:
    """Refuse (:class:`~xsys_jax.errors.UsageError`) a front.mcap made on other evaluation episodes or with
    another statistic than ``cfg``'s."""
    from xsys_jax.errors import UsageError

    made = logs.read_run(path).config
    now = to_dict(cfg)
    for sec, key in FRONT_KEYS:
        a, b = (made.get(sec), now[sec]) if key is None else (made.get(sec, {}).get(key), now[sec][key])
        if a != b:
            name = sec if key is None else f"{sec}.{key}"
            raise UsageError(f"--front {path}: made with another {name} than this run's, so on other episodes or "
                             "another statistic; leave --front out to sweep the families")


MODES = (("sampled", ""), ("greedy", "greedy_"), ("trained", "trained_"))
"""The rows of the comparison and their result keys' prefix: the output sampled and greedily, and (where
the calibrated trained snapshots were saved beside the outputs) the trained snapshot, sampled."""


def compare(rows: list[dict], points: dict[str, front.Points]) -> list[dict]:
    """Per seed: the output (sampled and greedy) beside random and the front at its own CVaR of Q_c, and the
    trained snapshot where ``rows`` have its ``trained_*`` results."""
    seeds = []
    for s, r in enumerate(rows):
        one = {"seed": s, "threshold_offset": r.get("threshold_offset", 0.0), "calibration": r.get("calibration", [])}
        for mode, pre in MODES:
            if pre + "constraint_statistic" not in r:
                continue
            c = r[pre + "constraint_statistic"]
            fr, who = front.front_rate(points, s, c)
            one[mode] = dict(packet_rate_hz=r[pre + "packet_rate_hz"], mean_error=r[pre + "mean_error"], cvar_qc=c,
                             held=bool(r[pre + "constraint_ok"]),
                             random_rate_at_same_cvar_hz=front.rate_at(*front.curve(points["random"], s)[:2], c),
                             front_rate_at_same_cvar_hz=fr, front_family=who,
                             joint_rate_hz=list(r.get(pre + "joint_rate_hz", [])),
                             front_joint_rate_hz=(front.joint_rates_at(points[who], s, c).tolist() if who else []))
        seeds.append(dict(one, **one["sampled"]))
    return seeds


def _ratio(a: float, b: float) -> float:
    """``a / b``, NaN where ``b`` is 0 (an output that never sends): left out of the means."""
    return a / b if b > 0 else float("nan")


def report(seeds: list[dict], points: dict[str, front.Points], budget: float, out: Path, note: str,
           statistic: str = "CVaR of Q_c") -> None:
    """``scheduler.md``; ``statistic`` names the constrained statistic (the mean of Q_c for WCVaR and WDK)."""
    short = "mean" if statistic.startswith("mean") else "CVaR"
    lines = [note, "",
             f"| output | seeds held | packet rate (1/s) | {statistic} | random at the same {short} (1/s) | front at the "
             f"same {short} (1/s) | random / policy | policy / front |", "|---|---|---|---|---|---|---|---|"]
    for mode in [m for m, _ in MODES if all(m in s for s in seeds)]:
        rs = [s[mode] for s in seeds]
        rate, cv = mean_ci([r["packet_rate_hz"] for r in rs]), mean_ci([r["cvar_qc"] for r in rs])
        rnd, fr = mean_ci([r["random_rate_at_same_cvar_hz"] for r in rs]), mean_ci([r["front_rate_at_same_cvar_hz"] for r in rs])
        ratio_r = mean_ci([_ratio(r["random_rate_at_same_cvar_hz"], r["packet_rate_hz"]) for r in rs])
        ratio_f = mean_ci([_ratio(r["packet_rate_hz"], r["front_rate_at_same_cvar_hz"]) for r in rs])
        f = lambda m: f"{m[0]:.2f} +- {m[1]:.2f}"  # noqa: E731
        label = "trained snapshot (sampled)" if mode == "trained" else mode
        lines.append(f"| {label} | {sum(r['held'] for r in rs)}/{len(rs)} | {f(rate)} | {f(cv)} | {f(rnd)} | {f(fr)} | "
                     f"{f(ratio_r)} | {f(ratio_f)} |")
    lines += ["", f"At the budget ({statistic} = {budget:.2f}), the rate each family needs (mean over seeds' episode sets):",
              "", "| family | packet rate at the budget (1/s) |", "|---|---|"]
    for name, pts in points.items():
        v = [front.rate_at(*front.curve(pts, s)[:2], budget) for s in range(pts.statistic.shape[0])]
        lines.append(f"| {name} | {mean_ci(v)[0]:.2f} +- {mean_ci(v)[1]:.2f} |")
    trained = all("trained" in s for s in seeds)
    lines += ["", f"Per seed (sampled output): packet rate, {statistic}, random and front at that {short} (1/s), the "
              "front's family:", "", f"| seed | rate | {statistic} | held | random | front | family | greedy rate | "
              f"greedy {short} |" + (f" trained rate | trained {short} |" if trained else ""),
              "|---|---|---|---|---|---|---|---|---|" + ("---|---|" if trained else "")]
    for s in seeds:
        g = s["greedy"]
        lines.append(f"| {s['seed']} | {s['packet_rate_hz']:.2f} | {s['cvar_qc']:.3f} | {s['held']} | "
                     f"{s['random_rate_at_same_cvar_hz']:.1f} | {s['front_rate_at_same_cvar_hz']:.2f} | {s['front_family']} | "
                     f"{g['packet_rate_hz']:.2f} | {g['cvar_qc']:.3f} |"
                     + (f" {s['trained']['packet_rate_hz']:.2f} | {s['trained']['cvar_qc']:.3f} |" if trained else ""))
    n_joints = len(seeds[0]["joint_rate_hz"])
    if n_joints:
        lines += ["", "Per joint (1/s; mean over seeds): the output's packets against the front family's at the output's "
                  f"own {statistic}, and their difference:", "",
                  "| output | | " + " | ".join(f"joint {i + 1}" for i in range(n_joints)) + " |", "|---|---|" + "---|" * n_joints]
        for mode in ("sampled", "greedy"):
            own = np.array([s[mode]["joint_rate_hz"] for s in seeds], float)
            ref = np.array([s[mode]["front_joint_rate_hz"] or [np.nan] * n_joints for s in seeds], float)
            for label, v in (("output", own), ("front", ref), ("output - front", own - ref)):
                means = [np.nanmean(c) if np.isfinite(c).any() else np.nan for c in v.T]
                lines.append(f"| {mode} | {label} | " + " | ".join(f"{x:.2f}" for x in means) + " |")
    write_text_atomic(out / "scheduler.md", "\n".join(lines) + "\n")


def figure(seeds: list[dict], points: dict[str, front.Points], budget: float, path: Path,
           statistic: str = "CVaR of Q_c") -> None:
    from xsys_jax.plotting import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 6), constrained_layout=True)
    for k, (name, pts) in enumerate(points.items()):
        for s in range(pts.statistic.shape[0]):
            r, st, _ = front.curve(pts, s)
            h = front.hull(r, st)  # the per-joint search is a cloud of delta vectors: its hull is the curve
            ax.plot(st[h], r[h], color=f"C{k}", lw=1, alpha=0.6, marker=".", label=name if s == 0 else None)
    for mode, marker in (("trained", "o"), ("sampled", "X"), ("greedy", "P")):  # the trained snapshot beneath
        if not all(mode in s for s in seeds):
            continue
        ax.plot([s[mode]["cvar_qc"] for s in seeds], [s[mode]["packet_rate_hz"] for s in seeds], ls="none",
                marker=marker, ms=10, mec="k", color={"sampled": "C9", "greedy": "C8", "trained": "C7"}[mode],
                label=(f"trained snapshot, sampled ({len(seeds)} seeds)" if mode == "trained"
                       else f"learned output, {mode} ({len(seeds)} seeds)"))
    ax.axvline(budget, color="k", ls="--", lw=1, label="budget")
    stat = "mean of Q$_c$" if statistic.startswith("mean") else "CVaR$_{0.95}$ of Q$_c$"
    ax.set(xscale="log", yscale="log", xlabel=f"{stat} on the evaluation episodes",
           ylabel="packet rate (packets/s, all joints)", title="the learned scheduler against the non-learning ones")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


def _overrides_last(argv: list[str]) -> list[str]:
    """``argv`` with the ``key=value`` words that follow ``--families`` moved to the end, so that the
    option's list of names stops at the first override (no family name holds a ``=``)."""
    out, moved, i = [], [], 0
    while i < len(argv):
        out.append(argv[i])
        i += 1
        if out[-1] == "--families":
            while i < len(argv) and not argv[i].startswith("-"):
                (moved if "=" in argv[i] else out).append(argv[i])
                i += 1
    return out + moved


def _main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="key=value")
    parser.add_argument("--scale", choices=list(SCALES), default="cpu")
    parser.add_argument("--config", default=str(HELD), help="a TOML config (default: experiments/cppo-held.toml)")
    parser.add_argument("--variant", default="cppo")
    parser.add_argument("--out", default="results/scheduler")
    parser.add_argument("--policies", default=None, metavar="DIR",
                        help="evaluate the output policies in DIR/<variant>/ instead of training")
    parser.add_argument("--families", nargs="+", default=["random", "periodic_linear", *front.FRONT],
                        choices=list(front.FAMILIES),
                        help="the families to sweep (default: random, periodic_linear and the front's)")
    parser.add_argument("--recalibrate", action="store_true",
                        help="with --policies: undo each output's threshold offset and calibrate it again on this "
                             "config's trajectories (learn.calibrate_episodes per set) before evaluating")
    parser.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                        help="stop training after the first round that ends past this many seconds; the "
                             "policies as they are then are the output (the episodes done are in summary.json)")
    parser.add_argument("--front", default=None, metavar="FILE",
                        help="reuse the front.mcap of a run on the same evaluation episodes (same system, "
                             "trajectories, seed, learn.seeds, learn.eval_episodes and statistic) instead of "
                             "sweeping the families again")
    args = parser.parse_args(_overrides_last(list(sys.argv[1:] if argv is None else argv)))
    if "random" not in args.families or not set(front.FRONT) & set(args.families):
        print("error: --families needs random and at least one of " + ", ".join(front.FRONT), file=sys.stderr)
        return 2
    if args.policies and Path(args.out).resolve() == Path(args.policies).resolve():
        print(f"error: --out {args.out} is the --policies folder, whose summary and front would be overwritten: "
              "give another --out", file=sys.stderr)
        return 2
    if args.recalibrate and not args.policies:
        print("error: --recalibrate calibrates saved outputs: needs --policies", file=sys.stderr)
        return 2
    if args.time_limit is not None and (args.time_limit < 0 or args.policies):
        print("error: --time-limit " + ("must be 0 or more seconds" if args.time_limit < 0 else
                                        "stops training: not with --policies"), file=sys.stderr)
        return 2
    try:
        base = load_config(args.config, SCALES[args.scale] + list(args.overrides))
        cfg = variant_config(base, args.variant)
        if cfg.learn.eval_episodes < 1:
            raise ConfigError("learn.eval_episodes: the comparison needs at least one evaluation episode per seed")
        if args.recalibrate and cfg.learn.calibrate_episodes < 1:
            raise ConfigError("--recalibrate: needs learn.calibrate_episodes > 0 (the trigger head's calibration)")
    except (ConfigError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.front is not None:
        check_front(Path(args.front), cfg)
    out = Path(args.out)
    command = "python experiments/scheduler.py " + " ".join(argv if argv is not None else sys.argv[1:])
    seeds = cfg.learn.seeds
    print(f"scheduler: {args.variant}, {seeds} seeds, {cfg.learn.eval_episodes} evaluation episodes of "
          f"{cfg.system.episode_ms / 1000:g} s each, JAX on {jax.default_backend()}", flush=True)
    folder = Path(args.policies) / args.variant if args.policies else out / args.variant
    if args.policies is None:
        res = train(base, out, args.variant, command=command, time_limit_s=args.time_limit)
        train_s = res["train_wall_s"]
        episodes = res["episodes"]
    else:
        episodes = None
        train_s = float("nan")
    try:
        rows, runs = evaluate_outputs(cfg, args.variant, folder, seeds, recalibrate=args.recalibrate)
    except (PolicyError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    if args.front is None:
        run_front(cfg, runs, out, args.families)
    elif Path(args.front).resolve() != (out / "front.mcap").resolve():
        shutil.copyfile(args.front, out / "front.mcap")
    points = read_front(out / "front.mcap")
    budget = float(runs.budgets[0])
    seeds_out = compare(rows, points)
    device = jax.devices()[0].device_kind
    summary = dict(device=device, platform=jax.default_backend(), command=command, date=time.strftime("%Y-%m-%d"),
                   variant=args.variant, budget=budget, train_wall_s=train_s, train_episodes=episodes,
                   trajectory_source=cfg.trajectory.source,
                   eval_episodes=cfg.learn.eval_episodes, episode_s=cfg.system.episode_ms / 1000,
                   statistic="cvar" if cfg.learn.constraint == "cvar" else "mean", seeds=seeds_out)
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    note = (f"{args.variant} on `{args.config}` ({args.scale} scale; trajectories {cfg.trajectory.source}): {seeds} seeds, "
            f"each output evaluated on {cfg.learn.eval_episodes} fresh episodes of {cfg.system.episode_ms / 1000:g} s, "
            f"the non-learning families on the same episodes; mean +- 95 % CI over seeds. Made by `{command}`, "
            f"JAX on {jax.default_backend()} ({device}), {summary['date']}.")
    statistic = "CVaR of Q_c" if cfg.learn.constraint == "cvar" else "mean of Q_c"
    report(seeds_out, points, budget, out, note, statistic)
    figure(seeds_out, points, budget, out / "scheduler.png", statistic)
    for line in (out / "scheduler.md").read_text().splitlines()[2:6]:
        print(line)
    print(f"wrote {out / 'summary.json'}\nwrote {out / 'scheduler.md'}\nwrote {out / 'scheduler.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
