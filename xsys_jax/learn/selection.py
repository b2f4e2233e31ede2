"""CRPO's output rule (docs/design.md section 4): which of a run's policies is its output.

Xu et al. (2021) return an iterate drawn from those that met the constraint, not the last one. With
``learn.select_episodes > 0``, each run's initial policy and its policy after every round are validated
on that many fresh episodes, and a snapshot qualifies when its statistic plus its bootstrap spread (to
``select_confidence``) is within the budget. The output is the qualifying snapshot of lowest packet rate;
with ``select_confirm > 0`` every qualifying snapshot is kept and, after training, they are validated
again, cheapest first, on independent episodes until one passes (the guard against the cheapest of many
noisy validations being a lucky draw). The initial policy is the snapshot of episode 0, so a run whose
training wanders off its start's budget keeps its start. A run with no such snapshot outputs its last
iterate.

With ``learn.calibrate_episodes > 0`` the output's trigger threshold is then calibrated
(:func:`calibrate`): CRPO approaches the budget slowly, so an output that holds it often holds it with room
to spare, and raising every joint's threshold by one offset moves it along its own curve towards the budget.
With the output rule on, the initial policy is calibrated beside the output on the same episodes and
replaces it where it sends less (:func:`calibrate_with_start`).

:class:`Runs` runs a program's policies on fresh episodes: validation, confirmation and the final
evaluation each draw their episodes and their noise from a :class:`~xsys_jax.learn.cppo.Stream` of their own.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax import program_cache
from xsys_jax.config import Config, LearnProgram
from xsys_jax.learn.cppo import Learner, Stream, TrainState, eval_round, stream_keys
from xsys_jax.learn.policy import shift_threshold
from xsys_jax.system import pipeline as P
from xsys_jax.trajectories import sources

__all__ = ["Runs", "episode_keys", "statistic_spread", "Selection", "CALIBRATION_OFFSETS", "CALIBRATION_TRIES",
           "calibrate", "calibrate_with_start", "host"]


def host(tree):
    """A pytree of device arrays as NumPy arrays on the host."""
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def trajectories(cfg: Config, key: jax.Array, batch: int) -> jax.Array:
    """``batch`` episodes of the config's trajectory source, ``[batch, T, 7]`` float32."""
    return sources.episodes(cfg, key, batch).q.astype(jnp.float32)


def trajectory_program(cfg: Config, n: int):
    """``keys [S] -> [S, n, T, 7]``: ``n`` episodes per run, one program per count and per the parts of the
    config the episodes depend on (configs that differ elsewhere share it, and its compilation)."""
    return _trajectory_program(_trajectory_cfg(cfg), n)


@functools.lru_cache(maxsize=16)
def _trajectory_program(cfg: Config, n: int):
    def draw(key):
        return trajectories(cfg, key, n)

    return jax.jit(jax.vmap(draw))


@functools.lru_cache(maxsize=16)
def _eval_program(learner: Learner):
    return program_cache.jit(jax.vmap(functools.partial(eval_round, learner), in_axes=(0, None, 0, 0, 0, 0)),
                             "evaluation", learner)


