"""The host driver of C-PPO (docs/design.md section 4): runs vmapped in one compiled program, their MCAP
logs, the output rule, the final evaluation, and the ``train`` / ``evaluate`` commands.

Each round the driver draws the runs' trajectories, runs the compiled round
(:func:`xsys_jax.learn.cppo.run_round`, ``vmap``ped over runs), writes one ``/train`` message per update
and one ``/train/episodes`` per round to each run's MCAP, and draws the progress bar; those writes, the
validation and the checkpoint of a round run in a worker thread while the next round runs.
"""

from __future__ import annotations

import concurrent.futures
import functools
import json
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax import errors, logs, program_cache, sharding
from xsys_jax.errors import UserError
from xsys_jax.config import Config, apply_overrides, to_dict
from xsys_jax.learn import checkpoint, cppo
from xsys_jax.learn.cppo import Hyper, Learner, Stream, hyper_of, make_learner, stream_keys
from xsys_jax.learn.policy import acting, check_policy, load_policy, save_policy
from xsys_jax.learn.selection import CALIBRATION_TRIES, Runs, Selection, calibrate, calibrate_with_start, host, \
    trajectories, trajectory_program
from xsys_jax.learn.variants import variant_config
from xsys_jax.system import kinematics, pipeline as P

__all__ = ["run_keys", "train", "shapes_after_training", "compile_after_training", "evaluate", "report", "main_train",
           "main_evaluate", "NonFiniteError"]


def run_keys(cfg: Config, seeds: list[int]) -> jax.Array:
    """The seed keys ``[S]`` of runs of seed indices ``seeds`` (every stream of a run derives from its key)."""
    key_seeds = jax.random.split(jax.random.key(cfg.seed))[1]
    return jax.random.split(key_seeds, max(seeds) + 1)[jnp.asarray(seeds)]


@functools.lru_cache(maxsize=16)
def _round_program(learner: Learner):
    """The compiled round, vmapped over runs (``hyper``, ``state``, ``q`` batched; cached per learner)."""
    return program_cache.jit(jax.vmap(functools.partial(cppo.run_round, learner), in_axes=(0, None, 0, 0)),
                             "round", learner)


@functools.lru_cache(maxsize=16)
def _validating_round_program(learner: Learner):
    """The compiled round that validates the policies it starts from alongside
    (:func:`~xsys_jax.learn.cppo.run_round_validating`), vmapped over runs."""
    return program_cache.jit(jax.vmap(functools.partial(cppo.run_round_validating, learner),
                                      in_axes=(0, None, 0, 0, 0, 0)), "validating-round", learner)


def _train_message(r: int, j: int, learner: Learner, e_n: int, m, u, s: int, budget: float) -> dict:
    return dict(episode=(r + (j + 1) / learner.num_segments) * e_n, update=r * learner.num_segments + j + 1,
                packet_rate_hz=float(m.segment_packet_rate_hz[s, j]), mean_error=float(m.segment_mean_error[s, j]),
                cost_cvar=float(u.cost_cvar[j]), budget=budget, statistic=float(u.statistic[j]),
                within_budget=bool(u.within_budget[j] > 0.5), reward_step=float(u.reward_step[j]),
                v=float(u.v[j]), lam=float(u.lam[j]), mean_cost_return=float(u.mean_cost_return[j]),
                loss_policy=float(u.loss_policy[j]), loss_reward_critic=float(u.loss_reward_critic[j]),
                loss_cost_critic=float(u.loss_cost_critic[j]), entropy=float(u.entropy[j]),
                approx_kl=float(u.approx_kl[j]), clip_frac=float(u.clip_frac[j]))


class NonFiniteError(UserError):
    """Training produced a non-finite loss, gradient step, parameter or metric (e.g. from a learning rate
    far too large): the message names the quantity, the update and the run."""


