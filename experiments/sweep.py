"""A hyperparameter grid of C-PPO (``make sweep``): ``python experiments/sweep.py experiments/sweep.toml``.

The grid file (TOML) names a variant, a number of seeds, ``[vmapped]`` lists of the learner fields
marked ``sweep`` in :class:`xsys_jax.config.LearnConfig` (the leaves of :data:`xsys_jax.learn.cppo.Hyper`:
``gamma_c``, ``lr_actor``, ``target_kl``, ...), ``[looped]`` lists of learner
fields that change the program (``horizon_bins``, ``hidden``, ...) and ``[config] overrides``. Every
combination of the vmapped values times every seed is one run of a single compiled program; each looped
value is its own program; the runs of that program are split over all visible devices. A grid larger than
one host runs as independent processes, one per slice (``--slice K/N`` takes every N-th run from the
K-th, on whatever devices that process sees). One MCAP per run (``OUT/<loop>/<variant>/<point>_seed<k>.mcap``); a loop
value whose runs all finished is skipped on a rerun, and with ``--resume`` an unfinished one goes on
from its last round's checkpoint. Then ``OUT/sweep.md`` (per grid point: mean over
seeds of packet rate, mean error, CVaR of the cost returns against the budget) and ``OUT/sweep.png``
(packet rate against CVaR across the grid), both read from the MCAP files.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
import tomllib
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from xsys_jax.errors import ArgumentParser  # noqa: E402
from xsys_jax import logs  # noqa: E402
from xsys_jax.fileio import write_text_atomic  # noqa: E402
from xsys_jax.config import Config, ConfigError, LearnConfig, apply_overrides  # noqa: E402

HYPER = LearnConfig.names("sweep")  # the [vmapped] keys: the learner fields that are Hyper leaves


class GridError(ValueError):
    """A grid file that cannot be run: missing, not TOML, or naming unknown or empty hyperparameters."""


def read_grid(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            grid = tomllib.load(f)
    except FileNotFoundError:
        raise GridError(f"grid file {path} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise GridError(f"grid file {path} is not valid TOML: {e}") from None
    vm = grid.get("vmapped", {})
    for k, v in vm.items():
        if k not in HYPER:
            raise GridError(f"{path}: [vmapped] {k} is not a vmappable hyperparameter; known: {', '.join(HYPER)}")
        if not isinstance(v, list) or not v or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise GridError(f"{path}: [vmapped] {k} must be a non-empty list of numbers")
    fields = set(LearnConfig.names("program")) | set(LearnConfig.names("run"))
    for k, v in grid.get("looped", {}).items():
        if k in HYPER:
            raise GridError(f"{path}: [looped] {k} is a vmappable hyperparameter: put it under [vmapped]")
        if k not in fields:
            raise GridError(f"{path}: [looped] {k} is not a learn field")
        if not isinstance(v, list) or not v:
            raise GridError(f"{path}: [looped] {k} must be a non-empty list")
    seeds = grid.get("seeds", 1)
    if not isinstance(seeds, int) or seeds < 1:
        raise GridError(f"{path}: seeds must be a positive integer")
    return grid


def point_name(values: dict) -> str:
    return "_".join(f"{k}{v:g}" for k, v in values.items()) or "default"


def parse_slice(text: str) -> tuple[int, int]:
    """``"K/N"`` -> ``(K, N)`` with ``0 <= K < N``."""
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise GridError(f"--slice {text!r}: expected K/N, e.g. 0/4") from None
    if n < 1 or not 0 <= k < n:
        raise GridError(f"--slice {text!r}: need 0 <= K < N")
    return k, n


def checkpoint_name(part: tuple[int, int]) -> str:
    """The per-round checkpoint of slice ``part`` (``K/N``): its own file, since slices train other runs
    into the same folders."""
    return "checkpoint.npz" if part == (0, 1) else f"checkpoint-slice{part[0]}of{part[1]}.npz"


def run_grid(grid: dict, out: Path, command: str, fresh: bool = False, part: tuple[int, int] = (0, 1),
             time_limit_s: float | None = None, resume: bool = False) -> list[Path]:
    """Train every looped value's runs of slice ``part`` (one program each); a loop value whose runs all
    finished is skipped unless ``fresh``; with ``resume`` an unfinished one goes on from the checkpoint
    its last round left (:func:`checkpoint_name`)."""
    import jax.numpy as jnp

    from xsys_jax.learn import cppo, train
    from xsys_jax.learn.variants import variant_config

    variant = grid.get("variant", "cppo")
    seeds = int(grid.get("seeds", 1))
    base = apply_overrides(Config(), grid.get("config", {}).get("overrides", []))
    vm = grid.get("vmapped", {})
    points = [dict(zip(vm, combo)) for combo in itertools.product(*vm.values())] if vm else [{}]
    looped = grid.get("looped", {})
    loops = [dict(zip(looped, combo)) for combo in itertools.product(*looped.values())] if looped else [{}]
    dirs = []
    for lp in loops:
        lp_dir = out / (point_name(lp) if lp else "default")
        dirs.append(lp_dir)
        cfg = base.replace(learn=dict(lp)) if lp else base
        runs = [(p, s) for p in points for s in range(seeds)][part[0]::part[1]]
        if not runs:
            continue
        names = [f"{point_name(p)}_seed{s}" for p, s in runs]
        run_dir = lp_dir / variant
        if not fresh and all(_finished(run_dir / f"{n}.mcap") for n in names):
            print(f"{lp_dir.name}: {len(names)} runs finished, skipped")
            continue
        hyper0 = cppo.hyper_of(variant_config(cfg, variant).learn)._asdict()
        hyper = cppo.Hyper(**{k: jnp.asarray([p.get(k, float(hyper0[k])) for p, _ in runs], jnp.float32)
                              for k in hyper0})
        where = f" (slice {part[0]}/{part[1]})" if part[1] > 1 else ""
        print(f"{lp_dir.name}: {len(names)} runs of {len(points)} grid points x {seeds} seeds{where} in one program")
        train.train(cfg, lp_dir, variant, command=command, hyper=hyper, run_names=names,
                    run_seeds=[s for _, s in runs], time_limit_s=time_limit_s, resume=resume,
                    checkpoint_name=checkpoint_name(part))
    return dirs


def _finished(path: Path) -> bool:
    return path.exists() and bool(logs.read_run(path).messages.get("/summary"))


def switch_stats(run, tail: float = 0.5) -> dict:
    """What the learner did over the last ``tail`` of its updates (the ``/train`` topic): the share of
    reward steps (C-PPO: updates whose statistic was within the learner's target; the others are cost
    steps) and the mean approximate KL of the policy from its behaviour policy on each kind."""
    tr = run.messages.get("/train", [])
    tr = tr[int(len(tr) * (1.0 - tail)):]
    reward = np.array([float(m.get("reward_step", np.nan)) >= 0.5 for m in tr], bool)
    kl = np.array([float(m.get("approx_kl", np.nan)) for m in tr])
    mean = lambda a: float(np.mean(a)) if a.size else float("nan")  # noqa: E731
    return dict(reward_share=mean(reward.astype(float)), kl_reward=mean(kl[reward]), kl_cost=mean(kl[~reward]))


def _finite_mean(values) -> float:
    """The mean of the finite values (nan if there are none: no update of that kind)."""
    a = np.asarray(values, float)
    a = a[np.isfinite(a)]
    return float(np.mean(a)) if a.size else float("nan")


def summarise(out: Path) -> list[dict]:
    rows = {}
    for path in sorted(out.glob("*/*/*_seed*.mcap")):
        run = logs.read_run(path)
        if not run.messages.get("/summary"):
            continue
        s = run.messages["/summary"][-1]
        point = path.stem.rsplit("_seed", 1)[0]
        key = (path.parent.parent.name, point)
        rows.setdefault(key, []).append(dict(hyper=run.config.get("hyper", {}), **s, **switch_stats(run)))
    table = []
    for (loop, point), rs in sorted(rows.items()):
        table.append(dict(loop=loop, point=point, seeds=len(rs), hyper=rs[0]["hyper"],
                          packet_rate_hz=float(np.mean([r["packet_rate_hz"] for r in rs])),
                          mean_error=float(np.mean([r["mean_error"] for r in rs])),
                          cost_cvar=float(np.mean([r["constraint_statistic"] for r in rs])),
                          budget=float(rs[0]["constraint_budget"]),
                          held=int(sum(bool(r["constraint_ok"]) for r in rs)),
                          device=rs[0].get("device", ""),
                          **{k: _finite_mean([r[k] for r in rs]) for k in ("reward_share", "kl_reward", "kl_cost")},
                          seed_packet_rate_hz=[float(r["packet_rate_hz"]) for r in rs],
                          seed_cost_cvar=[float(r["constraint_statistic"]) for r in rs]))
        if all("last_packet_rate_hz" in r for r in rs):  # learn.select_episodes: the last iterates beside them
            table[-1].update(last_packet_rate_hz=float(np.mean([r["last_packet_rate_hz"] for r in rs])),
                             last_cost_cvar=float(np.mean([r["last_constraint_statistic"] for r in rs])),
                             last_held=int(sum(bool(r["last_constraint_ok"]) for r in rs)),
                             selected=int(sum(int(r["selected_episode"]) >= 0 for r in rs)))
    return table


def write_outputs(rows: list[dict], out: Path, note: str) -> None:
    lines = [note, "", "| loop | grid point | seeds | packet rate (1/s) | mean error | CVaR of Q_c (budget) | held | "
             "reward steps * | approx. KL reward / cost steps * |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['loop']} | {r['point']} | {r['seeds']} | {r['packet_rate_hz']:.1f} | {r['mean_error']:.4f} | "
                     f"{r['cost_cvar']:.3f} ({r['budget']:.3f}) | {r['held']}/{r['seeds']} | {r['reward_share']:.2f} | "
                     f"{r['kl_reward']:.2g} / {r['kl_cost']:.2g} |")
    lines += ["", "* over the second half of the updates, mean over seeds: the share of C-PPO's reward steps (the "
              "updates whose constraint statistic was within the learner's target; the rest are cost steps), and "
              "the policy's mean approximate KL from its behaviour policy on each kind."]
    chosen = [r for r in rows if "last_held" in r]
    if chosen:  # learn.select_episodes: the output is a validated snapshot; the last iterates on the same episodes
        lines += ["", "With a validated output policy (learn.select_episodes), the rows above are the chosen snapshots; "
                  "the last iterates, evaluated on the same episodes:", "",
                  "| loop | grid point | seeds with a snapshot | last iterate: packet rate (1/s) | CVaR of Q_c | held |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {r['loop']} | {r['point']} | {r['selected']}/{r['seeds']} | {r['last_packet_rate_hz']:.1f} | "
                  f"{r['last_cost_cvar']:.3f} | {r['last_held']}/{r['seeds']} |" for r in chosen]
    write_text_atomic(out / "sweep.md", "\n".join(lines) + "\n")
    try:
        from xsys_jax.plotting import _pyplot
    except ImportError:
        return
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 5), constrained_layout=True)
    budgets = sorted({r["budget"] for r in rows})
    for b in budgets:
        ax.axvline(b, color="k", ls="--", lw=1, label=f"budget {b:.2f}")
    for r in rows:  # each seed faint, the mean over seeds bold and named
        label = r["point"] if r["loop"] == "default" else f"{r['loop']} {r['point']}"
        sc = ax.scatter(r["seed_cost_cvar"], r["seed_packet_rate_hz"], s=14, alpha=0.35)
        ax.scatter([r["cost_cvar"]], [r["packet_rate_hz"]], s=70, marker="D", color=sc.get_facecolor()[0],
                   edgecolor="k", label=f"{label} ({r['held']}/{r['seeds']} held)")
    ax.set(xlabel="CVaR$_{0.95}$ of the cost returns (final policy)", ylabel="packet rate (packets/s)", yscale="log",
           xscale="log", title="C-PPO across the grid (dots: seeds; diamonds: mean over seeds)")
    from matplotlib.ticker import ScalarFormatter

    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.legend(fontsize=7, loc="upper left")
    fig.savefig(out / "sweep.png", dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


def _main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("grid", nargs="?", default=str(Path(__file__).with_name("sweep.toml")))
    parser.add_argument("--out", default="results/sweep")
    parser.add_argument("--fresh", action="store_true")
    parser.add_argument("--slice", default="0/1", metavar="K/N",
                        help="run only every N-th run from the K-th (one process per slice; default all)")
    parser.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                        help="stop each program's training after this many seconds, then save and evaluate")
    parser.add_argument("--resume", action="store_true",
                        help="go on with an unfinished loop value from the checkpoint of its last round "
                             "(OUT/<loop>/<variant>/checkpoint*.npz, one per slice); finished ones are skipped")
    args = parser.parse_args(argv)
    if args.fresh and args.resume:
        print("error: --fresh retrains every run and --resume goes on from checkpoints: give one of them",
              file=sys.stderr)
        return 2
    out = Path(args.out)
    command = "python experiments/sweep.py " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        grid = read_grid(Path(args.grid))
        run_grid(grid, out, command, args.fresh, parse_slice(args.slice), args.time_limit, args.resume)
    except (GridError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = summarise(out)
    devices = sorted({r["device"] for r in rows if r.get("device")}) or ["unknown device"]
    write_outputs(rows, out, f"Made by `{command}` from the MCAP files under {out} (trained on {', '.join(devices)}), "
                             f"{time.strftime('%Y-%m-%d')}; means over seeds of the final policies' evaluation.")
    print(f"wrote {out / 'sweep.md'}\nwrote {out / 'sweep.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