@dataclasses.dataclass
class Runs:
    """The runs of one training program as the host sees them. Attributes: learner; cfg (the trajectory
    source); eparams; hyper (:data:`~xsys_jax.learn.cppo.Hyper` with a leading run axis ``[S]``);
    seed_keys ``[S]``; budgets ``[S]`` (each run's ``Gamma_c / (1 - gamma)``); batch_tries (whether
    :meth:`fresh_many` runs its tries side by side in one program call, or one call per try; default: side
    by side but on the CPU. A GPU is bound by the slot steps in sequence, whatever the batch, so there one
    call for all tries costs about what one try does; the CPU is bound by the arithmetic, so there one
    call per try costs about the same in all and needs one compiled program for every count of tries)."""

    learner: Learner
    cfg: Config
    eparams: P.EpisodeParams
    hyper: Any
    seed_keys: jax.Array
    budgets: np.ndarray
    batch_tries: bool | None = None

    def __post_init__(self):
        if self.batch_tries is None:
            self.batch_tries = jax.default_backend() != "cpu"

    def fresh(self, states: TrainState, stream: Stream, index: int, n: int, greedy: bool = False):
        """``n`` fresh episodes per run from ``stream`` (folded with ``index``), run by ``states``'
        policies without learning (sampled, or ``greedy``): the metrics and every decision's cost return
        ``[S, ...]``, on the host."""
        return self.fresh_many([(states, greedy)], stream, index, n)[0]

    def fresh_many(self, tries: list[tuple[TrainState, bool]], stream: Stream, index: int, n: int) -> list:
        """:meth:`fresh` for several ``(states, greedy)`` on the same episodes and noise, in one program call
        (the runs of all of them side by side) or, without ``batch_tries``, one call per try: one result per
        try, in order."""
        if not self.batch_tries and len(tries) > 1:
            return [self.run_tries([t], stream, index, n)[0] for t in tries]
        return self.run_tries(tries, stream, index, n)

    def run_tries(self, tries: list[tuple[TrainState, bool]], stream: Stream, index: int, n: int) -> list:
        """One call of the evaluation program for all of ``tries`` (``len(tries)`` x S runs of ``n``
        episodes): one result per try, in order."""
        out = host(_eval_program(self.learner)(*self._fresh_args(tries, stream, index, n)))
        s_n = len(self.budgets)
        return [jax.tree_util.tree_map(lambda a, j=j: a[j * s_n:(j + 1) * s_n], out) for j in range(len(tries))]

    def compile_fresh(self, states: TrainState, shapes: list[tuple[int, int]]) -> None:
        """Compile the programs :meth:`fresh_many` runs for each ``(n, k)`` of ``shapes``, ``k`` tries of
        ``n`` episodes per run, without running them, so that a later call of such a shape finds its
        program compiled. Each shape is traced and compiled in a thread of its own: XLA compiles a program
        mostly on one host core, and the programs are independent (training compiles its programs after
        the last round this way, beside its rounds, on a GPU). The programs are lowered from the shapes of
        their arguments, the episodes' program included, so that nothing runs on the device meanwhile; where
        the runs are spread over several devices the arguments are made, to carry their sharding."""
        spread = any(len(a.sharding.device_set) > 1 for a in jax.tree_util.tree_leaves(states))

        def one(shape):
            n, k = shape
            make = lambda: self._fresh_args([(states, False)] * k, Stream.VALIDATE, 0, n)  # noqa: E731
            if spread:
                args = make()
            else:
                args = jax.eval_shape(make)
                keys = jax.eval_shape(lambda: stream_keys(self.seed_keys, Stream.VALIDATE, 0))
                trajectory_program(self.cfg, n).lower(keys).compile()
            _eval_program(self.learner).lower(*args).compile()

        with concurrent.futures.ThreadPoolExecutor(max(1, len(shapes))) as pool:
            for f in [pool.submit(one, shape) for shape in shapes]:
                f.result()

    def _fresh_args(self, tries: list[tuple[TrainState, bool]], stream: Stream, index: int, n: int) -> tuple:
        """The evaluation program's arguments for :meth:`fresh_many`: the runs of every try side by side."""
        k = len(tries)
        q, key_noise = self.episodes(stream, index, n)
        tile = lambda a: jnp.concatenate([a] * k) if k > 1 else a  # noqa: E731
        cat = lambda *a: jnp.concatenate(a) if k > 1 else a[0]  # noqa: E731
        states = jax.tree_util.tree_map(cat, *[st for st, _ in tries])
        greedy = jnp.concatenate([jnp.full(self.budgets.shape, bool(g)) for _, g in tries])
        hyper = jax.tree_util.tree_map(tile, self.hyper)
        return hyper, self.eparams, states, tile(q), tile(key_noise), greedy

    def episodes(self, stream: Stream, index: int, n: int) -> tuple[jax.Array, jax.Array]:
        """The episodes :meth:`fresh` runs: trajectories ``[S, n, T, 7]`` and each run's noise key ``[S]``
        (:func:`episode_keys` gives the per-episode keys)."""
        keys = stream_keys(self.seed_keys, stream, index)
        key_q, key_noise = jax.vmap(jax.random.split, out_axes=1)(keys)
        return trajectory_program(self.cfg, n)(key_q), key_noise

    def result(self, metrics, q_c: np.ndarray, s: int, budget: float | None = None) -> dict:
        """Run ``s``'s result over its episodes: packet rate, mean error, CVaR of e(t), the constraint
        statistic of the cost returns against the budget (default: the run's own), each joint's packet rate."""
        budget = float(self.budgets[s] if budget is None else budget)
        stat = constraint_statistic(self.learner.program, q_c[s])
        return dict(packet_rate_hz=float(np.mean(metrics.packet_rate_hz[s])),
                    mean_error=float(np.mean(metrics.mean_error[s])),
                    error_cvar=float(np.mean(metrics.error_cvar[s])), constraint_statistic=stat,
                    constraint_budget=budget, constraint_ok=bool(stat <= budget),
                    p_cost_return_within_budget=float(np.mean(q_c[s] <= budget)),
                    joint_rate_hz=np.mean(metrics.joint_rate_hz[s], axis=0).tolist())