def _first_non_finite(m, nets, names: list[str], r: int, num_segments: int) -> str | None:
    """Where the first non-finite value of round ``r`` is: its quantity, update and run; None if all are
    finite. ``m`` is the round's metrics and ``nets`` the runs' (policy, reward critic, cost critic) after
    it, on the host."""
    fields = [(f"update metric {k}", getattr(m.update, k)) for k in m.update._fields]
    fields += [("episode packet rate", m.packet_rate_hz), ("episode mean error", m.mean_error)]
    for s, name in enumerate(names):
        for label, arr in fields:
            bad = ~np.isfinite(np.asarray(arr[s], float))
            if bad.any():
                j = int(np.flatnonzero(bad.reshape(bad.shape[0], -1).any(axis=1) if bad.ndim else [0])[0])
                where = f"update {r * num_segments + j + 1}" if label.startswith("update") else f"round {r + 1}"
                return f"{label} is not finite at {where} of run {name}"
        for part, tree in zip(("policy", "critic_r", "critic_c"), nets):
            for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
                if not np.all(np.isfinite(np.asarray(leaf[s], float))):
                    return (f"parameter {part}{jax.tree_util.keystr(path)} is not finite after round {r + 1} "
                            f"(updates {r * num_segments + 1}..{(r + 1) * num_segments}) of run {name}")
    return None


def _replay(path: Path, writer, upto_update: int, upto_episode: int, upto_validated: int) -> None:
    """The messages of a run's log (possibly cut short by a kill) up to a checkpoint, written again
    (``/select`` up to the last validated episode: a round's validation is made in the next round)."""
    run = logs.read_run(path)
    for topic, msgs in run.messages.items():
        for m in msgs:
            if topic == "/train" and m.get("update", 0) > upto_update:
                continue
            if topic == "/train/episodes" and m.get("episode", 0) > upto_episode:
                continue
            if topic == "/select" and m.get("episode", 0) > upto_validated:
                continue
            if topic not in ("/train", "/train/episodes", "/select"):
                continue
            writer.write(topic, m)


