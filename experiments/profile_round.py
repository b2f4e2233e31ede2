"""Where a C-PPO round's device time goes: a ``jax.profiler`` trace of the compiled programs, summarised.

    python experiments/profile_round.py --out OUT                          # the held preset, 4 s episodes
    python experiments/profile_round.py --out OUT system.episode_ms=50000  # a whole paper-scale round
    python experiments/profile_round.py --summarise OUT/trace              # summarise a trace again
    python experiments/profile_round.py --out OUT --no-trace --kernel segment=off   # time it with a kernel forced off

Builds the training program of ``--config`` (default: the held preset, ``experiments/cppo-held.toml``,
at its paper layout of 10 seeds x 80 parallel episodes, 400 ms segments; the episodes shortened to
``system.episode_ms`` = 4 s by default, ten of the preset's 400 ms segments, so that the trace stays small), runs each program once to compile
it, then traces one call of each: the training round (rollout and updates, ``cppo.run_round``), the same
round's rollout alone (``cppo.eval_round``) and a validation round (``learn.select_episodes`` episodes per
seed). The summary (``OUT/profile.json`` and ``OUT/profile.md``) gives per program: wall-clock, the
device's busy time (the union of its kernels' intervals), the count of kernels launched, and the kernels
that took most of the time; and, divided by the program's sequential steps (slots for a rollout, the
update's steps for an update), kernels and microseconds per step.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

HELD = Path(__file__).resolve().parent / "cppo-held.toml"
SHORT = "system.episode_ms=4000"  # the default episode: a whole number of the preset's segments


def _busy(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of ``(start, end)`` intervals."""
    total, end = 0.0, -float("inf")
    for s, e in sorted(intervals):
        if s > end:
            total += e - s
            end = e
        elif e > end:
            total += e - end
            end = e
    return total


def summarise_trace(path: Path, top: int = 60) -> dict:
    """The device events of a perfetto trace (``*.trace.json.gz`` or ``perfetto_trace.json.gz``): per
    device process, the busy time, the kernel count and the ``top`` kernels by total time; ``path`` is the
    file or a folder searched for it."""
    if path.is_dir():
        found = sorted(path.rglob("perfetto_trace.json.gz")) or sorted(path.rglob("*.trace.json.gz"))
        if not found:
            raise FileNotFoundError(f"{path}: no perfetto trace under it")
        path = found[-1]
    with gzip.open(path, "rt") as f:
        events = json.load(f)
    events = events["traceEvents"] if isinstance(events, dict) else events
    names = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    per = collections.defaultdict(list)
    for e in events:
        if e.get("ph") == "X" and "dur" in e:
            per[e["pid"]].append(e)
    out = {}
    for pid, evs in per.items():
        pname = names.get(pid, str(pid))
        device = "GPU" in pname or "/device:" in pname
        if not device:
            continue
        by_name = collections.defaultdict(lambda: [0.0, 0])
        by_module = collections.defaultdict(lambda: [0.0, 0])
        for e in evs:
            by_name[e["name"]][0] += e["dur"]
            by_name[e["name"]][1] += 1
            mod = (e.get("args") or {}).get("hlo_module", "?")
            by_module[mod][0] += e["dur"]
            by_module[mod][1] += 1
        span = max(e["ts"] + e["dur"] for e in evs) - min(e["ts"] for e in evs)
        out[pname] = dict(
            kernels=len(evs), busy_us=_busy([(e["ts"], e["ts"] + e["dur"]) for e in evs]), span_us=span,
            modules={k: dict(us=v[0], kernels=v[1]) for k, v in sorted(by_module.items(), key=lambda kv: -kv[1][0])},
            top=[dict(name=k[:160], us=v[0], count=v[1]) for k, v in
                 sorted(by_name.items(), key=lambda kv: -kv[1][0])[:top]])
    return dict(trace=str(path), processes=sorted(set(names.values())), devices=out)


def set_kernels(items: list[str]) -> dict[str, bool]:
    """``NAME=on|off`` items -> each kernel module's ``ENABLED`` (:func:`xsys_jax.kernels.set_from`), set
    before any program is traced; returns whether each kernel runs."""
    from xsys_jax import kernels

    return kernels.set_from(items)


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


