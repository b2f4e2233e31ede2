"""C-PPO, the paper's Algorithm 1 (section III; docs/design.md section 4): one pure function per round.

Per run (everything below is jitted once and ``vmap``ped over runs):

* a **round** rolls ``parallel_episodes`` fresh trajectories of the real arm through the pipeline, with
  the policy (:mod:`xsys_jax.learn.policy`) as its scheduler, in ``episode_ms / segment_ms`` segments;
  after each segment comes one **update**;
* an update recomputes the states the policy saw, the critics' values and the behaviour policy's
  log-probabilities; GAE of reward and cost; the Monte Carlo cost returns ``Q_c`` and their CVaR by
  Rockafellar-Uryasev (``K`` subgradient steps on ``v`` from its previous value); then ``update_epochs``
  passes of minibatches descending :func:`policy_loss` and :func:`critic_loss`.

The policy loss is the CRPO switch (the reward objective while the constraint statistic is within
``(1 - constraint_margin) Gamma_c / (1 - gamma)``, else the cost objective), PPO-Lagrangian, or
unconstrained PPO. The reward (the load saved) does not depend on the horizons, so the reward side's
PPO ratio is over the sends alone, and the horizons' entropy bonus is weighted like the cost term: a
CRPO reward step leaves the horizon branch as it is, its parameters and its Adam moments alike
(:func:`_policy_optimiser`).

The critics predict in per-slot units: ``V = (1 / (1 - gamma)) net(s)``, so their targets are O(1) for
both reward (in [0, 1] per slot) and cost. Transitions are the decision slots (``system.decide_every``);
with ``decide_every > 1`` a transition's reward and cost are the means over its slots. The rollout keeps
the scheduler's state before each decision (a few numbers per joint); the policy's inputs are rebuilt
from it and the real arm after the rollout rather than carried through it.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from xsys_jax import optim
from xsys_jax.config import Config, ConfigError, LearnConfig, LearnProgram, SystemConfig
from xsys_jax.learn import rl, segment_kernel
from xsys_jax.learn.policy import PolicyParams, acting, acting_stacked, fit_bounds, initial_horizon_bin, init_policy, \
    policy_config, policy_scheduler, state_features
from xsys_jax.system import kinematics, kpi, pipeline as P

__all__ = [
    "Hyper",
    "hyper_of",
    "Stream",
    "stream_keys",
    "TrainState",
    "Segment",
    "Batch",
    "UpdateMetrics",
    "RoundMetrics",
    "Learner",
    "make_learner",
    "init_state",
    "init_states",
    "Group",
    "collect",
    "collect_groups",
    "policy_loss",
    "critic_loss",
    "update",
    "run_round",
    "run_round_validating",
    "eval_round",
    "cost_returns",
]

Hyper = NamedTuple("Hyper", [(name, jax.Array) for name in LearnConfig.names("sweep")])
Hyper.__doc__ = """The ``sweep`` fields of :class:`~xsys_jax.config.LearnConfig` as float32 array leaves (one
per field, same names): what the compiled round reads of them, so runs differing in them share a program
and may be ``vmap``ped."""


def hyper_of(lcfg: LearnConfig) -> Hyper:
    """The config's sweepable values as a :data:`Hyper` of float32 scalars."""
    return Hyper(*(jnp.asarray(getattr(lcfg, name), jnp.float32) for name in Hyper._fields))


class Stream(enum.IntEnum):
    """The independent random streams of a run: its seed key folded with one of these, then with the
    round, try or nothing. No two draw the same episodes or the same noise."""

    INIT = 0  # the networks and the training state's own key (the training rounds' noise)
    TRAIN = 1  # the training rounds' trajectories, folded again with the round
    VALIDATE = 2  # the episodes validating the policy after a round, folded with the round
    CONFIRM = 3  # the confirmation tries, folded with the try
    EVALUATE = 4  # the final evaluation (the output and its last iterate on the same episodes)
    CALIBRATE = 5  # the output's threshold calibration, folded with the set


def stream_keys(seed_keys: jax.Array, stream: Stream, index: int = 0) -> jax.Array:
    """``seed_keys [S]`` -> the keys of one stream ``[S]``."""
    return jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, int(stream)), index))(seed_keys)


class TrainState(NamedTuple):
    """One run's learner. Attributes: policy (:class:`~xsys_jax.learn.policy.PolicyParams`); critic_r,
    critic_c (value nets); opt_policy, opt_r, opt_c (their optimiser states); v (the CVaR threshold, []);
    lam (the Lagrange multiplier, []); key (the training rounds' noise); updates (int32 [], updates done); pool (``[cvar_pool, M]``, the last updates' cost-return samples, a
    ring indexed by ``updates``; ``None`` when ``cvar_pool = 1``)."""

    policy: PolicyParams
    critic_r: Any
    critic_c: Any
    opt_policy: Any
    opt_r: Any
    opt_c: Any
    v: jax.Array
    lam: jax.Array
    key: jax.Array
    updates: jax.Array
    pool: Any = None