def episode_keys(noise_keys: jax.Array, n: int) -> jax.Array:
    """``[S]`` run noise keys -> ``[S, n]``: the key of each episode's network noise, as
    :func:`xsys_jax.learn.cppo.eval_round` splits them."""
    return jax.vmap(lambda k: jax.random.split(k, n))(noise_keys)


def _trajectory_cfg(cfg: Config) -> Config:
    """The parts of a config the episodes depend on (so that configs differing elsewhere share a program)."""
    return Config(system=cfg.system, trajectory=cfg.trajectory)


def _tail_count(alpha: float, n: int) -> int:
    """How many of ``n`` samples the CVaR at tail ``alpha`` averages, computed as ``rl.cvar_sorted`` does."""
    return int(np.clip(np.ceil(np.float32(alpha) * np.float32(n) * np.float32(1.0 - 1e-6)), 1, n))


def cvar_host(samples: np.ndarray, alpha: float) -> float:
    """:func:`xsys_jax.learn.rl.cvar_sorted` on the host: the mean of the worst ``k = ceil(alpha N)`` of
    ``samples`` (flattened; ``k`` as there, in float32), found by a partial sort and summed in float64.
    The selection's samples are already on the host, and a device program there would queue behind the
    round the device is running."""
    x = np.asarray(samples, np.float32).reshape(-1)
    k = _tail_count(alpha, x.size)
    return float(-np.mean(np.partition(-x, k - 1)[:k], dtype=np.float64))


def constraint_statistic(prog: LearnProgram, q_c: np.ndarray) -> float:
    """The constrained statistic of cost returns ``q_c``: their CVaR or their mean (on the host)."""
    if prog.constraint == "cvar":
        return cvar_host(q_c, prog.cvar_tail)
    return float(np.mean(q_c))