def _main(argv=None) -> int:
    from xsys_jax.errors import ArgumentParser

    parser = ArgumentParser(prog="experiments/profile_round.py", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="key=value")
    parser.add_argument("--out", default=None, help="output folder (required unless --summarise)")
    parser.add_argument("--config", default=str(HELD), help="TOML config (default: the held preset)")
    parser.add_argument("--summarise", default=None, metavar="TRACE", help="only summarise this trace (file or folder)")
    parser.add_argument("--programs", nargs="+", choices=["round", "rollout", "validation", "validating"],
                        default=["round", "rollout", "validation"],
                        help="which programs (default round, rollout, validation; validating: the round with the "
                             "validation beside it, as training runs it with the output rule)")
    parser.add_argument("--no-trace", action="store_true",
                        help="time --repeats calls of each program without the profiler (writes OUT/timing.json)")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per program with --no-trace (default 3)")
    parser.add_argument("--kernel", action="append", default=[], metavar="NAME=on|off",
                        help="run a Pallas kernel (policy, segment, kinematics, means, forecast) or not, whatever its "
                             "module's ENABLED says; "
                             "repeatable (for A/B timings of the kernels)")
    args = parser.parse_args(argv)
    kernels = set_kernels(args.kernel)
    if args.summarise:
        print(json.dumps(summarise_trace(Path(args.summarise)), indent=1))
        return 0
    if not args.out:
        parser.error("--out is required (or --summarise TRACE)")
    print("kernels: " + ", ".join(f"{k} {'on' if v else 'off'}" for k, v in kernels.items()), flush=True)

    import jax
    import numpy as np

    from xsys_jax.config import load_config
    from xsys_jax.learn import cppo
    from xsys_jax.learn.cppo import Stream, hyper_of, make_learner, stream_keys
    from xsys_jax.learn.selection import _eval_program, trajectories, trajectory_program
    from xsys_jax.learn.train import _round_program, run_keys
    from xsys_jax.system import pipeline as P

    cfg = load_config(args.config, [SHORT, *args.overrides])
    lcfg = cfg.learn
    learner, pred_params = make_learner(cfg)
    s_n, e_n, v_n = lcfg.seeds, lcfg.parallel_episodes, max(1, lcfg.select_episodes)
    eparams = P.EpisodeParams(P.system_params(cfg.system), (), pred_params)
    hyper = jax.tree_util.tree_map(lambda a: jax.numpy.broadcast_to(a, (s_n,) + jax.numpy.shape(a)), hyper_of(lcfg))
    seed_keys = run_keys(cfg, list(range(s_n)))
    _, states = cppo.init_states(learner, trajectories(cfg, jax.random.key(0), min(8, e_n)),
                                 stream_keys(seed_keys, Stream.INIT))
    q = trajectory_program(cfg, e_n)(stream_keys(seed_keys, Stream.TRAIN, 0))
    q_v = trajectory_program(cfg, v_n)(stream_keys(seed_keys, Stream.VALIDATE, 0))
    noise = stream_keys(seed_keys, Stream.EVALUATE, 0)
    round_fn, eval_fn = _round_program(learner), _eval_program(learner)
    sampled = (jax.numpy.zeros((s_n,), bool),)
    programs = {
        "round": (lambda: round_fn(hyper, eparams, states, q), learner.pipe.num_slots),
        "rollout": (lambda: eval_fn(hyper, eparams, states, q, noise, *sampled), learner.pipe.num_slots),
        "validation": (lambda: eval_fn(hyper, eparams, states, q_v, noise, *sampled), learner.pipe.num_slots),
    }
    if "validating" in args.programs:
        from xsys_jax.learn.train import _validating_round_program

        programs["validating"] = (lambda: _validating_round_program(learner)(hyper, eparams, states, q, q_v, noise),
                                  learner.pipe.num_slots)
    programs = {k: v for k, v in programs.items() if k in args.programs}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    walls = {}
    for name, (fn, _) in programs.items():
        print(f"compiling {name} ({s_n} seeds x {e_n if name != 'validation' else v_n} episodes of "
              f"{learner.pipe.num_slots} slots) ...", flush=True)
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        print(f"  first call {time.perf_counter() - t0:.1f} s", flush=True)
    if args.no_trace:
        rows = {}
        for name, (fn, _) in programs.items():
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(fn())
                times.append(time.perf_counter() - t0)
            rows[name] = dict(median_s=float(np.median(times)), times_s=times)
            print(f"timed {name}: median {rows[name]['median_s']:.3f} s of {args.repeats}", flush=True)
        (out / "timing.json").write_text(json.dumps(dict(
            config=args.config, overrides=[SHORT, *args.overrides],
            xla_flags=os.environ.get("XLA_FLAGS", ""), kernels=kernels, device=jax.devices()[0].device_kind, seeds=s_n,
            parallel_episodes=e_n, slots=learner.pipe.num_slots, programs=rows), indent=1) + "\n")
        return 0
    trace_dir = out / "trace"
    with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
        for name, (fn, _) in programs.items():
            t0 = time.perf_counter()
            with jax.profiler.TraceAnnotation(f"program {name}"):
                jax.block_until_ready(fn())
            walls[name] = time.perf_counter() - t0
            print(f"traced {name}: {walls[name]:.3f} s", flush=True)
    summary = summarise_trace(trace_dir)
    updates = learner.num_segments
    prog = learner.program
    n_mb = prog.minibatches or max(1, (e_n * learner.decisions) // prog.minibatch)
    summary.update(
        config=args.config, overrides=[SHORT, *args.overrides], kernels=kernels, device=jax.devices()[0].device_kind,
        wall_s=walls, seeds=s_n, parallel_episodes=e_n, validation_episodes=v_n, slots=learner.pipe.num_slots,
        updates_per_round=updates, minibatch_steps_per_update=prog.update_epochs * n_mb,
        cvar_steps_per_update=prog.cvar_steps)
    for pname, dev in summary["devices"].items():
        mods = dev["modules"]
        for name, (_, steps) in programs.items():
            match = [m for m in mods if ("eval_round" in m if name != "round" else "run_round" in m)]
            if match:  # the rollout and the validation compile one function: traced together, they share a module
                mod = mods[match[0]]
                dev.setdefault("per_program", {})[name] = dict(
                    module=match[0], wall_s=walls[name], steps=steps, kernels_per_step=mod["kernels"] / steps,
                    device_us_per_step=mod["us"] / steps)
    (out / "profile.json").write_text(json.dumps(summary, indent=1) + "\n")
    lines = [f"# Profile of one C-PPO round ({summary['device']}, {s_n} seeds x {e_n} episodes of "
             f"{learner.pipe.num_slots} slots, {updates} updates)", ""]
    lines += ["- wall: " + ", ".join(f"{k} {v:.3f} s" for k, v in walls.items())]
    for pname, dev in summary["devices"].items():
        lines += ["", f"## {pname}: {dev['kernels']} kernels, busy {dev['busy_us'] / 1e6:.3f} s of a "
                  f"{dev['span_us'] / 1e6:.3f} s span", "", "| module | kernels | device s |", "|---|---|---|"]
        lines += [f"| {m} | {v['kernels']} | {v['us'] / 1e6:.4f} |" for m, v in list(dev["modules"].items())[:12]]
        lines += ["", "| program | module | slot steps | kernels per step | device us per step |", "|---|---|---|---|---|"]
        lines += [f"| {k} | {v['module']} | {v['steps']} | {v['kernels_per_step']:.1f} | {v['device_us_per_step']:.1f} |"
                  for k, v in dev.get("per_program", {}).items()]
        lines += ["", "| kernel | count | device s | us each |", "|---|---|---|---|"]
        lines += [f"| `{k['name'][:90]}` | {k['count']} | {k['us'] / 1e6:.4f} | {k['us'] / max(1, k['count']):.2f} |"
                  for k in dev["top"]]
    (out / "profile.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
