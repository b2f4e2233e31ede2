"""Command line: ``python -m xsys_jax <command> [--config FILE] [key=value ...] [--out DIR]``.

Commands:
  demo             the main job at a CPU-sized scale: trajectories of the real arm (synthetic and human),
                   their kinematics, baseline episodes; MCAP logs and figures under --out.
  train-predictor  train the attention predictor on windows made by the project's own channel and
                   reconstruction; checkpoint, MCAP log, evaluation table and figure under --out.
  train            train the C-PPO scheduler (or an ablation / peer: --variant) over seeds vmapped in one
                   program; one MCAP per seed, the final policies, a summary and the training-curve figure.
  evaluate         run a trained policy (a --policy checkpoint) on fresh episodes; MCAP with traces.
  generate         write trajectories of the configured source to an MCAP (ROS 2 JointState), CSV or NPY.
  config           print every config key with its value (the defaults, or --config and overrides
                   applied) and its meaning, as TOML.

Every command takes a TOML config file (``--config``) and ``section.field=value`` overrides, e.g.
``python -m xsys_jax demo system.num_joints=7 trajectory.synthetic.tremor_rad=0``.

Matrix products run in float32 on every platform (``JAX_DEFAULT_MATMUL_PRECISION=highest`` unless the
environment sets it), so a GPU's run follows the CPU's up to rounding rather than TF32's 10-bit
mantissas; set ``JAX_DEFAULT_MATMUL_PRECISION=tensorfloat32`` for the faster products.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")  # before JAX is imported (the docstring)

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    """argparse with a usage mistake on one line (exit code 2), pointing to ``--help``."""

    def error(self, message: str):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python -m xsys_jax", description=__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser, out_default: str) -> None:
        p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. system.n_c_ms=4")
        p.add_argument("--config", default=None, help="a TOML config file")
        p.add_argument("--out", default=out_default, help=f"output (default {out_default})")

    demo = sub.add_parser("demo", help="the main job at a CPU-sized scale")
    common(demo, "runs/demo")
    demo.add_argument("--episodes", type=int, default=4, help="synthetic episodes to generate (default 4)")

    tp = sub.add_parser("train-predictor", help="train and evaluate the attention predictor")
    common(tp, "results/predictor")
    tp.add_argument("--scale", choices=["tiny", "cpu", "cpu-large", "paper"], default="cpu",
                    help="data and training size (default cpu; paper: for the GPU machine)")
    tp.add_argument("--epochs", type=int, default=None, help="override the scale's epochs")
    tp.add_argument("--weight-power", type=float, default=None, metavar="P",
                    help="horizon weights 1 / RMS^P of linear extrapolation's error (default: the scale's, 1)")
    tp.add_argument("--window-power", type=float, default=None, metavar="P",
                    help="weight each window by its linear extrapolation's RMS error^-P (default: the scale's, 2)")
    tp.add_argument("--lr", type=float, default=None, help="override the scale's Adam learning rate (3e-4)")
    tp.add_argument("--checkpoint", default=None, help="where to write the checkpoint (default OUT/predictor.npz)")
    tp.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                    help="stop training after the epoch that passes this wall-clock time, then evaluate")

    tr = sub.add_parser("train", help="train the C-PPO scheduler",
                        description="Train the C-PPO scheduler. The defaults are paper-sized (10 seeds x 800 episodes "
                                    "of 50 s: minutes on a GPU, hours on a CPU); for a CPU try e.g. learn.seeds=2 "
                                    "learn.episodes=32 system.episode_ms=10000 learn.predictor=linear.")
    common(tr, "runs/train")
    tr.add_argument("--variant", default="cppo", help="cppo (default), w2b, wjm, wcvar, wdk, ppo_lagrangian, ppo, cppo_logit or cppo_paper")
    tr.add_argument("--seeds", type=int, default=None, help="override learn.seeds")
    tr.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                    help="stop training after the round that passes this wall-clock time, then save and evaluate")
    tr.add_argument("--resume", action="store_true",
                    help="go on from OUT/<variant>/checkpoint.npz (written after every round) of a run started with "
                         "the same arguments, e.g. after a kill; it ends as the uninterrupted run would")

    ev = sub.add_parser("evaluate", help="evaluate a trained policy on fresh episodes")
    common(ev, "runs/evaluate")
    ev.add_argument("--policy", required=True, help="a policy checkpoint written by train (seed<k>_policy.npz)")
    ev.add_argument("--episodes", type=int, default=4, help="evaluation episodes (default 4)")

    gen = sub.add_parser("generate", help="write trajectories to a file (.mcap, .csv or .npy)")
    common(gen, "trajectory.mcap")
    gen.add_argument("--episodes", type=int, default=1, help="episodes (one topic / file each)")

    conf = sub.add_parser("config", help="print every config key, its value and its meaning")
    conf.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. system.n_c_ms=4")
    conf.add_argument("--config", default=None, help="a TOML config file")
    return parser


def check_args(args, cfg) -> None:
    """Refuse what cannot work before anything is computed or written (:class:`~xsys_jax.errors.UsageError`)."""
    from xsys_jax.errors import UsageError

    episodes = getattr(args, "episodes", None)
    if episodes is not None and episodes < 1:
        raise UsageError(f"--episodes {episodes}: must be at least 1")
    if args.command == "generate":
        suffix = Path(args.out).suffix.lower()
        if suffix not in (".mcap", ".csv", ".npy"):
            raise UsageError(f"--out {args.out}: unknown file type {suffix!r}; use .mcap, .csv or .npy")
        if suffix != ".mcap" and episodes != 1:
            raise UsageError(f"--out {args.out}: CSV and NPY hold one trajectory; use --episodes 1 or an .mcap file")
    if args.command == "train" and args.seeds is not None and args.seeds < 1:
        raise UsageError(f"--seeds {args.seeds}: must be at least 1")
    if args.command == "train" and args.time_limit is not None and not args.time_limit > 0:
        raise UsageError(f"--time-limit {args.time_limit:g}: must be positive")


def cmd_config(args, cfg) -> int:
    from xsys_jax.config import describe

    section = ""
    rows = describe(cfg)
    for key, value, meaning in sorted(rows, key=lambda r: "." in r[0]):  # top-level keys before any table
        head, _, name = key.rpartition(".")
        if head != section:
            print(f"\n[{head}]")
            section = head
        text = json.dumps(value) if not isinstance(value, bool) else str(value).lower()
        print(f"{name} = {text}  # {meaning}")
    return 0


def _kinematics_summary(name, q, kin) -> dict:
    import numpy as np

    pos = np.asarray(kin.pos)
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) * 1000.0
    qd = np.abs(np.diff(np.asarray(q), axis=0)) * 1000.0
    jac = np.asarray(kin.jac)
    return dict(
        name=name,
        seconds=len(q) / 1000.0,
        ee_speed_mean_m_s=float(speed.mean()),
        ee_speed_p99_m_s=float(np.percentile(speed, 99)),
        ee_workspace_extent_m=[round(float(v), 4) for v in pos.max(0) - pos.min(0)],
        joint_speed_max_rad_s=[round(float(v), 4) for v in qd.max(0)],
        jacobian_linear_norm_mean=float(np.linalg.norm(jac[:, :3, :5], axis=(1, 2)).mean()),
    )


def cmd_demo(args, cfg) -> int:
    import jax
    import numpy as np

    from xsys_jax.system import kinematics
    from xsys_jax import plotting
    from xsys_jax.progress import Progress
    from xsys_jax.trajectories import files, human, sources

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n = cfg.system.episode_slots
    backend = cfg.kinematics_backend
    print(f"xsys_jax demo: {args.episodes} synthetic episodes + 1 human episode of {n / 1000:g} s, "
          f"JAX on {jax.default_backend()}, kinematics backend {backend}")

    t0 = time.perf_counter()
    synth = sources.episodes(cfg.replace(trajectory=dict(source="synthetic")), jax.random.key(cfg.seed), args.episodes)
    jax.block_until_ready(synth.q)
    gen_s = time.perf_counter() - t0
    pid = human.participants()[0]
    person = human.human_episodes(n, participants=[pid])
    streams = {f"synthetic_{k}": np.asarray(synth.q[k]) for k in range(args.episodes)}
    streams[f"human_{pid}"] = np.asarray(person.q[0])

    log = out / "trajectories.mcap"
    t = np.arange(n) / 1000.0
    files.write_joint_states_mcap(log, {f"/{name}/joint_states": (t, q) for name, q in streams.items()})

    # Everything below is computed from the log, read back.
    joints, ee, summaries = {}, {}, []
    kin_s = 0.0
    with Progress(len(streams), "kinematics", unit="traj") as bar:
        for name in streams:
            traj = files.load_mcap(log, topic=f"/{name}/joint_states")
            t1 = time.perf_counter()
            kin = jax.block_until_ready(kinematics.along_trajectory(traj.q, backend=backend))
            kin_s += time.perf_counter() - t1
            joints[name] = np.asarray(traj.q)
            ee[name] = np.asarray(kin.pos)
            summaries.append(_kinematics_summary(name, traj.q, kin))
            bar.update(1)
    fig = plotting.trajectory_figure(joints, ee, out / "trajectories.png", num_joints=cfg.system.num_joints)
    episodes_fig, episodes_log, eval_rows = _demo_episodes(cfg, joints["synthetic_0"], backend, out)
    summary = dict(
        generated_slots=int(args.episodes * n),
        generation_s=round(gen_s, 3),
        kinematics_configs_per_s=round(len(streams) * n / kin_s, 1),
        trajectories=summaries,
    )
    for s in summaries:
        print(f"  {s['name']:>16s}: mean EE speed {s['ee_speed_mean_m_s']:.3f} m/s, "
              f"p99 {s['ee_speed_p99_m_s']:.3f} m/s, workspace {s['ee_workspace_extent_m']} m")
    print(f"  generation {gen_s:.2f} s (incl. compile); kinematics {summary['kinematics_configs_per_s']:.3g} configs/s")
    summary["episodes"] = eval_rows
    summary["cppo"] = _demo_training(cfg, out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    for r in eval_rows:
        print(f"  {r['name']:>28s}: {r['packet_rate_hz']:8.1f} packets/s, mean error {r['mean_error']:.5f}, "
              f"CVaR of e(t) {r['error_cvar']:.5f}")
    print(f"wrote {log}\nwrote {fig}\nwrote {episodes_log}\nwrote {episodes_fig}\nwrote {out / 'summary.json'}")
    return 0


DEMO_TRAINING = ["system.episode_ms=5000", "learn.segment_ms=500", "learn.parallel_episodes=4", "learn.episodes=16",
                 "learn.seeds=2", "learn.predictor=linear", "learn.eval_episodes=1", "learn.cvar_steps=100"]


def constraint_line(ev: list[dict]) -> str:
    """Whether each run's evaluated output held the constraint, as the demo prints it."""
    held = sum(bool(r["constraint_ok"]) for r in ev)
    stats = ", ".join(f"{r['constraint_statistic']:.2f}" for r in ev)
    return (f"constraint held in {held}/{len(ev)} seeds (CVaR of Q_c {stats} against the budget "
            f"{ev[0]['constraint_budget']:.2f}; a demonstration of the loop: this scale is too small to learn the task)")