class Segment(NamedTuple):
    """One segment's transitions of ``E`` episodes and ``L`` decisions. Attributes: states ``[E, L, D]``;
    send ``[E, L, I]`` bool; bins ``[E, L, I]`` int32; reward, cost ``[E, L]``; boot ``[E, D]`` (the
    state after the segment)."""

    states: jax.Array
    send: jax.Array
    bins: jax.Array
    reward: jax.Array
    cost: jax.Array
    boot: jax.Array


class Batch(NamedTuple):
    """An update's transitions, flat ``[N, ...]``. Attributes: states ``[N, D]``; send, bins ``[N, I]``;
    adv_r, adv_c (GAE advantages); logp_old (the behaviour policy's log-probability of the action) and
    logp_send_old (of the sends alone); target_r, target_c (the critics' regression targets, per slot)."""

    states: jax.Array
    send: jax.Array
    bins: jax.Array
    adv_r: jax.Array
    adv_c: jax.Array
    logp_old: jax.Array
    logp_send_old: jax.Array
    target_r: jax.Array
    target_c: jax.Array


class UpdateMetrics(NamedTuple):
    """Per update (scalars): cost_cvar (the CVaR of the cost returns, at the new v); mean_cost_return; v; lam;
    statistic (the constrained statistic the learner acted on: the CVaR or the mean of Q_c);
    within_budget (1: the statistic is within the budget ``Gamma_c / (1 - gamma)``); reward_step (the
    reward objective's weight in the step: CRPO 1 or 0, by the statistic against ``(1 - margin)`` x the
    budget; PPO-Lagrangian ``1 / (1 + lam)``; PPO 1); loss_policy, loss_reward_critic, loss_cost_critic,
    entropy, approx_kl, clip_frac (means over minibatches)."""

    cost_cvar: jax.Array
    mean_cost_return: jax.Array
    v: jax.Array
    lam: jax.Array
    statistic: jax.Array
    within_budget: jax.Array
    reward_step: jax.Array
    loss_policy: jax.Array
    loss_reward_critic: jax.Array
    loss_cost_critic: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_frac: jax.Array


class RoundMetrics(NamedTuple):
    """A round's metrics. Attributes: update (:class:`UpdateMetrics`, ``[S]`` per segment); packet_rate_hz,
    mean_error, error_cvar ``[E]`` per episode (error_cvar: CVaR_0.95 of e(t) over the episode's slots);
    segment_packet_rate_hz, segment_mean_error ``[S]`` (means over episodes); mean_horizon ``[I]``;
    joint_rate_hz ``[E, I]`` (each joint's packets per second)."""

    update: UpdateMetrics
    packet_rate_hz: jax.Array
    mean_error: jax.Array
    error_cvar: jax.Array
    segment_packet_rate_hz: jax.Array
    segment_mean_error: jax.Array
    mean_horizon: jax.Array
    joint_rate_hz: jax.Array


