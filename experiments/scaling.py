"""C-PPO training throughput against the number of devices the runs are split over.

    python experiments/scaling.py                          # paper-scale rounds on every device count
    python experiments/scaling.py --devices 1 2 --rounds 2 system.episode_ms=5000   # smaller

For each device count d (default 1, 2, 4, 8 up to the visible devices) one training job of ``--seeds``
runs (default 10 x the largest count, the same job on every count) is timed over ``--rounds`` rounds of ``learn.parallel_episodes`` episodes per run; the first round
(compilation) is reported apart. Samples are slots of experience: runs x episodes x slots per episode.
Writes ``OUT/scaling-<platform>.json`` (command, device, date, one row per d, with speed-up and scaling
efficiency against d = 1).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from xsys_jax.errors import ArgumentParser  # noqa: E402
from xsys_jax import logs  # noqa: E402
from xsys_jax.config import ConfigError, Config, apply_overrides  # noqa: E402
from xsys_jax.fileio import write_text_atomic  # noqa: E402


def time_training(cfg: Config, variant: str, seeds: int, devices: int) -> dict:
    """Wall-clock of one training job split over ``devices`` devices, read from its MCAP logs."""
    from xsys_jax.learn import train

    cfg = cfg.replace(learn=dict(devices=devices, eval_episodes=0))
    with tempfile.TemporaryDirectory() as tmp:
        res = train.train(cfg, tmp, variant, seeds=seeds, progress=False)
        run = logs.read_run(Path(tmp) / variant / "seed0.mcap")
    walls = np.asarray(run.table("/train/episodes")["wall_s"], float)
    rounds = np.diff(walls) if walls.size > 1 else walls
    per_round = float(np.median(rounds))
    slots = seeds * cfg.learn.parallel_episodes * round(cfg.system.episode_ms / cfg.system.slot_ms)
    return dict(devices=devices, mesh=run.metadata["run"].get("devices", "?"), seeds=seeds,
                rounds=int(walls.size), first_round_s=float(walls[0]), round_s_median=per_round,
                samples_per_s=slots / per_round, train_wall_s=res["train_wall_s"])


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


def _main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="key=value")
    parser.add_argument("--devices", type=int, nargs="+", default=None, help="device counts (default 1, 2, 4, 8 <= visible)")
    parser.add_argument("--seeds", type=int, default=None, help="runs in the job (default 10 x the largest count)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds timed per count (default 3, the first compiles)")
    parser.add_argument("--variant", default="cppo")
    parser.add_argument("--out", default="results/bench")
    args = parser.parse_args(argv)
    import jax

    n_vis = len(jax.devices())
    counts = args.devices or [d for d in (1, 2, 4, 8) if d <= n_vis]
    bad = [d for d in counts if not 1 <= d <= n_vis]
    if bad:
        print(f"error: --devices {bad}: {n_vis} device(s) visible", file=sys.stderr)
        return 2
    seeds = args.seeds or 10 * max(counts)
    uneven = [d for d in counts if seeds % d]
    if uneven:
        print(f"error: {seeds} runs do not split evenly over {uneven} devices; pass --seeds", file=sys.stderr)
        return 2
    try:
        cfg = apply_overrides(Config(), ["learn.predictor=linear"] + list(args.overrides))
        cfg = cfg.replace(learn=dict(episodes=args.rounds * cfg.learn.parallel_episodes))
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    command = "python experiments/scaling.py " + " ".join(argv if argv is not None else sys.argv[1:])
    rows = []
    for d in counts:
        row = time_training(cfg, args.variant, seeds, d)
        rows.append(row)
        print(f"{d} device(s) [{row['mesh']}]: {row['round_s_median']:.2f} s per round, "
              f"{row['samples_per_s']:.3g} samples/s (first round {row['first_round_s']:.1f} s)")
    base = next((r for r in rows if r["devices"] == 1), rows[0])
    for r in rows:
        r["speedup"] = r["samples_per_s"] / base["samples_per_s"]
        r["efficiency"] = r["speedup"] * base["devices"] / r["devices"]
    out = Path(args.out)
    path = out / f"scaling-{jax.default_backend()}.json"
    write_text_atomic(path, json.dumps(dict(
        benchmark="C-PPO training throughput against devices", command=command,
        device=f"{n_vis} x {jax.devices()[0].device_kind}", platform=jax.default_backend(),
        date=time.strftime("%Y-%m-%d"), episode_ms=cfg.system.episode_ms,
        note=("CPU devices (e.g. --xla_force_host_platform_device_count) share the host's cores: this checks the "
              "sharded path end to end; no speed-up is expected" if jax.default_backend() == "cpu" else ""),
        parallel_episodes=cfg.learn.parallel_episodes, rows=rows), indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