def train(cfg: Config, out: str | Path, variant: str = "cppo", seeds: int | None = None, progress: bool = True,
          command: str = "", hyper: Hyper | None = None, run_names: list[str] | None = None,
          run_seeds: list[int] | None = None, time_limit_s: float | None = None, resume: bool = False,
          stop_after: int | None = None, checkpoint_name: str = "checkpoint.npz") -> dict:
    """Train runs of ``variant`` in one program, vmapped over runs, and evaluate each; one MCAP per run,
    ``OUT/<variant>/<run name>.mcap`` (default names ``seed<k>``), and the output policies beside them.

    By default the runs are ``seeds`` seeds (``learn.seeds``) with the config's hyperparameters. A sweep
    passes ``hyper`` with a leading run axis ``[n]`` (one :data:`~xsys_jax.learn.cppo.Hyper` per run),
    ``run_names`` and ``run_seeds`` (the seed index of each run: equal seeds share their random numbers
    across points). With ``time_limit_s``, training stops after the first round that ends past that many
    seconds; the policies are then saved and evaluated as at the end (the summary's ``episodes`` says how
    far it got).

    After every round the state goes to ``OUT/<variant>/<checkpoint_name>`` (:mod:`xsys_jax.learn.checkpoint`;
    processes that train other runs into one folder, as a sweep's slices, name theirs apart);
    with ``resume`` a run started with the same arguments goes on from it, its logs rewritten up to the
    checkpoint, and ends as an uninterrupted run would. ``stop_after`` (rounds) returns after that many
    rounds with nothing evaluated, as a kill would leave it. A non-finite loss, step, parameter or metric
    raises :class:`NonFiniteError` in the round it appears; the previous round's checkpoint and the logs
    up to it are kept. Returns a summary."""
    from xsys_jax.progress import Progress

    cfg = variant_config(cfg, variant)
    lcfg = cfg.learn
    out = Path(out) / variant
    learner, pred_params = make_learner(cfg)
    e_n = lcfg.parallel_episodes
    rounds = lcfg.episodes // e_n
    if hyper is not None and jnp.ndim(hyper.gamma_c) == 1:
        n_runs = int(hyper.gamma_c.shape[0])
        hyper_s = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), hyper)
    else:
        n_runs = lcfg.seeds if seeds is None else int(seeds)
        one = hyper_of(lcfg) if hyper is None else hyper
        hyper_s = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n_runs,) + jnp.shape(a)), one)
    if n_runs < 1:
        raise ValueError(f"train: needs at least one run, got {n_runs}")
    names = run_names or [f"seed{s}" for s in range(n_runs)]
    seeds_of = list(run_seeds) if run_seeds is not None else list(range(n_runs))
    if len(names) != n_runs or len(seeds_of) != n_runs:
        raise ValueError(f"train: {n_runs} runs need as many run names and seeds (got {len(names)}, {len(seeds_of)})")
    eparams = P.EpisodeParams(P.system_params(cfg.system), (), pred_params)

    out.mkdir(parents=True, exist_ok=True)  # a folder that cannot be made fails here, before any compilation
    if progress:
        print(f"train {variant}: preparing {n_runs} runs (the state's input bounds, the initial policies; "
              "compiling) ...", file=sys.stderr, flush=True)
    key_bounds = jax.random.split(jax.random.key(cfg.seed))[0]
    # the bounds' episodes by the program that makes the runs' (same draws): with as many episodes as a
    # validation's or a round's, it is compiled once for both
    q_bounds = trajectory_program(cfg, min(8, e_n))(jnp.stack([key_bounds] * n_runs))[0]
    seed_keys = run_keys(cfg, seeds_of)
    _, states = cppo.init_states(learner, q_bounds, stream_keys(seed_keys, Stream.INIT))
    initial = states.policy  # (a resumed run rebuilds them here too: they compete with the output after calibration)

    mesh = sharding.run_mesh(n_runs, lcfg.devices)
    if mesh.devices.size > 1:  # the runs split over the devices; jit partitions the vmapped program
        states, hyper_s, seed_keys = sharding.shard_runs((states, hyper_s, seed_keys), mesh)
        eparams = sharding.replicate(eparams, mesh)
    traj_fn = trajectory_program(cfg, e_n)

    budgets = np.asarray(hyper_s.gamma_c, float) / (1.0 - lcfg.gamma)
    runs = Runs(learner, cfg, eparams, hyper_s, seed_keys, budgets)
    hyper_host = host(hyper_s)._asdict()
    device = jax.devices()[0].device_kind
    select = Selection(runs, states.policy, e_n) if lcfg.select_episodes else None
    # With the output rule, each round also runs the policies it starts from (the last round's) on that
    # round's validation episodes, in the same slot scan; the last round's are validated after the loop.
    round_fn = _validating_round_program(learner) if select is not None else _round_program(learner)
    ckpt = out / checkpoint_name
    print_ = checkpoint.fingerprint(to_dict(cfg), variant, names, seeds_of,
                                    {k: np.asarray(v).tolist() for k, v in hyper_host.items()})
    start, before_s = 0, 0.0
    if not resume:
        ckpt.unlink(missing_ok=True)
    elif ckpt.exists():
        start, states, before_s = checkpoint.load(ckpt, states, select, print_)
        if mesh.devices.size > 1:
            states = sharding.shard_runs(states, mesh)
        if progress:
            print(f"train {variant}: resuming after round {start} of {rounds} ({start * e_n} episodes) from {ckpt}",
                  file=sys.stderr)
    writers = []
    for s in range(n_runs):
        path = out / f"{names[s]}.mcap"
        old = path if start and path.exists() else None
        tmp = path.with_name(path.name + ".partial") if old else path
        w = logs.RunWriter(tmp, config=dict(to_dict(cfg), hyper={k: float(v[s]) for k, v in hyper_host.items()}),
                           metadata={"command": command, "variant": variant, "seed": str(seeds_of[s]),
                                     "device": device, "platform": jax.default_backend(),
                                     "devices": sharding.describe(mesh)})
        if old:  # the log up to the checkpoint, then on as if never cut
            _replay(old, w, start * learner.num_segments, start * e_n, (start - 1) * e_n)
            w.flush()
            tmp.replace(path)
        writers.append(w)
    t0 = time.perf_counter() - before_s
    ahead = None  # on a GPU, whose host's cores idle while the device runs the rounds, the programs run after
    # the last round are compiled in a thread from the second round on (not beside the first round's own
    # compilation), so that their compilation does not follow the last round
    episodes_done = start * e_n
    bar = Progress(lcfg.episodes, f"train {variant}", unit="ep") if progress else None
    if bar is not None and start:
        bar.done = float(start * e_n)

    def after_round(r: int, m, states, before, checked) -> None:
        """The host's part of round ``r``: its logs, the validation of the policies it started from and
        the checkpoint after it. It runs in a worker thread while the device runs round ``r + 1``, which
        depends on none of it; the next round's outcome waits for it, so that an error here (a
        non-finite value) is raised before anything of round ``r + 1`` is kept."""
        m = host(m)
        bad = _first_non_finite(m, host((states.policy, states.critic_r, states.critic_c)), names, r,
                                learner.num_segments)
        for s, w in enumerate(writers):
            u = jax.tree_util.tree_map(lambda a: a[s], m.update)
            for j in range(learner.num_segments):
                w.write("/train", _train_message(r, j, learner, e_n, m, u, s, float(budgets[s])))
            statistic = float(np.mean(u.statistic))
            w.write("/train/episodes", dict(
                episode=(r + 1) * e_n, packet_rate_hz=float(np.mean(m.packet_rate_hz[s])),
                mean_error=float(np.mean(m.mean_error[s])), error_cvar=float(np.mean(m.error_cvar[s])),
                cost_cvar=float(np.mean(u.cost_cvar)), statistic=statistic, budget=float(budgets[s]),
                within_budget=bool(statistic <= budgets[s]), mean_horizon=m.mean_horizon[s].tolist(),
                wall_s=time.perf_counter() - t0, device=device))
            w.flush()
        if bad is not None:
            kept = f"the checkpoint after round {r} ({ckpt}) and the logs" if r else "the logs"
            raise NonFiniteError(f"train {variant}: stopped in round {r + 1}: {bad}; {kept} up to here are kept")
        if bar is not None:
            bar.update(e_n, pkt_s=float(np.mean(m.packet_rate_hz)), err=float(np.mean(m.mean_error)),
                       **{"cost_cvar" if lcfg.constraint == "cvar" else "cost_mean": float(np.mean(m.update.statistic))},
                       budget=float(budgets[0]))
        if select is not None:  # the policies this round started from: round 0's are the initial ones
            select.validate(r - 1, before, writers, host(checked))
            for w in writers:
                w.flush()
        checkpoint.save(ckpt, r + 1, states, select, time.perf_counter() - t0, print_)

    try:
        with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="after-round") as worker:
            pending = None  # the last round's after_round, running while this round runs
            for r in range(start, rounds):
                q = traj_fn(stream_keys(seed_keys, Stream.TRAIN, r))
                before, checked = states, None
                if select is not None:  # the policies the round starts from, validated in the same program
                    states, m, checked = round_fn(hyper_s, eparams, states, q,
                                                  *select.validation_episodes(max(r - 1, 0)))
                else:
                    states, m = round_fn(hyper_s, eparams, states, q)
                if pending is not None:
                    pending.result()
                pending = worker.submit(after_round, r, m, states, before, checked)
                if r == start and r + 1 < rounds and jax.default_backend() != "cpu":
                    jax.block_until_ready(m)
                    ahead = threading.Thread(target=compile_after_training, args=(runs, states, lcfg, select is not None),
                                             daemon=True)
                    ahead.start()
                episodes_done = (r + 1) * e_n
                stop = time_limit_s is not None and r + 1 < rounds and time.perf_counter() - t0 > time_limit_s
                if stop_after is not None and r + 1 >= stop_after and r + 1 < rounds:
                    pending.result()
                    if bar is not None:
                        bar.close()
                    if ahead is not None:
                        ahead.join()
                    return dict(variant=variant, seeds=n_runs, episodes=episodes_done, stopped_after=r + 1)
                if stop:
                    pending.result()
                    if bar is not None:
                        bar.close()
                        bar = None
                    print(f"train {variant}: time limit of {time_limit_s:g} s reached after {episodes_done} of "
                          f"{rounds * e_n} episodes; saving and evaluating the policies as they are", file=sys.stderr)
                    break
            if pending is not None:
                pending.result()
        if bar is not None:
            bar.close()
        if ahead is not None:
            ahead.join()
        if select is not None and episodes_done >= e_n:  # the last round's policies, validated on their own
            select.validate(episodes_done // e_n - 1, states, writers)
        train_s = time.perf_counter() - t0
        last = states
        if select is not None:  # the output is each run's chosen snapshot; the last iterate is kept beside it
            if progress and lcfg.select_confirm and select.snapshots:
                print(f"confirming the validated snapshots on {lcfg.select_confirm} fresh episodes per try, "
                      "each run's cheapest first", file=sys.stderr)
            select.confirm(last, writers)
            states = select.output(last)
        offsets, won, trained, trained_at = np.zeros(n_runs), np.zeros(n_runs, bool), None, None
        if lcfg.calibrate_episodes:
            if progress:
                start = "" if select is None else ", and the initial policies' beside them,"
                print(f"calibrating the output policies' thresholds{start} on {lcfg.calibrate_episodes} fresh episodes "
                      "per try", file=sys.stderr)
            if select is None:
                states, offsets = calibrate(runs, states, writers, lcfg.calibrate_episodes, lcfg.select_confidence)
            else:  # the calibrated initial policy competes with the calibrated output
                states, offsets, won, trained, trained_offsets = calibrate_with_start(
                    runs, states, initial, writers, lcfg.calibrate_episodes, lcfg.select_confidence)
                trained_at = select.episode.copy()
                select.episode = np.where(won, 0, select.episode)
        for s in range(n_runs):  # the policies first: an evaluation cut short leaves them
            meta = {"command": command, "variant": variant, "seed": seeds_of[s], "run": names[s]}
            if select is not None:
                save_policy(out / f"{names[s]}_last_policy.npz", jax.tree_util.tree_map(lambda a: a[s], last.policy),
                            cfg, meta)
                meta["selected_episode"] = int(select.episode[s])
            meta["threshold_offset"] = float(offsets[s])
            meta["calibrated_start"] = bool(won[s])
            save_policy(out / f"{names[s]}_policy.npz", jax.tree_util.tree_map(lambda a: a[s], states.policy), cfg, meta)
            if trained is not None:  # the calibrated trained snapshot, as it was before the start competed
                save_policy(out / f"{names[s]}_trained_policy.npz",
                            jax.tree_util.tree_map(lambda a: a[s], trained.policy), cfg,
                            dict(meta, selected_episode=int(trained_at[s]), threshold_offset=float(trained_offsets[s]),
                                 calibrated_start=False))
        if progress:
            print(f"evaluating the output policies on {lcfg.eval_episodes} fresh episodes per run", file=sys.stderr)
        n_ev = lcfg.eval_episodes
        # the output policies sampled and greedily, the last iterates and (where the calibrated start competed)
        # the calibrated trained snapshots, on the same episodes, in one call
        tries = [(states, False), (states, True)] + ([(last, False)] if select is not None else []) \
            + ([(trained, False)] if trained is not None else [])
        done = runs.fresh_many(tries, Stream.EVALUATE, 0, n_ev) if n_ev else None
        results = evaluate(runs, states, writers, done[0] if done else None)
        if n_ev:
            for prefix, (m, q_c) in zip(["greedy_", "last_", "trained_"], done[1:]):
                for s in range(n_runs):
                    results[s].update({f"{prefix}{k}": v for k, v in runs.result(m, q_c, s).items()
                                       if k != "constraint_budget"})
            for s in range(n_runs):
                results[s]["threshold_offset"] = float(offsets[s])
                if select is not None:
                    results[s]["selected_episode"] = int(select.episode[s])
                    results[s]["calibrated_start"] = bool(won[s])
        for s, w in enumerate(writers):
            w.write("/summary", dict(train_wall_s=train_s, device=device, episodes=episodes_done, **results[s]))
    finally:
        for w in writers:
            w.close()
    return dict(variant=variant, seeds=n_runs, episodes=episodes_done, episodes_asked=rounds * e_n,
                train_wall_s=train_s, eval=results, out=str(out), device=device)


def shapes_after_training(lcfg, selecting: bool, batch_tries: bool = True) -> list[tuple[int, int]]:
    """``(episodes per run, tries per call)`` of each evaluation program :func:`train` runs after its last
    round (the last validation, the confirmation, the calibration, the final evaluation), without repeats;
    without ``batch_tries`` (:class:`~xsys_jax.learn.selection.Runs`) every call runs one try."""
    if not batch_tries:
        return list(dict.fromkeys((n, 1) for n, _ in shapes_after_training(lcfg, selecting)))
    shapes = []
    if selecting:
        shapes.append((lcfg.select_episodes, 1))
        if lcfg.select_confirm:
            shapes.append((lcfg.select_confirm, 1))
    if lcfg.calibrate_episodes:
        shapes.append((lcfg.calibrate_episodes, CALIBRATION_TRIES))
    if lcfg.eval_episodes:
        shapes.append((lcfg.eval_episodes, 2 + int(selecting) + int(selecting and lcfg.calibrate_episodes > 0)))
    return list(dict.fromkeys(shapes))


def compile_after_training(runs: Runs, states: cppo.TrainState, lcfg, selecting: bool) -> None:
    """Compile every program of :func:`shapes_after_training`, side by side (:meth:`Runs.compile_fresh`)."""
    runs.compile_fresh(states, shapes_after_training(lcfg, selecting, runs.batch_tries))


def evaluate(runs: Runs, states: cppo.TrainState, writers, done=None) -> list[dict]:
    """``eval_episodes`` fresh episodes per run with the output (sampled) policies: ``/eval`` messages and a
    per-run result (packet rate, mean error, CVaR of e(t), the constraint statistic against its budget).
    ``done``: their ``(metrics, cost returns)`` if already run."""
    n_ev = runs.cfg.learn.eval_episodes
    if n_ev == 0:
        return [dict() for _ in writers]
    m, q_c = runs.fresh(states, Stream.EVALUATE, 0, n_ev) if done is None else done
    results = []
    for s, w in enumerate(writers):
        for k in range(n_ev):
            w.write("/eval", dict(episode=k, packet_rate_hz=float(m.packet_rate_hz[s, k]),
                                  mean_error=float(m.mean_error[s, k]), error_cvar=float(m.error_cvar[s, k]),
                                  mean_horizon=m.mean_horizon[s].tolist()))
        results.append(runs.result(m, q_c, s))
        w.write("/eval/cost_returns", dict(q_c=np.quantile(q_c[s], np.linspace(0, 1, 201)).tolist(),
                                           budget=float(runs.budgets[s])))
    return results


# ----------------------------------------------------------------------------------------------- CLI


def report(out: Path, variant: str) -> Path:
    """The training-curve figure of a variant's runs, read back from their MCAP files."""
    from xsys_jax import plotting

    runs = logs.read_runs(out / variant, "seed*.mcap")
    return plotting.training_curves({variant: runs}, out / f"{variant}_training.png",
                                    title=f"{variant}: mean and min-max over {len(runs)} seeds")


def main_train(args, cfg: Config) -> int:
    out = Path(args.out)
    command = "python -m xsys_jax " + " ".join(sys.argv[1:])
    n_runs = cfg.learn.seeds if args.seeds is None else args.seeds
    if n_runs < 1:
        print(f"error: --seeds must be at least 1, got {n_runs}", file=sys.stderr)
        return 2
    shown = variant_config(cfg, args.variant)  # an unknown variant is an error before anything is printed
    errors.writable_folder(out)  # and so is an output folder that cannot be made
    print(f"xsys_jax train: variant {args.variant}, {n_runs} seeds x {shown.learn.episodes} episodes "
          f"of {shown.system.episode_ms / 1000:g} s, predictor {shown.learn.predictor}, JAX on {jax.default_backend()}")
    res = train(cfg, out, args.variant, seeds=n_runs, command=command, time_limit_s=args.time_limit,
                resume=args.resume)
    try:
        fig = report(out, args.variant)
    except ImportError as e:  # a machine without matplotlib: the MCAP logs are there to plot later
        fig = f"(no figure: {e})"
    (out / f"{args.variant}_summary.json").write_text(json.dumps(res, indent=2) + "\n")
    ok = sum(r.get("constraint_ok", False) for r in res["eval"])
    rates = [r["packet_rate_hz"] for r in res["eval"] if r]
    errs = [r["mean_error"] for r in res["eval"] if r]
    if rates:
        print(f"  evaluation: {np.mean(rates):.1f} packets/s (seeds {min(rates):.1f}..{max(rates):.1f}), mean error "
              f"{np.mean(errs):.4f}, constraint held in {ok}/{len(rates)} seeds; training {res['train_wall_s']:.0f} s")
    if rates and "greedy_packet_rate_hz" in res["eval"][0]:
        ok_g = sum(r["greedy_constraint_ok"] for r in res["eval"])
        print(f"  greedily: {np.mean([r['greedy_packet_rate_hz'] for r in res['eval']]):.1f} packets/s, mean error "
              f"{np.mean([r['greedy_mean_error'] for r in res['eval']]):.4f}, held in {ok_g}/{len(rates)} seeds")
    if rates and "last_packet_rate_hz" in res["eval"][0]:  # the output is a validated snapshot
        n_sel = sum(r["selected_episode"] >= 0 for r in res["eval"])
        ok_last = sum(r["last_constraint_ok"] for r in res["eval"])
        print(f"  (validated snapshots in {n_sel}/{len(rates)} seeds; the last iterates: "
              f"{np.mean([r['last_packet_rate_hz'] for r in res['eval']]):.1f} packets/s, held in {ok_last}/{len(rates)})")
    print(f"wrote {out / args.variant}/seed*.mcap\nwrote {fig}\nwrote {out / (args.variant + '_summary.json')}")
    return 0


def main_evaluate(args, cfg_cli: Config) -> int:
    from xsys_jax.system import trace

    policy, trained = load_policy(args.policy)
    cfg = apply_overrides(trained, args.overrides)
    check_policy(args.policy, trained, cfg)
    learner, pred_params = make_learner(cfg)
    eparams = P.EpisodeParams(P.system_params(cfg.system), acting(policy), pred_params)
    q = trajectories(cfg, jax.random.key(cfg.seed + 12345), args.episodes)
    path = Path(args.out) / "evaluate.mcap"
    tmp = path.with_name(path.name + ".partial")
    try:
        with logs.RunWriter(tmp, config=to_dict(cfg), metadata={"policy": str(args.policy)}) as log:
            for k in range(args.episodes):
                kin = kinematics.along_trajectory(q[k], backend=learner.backend, with_jacobian=cfg.learn.use_jacobian)
                summary, slots = trace.run_traced(learner.pipe, eparams, jax.random.key(k), q[k], kin)
                trace.log_episode(log, f"episode{k}", learner.pipe, summary, slots, np.asarray(q[k]), kin)
                print(f"  episode {k}: {float(summary.packet_rate_hz):.1f} packets/s, mean error "
                      f"{float(summary.mean_error):.4f}, CVaR of e(t) {float(summary.error_cvar):.4f}")
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)
    print(f"wrote {path}")
    return 0