@dataclasses.dataclass(frozen=True)
class Learner:
    """Everything static of a training run (hashable): two learners that compare equal share their
    compiled programs. Attributes: system; program (the learner's ``program`` fields); backend
    (kinematics); pipe (:class:`~xsys_jax.system.pipeline.Pipeline`, the policy as its scheduler); pcfg
    (:class:`~xsys_jax.learn.rl.PolicyConfig`); segment (slots per segment)."""

    system: SystemConfig
    program: LearnProgram
    backend: str
    pipe: P.Pipeline
    pcfg: rl.PolicyConfig
    segment: int

    @property
    def num_segments(self) -> int:
        return self.pipe.num_slots // self.segment

    @property
    def decisions(self) -> int:
        return self.segment // self.system.decide_every

    @property
    def skipped(self) -> int:
        """Decisions at a segment's end whose Monte Carlo cost returns, mostly bootstrap, are left out."""
        prog = self.program
        return min(int(round(prog.cvar_skip_end / (1.0 - prog.gamma))), self.decisions // 2)


@functools.lru_cache(maxsize=8)
def _predictor(name: str):
    if name == "attention":
        from xsys_jax.predictor.load import load_predictor

        return load_predictor()
    return name, ()


def make_learner(cfg: Config) -> tuple[Learner, Any]:
    """``(Learner, predictor params)`` for a config."""
    cfg.check_learner()
    scfg, prog = cfg.system, cfg.learn.program()
    seg = scfg.slots(prog.segment_ms)
    if seg % scfg.decide_every:
        raise ConfigError(f"learn.segment_ms={prog.segment_ms}: a segment must hold a whole number of decisions "
                          f"(system.decide_every={scfg.decide_every})")
    predictor, pred_params = _predictor(prog.predictor)
    backend = cfg.kinematics_backend
    pipe = P.Pipeline.build(scfg, predictor=predictor, scheduler=policy_scheduler(prog, scfg),
                           backend=backend)
    return Learner(scfg, prog, backend, pipe, policy_config(prog, scfg), seg), pred_params


def _optimiser(lr, max_norm: float) -> optim.GradientTransformation:
    return optim.adam_with_clipping(lr, max_norm)


def _policy_optimiser(lr, max_norm: float, two_branch: bool, hold_horizons: bool | jax.Array = False,
                      stop: bool | jax.Array = False) -> optim.GradientTransformation:
    """The policy's: clipping and Adam, the two-branch network's horizon branch with an Adam state of its own
    that steps only where ``hold_horizons`` is false (CRPO's reward steps hold it: the reward carries no
    information about the horizons), and no step at all where ``stop`` (early stopping). The state does not
    depend on the arguments that may be traced."""
    adam = optim.adam(lr)
    inner = optim.per_key({"horizon": optim.skip_if(adam, hold_horizons)}, adam) if two_branch else adam
    return optim.skip_if(optim.chain(optim.clip_by_global_norm(max_norm), inner), stop)


def _small_head(critic, scale: float = 0.01):
    last = dict(critic["mlp"][-1])
    last["w"] = last["w"] * scale
    return {"mlp": critic["mlp"][:-1] + [last]}


def init_state(learner: Learner, key: jax.Array, bounds: rl.MinMax) -> TrainState:
    """A fresh learner for one run (``key``: its :attr:`Stream.INIT` key)."""
    prog = learner.program
    key_pi, key_r, key_c, key_run = jax.random.split(key, 4)
    policy = init_policy(key_pi, learner.pcfg, bounds, prog.init_send_prob,
                         initial_horizon_bin(prog, learner.system), prog.init_horizon_logit)
    hidden = (prog.hidden, prog.hidden)
    # The critics' outputs are scaled by 1 / (1 - gamma): start them near zero, or an untrained critic's
    # O(1) outputs would become O(100) values and swamp the GAE returns (and the CVaR of Q_c) at first.
    critic_r, critic_c = (_small_head(rl.value_init(k, learner.pcfg.state_dim, hidden)) for k in (key_r, key_c))
    opt = _optimiser(1.0, prog.max_grad_norm)  # the state does not depend on the learning rate
    pool = None
    if prog.cvar_pool > 1:
        samples = prog.parallel_episodes * (learner.decisions - learner.skipped)
        pool = jnp.zeros((prog.cvar_pool, samples), jnp.float32)
    zero = jnp.zeros((), jnp.float32)
    opt_policy = _policy_optimiser(1.0, prog.max_grad_norm, prog.two_branch).init(policy.net)
    return TrainState(policy, critic_r, critic_c, opt_policy,
                      opt.init(critic_r), opt.init(critic_c), zero, zero, key_run, jnp.zeros((), jnp.int32), pool)


@functools.partial(jax.jit, static_argnums=0)
def init_states(learner: Learner, q: jax.Array, keys: jax.Array) -> tuple[rl.MinMax, TrainState]:
    """The state's input bounds fitted on the episodes ``q [..., T, 7]`` (:func:`~xsys_jax.learn.policy.fit_bounds`)
    and a fresh learner per run from ``keys [S]`` (their :attr:`Stream.INIT` keys), in one compiled
    program: ``(bounds, TrainState [S, ...])``. Run op by op, the same work is about 120 programs too small
    for the persistent compilation cache, compiled again in every process."""
    bounds = fit_bounds(learner.program, learner.system, learner.backend, q)
    return bounds, jax.vmap(lambda k: init_state(learner, k, bounds))(keys)


# ------------------------------------------------------------------------------------------ collection


def _segment_inputs(learner: Learner, q: jax.Array, key: jax.Array, start: jax.Array) -> tuple[P.SlotInput, jax.Array, Any]:
    """Slot inputs of one segment of one episode ``q [T, 7]`` with noise ``key`` from slot ``start`` (traced), and the state
    inputs of the slot after it (``q [7]``, ``jac [6, 7]`` or ``()``; the last slot for the last segment)."""
    pipe, n = learner.pipe, learner.segment
    qs = q[jnp.minimum(start + jnp.arange(n + 1), pipe.num_slots - 1)]
    kin = kinematics.along_trajectory(qs, backend=learner.backend, with_jacobian=learner.program.use_jacobian)
    inputs = P.slot_inputs(pipe, qs[:n], jax.tree_util.tree_map(lambda a: a[:n], kin), key, start)
    return inputs, qs[n], (kin.jac[n] if kin.jac is not None else ())


def _block_mean(learner: Learner, x: jax.Array) -> jax.Array:
    """``[E, L_slots, ...]`` -> per-decision means ``[E, L, ...]``."""
    d = learner.system.decide_every
    return x.reshape((x.shape[0], -1, d) + x.shape[2:]).mean(axis=2)


class Group(NamedTuple):
    """Episodes run side by side by one policy through a segment. Attributes: policy
    (:class:`~xsys_jax.learn.policy.PolicyParams`); greedy ``[]`` bool; keys ``[E]`` (each episode's
    noise); q ``[E, T, 7]``; carry (:class:`~xsys_jax.system.pipeline.Carry`, batched ``[E]``)."""

    policy: PolicyParams
    greedy: jax.Array
    keys: jax.Array
    q: jax.Array
    carry: P.Carry


def collect(learner: Learner, policy: PolicyParams, eparams: P.EpisodeParams, keys: jax.Array, q: jax.Array,
            carry: P.Carry, start: jax.Array, greedy: bool | jax.Array = False) -> tuple[P.Carry, Segment, P.SlotOutput]:
    """Roll ``E`` episodes through one segment: ``keys [E]``, ``q [E, T, 7]``, ``carry`` batched ``[E]``;
    ``greedy`` (``[]`` bool) runs the policy greedily. Returns the new carry, the :class:`Segment` of
    transitions and the raw per-slot outputs ``[E, L]``."""
    (res,) = collect_groups(learner, eparams, start, (Group(policy, jnp.asarray(greedy, bool), keys, q, carry),))
    return res


def scan_groups(learner: Learner, eparams: P.EpisodeParams, acts, which, q0s: jax.Array, carry: P.Carry,
                inputs: P.SlotInput, aligned: bool) -> tuple[P.Carry, tuple[P.SlotOutput, Any]]:
    """The slots of one segment for episodes that each run one of the policies of ``acts`` (stacked,
    episode ``e`` running policy ``which[e]``; ``which`` None: one policy): ``carry`` ``[E]``, ``inputs``
    ``[L, E, ...]``, ``q0s [E, 7]``. Returns the carry after them and, ``[L, E, ...]``, each slot's
    outputs (pose fields None) and the scheduler's state its decision read. The segment kernel
    (:mod:`xsys_jax.learn.segment_kernel`) where it runs and fits the learner, else the slot scan."""
    if segment_kernel.enabled() and segment_kernel.fits(learner):
        return segment_kernel.scan(learner, eparams, acts, which, q0s, carry, inputs)
    ep = eparams._replace(scheduler=acts)

    def one(q0, ce, xe, w, predict_now):
        ep_w = ep if w is None else ep._replace(scheduler=acts._replace(which=w))
        c_next, out = P.step(learner.pipe, ep_w, q0, ce, xe, predict_now)
        return c_next, (out, ce.sched)

    def body(c, x, predict_now):  # a slot of every episode, and the scheduler's state each decision read
        return jax.vmap(lambda *a: one(*a, predict_now))(q0s, c, x, which)

    return P.scan_slots(learner.pipe, body, carry, inputs, aligned)


def collect_groups(learner: Learner, eparams: P.EpisodeParams, start: jax.Array,
                   groups: tuple[Group, ...]) -> tuple[tuple[P.Carry, Segment, P.SlotOutput], ...]:
    """:func:`collect` for several :class:`Group` at once, in one scan over the segment's slots, so that
    episodes of other policies (a validation's) add no slots to run one after another. The groups'
    episodes are one batch, each running its own group's policy: the policies are stacked and every one
    is applied to every episode's state (one matrix product per layer for all), so that on a GPU, where a
    slot step is bound by its kernels' latency, the extra episodes add few kernels. One ``(carry,
    Segment, outputs)`` per group."""
    prog, scfg = learner.program, learner.system
    h, d = scfg.h, scfg.decide_every
    aligned = learner.segment % scfg.predict_every == 0  # segments start at multiples of their length
    swap = lambda a: jnp.swapaxes(a, 0, 1)  # noqa: E731  [E, L, ...] <-> [L, E, ...]
    tree = jax.tree_util.tree_map
    prepared = [jax.vmap(lambda qe, ke: _segment_inputs(learner, qe, ke, start))(g.q, g.keys) for g in groups]
    # every group's episodes in one batch, each running its own group's policy (with one group: its policy)
    cat = lambda *a: jnp.concatenate(a)  # noqa: E731
    sizes = [g.q.shape[0] for g in groups]
    if len(groups) == 1:
        acts, which = acting(groups[0].policy, groups[0].greedy), None
    else:
        acts = acting_stacked([g.policy for g in groups], [g.greedy for g in groups])
        which = jnp.concatenate([jnp.full((n,), k, jnp.int32) for k, n in enumerate(sizes)])
    q0s = cat(*[g.q[:, 0] for g in groups])
    inputs = tree(swap, tree(cat, *[x for x, _, _ in prepared]))  # [L, sum E, ...]
    carry, (out, scheds) = scan_groups(learner, eparams, acts, which, q0s, tree(cat, *[g.carry for g in groups]),
                                       inputs, aligned)
    y = (P.observe(learner.pipe, eparams, inputs, out), scheds)
    edges = [sum(sizes[:k]) for k in range(len(sizes) + 1)]
    carries = [tree(lambda a, i=i: a[edges[i]:edges[i + 1]], carry) for i in range(len(groups))]
    ys = [tree(lambda a, i=i: a[:, edges[i]:edges[i + 1]], y) for i in range(len(groups))]
    results = []
    for g, (inputs, q_next, jac_next), c, y in zip(groups, prepared, carries, ys):
        out, scheds = tree(swap, y)  # [E, L, ...]
        t, q_dec, send, z = inputs.t[:, ::d], inputs.q[:, ::d], out.send[:, ::d], out.horizon[:, ::d]
        scheds = tree(lambda a: a[:, ::d], scheds)
        jac = inputs.jac[:, ::d] if prog.use_jacobian else None
        states = state_features(prog, scfg, g.policy.bounds, q_dec, jac, t, scheds)
        boot = state_features(prog, scfg, g.policy.bounds, q_next, jac_next if prog.use_jacobian else None,
                              jnp.broadcast_to(start + learner.segment, q_next.shape[:1]), c.sched)
        bins = rl.horizon_to_bin(z, learner.pcfg.num_bins, h)
        seg = Segment(states, send, bins, _block_mean(learner, out.r), _block_mean(learner, out.e), boot)
        results.append((c, seg, out))
    return tuple(results)


# ----------------------------------------------------------------------------------------- the losses


def policy_loss(net: Any, batch: Batch, learner: Learner, hyper: Hyper, statistic: jax.Array, target: jax.Array,
                lam: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The policy's loss on a minibatch, for ``jax.value_and_grad(..., has_aux=True)``: the algorithm's
    objective (CRPO's switch on ``statistic`` against ``target``, PPO-Lagrangian with ``lam``, or PPO)
    less the entropy bonus. Metrics: entropy, approx_kl, clip_frac."""
    prog = learner.program
    send_logits, horizon_logits = rl.policy_apply(net, learner.pcfg, batch.states)
    logp = rl.action_log_prob(send_logits, horizon_logits, batch.send, batch.bins, True)
    logp_send = rl.send_log_prob(send_logits, batch.send)
    adv_r, adv_c = rl.normalise(batch.adv_r), rl.normalise(batch.adv_c)
    if prog.algorithm == "cppo":
        loss, m = rl.crpo_policy_loss(logp, batch.logp_old, adv_r, adv_c, statistic, target, prog.clip_eps,
                                      logp_send, batch.logp_send_old)
        horizon_weight = 1.0 - m["constraint_ok"]  # the horizons' entropy counts as the cost term does
    elif prog.algorithm == "lagrangian":
        loss, m = rl.lagrangian_policy_loss(logp, batch.logp_old, adv_r, adv_c, lam, prog.clip_eps, logp_send,
                                            batch.logp_send_old)
        horizon_weight = lam / (1.0 + lam)
    else:
        loss = -rl.ppo_surrogate(logp_send, batch.logp_send_old, adv_r, prog.clip_eps)
        m = rl.ratio_metrics(logp, batch.logp_old, prog.clip_eps)
        horizon_weight = 1.0
    entropy = jnp.mean(rl.action_entropy(send_logits, horizon_logits, True))
    entropy_send = jnp.mean(rl.send_entropy(send_logits))
    bonus = hyper.entropy_coef * (entropy_send + horizon_weight * (entropy - entropy_send))
    return loss - bonus, dict(entropy=entropy, approx_kl=m["approx_kl"], clip_frac=m["clip_frac"])


def critic_loss(net: Any, states: jax.Array, target: jax.Array) -> jax.Array:
    """A critic's regression loss on a minibatch (per-slot units)."""
    return rl.value_loss(rl.value_apply(net, states), target)


# ------------------------------------------------------------------------------------------ the update


def _constraint(learner: Learner, hyper: Hyper, state: TrainState, seg: Segment, values_c: jax.Array,
                boot_c: jax.Array):
    """The Monte Carlo cost returns of the segment (V_c only past its end; the last ``skipped`` decisions
    left out), pooled with the last updates'; the new ``v``, the CVaR and the constrained statistic."""
    prog = learner.program
    l = seg.reward.shape[1]
    _, q_c = rl.gae(seg.cost.T, values_c.T, boot_c, prog.gamma, 1.0)  # [L, E]
    q_c = q_c[: l - learner.skipped].reshape(-1)
    pool, samples = state.pool, q_c
    if prog.cvar_pool > 1:  # the first update fills the whole pool
        pool = jnp.where(state.updates == 0, jnp.broadcast_to(q_c, pool.shape),
                         pool.at[state.updates % prog.cvar_pool].set(q_c))
        samples = pool.reshape(-1)
    v, cvar = rl.cvar_update(state.v, samples, prog.cvar_tail, hyper.cvar_step_size, prog.cvar_steps)
    statistic = cvar if prog.constraint == "cvar" else jnp.mean(samples)
    return q_c, pool, v, cvar, statistic


def _batch(learner: Learner, state: TrainState, seg: Segment, values_r, values_c, boot_r, boot_c) -> Batch:
    prog = learner.program
    scale = 1.0 / (1.0 - prog.gamma)
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  episode-major [E, L, ...] <-> time-major [L, E, ...]
    adv_r, ret_r = rl.gae(swap(seg.reward), swap(values_r), boot_r, prog.gamma, prog.gae_lambda)  # [L, E]
    adv_c, ret_c = rl.gae(swap(seg.cost), swap(values_c), boot_c, prog.gamma, prog.gae_lambda)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731  episode-major [E, L, ...] -> [N, ...]
    states, send, bins = flat(seg.states), flat(seg.send), flat(seg.bins)
    send_logits, horizon_logits = rl.policy_apply(state.policy.net, learner.pcfg, states)
    return Batch(states, send, bins, flat(swap(adv_r)), flat(swap(adv_c)),
                 rl.action_log_prob(send_logits, horizon_logits, send, bins, True), rl.send_log_prob(send_logits, send),
                 flat(swap(ret_r)) / scale, flat(swap(ret_c)) / scale)


def _varying_as(tree, key: jax.Array):
    """``tree`` as it is, made to depend on ``key``. Under ``vmap`` over runs a scan's carry that starts as
    a constant and comes out batched makes vmap trace the scan's body a second time (its fixpoint over
    the carries), and nested scans multiply that; tied to a run's key, the carry is batched from the
    start. ``where(p, x, x)`` is ``x`` for every dtype, and XLA drops it."""
    p = jax.random.key_data(key).reshape(-1)[0] > 0
    return jax.tree_util.tree_map(lambda x: jnp.where(p, x, x), tree)


def update(learner: Learner, hyper: Hyper, state: TrainState, seg: Segment) -> tuple[TrainState, UpdateMetrics]:
    """One update of Algorithm 1 on a segment's transitions (``E x L`` of them)."""
    prog = learner.program
    scale = 1.0 / (1.0 - prog.gamma)
    # the two critics share a shape, so they run stacked [2, ...] (reward, cost): one kernel where two were
    stack = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.stack([x, y]), a, b)  # noqa: E731
    critics, opt_critics = stack(state.critic_r, state.critic_c), stack(state.opt_r, state.opt_c)
    values_r, values_c = jax.vmap(rl.value_apply, (0, None))(critics, seg.states) * scale
    boot_r, boot_c = jax.vmap(rl.value_apply, (0, None))(critics, seg.boot) * scale
    q_c, pool, v, cvar, statistic = _constraint(learner, hyper, state, seg, values_c, boot_c)
    budget = hyper.gamma_c / (1.0 - prog.gamma)
    target = budget * (1.0 - hyper.constraint_margin)
    batch = _batch(learner, state, seg, values_r, values_c, boot_r, boot_c)
    lam = state.lam
    if prog.algorithm == "cppo":
        reward_step = (statistic <= target).astype(jnp.float32)
    elif prog.algorithm == "lagrangian":
        reward_step = 1.0 / (1.0 + lam)
    else:
        reward_step = jnp.ones((), jnp.float32)
    hold_horizons = (reward_step > 0.5) if prog.algorithm == "cppo" else False  # a CRPO reward step

    n = batch.adv_r.shape[0]
    mb = min(prog.minibatch, n)
    n_mb = n // mb if prog.minibatches == 0 else min(prog.minibatches, n // mb)
    lr_critics = jnp.stack([jnp.asarray(lr, jnp.float32) for lr in (hyper.lr_reward_critic, hyper.lr_cost_critic)])
    critic_step = jax.vmap(lambda lr, g, o, p: _optimiser(lr, prog.max_grad_norm).update(g, o, p))

    def minibatch(carry, mbatch):
        (st, critics, opt_critics), stopped = carry
        (loss_pi, m), g_pi = jax.value_and_grad(policy_loss, has_aux=True)(
            st.policy.net, mbatch, learner, hyper, statistic, target, lam)
        targets = jnp.stack([mbatch.target_r, mbatch.target_c])
        (loss_r, loss_c), g_critics = jax.vmap(jax.value_and_grad(critic_loss), (0, None, 0))(
            critics, mbatch.states, targets)
        # early stopping of the policy's passes: once a minibatch's approximate KL from the behaviour
        # policy passes 1.5 target_kl, the policy and its Adam states stay as they are for the update
        stopped = stopped | ((hyper.target_kl > 0.0) & (m["approx_kl"] > 1.5 * hyper.target_kl))
        opt_pi = _policy_optimiser(hyper.lr_actor, prog.max_grad_norm, prog.two_branch, hold_horizons, stopped)
        u_pi, o_pi = opt_pi.update(g_pi, st.opt_policy, st.policy.net)
        u_critics, opt_critics = critic_step(lr_critics, g_critics, opt_critics, critics)
        st = st._replace(policy=st.policy._replace(net=optim.apply_updates(st.policy.net, u_pi)), opt_policy=o_pi)
        metrics = dict(loss_policy=loss_pi, loss_reward_critic=loss_r, loss_cost_critic=loss_c, **m)
        return ((st, optim.apply_updates(critics, u_critics), opt_critics), stopped), metrics

    def epoch(carry, key):  # the pass's minibatches gathered at once, so that each step reads a slice
        order = jax.random.permutation(key, n)[: n_mb * mb]
        mbatches = jax.tree_util.tree_map(lambda x: x[order].reshape((n_mb, mb) + x.shape[1:]), batch)
        return jax.lax.scan(minibatch, carry, mbatches)

    key, key_epochs = jax.random.split(state.key)
    ((state, critics, opt_critics), _), ms = jax.lax.scan(
        epoch, ((state._replace(key=key), critics, opt_critics), _varying_as(jnp.zeros((), bool), key)),
        jax.random.split(key_epochs, prog.update_epochs))
    part = lambda tree, k: jax.tree_util.tree_map(lambda x: x[k], tree)  # noqa: E731
    state = state._replace(critic_r=part(critics, 0), critic_c=part(critics, 1), opt_r=part(opt_critics, 0),
                           opt_c=part(opt_critics, 1))
    ms = jax.tree_util.tree_map(jnp.mean, ms)
    if prog.algorithm == "lagrangian":
        lam = rl.lagrange_update(state.lam, statistic, target, hyper.lagrange_lr)
    state = state._replace(v=v, lam=lam, updates=state.updates + 1, pool=pool)
    return state, UpdateMetrics(cost_cvar=cvar, mean_cost_return=jnp.mean(q_c), v=v, lam=lam, statistic=statistic,
                                within_budget=(statistic <= budget).astype(jnp.float32), reward_step=reward_step,
                                **ms)


# ---------------------------------------------------------------------------------------------- rounds


def _metrics(learner: Learner, um: UpdateMetrics, episodes: P.Carry, rates, errs, e_all, hor) -> tuple[RoundMetrics, jax.Array]:
    """A round's metrics from the segment scan's outputs; and the errors ``[E, T]``."""
    e_n = episodes.packets.shape[0]
    errors = jnp.moveaxis(e_all, 0, 1).reshape(e_n, -1)  # [E, T]
    per_joint = episodes.packets.astype(jnp.float32)  # [E, I]
    seconds = learner.pipe.num_slots * learner.pipe.slot_s
    metrics = RoundMetrics(um, jnp.sum(per_joint, axis=-1) / seconds, jnp.mean(errors, axis=-1),
                           kpi.cvar(errors, learner.program.cvar_level), rates, errs, jnp.mean(hor, axis=0),
                           per_joint / seconds)
    return metrics, errors


def _rollout(learner: Learner, hyper: Hyper, eparams: P.EpisodeParams, state: TrainState, q: jax.Array,
             key: jax.Array, learn: bool, greedy: bool | jax.Array = False, beside: tuple | None = None):
    """``q [E, T, 7]`` rolled out segment by segment with the episodes' noise from ``key``, with an update
    after each segment when ``learn``. Returns the state, the metrics and the errors ``[E, T]``; with
    ``beside = (policy, q_b, key_b)`` the episodes ``q_b`` run alongside, in the same slot scan, by that
    fixed policy without learning, and their ``(metrics, errors)`` come fourth."""
    greedy = jnp.asarray(greedy, bool)
    seg_s = learner.segment * learner.pipe.slot_s

    def group(policy, q_g, key_g, greedy_g):
        ep = eparams._replace(scheduler=acting(policy, greedy_g))
        carry = _varying_as(jax.vmap(lambda qe: P.init_carry(learner.pipe, ep, qe[0]))(q_g), key_g)
        return Group(policy, greedy_g, jax.random.split(key_g, q_g.shape[0]), q_g, carry)

    groups = [group(state.policy, q, key, greedy)]
    if beside is not None:
        groups.append(group(beside[0], beside[1], beside[2], jnp.zeros((), bool)))

    def outputs(out):
        rate = jnp.mean(jnp.sum(out.send, axis=(1, 2)).astype(jnp.float32)) / seg_s
        return rate, jnp.mean(out.e), out.e, jnp.mean(out.horizon.astype(jnp.float32), axis=(0, 1))

    def body(c, j):
        st, carries = c
        start = (j * learner.segment).astype(jnp.int32)
        gs = tuple(g._replace(policy=st.policy if k == 0 else g.policy, carry=cg)
                   for k, (g, cg) in enumerate(zip(groups, carries)))
        res = collect_groups(learner, eparams, start, gs)
        (episodes, seg, out), rest = res[0], res[1:]
        if learn:
            st, um = update(learner, hyper, st, seg)
        else:
            um = UpdateMetrics(*([jnp.zeros((), jnp.float32)] * len(UpdateMetrics._fields)))
        ys = (um, outputs(out)) + tuple(outputs(o) for _, _, o in rest)
        return (st, (episodes,) + tuple(c for c, _, _ in rest)), ys

    (state, carries), ys = jax.lax.scan(body, (state, tuple(g.carry for g in groups)),
                                        jnp.arange(learner.num_segments))
    metrics, errors = _metrics(learner, ys[0], carries[0], *ys[1])
    if beside is None:
        return state, metrics, errors
    zero = UpdateMetrics(*([jnp.zeros((learner.num_segments,), jnp.float32)] * len(UpdateMetrics._fields)))
    return state, metrics, errors, _metrics(learner, zero, carries[1], *ys[2])


def run_round(learner: Learner, hyper: Hyper, eparams: P.EpisodeParams, state: TrainState,
              q: jax.Array) -> tuple[TrainState, RoundMetrics]:
    """One training round for one run: ``q [E, T, 7]`` episodes, an update after each segment; the
    episodes' noise comes from (and advances) the state's key."""
    key, key_episodes = jax.random.split(state.key)
    state, metrics, _ = _rollout(learner, hyper, eparams, state._replace(key=key), q, key_episodes, True)
    return state, metrics


def run_round_validating(learner: Learner, hyper: Hyper, eparams: P.EpisodeParams, state: TrainState, q: jax.Array,
                         q_val: jax.Array, key_val: jax.Array) -> tuple[TrainState, RoundMetrics, tuple]:
    """:func:`run_round`, with the policy it starts from run beside it, without learning, on the episodes
    ``q_val [V, T, 7]`` with noise from ``key_val``, in the same slot scan: the training state and metrics
    are those of :func:`run_round`, and third comes what :func:`eval_round` gives for the starting policy
    on those episodes, ``(metrics, cost returns)``."""
    key, key_episodes = jax.random.split(state.key)
    state1, metrics, _, (m_val, errors_val) = _rollout(learner, hyper, eparams, state._replace(key=key), q, key_episodes,
                                                       True, beside=(state.policy, q_val, key_val))
    return state1, metrics, (m_val, _eval_cost_returns(learner, errors_val))


def eval_round(learner: Learner, hyper: Hyper, eparams: P.EpisodeParams, state: TrainState, q: jax.Array,
               key: jax.Array, greedy: bool | jax.Array = False) -> tuple[RoundMetrics, jax.Array]:
    """Episodes ``q`` run by the state's policy without learning (sampled, or with ``greedy`` ``[]`` bool
    greedily), their noise from ``key`` (never the state's): the metrics and every decision's discounted cost return (the long-term cost of Fig. 9; the
    last ``5 / (1 - gamma)`` decisions left out when the episode is long enough, their sums being cut
    short by its end)."""
    _, m, errors = _rollout(learner, hyper, eparams, state, q, key, False, greedy)
    return m, _eval_cost_returns(learner, errors)


def _eval_cost_returns(learner: Learner, errors: jax.Array) -> jax.Array:
    d = learner.system.decide_every
    n_dec = errors.shape[1] // d
    tail = int(5.0 / (1.0 - learner.program.gamma))
    return cost_returns(errors, learner.program.gamma, d, tail if n_dec > 4 * tail else 0)


def cost_returns(errors: jax.Array, gamma: float, decide_every: int = 1, drop_tail: int = 0) -> jax.Array:
    """The long-term cost ``Q_c(t) = sum_k gamma^k c(t + k)`` at every decision of episodes ``errors [E, T]``
    (``c`` the per-decision mean error), by a reverse scan truncated at the episode's end; the last
    ``drop_tail`` decisions, whose sums the end cuts short, are left out. Returns ``[E * (T / d - drop_tail)]``."""
    e_n = errors.shape[0]
    c = errors.reshape(e_n, -1, decide_every).mean(axis=-1).T  # [T/d, E]
    _, ret = rl.gae(c, jnp.zeros_like(c), jnp.zeros((e_n,), c.dtype), gamma, 1.0)
    return ret[: ret.shape[0] - drop_tail].T.reshape(-1)