def _demo_training(cfg, out: Path) -> dict:
    """C-PPO at a CPU size (2 seeds x 16 episodes of 5 s, the linear predictor): MCAP per seed and the
    training-curve figure, drawn from the MCAP files."""
    import numpy as np

    from xsys_jax.config import apply_overrides
    from xsys_jax.learn import train

    small = apply_overrides(cfg, DEMO_TRAINING)
    res = train.train(small, out / "train", "cppo", command="python -m xsys_jax demo")
    fig = train.report(out / "train", "cppo")
    ev = [r for r in res["eval"] if r]
    print(f"  C-PPO (CPU-sized: {small.learn.seeds} seeds x {small.learn.episodes} episodes of "
          f"{small.system.episode_ms / 1000:g} s): {np.mean([r['packet_rate_hz'] for r in ev]):.1f} packets/s, "
          f"mean error {np.mean([r['mean_error'] for r in ev]):.4f} after {res['train_wall_s']:.0f} s of training; "
          + constraint_line(ev))
    print(f"wrote {out / 'train' / 'cppo'}/seed*.mcap\nwrote {fig}")
    return dict(train_wall_s=res["train_wall_s"], eval=res["eval"], figure=str(fig))


def _demo_episodes(cfg, q, backend, out: Path):
    """The baseline framework and a predictive-deadband episode on the same trajectory, logged with
    their per-slot traces; the figure is drawn from the log read back."""
    import jax
    import jax.numpy as jnp

    from xsys_jax.system import trace, kinematics, pipeline as P, scheduling as S
    from xsys_jax import logs, plotting
    from xsys_jax.config import to_dict
    from xsys_jax.progress import Progress

    q = jnp.asarray(q)
    kin = kinematics.along_trajectory(q, backend=backend, with_jacobian=False)
    runs = [
        ("baseline_framework", "hold", "every_slot", S.fixed_params(1)),
        ("predictive_deadband", "linear", "deadband_linear", S.deadband_params(0.005, 10)),
    ]
    path = out / "episodes.mcap"
    with logs.RunWriter(path, config=to_dict(cfg)) as log, Progress(len(runs), "episodes", unit="ep") as bar:
        for name, pred, sched, sp in runs:
            pipe = P.Pipeline.build(cfg.system, pred, sched, backend=backend)
            ep = P.EpisodeParams(P.system_params(cfg.system), sp)
            summary, slots = trace.run_traced(pipe, ep, jax.random.key(cfg.seed + 7), q, kin)
            trace.log_episode(log, name, pipe, summary, slots, q, kin)
            bar.update(1, run=name)
    run = logs.read_run(path)
    evals = {m["name"]: m for m in run.messages["/eval"]}
    traces = {name: trace.trace_table(run, name) for name, *_ in runs}
    fig = plotting.episodes_figure(traces, evals, out / "episodes.png")
    return fig, path, list(evals.values())