def statistic_spread(prog: LearnProgram, q_c: np.ndarray, confidence: float, rng: np.random.Generator,
                     resamples: int = 200, per_episode: int = 1000) -> float:
    """How far the constraint statistic of cost returns ``q_c [episodes, K]`` may be above its estimate:
    ``quantile_confidence - median`` of its bootstrap over whole episodes (0 for ``confidence`` 0 or a
    single episode). Consecutive returns overlap, so each episode is thinned to ``per_episode`` of them."""
    n = q_c.shape[0]
    if confidence <= 0.0 or n < 2:
        return 0.0
    x = q_c[:, :: max(1, q_c.shape[1] // per_episode)]
    picks = x[rng.integers(0, n, (resamples, n))].reshape(resamples, -1)  # [B, n K']
    if prog.constraint == "cvar":
        k = _tail_count(prog.cvar_tail, picks.shape[1])
        boot = -np.mean(np.partition(-picks, k - 1, axis=1)[:, :k], axis=1)
    else:
        boot = np.mean(picks, axis=1)
    return float(max(0.0, np.quantile(boot, confidence) - np.median(boot)))


@jax.jit
def _where_runs(mask, new, old):
    """Per run (the leading axis of every leaf): ``new`` where ``mask``, else ``old``. (Compiled whole:
    op by op it is a program per leaf shape, compiled again in every process.)"""
    keep = jnp.asarray(mask)
    return jax.tree_util.tree_map(lambda n, o: jnp.where(keep.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, old)


@jax.jit
def _stack_trees(trees: list):
    """The trees of ``trees`` stacked leaf by leaf on a new leading axis."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)


@jax.jit
def _pick_runs(stacked, idx):
    """Per run ``s``: the ``idx[s]``-th of the stacked trees (``stacked`` ``[N, S, ...]`` leaves)."""
    return jax.tree_util.tree_map(lambda a: a[idx, jnp.arange(a.shape[1])], stacked)


class Selection:
    """The output rule over a training program's runs: each run's best validated policy so far, or with
    ``select_confirm`` every qualifying snapshot, for :meth:`confirm`."""

    def __init__(self, runs: Runs, policy, e_n: int):
        self.runs, self.e_n = runs, e_n
        lcfg = runs.cfg.learn
        self.episodes, self.confidence, self.confirm_episodes = (lcfg.select_episodes, lcfg.select_confidence,
                                                                 lcfg.select_confirm)
        self.limits = np.asarray(runs.budgets, float)
        self.policy = policy
        self.rate = np.full(len(self.limits), np.inf)
        self.episode = np.full(len(self.limits), -1, int)
        self.snapshots: list[tuple[int, object, np.ndarray, np.ndarray]] = []  # (episode, policy, qualified, rate)

    def _bounds(self, states: TrainState, stream: Stream, index: int, n: int, done=None):
        """Per run: the result over ``n`` fresh episodes of ``stream`` and the statistic's upper bound
        (``done``: those episodes' ``(metrics, cost returns)`` if already run)."""
        m, q_c = self.runs.fresh(states, stream, index, n) if done is None else done
        res = [self.runs.result(m, q_c, s) for s in range(len(self.limits))]
        stat = np.array([x["constraint_statistic"] for x in res])
        spread = np.array([statistic_spread(self.runs.learner.program, q_c[s].reshape(n, -1), self.confidence,
                                            np.random.default_rng([int(stream), index % 2**32, s]))
                           for s in range(len(res))])  # index -1 (the initial policies) draws as 2**32 - 1
        return res, stat, stat + spread

    def validate(self, r: int, states: TrainState, writers, done=None) -> None:
        """Validate the policies after round ``r`` (``(r + 1) e_n`` episodes of experience; ``r = -1``: the
        initial policies); keep the better (with ``select_confirm``: keep every qualifying snapshot). ``done``: the ``(metrics, cost
        returns)`` of those policies on :meth:`validation_episodes` ``(r)``, if already run."""
        res, stat, bound = self._bounds(states, Stream.VALIDATE, r, self.episodes, done)
        rate = np.array([x["packet_rate_hz"] for x in res])
        ok = bound <= self.limits
        better = ok if self.confirm_episodes else ok & (rate < self.rate)
        episode = (r + 1) * self.e_n
        for s, w in enumerate(writers):
            w.write("/select", dict(episode=episode, packet_rate_hz=res[s]["packet_rate_hz"],
                                    mean_error=res[s]["mean_error"], statistic=float(stat[s]),
                                    upper_bound=float(bound[s]), limit=float(self.limits[s]), chosen=bool(better[s])))
        if self.confirm_episodes:
            if ok.any():
                self.snapshots.append((episode, states.policy, ok, rate))
            return
        if better.any():
            self.policy = _where_runs(better, states.policy, self.policy)
            self.rate = np.where(better, rate, self.rate)
            self.episode = np.where(better, episode, self.episode)

    def validation_episodes(self, r: int) -> tuple[jax.Array, jax.Array]:
        """The episodes ``[S, V, T, 7]`` and noise keys ``[S]`` that validate the policies after round ``r``."""
        return self.runs.episodes(Stream.VALIDATE, r, self.episodes)

    def confirm(self, states: TrainState, writers) -> None:
        """Each run's qualifying snapshots, cheapest (on validation) first, are run on fresh, independent
        episodes until one's upper bound is again within the limit; ``/confirm`` logs every try. A run none
        of whose snapshots confirms keeps its last iterate."""
        if not self.confirm_episodes or not self.snapshots:
            return
        n_s = len(self.limits)
        runs = np.arange(n_s)
        rates = np.stack([np.where(q, r, np.inf) for _, _, q, r in self.snapshots])  # [N, S]
        order = np.argsort(rates, axis=0, kind="stable")  # each run's candidates, cheapest first
        tries = np.zeros(n_s, int)
        stacked = _stack_trees([p for _, p, _, _ in self.snapshots])
        for j in range(len(self.snapshots)):
            idx = order[np.minimum(tries, len(self.snapshots) - 1), runs]
            pending = (self.episode < 0) & np.isfinite(rates[idx, runs])
            if not pending.any():
                break
            pol = _pick_runs(stacked, jnp.asarray(idx))
            res, stat, bound = self._bounds(states._replace(policy=pol), Stream.CONFIRM, j, self.confirm_episodes)
            passed = pending & (bound <= self.limits)
            for s in np.flatnonzero(pending):
                writers[s].write("/confirm", dict(episode=int(self.snapshots[idx[s]][0]),
                                                  validation_packet_rate_hz=float(rates[idx[s], s]),
                                                  packet_rate_hz=res[s]["packet_rate_hz"],
                                                  mean_error=res[s]["mean_error"], statistic=float(stat[s]),
                                                  upper_bound=float(bound[s]), limit=float(self.limits[s]),
                                                  passed=bool(passed[s])))
            if passed.any():
                self.policy = _where_runs(passed, pol, self.policy)
                self.rate = np.where(passed, rates[idx, runs], self.rate)
                self.episode = np.where(passed, [self.snapshots[i][0] for i in idx], self.episode)
            tries = tries + pending

    def output(self, states: TrainState) -> TrainState:
        """The states with each run's chosen policy (its last iterate where no snapshot qualified)."""
        return states._replace(policy=_where_runs(self.episode >= 0, self.policy, states.policy))


CALIBRATION_OFFSETS = tuple(round(0.05 * k, 2) for k in range(24))
"""The threshold offsets :func:`calibrate` may try, in decades of the trigger head's input u_i (0 to 1.15):
the first :data:`_ALWAYS` always, the larger ones only while some run passed the largest tried."""
_ALWAYS = 12  # 0 to 0.55 decades
CALIBRATION_TRIES = 3  # offsets run side by side per program call


def _largest_passing(passed: np.ndarray, k: int) -> np.ndarray:
    """``passed [K, S]`` (offsets ascending) -> ``[k, S]``: per run the indices of its ``k`` largest offsets
    that passed, largest first, padded with -1."""
    passed = np.asarray(passed, bool)
    order = np.arange(passed.shape[0])[::-1]
    out = np.full((k, passed.shape[1]), -1)
    for s in range(passed.shape[1]):
        got = [int(i) for i in order if passed[i, s]][:k]
        out[: len(got), s] = got
    return out


def calibrate(runs: Runs, states: TrainState, writers, n: int, confidence: float) -> tuple[TrainState, np.ndarray]:
    """Raise each run's trigger threshold by the largest offset of :data:`CALIBRATION_OFFSETS` whose
    statistic, plus its bootstrap spread to ``confidence``, is within the budget on ``n`` fresh episodes and
    again on ``n`` other fresh episodes: the offsets run on the first set from 0 up, to 0.55 decades and
    then on while some run passed the largest tried (a policy far inside the budget, as under a constraint
    on the mean of Q_c); the three largest that pass it run on the second, and the largest of them that
    passes again is the run's offset (none passes: no offset). The second set guards against the largest of many noisy passes being a lucky draw, as the
    snapshots' confirmation does. ``/calibrate`` logs every try (``set`` 0 or 1). Returns the states with the
    calibrated policies and each run's offset ``[S]``."""
    cal = _calibrate(runs, states, writers, n, confidence, "/calibrate")
    return cal.states, cal.offsets


class _Calibrated(NamedTuple):
    """One calibration's outcome (:func:`_calibrate`). Attributes: states (the calibrated policies); offsets ``[S]``; rate ``[S]``
    (packets/s at the chosen offset on the second set of episodes); passed ``[S]`` bool (the chosen offset
    passed both sets; False where none did and the offset is 0)."""

    states: TrainState
    offsets: np.ndarray
    rate: np.ndarray
    passed: np.ndarray


def calibrate_with_start(runs: Runs, states: TrainState, start: Any, writers, n: int,
                         confidence: float) -> tuple[TrainState, np.ndarray, np.ndarray, TrainState, np.ndarray]:
    """:func:`calibrate` the output policies, and the runs' initial policies ``start`` on the same episodes
    (``/calibrate/start`` logs their tries); a run whose calibrated start passed both sets and sends less
    on the second set than its calibrated output (or whose output passed neither) outputs its calibrated
    start instead. The learner begins at a hand-made trigger that calibration alone tunes to the budget, so
    an output is never one that its own start beats on the same episodes. Returns the states, each run's
    offset ``[S]``, where the start won ``[S]`` bool, and the calibrated outputs as they were before the
    start competed (the trained policies, to be evaluated beside the output) with their offsets ``[S]``."""
    out = _calibrate(runs, states, writers, n, confidence, "/calibrate")
    begin = _calibrate(runs, states._replace(policy=start), writers, n, confidence, "/calibrate/start")
    won = begin.passed & (~out.passed | (begin.rate < out.rate))
    policy = _where_runs(won, begin.states.policy, out.states.policy)
    return states._replace(policy=policy), np.where(won, begin.offsets, out.offsets), won, out.states, out.offsets


def _calibrate(runs: Runs, states: TrainState, writers, n: int, confidence: float, topic: str) -> _Calibrated:
    n_s = len(runs.budgets)
    limits = np.asarray(runs.budgets, float)
    prog, n_j = runs.learner.program, runs.learner.pcfg.num_joints
    offsets = np.asarray(CALIBRATION_OFFSETS, float)

    def run_tries(offs: list[np.ndarray], stream_set: int, index: int):
        """Each ``[S]`` offset of ``offs`` (at most ``CALIBRATION_TRIES``, padded where the tries run side by
        side) on set ``stream_set``'s episodes (``index``: the call's place among the set's calls, for the bootstrap's draws)."""
        pad = offs + [offs[-1]] * (CALIBRATION_TRIES - len(offs)) if getattr(runs, "batch_tries", True) else offs
        tries = [(states._replace(policy=shift_threshold(states.policy, jnp.asarray(o, jnp.float32), n_j)), False)
                 for o in pad]
        out = runs.fresh_many(tries, Stream.CALIBRATE, stream_set, n)[: len(offs)]
        rows = []
        for o, (m, q_c) in zip(offs, out):
            res = [runs.result(m, q_c, s) for s in range(n_s)]
            stat = np.array([r["constraint_statistic"] for r in res])
            spread = np.array([statistic_spread(prog, q_c[s].reshape(n, -1), confidence,
                                                np.random.default_rng([int(Stream.CALIBRATE), stream_set, index, s]))
                               for s in range(n_s)])
            ok = stat + spread <= limits
            for s, w in enumerate(writers):
                w.write(topic, dict(offset=float(o[s]), set=stream_set, packet_rate_hz=res[s]["packet_rate_hz"],
                                           mean_error=res[s]["mean_error"], statistic=float(stat[s]),
                                           upper_bound=float(stat[s] + spread[s]), limit=float(limits[s]),
                                           passed=bool(ok[s])))
            rows.append((ok, np.array([r["packet_rate_hz"] for r in res])))
        return rows

    passed = []
    for c, lo in enumerate(range(0, len(offsets), CALIBRATION_TRIES)):  # the first set, from offset 0 up
        if lo >= _ALWAYS and not passed[-1].any():
            break
        passed += [ok for ok, _ in run_tries([np.full(n_s, b) for b in offsets[lo: lo + CALIBRATION_TRIES]], 0, c)]
    best = _largest_passing(np.stack(passed), CALIBRATION_TRIES)  # [CALIBRATION_TRIES, S], largest first
    second = run_tries([offsets[np.maximum(i, 0)] for i in best], 1, 0)
    chosen, rate, won = np.zeros(n_s), second[0][1], np.zeros(n_s, bool)  # none passed: offset 0, its rate
    for i, (ok, r) in zip(best[::-1], second[::-1]):  # the largest that passed both sets wins
        hit = ok & (i >= 0)
        chosen, rate, won = np.where(hit, offsets[np.maximum(i, 0)], chosen), np.where(hit, r, rate), won | hit
    policy = shift_threshold(states.policy, jnp.asarray(chosen, jnp.float32), n_j)
    return _Calibrated(states._replace(policy=policy), chosen, rate, won)