def cmd_generate(args, cfg) -> int:
    import jax
    import numpy as np

    from xsys_jax.trajectories import files, sources

    out = Path(args.out)
    traj = sources.episodes(cfg, jax.random.key(cfg.seed), args.episodes)
    q = np.asarray(traj.q)
    t = np.arange(q.shape[1]) / 1000.0
    suffix = out.suffix.lower()
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".mcap":
        topics = ["/joint_states"] if len(q) == 1 else [f"/episode_{k}/joint_states" for k in range(len(q))]
        files.write_joint_states_mcap(out, {tp: (t, qk) for tp, qk in zip(topics, q)})
    else:  # .csv or .npy, one episode (check_args)
        table = np.column_stack([t, q[0]])
        tmp = out.with_name(out.name + ".partial")
        if suffix == ".csv":
            header = "time," + ",".join(f"panda_joint{j}" for j in range(1, 8))
            np.savetxt(tmp, table, delimiter=",", header=header, comments="", fmt="%.9g")
        else:
            with open(tmp, "wb") as f:
                np.save(f, table)
        tmp.replace(out)
    print(f"wrote {out} ({len(q)} x {q.shape[1] / 1000:g} s from {traj.source})")
    return 0


def _main(args) -> int:
    from xsys_jax.config import load_config

    cfg = load_config(args.config, args.overrides)
    check_args(args, cfg)
    if args.command == "config":
        return cmd_config(args, cfg)
    if args.command == "demo":
        return cmd_demo(args, cfg)
    if args.command == "generate":
        return cmd_generate(args, cfg)
    if args.command == "train":
        from xsys_jax.learn import train

        return train.main_train(args, cfg)
    if args.command == "evaluate":
        from xsys_jax.learn import train

        return train.main_evaluate(args, cfg)
    from xsys_jax.predictor import train as train_predictor

    return train_predictor.main(args, cfg)


def main(argv=None) -> int:
    from xsys_jax import errors

    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # overrides given after an option (``--out x key=value``) are overrides still
        stray = [a for a in extra if a.startswith("-") or "=" not in a]
        if stray:
            parser.error(f"unrecognized arguments: {' '.join(stray)}")
        args.overrides = list(args.overrides) + extra
    return errors.run(_main, args)


if __name__ == "__main__":
    sys.exit(main())
