"""C-PPO (paper section III, Algorithm 1; DESIGN.md section 4): the learned scheduler and its training.

The policy is one more :class:`xsys_jax.system.scheduling.Scheduler`: at every decision slot it reads the state
``s_t = {tau(t), J(tau(t))}`` of the scheduled joints (min-max normalised to (0, 1) with bounds fitted on
training trajectories and stored with the policy; optional extra features behind flags), samples each
joint's send bit and horizon bin from :func:`xsys_jax.learn.rl.policy_apply` and hands the pipeline an
:class:`~xsys_jax.system.scheduling.Action`.

Training, per seed (everything below is one pure function, jitted once and ``vmap``ped over seeds):

* a **round** draws ``parallel_episodes`` fresh trajectories of the real arm and rolls them out through
  the pipeline in ``episode_ms / segment_ms`` segments; after each segment comes one **update**;
* an update recomputes the states the policy saw, the critics' values and the behaviour policy's
  log-probabilities, GAE of reward and cost (one :func:`xsys_jax.learn.rl.gae` for both), the cost returns
  ``Q_c`` and their CVaR by Rockafellar-Uryasev (``K`` subgradient steps on ``v`` from its previous
  value, :func:`xsys_jax.learn.rl.cvar_update`), then ``update_epochs`` passes of minibatches of PPO: the CRPO
  switch (reward objective while the constrained statistic is within ``Gamma_c / (1 - gamma)``, else
  the cost objective), or PPO-Lagrangian, or unconstrained PPO;
* the Python loop around the jitted round logs one ``/train`` message per update to each seed's MCAP and
  draws the progress bar.

The critics predict in per-slot units: ``V = (1 / (1 - gamma)) net(s)``, so their targets are O(1)
for both reward (in [0, 1] per slot) and cost.

Transitions are the decision slots (``system.decide_every``); with ``decide_every > 1`` the reward and
the cost of a transition are the means over its slots. The states of a segment depend only on the real
arm (and, for the extra features, on the sends), so they are recomputed after the rollout rather than
carried through it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.system import kinematics, kpi, pipeline as P, scheduling, twin
from xsys_jax import logs, optim, sharding
from xsys_jax.learn import rl
from xsys_jax.fileio import open_npz, write_npz_atomic
from xsys_jax.config import Config, ConfigError, LearnConfig, SystemConfig, to_dict
from xsys_jax.trajectories import sources

__all__ = [
    "VARIANTS",
    "variant_config",
    "Hyper",
    "PolicyParams",
    "SchedState",
    "TrainState",
    "Learner",
    "policy_config",
    "state_features",
    "policy_scheduler",
    "make_learner",
    "train",
    "save_policy",
    "load_policy",
]

VARIANTS: dict[str, dict[str, Any]] = {
    "cppo": {},
    "w2b": {"two_branch": False},
    "wjm": {"use_jacobian": False},
    "wcvar": {"constraint": "mean"},
    "wdk": {"two_branch": False, "use_jacobian": False, "constraint": "mean"},
    "ppo_lagrangian": {"algorithm": "lagrangian"},
    "ppo": {"algorithm": "ppo"},
    "cppo_paper_state": {"feature_since_last": False, "feature_deviation": False, "feature_extrapolation": False},
}
"""The paper's ablations (section IV-B), the peers, and C-PPO on the paper's state alone (angles and
Jacobian, without the send-state features that every other variant has), as changes to :class:`LearnConfig`."""


def variant_config(cfg: Config, name: str) -> Config:
    """``cfg`` with the learner changes of variant ``name`` (one of :data:`VARIANTS`)."""
    if name not in VARIANTS:
        raise ConfigError(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    return cfg.replace(learn=dataclasses.replace(cfg.learn, **VARIANTS[name]))


# ----------------------------------------------------------------------------------------- the policy


class Hyper(NamedTuple):
    """The continuous hyperparameters, array leaves that may be ``vmap``ped (float32 scalars).

    Attributes: gamma_c (per-slot error budget); beta (step of v); lr_actor, lr_reward_critic,
    lr_cost_critic; entropy_coef; lagrange_lr; cvar_smoothing (rho of the statistic's moving average);
    horizon_entropy_coef; target_kl (0: no early stopping); horizon_lr_scale (the horizon branch's step
    as a fraction of the policy's); constraint_margin (the learner's target is ``(1 - margin)`` budget);
    cost_lr_scale (CRPO's cost steps' policy step as a multiple of its reward steps')."""

    gamma_c: jax.Array
    beta: jax.Array
    lr_actor: jax.Array
    lr_reward_critic: jax.Array
    lr_cost_critic: jax.Array
    entropy_coef: jax.Array
    lagrange_lr: jax.Array
    cvar_smoothing: jax.Array
    horizon_entropy_coef: jax.Array
    target_kl: jax.Array
    horizon_lr_scale: jax.Array
    constraint_margin: jax.Array
    cost_lr_scale: jax.Array

    @staticmethod
    def of(lcfg: LearnConfig) -> "Hyper":
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        return Hyper(f(lcfg.gamma_c), f(lcfg.cvar_step_size), f(lcfg.lr_actor), f(lcfg.lr_reward_critic),
                     f(lcfg.lr_cost_critic), f(lcfg.entropy_coef), f(lcfg.lagrange_lr),
                     f(lcfg.cvar_smoothing), f(lcfg.horizon_entropy_coef), f(lcfg.target_kl),
                     f(lcfg.horizon_lr_scale), f(lcfg.constraint_margin), f(lcfg.cost_lr_scale))


class PolicyParams(NamedTuple):
    """The scheduler's parameters. Attributes: net (:func:`rl.policy_init` pytree); bounds
    (:class:`rl.MinMax` of the base state, ``[I]`` angles then ``[6 I]`` Jacobian entries if used)."""

    net: Any
    bounds: rl.MinMax


class SchedState(NamedTuple):
    """The policy scheduler's state per episode. Attributes: last_slot ``[I]`` int32, the slot of each
    joint's last packet (-1: none yet); last_value ``[I]`` (rad), its value (the initial pose if none);
    horizon ``[I]`` int32, the horizon z sent with each joint's last packet (slots); prev_slot, prev_value
    ``[I]``: the packet before the last (-1 / the initial pose if none)."""

    last_slot: jax.Array
    last_value: jax.Array
    horizon: jax.Array
    prev_slot: jax.Array
    prev_value: jax.Array


def base_dim(num_joints: int, use_jacobian: bool) -> int:
    return num_joints * (7 if use_jacobian else 1)


def state_dim(lcfg: LearnConfig, num_joints: int) -> int:
    extra = num_joints * (int(lcfg.feature_since_last) + int(lcfg.feature_deviation) + int(lcfg.feature_extrapolation))
    return base_dim(num_joints, lcfg.use_jacobian) + extra


def policy_config(lcfg: LearnConfig, scfg: SystemConfig) -> rl.PolicyConfig:
    h = lcfg.hidden
    return rl.PolicyConfig(state_dim=state_dim(lcfg, scfg.num_joints), num_joints=scfg.num_joints,
                           num_bins=lcfg.horizon_bins, hidden=(h, h), branch_hidden=h, two_branch=lcfg.two_branch)


def raw_state(q: jax.Array, jac: Any, num_joints: int, use_jacobian: bool) -> jax.Array:
    """The un-normalised base state ``[..., D_base]``: ``q [..., 7]`` -> joints 1..I, then the Jacobian's
    columns of those joints ``jac [..., 6, 7]`` (row-major ``6 x I``)."""
    parts = [q[..., :num_joints]]
    if use_jacobian:
        parts.append(jac[..., :, :num_joints].reshape(jac.shape[:-2] + (6 * num_joints,)))
    return jnp.concatenate(parts, axis=-1).astype(jnp.float32)


def state_features(lcfg: LearnConfig, h: int, bounds: rl.MinMax, q: jax.Array, jac: Any, t: jax.Array,
                   st: SchedState) -> jax.Array:
    """The policy's input ``[..., D]`` in (0, 1): the min-max normalised base state, then (flags) the
    slots since each joint's last packet over ``H`` (1 when none, clipped) and each joint's deviation
    from its last sent value, ``0.5 + 0.5 clip(dev / scale, -1, 1)``."""
    n_j = st.last_slot.shape[-1]
    parts = [rl.minmax_apply(bounds, raw_state(q, jac, n_j, lcfg.use_jacobian))]
    if lcfg.feature_since_last:
        age = (t[..., None] - st.last_slot).astype(jnp.float32) / float(h)
        parts.append(jnp.where(st.last_slot < 0, 1.0, jnp.clip(age, 0.0, 1.0)))
    if lcfg.feature_deviation:
        dev = (q[..., :n_j] - st.last_value) / lcfg.deviation_scale_rad
        parts.append(0.5 + 0.5 * jnp.clip(dev, -1.0, 1.0))
    if lcfg.feature_extrapolation:
        dev = (q[..., :n_j] - sent_extrapolation(st, t)) / lcfg.deviation_scale_rad
        parts.append(0.5 + 0.5 * jnp.clip(dev, -1.0, 1.0))
    return jnp.concatenate(parts, axis=-1)


def sent_extrapolation(st: SchedState, t: jax.Array) -> jax.Array:
    """``[..., I]``: the line through each joint's last two sent samples at slot ``t`` (the last sample
    if only one, the initial pose if none), what a server extrapolating linearly would show."""
    has2 = st.prev_slot >= 0
    gap = jnp.maximum(st.last_slot - st.prev_slot, 1).astype(jnp.float32)
    slope = jnp.where(has2, (st.last_value - st.prev_value) / gap, 0.0)
    age = (t[..., None] - jnp.maximum(st.last_slot, 0)).astype(jnp.float32)
    return st.last_value + slope * age


def _advance(st: SchedState, send: jax.Array, t: jax.Array, q: jax.Array, horizon: jax.Array) -> SchedState:
    """The state after a decision: ``horizon [I]`` is the one in force after it (new where sent)."""
    n_j = st.last_slot.shape[-1]
    tt = jnp.broadcast_to(t.astype(jnp.int32)[..., None], send.shape)
    return SchedState(jnp.where(send, tt, st.last_slot), jnp.where(send, q[..., :n_j].astype(jnp.float32), st.last_value),
                      horizon.astype(jnp.int32), jnp.where(send, st.last_slot, st.prev_slot),
                      jnp.where(send, st.last_value, st.prev_value))


@functools.lru_cache(maxsize=None)
def policy_scheduler(lcfg: LearnConfig, scfg: SystemConfig, greedy: bool = False) -> scheduling.Scheduler:
    """The policy as a :class:`~xsys_jax.system.scheduling.Scheduler` (params: :class:`PolicyParams`). With
    ``greedy`` it sends where ``p > 0.5`` and takes the most likely horizon bin instead of sampling.
    Cached, so that equal configs give the same (hashable) pipeline and the compiled program is reused."""
    pcfg = policy_config(lcfg, scfg)
    n_j, h = scfg.num_joints, scfg.h

    b0 = initial_horizon_bin(lcfg, scfg)
    z0 = 1 if b0 is None else int(rl.bin_to_horizon(jnp.asarray(b0), pcfg.num_bins, h))

    def init(params: PolicyParams, q0):
        none = jnp.full((n_j,), -1, jnp.int32)
        q0 = q0[:n_j].astype(jnp.float32)
        return SchedState(none, q0, jnp.full((n_j,), z0, jnp.int32), none, q0)

    def act(params: PolicyParams, st: SchedState, obs: scheduling.Observation, key):
        s = state_features(lcfg, h, params.bounds, obs.q, obs.jac, obs.t, st)
        send_logits, horizon_logits = rl.policy_apply(params.net, pcfg, s)
        if greedy:
            send, b = send_logits > 0, jnp.argmax(horizon_logits, axis=-1).astype(jnp.int32)
        else:
            send, b = rl.sample_action(key, send_logits, horizon_logits)
        z = rl.bin_to_horizon(b, pcfg.num_bins, h)
        if lcfg.horizon_with_packet:  # z travels with the packet: a joint that does not send keeps its z
            z = jnp.where(send, z, st.horizon)
        return scheduling.Action(send, z), _advance(st, send, obs.t, obs.q, z)

    return scheduling.Scheduler("cppo_greedy" if greedy else "cppo", init, act)


def init_policy(key: jax.Array, pcfg: rl.PolicyConfig, bounds: rl.MinMax, send_prob: float,
                horizon_bin: int | None = None, horizon_logit: float = 0.0) -> PolicyParams:
    """Fresh policy params. The output kernels are near zero, so the biases set the untrained policy:
    it sends with probability ``send_prob`` and favours ``horizon_bin`` (None: uniform) by ``horizon_logit``."""
    net = rl.policy_init(key, pcfg)
    n_j, n_b = pcfg.num_joints, pcfg.num_bins
    send_b = jnp.full((n_j,), math.log(send_prob / (1.0 - send_prob)), jnp.float32)
    hor_b = jnp.zeros((n_j, n_b), jnp.float32)
    if horizon_bin is not None:
        hor_b = hor_b.at[:, horizon_bin].set(horizon_logit)
    if pcfg.two_branch:
        net["send"][-1]["b"] = send_b
        net["horizon"][-1]["b"] = hor_b.reshape(-1)
    else:
        net["mlp"][-1]["b"] = jnp.concatenate([send_b, hor_b.reshape(-1)])
    return PolicyParams(net, bounds)


def initial_horizon_bin(lcfg: LearnConfig, scfg: SystemConfig) -> int | None:
    """The horizon bin nearest ``init_horizon_ms`` (None for a uniform start)."""
    if lcfg.init_horizon_ms <= 0:
        return None
    z = scfg.slots(lcfg.init_horizon_ms)
    grid = np.asarray(rl.bin_to_horizon(jnp.arange(lcfg.horizon_bins), lcfg.horizon_bins, scfg.h))
    return int(np.argmin(np.abs(grid - z)))


# ------------------------------------------------------------------------------------------- learning


class TrainState(NamedTuple):
    """One seed's learner. Attributes: policy (:class:`PolicyParams`); critic_r, critic_c (value nets);
    opt_policy, opt_r, opt_c (Adam states); v (the CVaR threshold, []); lam (the Lagrange multiplier,
    []); key; updates (int32 [], updates done); statistic (the constraint statistic's moving average, [],
    ``LearnConfig.cvar_smoothing``; meaningful once ``updates > 0``); pool (``[cvar_pool, M]``, the last
    updates' cost-return samples, a ring indexed by ``updates``; ``None`` when ``cvar_pool = 1``)."""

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
    statistic: jax.Array
    pool: Any = None


class Segment(NamedTuple):
    """One segment's transitions of ``E`` episodes and ``L`` decisions. Attributes: states ``[E, L, D]``;
    send ``[E, L, I]`` bool; bins ``[E, L, I]`` int32; reward, cost ``[E, L]``; boot ``[E, D]`` (the
    state after the segment); reward_joint, cost_joint ``[E, L, I]``, their shares per joint
    (``LearnConfig.joint_credit``; ``None`` without it), which sum to reward and cost."""

    states: jax.Array
    send: jax.Array
    bins: jax.Array
    reward: jax.Array
    cost: jax.Array
    boot: jax.Array
    reward_joint: jax.Array | None = None
    cost_joint: jax.Array | None = None


class RoundCarry(NamedTuple):
    """The carry of a round's scan over segments. Attributes: state (:class:`TrainState`); episodes
    (:class:`pipeline.Carry`, batched ``[E]``)."""

    state: TrainState
    episodes: P.Carry


# the learn fields that reach the compiled programs only as :class:`Hyper` array leaves
_LEARN_DEFAULTS = LearnConfig()
HYPER_FIELDS = ("gamma_c", "cvar_step_size", "lr_actor", "lr_reward_critic", "lr_cost_critic", "entropy_coef",
                "lagrange_lr", "cvar_smoothing", "horizon_entropy_coef", "target_kl", "horizon_lr_scale",
                "constraint_margin", "cost_lr_scale")


# learn fields only the driver reads (how long, how many runs, how evaluated) and those passed as Hyper
# leaves: learners that differ in these alone compare equal, so that they share their compiled programs
def _program_learn(lcfg: LearnConfig) -> LearnConfig:
    """``lcfg`` with the fields only the driver reads, and the :data:`HYPER_FIELDS`, set to fixed values."""
    fixed = {f: getattr(_LEARN_DEFAULTS, f) for f in HYPER_FIELDS}
    return dataclasses.replace(lcfg, episodes=lcfg.parallel_episodes, seeds=1, eval_episodes=0, select_episodes=0,
                               select_every=1, select_margin=0.0, select_confidence=0.0, select_confirm=0,
                               devices=0, **fixed)


@dataclasses.dataclass(frozen=True, eq=False)
class Learner:
    """Everything static of a training run (hashable): the config, the pipeline, the policy's shape.

    Attributes: cfg; pipe (:class:`pipeline.Pipeline`, the policy as its scheduler); pcfg
    (:class:`rl.PolicyConfig`); segment (slots per segment); backend (kinematics). Two learners are equal
    when they differ at most in the driver's fields (``episodes``, ``seeds``, evaluation, selection,
    devices) and the :data:`HYPER_FIELDS`, which the compiled programs never read from the config."""

    cfg: Config
    pipe: P.Pipeline
    pcfg: rl.PolicyConfig
    segment: int
    backend: str

    def _key(self):
        cfg = self.cfg
        rest = tuple(getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name != "learn")
        return (rest, _program_learn(cfg.learn), self.pipe, self.pcfg, self.segment, self.backend)

    def __eq__(self, other):
        return isinstance(other, Learner) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    @property
    def lcfg(self) -> LearnConfig:
        return self.cfg.learn

    @property
    def num_segments(self) -> int:
        return self.pipe.num_slots // self.segment

    @property
    def decisions(self) -> int:
        return self.segment // self.cfg.system.decide_every


def _predictor(lcfg: LearnConfig):
    if lcfg.predictor == "attention":
        from xsys_jax.predictor.load import load_predictor

        return load_predictor()
    return lcfg.predictor, ()


@functools.lru_cache(maxsize=8)
def _cached_predictor(lcfg_predictor: str):
    return _predictor(dataclasses.replace(LearnConfig(), predictor=lcfg_predictor))


def make_learner(cfg: Config) -> tuple[Learner, Any]:
    """``(Learner, predictor params)`` for a config."""
    cfg.check_learner()
    scfg, lcfg = cfg.system, cfg.learn
    seg = scfg.slots(lcfg.segment_ms)
    if seg % scfg.decide_every:
        raise ConfigError(f"learn.segment_ms={lcfg.segment_ms}: a segment must hold a whole number of decisions "
                          f"(system.decide_every={scfg.decide_every})")
    predictor, pred_params = _cached_predictor(lcfg.predictor)
    backend = kinematics.default_backend() if cfg.kinematics_backend == "auto" else cfg.kinematics_backend
    pipe = P.Pipeline.build(scfg, predictor=predictor, scheduler=policy_scheduler(_program_learn(lcfg), scfg),
                        backend=backend)
    return Learner(cfg, pipe, policy_config(lcfg, scfg), seg, backend), pred_params


def _adam(lr, max_norm: float):
    return optim.adam_with_clipping(lr, max_norm)


def fit_bounds(learner: Learner, q: jax.Array) -> rl.MinMax:
    """Min-max bounds of the base state over trajectories ``q [..., T, 7]`` (every 10th slot)."""
    lcfg, n_j = learner.lcfg, learner.cfg.system.num_joints
    sub = q[..., ::10, :]
    kin = kinematics.along_trajectory(sub, backend=learner.backend, with_jacobian=lcfg.use_jacobian)
    return rl.minmax_fit(raw_state(sub, kin.jac, n_j, lcfg.use_jacobian))


def _small_head(critic, scale: float = 0.01):
    last = dict(critic["mlp"][-1])
    last["w"] = last["w"] * scale
    return {"mlp": critic["mlp"][:-1] + [last]}


def init_state(learner: Learner, key: jax.Array, bounds: rl.MinMax) -> TrainState:
    """A fresh learner for one seed (``key``)."""
    lcfg = learner.lcfg
    key_pi, key_r, key_c, key_run = jax.random.split(key, 4)
    policy = init_policy(key_pi, learner.pcfg, bounds, lcfg.init_send_prob,
                         initial_horizon_bin(lcfg, learner.cfg.system), lcfg.init_horizon_logit)
    hidden = (lcfg.hidden, lcfg.hidden)
    # The critics' outputs are scaled by 1 / (1 - gamma): start them near zero, or an untrained critic's
    # O(1) outputs would become O(100) values and swamp the GAE returns (and the CVaR of Q_c) at first.
    outputs = learner.cfg.system.num_joints if lcfg.joint_credit else 1  # one value per joint
    critic_r, critic_c = (_small_head(rl.value_init(k, learner.pcfg.state_dim, hidden, outputs)) for k in (key_r, key_c))
    opt = _adam(1.0, lcfg.max_grad_norm)  # the state does not depend on the learning rate
    pool = None
    if lcfg.cvar_pool > 1:
        pool = jnp.zeros((lcfg.cvar_pool, constraint_samples(lcfg, lcfg.parallel_episodes, learner.decisions)), jnp.float32)
    return TrainState(policy, critic_r, critic_c, opt.init(policy.net), opt.init(critic_r), opt.init(critic_c),
                      jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32), key_run, jnp.zeros((), jnp.int32),
                      jnp.zeros((), jnp.float32), pool)


def _skipped(lcfg: LearnConfig, l: int) -> int:
    """Decisions at a segment's end whose Monte Carlo cost returns are left out (``cvar_skip_end``)."""
    return min(int(round(lcfg.cvar_skip_end / (1.0 - lcfg.gamma))), l // 2)


def constraint_samples(lcfg: LearnConfig, e: int, l: int) -> int:
    """How many cost-return samples one update of ``e`` episodes x ``l`` decisions gives the statistic."""
    return e * (l - _skipped(lcfg, l) if lcfg.cvar_returns == "monte_carlo" else l)


def _segment_inputs(learner: Learner, q: jax.Array, start: jax.Array) -> tuple[P.SlotInput, jax.Array, Any]:
    """Slot inputs of one segment of one episode ``q [T, 7]`` from slot ``start`` (traced), and the state
    inputs of the slot after it (``q [7]``, ``jac [6, 7]`` or ``()``; the last slot for the last segment)."""
    pipe, n = learner.pipe, learner.segment
    idx = jnp.minimum(start + jnp.arange(n + 1), pipe.num_slots - 1)
    qs = q[idx]
    kin = kinematics.along_trajectory(qs, backend=learner.backend,
                                      with_jacobian=learner.lcfg.use_jacobian or learner.lcfg.joint_credit)
    mask = jnp.asarray(twin.refresh_mask(pipe.cfg, pipe.num_slots))
    jac = kin.jac[:n] if kin.jac is not None else ()
    inputs = P.SlotInput(start + jnp.arange(n, dtype=jnp.int32), mask[idx[:n]], qs[:n], kin.pos[:n], kin.quat[:n], jac)
    return inputs, qs[n], (kin.jac[n] if kin.jac is not None else ())


def _decision_view(learner: Learner, x: jax.Array) -> jax.Array:
    """``[E, L_slots, ...]`` -> the decision slots ``[E, L, ...]``."""
    return x[:, :: learner.cfg.system.decide_every]


def _block_mean(learner: Learner, x: jax.Array) -> jax.Array:
    """``[E, L_slots, ...]`` -> per-decision means ``[E, L, ...]``."""
    d = learner.cfg.system.decide_every
    return x.reshape((x.shape[0], -1, d) + x.shape[2:]).mean(axis=2)


def joint_shares(e: jax.Array, q: jax.Array, theta: jax.Array, jac: jax.Array, omega_pos: float,
                 omega_rot: float) -> jax.Array:
    """The pose error ``e [...]`` apportioned to the joints, ``[..., I]`` (summing to ``e``): by their
    first-order shares ``w_i = |q_i - theta_i| (omega_pos ||J_p[:, i]|| + omega_rot ||J_r[:, i]|| / 2)``,
    with ``q [..., >= I]`` the arm, ``theta [..., I]`` the twin and ``jac [..., 6, >= I]`` the arm's
    Jacobian (linear rows first). The quaternion distance of a small rotation by angle ``phi`` is about
    ``phi / 2``, hence the half. Equal shares where every ``w_i`` is 0."""
    n_j = theta.shape[-1]
    col_p = jnp.linalg.norm(jac[..., :3, :n_j], axis=-2)
    col_r = jnp.linalg.norm(jac[..., 3:, :n_j], axis=-2)
    w = jnp.abs(q[..., :n_j] - theta) * (omega_pos * col_p + 0.5 * omega_rot * col_r)
    total = jnp.sum(w, axis=-1, keepdims=True)
    share = jnp.where(total > 0, w / jnp.where(total > 0, total, 1.0), 1.0 / n_j)
    return e[..., None] * share


def collect(learner: Learner, policy: PolicyParams, eparams: P.EpisodeParams, keys: jax.Array, q: jax.Array,
            carry: P.Carry, start: jax.Array) -> tuple[P.Carry, Segment, P.SlotOutput]:
    """Roll ``E`` episodes through one segment: ``keys [E]``, ``q [E, T, 7]``, ``carry`` batched ``[E]``.
    Returns the new carry, the :class:`Segment` of transitions and the raw per-slot outputs ``[E, L]``."""
    lcfg, scfg = learner.lcfg, learner.cfg.system
    h = scfg.h
    eparams = eparams._replace(scheduler=policy)

    def one(key, qe, c):
        inputs, q_next, jac_next = _segment_inputs(learner, qe, start)
        sched0 = c.sched
        # segments start at multiples of their length
        aligned = learner.segment % scfg.predict_every == 0
        c, out = P.rollout(learner.pipe, eparams, key, qe[0], c, inputs, aligned)
        # The scheduler states before each decision, recomputed from the sends.
        dec_t = inputs.t[:: scfg.decide_every]
        dec_q = inputs.q[:: scfg.decide_every]
        dec_send = out.send[:: scfg.decide_every]

        def before(st, xs):
            t, qq, send, z = xs
            return _advance(st, send, t, qq, z), st

        dec_z = out.horizon[:: scfg.decide_every]
        st_end, sts = jax.lax.scan(before, sched0, (dec_t, dec_q, dec_send, dec_z))
        dec_jac = inputs.jac[:: scfg.decide_every] if lcfg.use_jacobian else None
        states = state_features(lcfg, h, policy.bounds, dec_q, dec_jac, dec_t, sts)
        t_next = start + learner.segment
        boot = state_features(lcfg, h, policy.bounds, q_next, jac_next if lcfg.use_jacobian else None, t_next, st_end)
        bins = rl.horizon_to_bin(out.horizon[:: scfg.decide_every], learner.pcfg.num_bins, h)
        shares = (joint_shares(out.e, inputs.q, out.theta, inputs.jac, scfg.omega_pos, scfg.omega_rot)
                  if lcfg.joint_credit else None)
        return c, (states, dec_send, bins, boot, shares), out

    carry, (states, send, bins, boot, shares), out = jax.vmap(one)(keys, q, carry)
    seg = Segment(states, send, bins, _block_mean(learner, out.r), _block_mean(learner, out.e), boot)
    if lcfg.joint_credit:  # r = sum_i (1 - x_i) / I splits exactly
        n_j = scfg.num_joints
        seg = seg._replace(reward_joint=_block_mean(learner, (1.0 - out.send.astype(jnp.float32)) / n_j),
                           cost_joint=_block_mean(learner, shares))
    return carry, seg, out


class UpdateMetrics(NamedTuple):
    """Per update (scalars): cvar (of the cost returns, at the new v); mean_cost_return; v; lam;
    constraint_ok (1: the statistic within the budget); loss_policy, loss_reward_critic,
    loss_cost_critic, entropy, approx_kl, clip_frac (means over minibatches); statistic (what the learner
    acted on: the CVaR or the mean of Q_c, smoothed over updates by ``cvar_smoothing``)."""

    cvar: jax.Array
    mean_cost_return: jax.Array
    v: jax.Array
    lam: jax.Array
    constraint_ok: jax.Array
    loss_policy: jax.Array
    loss_reward_critic: jax.Array
    loss_cost_critic: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_frac: jax.Array
    statistic: jax.Array


def update(learner: Learner, hyper: Hyper, state: TrainState, seg: Segment) -> tuple[TrainState, UpdateMetrics]:
    """One update of Algorithm 1 on a segment's transitions (``E x L`` of them)."""
    return update_step(learner.lcfg, learner.pcfg, hyper, state, seg)


def update_step(lcfg: LearnConfig, pcfg: rl.PolicyConfig, hyper: Hyper, state: TrainState,
                seg: Segment) -> tuple[TrainState, UpdateMetrics]:
    """:func:`update` on any batch of transitions (the learner needs no pipeline: the probe tests use it)."""
    gamma = lcfg.gamma
    scale = 1.0 / (1.0 - gamma)
    e, l = seg.reward.shape

    jc = lcfg.joint_credit  # per joint: the critics' values, GAE, advantages and targets carry a trailing [I]
    values_r = rl.value_apply(state.critic_r, seg.states) * scale  # [E, L] ([E, L, I] with joint credit)
    values_c = rl.value_apply(state.critic_c, seg.states) * scale
    boot_r = rl.value_apply(state.critic_r, seg.boot) * scale
    boot_c = rl.value_apply(state.critic_c, seg.boot) * scale
    tm = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  [E, L, ...] <-> [L, E, ...]
    reward, cost = (seg.reward_joint, seg.cost_joint) if jc else (seg.reward, seg.cost)
    adv_r, ret_r = rl.gae(tm(reward), tm(values_r), boot_r, gamma, lcfg.gae_lambda)  # [L, E(, I)]
    adv_c, ret_c = rl.gae(tm(cost), tm(values_c), boot_c, gamma, lcfg.gae_lambda)
    v_c_total, boot_c_total = (values_c.sum(-1), boot_c.sum(-1)) if jc else (values_c, boot_c)
    _, mc_c = rl.gae(seg.cost.T, v_c_total.T, boot_c_total, gamma, 1.0)  # [L, E] Q_c(t): V_c only past the segment
    if lcfg.cvar_returns == "monte_carlo":  # Q_c(t) as evaluated: discounted sums, V_c only past the segment
        q_c = mc_c[: l - _skipped(lcfg, l)].reshape(-1)  # the end's returns are mostly bootstrap: left out
    else:  # the critic's lambda-returns: their tail is shrunk towards V_c's mean
        q_c = (ret_c.sum(-1) if jc else ret_c).reshape(-1)
    alpha = lcfg.cvar_tail
    pool, samples = state.pool, q_c
    if lcfg.cvar_pool > 1:  # the last cvar_pool updates' samples together; the first update fills the pool
        if pool is None or pool.shape != (lcfg.cvar_pool, q_c.shape[0]):
            raise ValueError(f"learn.cvar_pool={lcfg.cvar_pool}: the state's pool must be [{lcfg.cvar_pool}, "
                             f"{q_c.shape[0]}], got {None if pool is None else pool.shape}")
        pool = jnp.where(state.updates == 0, jnp.broadcast_to(q_c, pool.shape),
                         pool.at[state.updates % lcfg.cvar_pool].set(q_c))
        samples = pool.reshape(-1)
    v, cvar = rl.cvar_update(state.v, samples, alpha, hyper.beta, lcfg.cvar_steps)
    budget = hyper.gamma_c / (1.0 - gamma)
    target = budget * (1.0 - hyper.constraint_margin)
    statistic = smoothed_statistic(state.statistic, cvar if lcfg.constraint == "cvar" else jnp.mean(samples),
                                   hyper.cvar_smoothing, state.updates == 0)

    flat = lambda x: x.reshape((e * l,) + x.shape[2:])  # noqa: E731  [E, L, ...] -> [N, ...]
    states, send, bins = flat(seg.states), flat(seg.send), flat(seg.bins)
    adv_r, adv_c = flat(tm(adv_r)), flat(tm(adv_c))  # [N(, I)]
    # The CVaR's gradient is the mean cost's gradient over the tail {Q_c >= v}: the other transitions'
    # cost advantages get weight 0 (Rockafellar-Uryasev: d/dtheta E[(Q_c - v)+] at the current v).
    use_tail = lcfg.cvar_gradient == "tail" and lcfg.constraint == "cvar"
    tail = (mc_c.T.reshape(-1) >= v).astype(adv_c.dtype) if use_tail else None
    if use_tail and jc:
        tail = jnp.broadcast_to(tail[:, None], adv_c.shape)
    tgt_r, tgt_c = flat(tm(ret_r)) / scale, flat(tm(ret_c)) / scale
    send_l, hor_l = rl.policy_apply(state.policy.net, pcfg, states)
    hws = lcfg.horizon_with_packet
    # with joint credit every joint's factor of the policy has its own ratio (log-probabilities [N, I])
    log_prob = rl.joint_log_probs if jc else rl.action_log_prob
    log_prob_send = rl.send_log_probs if jc else rl.send_log_prob
    logp_old = log_prob(send_l, hor_l, send, bins, hws)
    sends_only = lcfg.reward_ratio_sends_only
    logp_send_old = log_prob_send(send_l, send) if sends_only else None

    n = e * l
    mb = min(lcfg.minibatch, n)
    n_mb = n // mb if lcfg.minibatches == 0 else min(lcfg.minibatches, n // mb)
    opt_pi = _adam(hyper.lr_actor, lcfg.max_grad_norm)
    opt_r = _adam(hyper.lr_reward_critic, lcfg.max_grad_norm)
    opt_c = _adam(hyper.lr_cost_critic, lcfg.max_grad_norm)
    lam = state.lam
    step_scale = jnp.where(statistic <= target, 1.0, hyper.cost_lr_scale)

    def policy_loss(net, idx):
        s_l, h_l = rl.policy_apply(net, pcfg, states[idx])
        logp = log_prob(s_l, h_l, send[idx], bins[idx], hws)
        # the reward side's ratio: over the sends alone (the reward does not depend on z), or the action's
        lr_new, lr_old = (log_prob_send(s_l, send[idx]), logp_send_old[idx]) if sends_only else (None, None)
        a_r, a_c = rl.normalise(adv_r[idx]), rl.normalise(adv_c[idx])
        if use_tail:
            a_c = rl.tail_advantages(adv_c[idx], tail[idx])
        if lcfg.algorithm == "cppo":
            loss, m = rl.crpo_policy_loss(logp, logp_old[idx], a_r, a_c, statistic, target, lcfg.clip_eps,
                                          lr_new, lr_old)
        elif lcfg.algorithm == "lagrangian":
            loss, m = rl.lagrangian_policy_loss(logp, logp_old[idx], a_r, a_c, lam, lcfg.clip_eps, lr_new, lr_old)
        else:
            lr_new, lr_old = (logp, logp_old[idx]) if lr_new is None else (lr_new, lr_old)
            loss = -rl.ppo_surrogate(lr_new, lr_old, a_r, lcfg.clip_eps)
            m = rl._ratio_metrics(logp, logp_old[idx], lcfg.clip_eps)
        if jc:  # the surrogates are means over joints too: summed over them as the whole action's are; the
            # diagnostics (and target_kl) are the whole action's
            loss = loss * logp.shape[-1]
            m = {**m, **rl.ratio_metrics(jnp.sum(logp, -1), jnp.sum(logp_old[idx], -1), lcfg.clip_eps)}
        ent = jnp.mean(rl.action_entropy(s_l, h_l, hws))
        bonus = hyper.entropy_coef * ent
        if sends_only and lcfg.algorithm != "ppo":
            # the horizons' entropy bonus is weighted like the cost term, the only one that trains them: a
            # CRPO reward step leaves the horizon branch alone altogether
            ent_send = jnp.mean(rl.send_entropy(s_l))
            w_cost = 1.0 - m["constraint_ok"] if lcfg.algorithm == "cppo" else lam / (1.0 + lam)
            bonus = hyper.entropy_coef * ent_send + hyper.horizon_entropy_coef * w_cost * (ent - ent_send)
        return loss - bonus, (ent, m["approx_kl"], m["clip_frac"])

    def critic_loss(net, idx, target):
        return rl.value_loss(rl.value_apply(net, states[idx]), target[idx])

    def minibatch(carry, idx):
        st, stopped = carry
        (lp, (ent, kl, cf)), g_pi = jax.value_and_grad(policy_loss, has_aux=True)(st.policy.net, idx)
        lr_, g_r = jax.value_and_grad(critic_loss)(st.critic_r, idx, tgt_r)
        lc_, g_c = jax.value_and_grad(critic_loss)(st.critic_c, idx, tgt_c)
        u_pi, o_pi = opt_pi.update(g_pi, st.opt_policy, st.policy.net)
        if lcfg.algorithm == "cppo":  # CRPO's cost steps may take a larger step than its reward steps
            u_pi = jax.tree_util.tree_map(lambda u: u * step_scale, u_pi)
        if pcfg.two_branch:  # Adam's step is scale-free in the gradient: the horizon branch's step is scaled
            u_pi = {**u_pi, "horizon": jax.tree_util.tree_map(lambda u: u * hyper.horizon_lr_scale, u_pi["horizon"])}
        u_r, o_r = opt_r.update(g_r, st.opt_r, st.critic_r)
        u_c, o_c = opt_c.update(g_c, st.opt_c, st.critic_c)
        # early stopping of the policy's epochs (as Stable-Baselines3): once this minibatch's approx. KL from
        # the behaviour policy passes 1.5 target_kl, the policy (and its Adam state) stays for the update
        stopped = stopped | ((hyper.target_kl > 0.0) & (kl > 1.5 * hyper.target_kl))
        keep = lambda old, new: jax.tree_util.tree_map(lambda a, b: jnp.where(stopped, a, b), old, new)  # noqa: E731
        st = st._replace(policy=st.policy._replace(net=keep(st.policy.net, optim.apply_updates(st.policy.net, u_pi))),
                         critic_r=optim.apply_updates(st.critic_r, u_r), critic_c=optim.apply_updates(st.critic_c, u_c),
                         opt_policy=keep(st.opt_policy, o_pi), opt_r=o_r, opt_c=o_c)
        return (st, stopped), jnp.stack([lp, lr_, lc_, ent, kl, cf])

    def epoch(carry, key):
        order = jax.random.permutation(key, n)[: n_mb * mb].reshape(n_mb, mb)
        return jax.lax.scan(minibatch, carry, order)

    key, key_epochs = jax.random.split(state.key)
    (state, _), ms = jax.lax.scan(epoch, (state._replace(key=key), jnp.zeros((), bool)),
                                  jax.random.split(key_epochs, lcfg.update_epochs))
    ms = jnp.mean(ms.reshape(-1, 6), axis=0)
    if lcfg.algorithm == "lagrangian":
        lam = rl.lagrange_update(state.lam, statistic, target, hyper.lagrange_lr)
    ok = statistic <= budget
    state = state._replace(v=v, lam=lam, updates=state.updates + 1, statistic=statistic, pool=pool)
    return state, UpdateMetrics(cvar, jnp.mean(q_c), v, lam, ok.astype(jnp.float32), ms[0], ms[1], ms[2], ms[3],
                                ms[4], ms[5], statistic)


def smoothed_statistic(previous: jax.Array, estimate: jax.Array, rho: jax.Array, first: jax.Array) -> jax.Array:
    """The constraint statistic the learner acts on: ``rho previous + (1 - rho) estimate``, or ``estimate``
    alone at the first update (``first``)."""
    return jnp.where(first, estimate, rho * previous + (1.0 - rho) * estimate)


class RoundMetrics(NamedTuple):
    """A round's metrics. Attributes: update (:class:`UpdateMetrics`, ``[S]`` per segment); packet_rate_hz,
    mean_error, error_cvar ``[E]`` per episode (error_cvar: CVaR_0.95 of e(t) over the episode's slots);
    segment_packet_rate_hz, segment_mean_error ``[S]`` (means over episodes); mean_horizon ``[I]``."""

    update: UpdateMetrics
    packet_rate_hz: jax.Array
    mean_error: jax.Array
    error_cvar: jax.Array
    segment_packet_rate_hz: jax.Array
    segment_mean_error: jax.Array
    mean_horizon: jax.Array


def run_round(learner: Learner, hyper: Hyper, eparams: P.EpisodeParams, state: TrainState, q: jax.Array,
              learn: bool = True) -> tuple[TrainState, RoundMetrics]:
    """One round for one seed: ``q [E, T, 7]`` episodes, rolled out segment by segment, with an update
    after each segment when ``learn`` (else the policy is only evaluated)."""
    state, metrics, _ = _round(learner, hyper, eparams, state, q, learn)
    return state, metrics


def _round(learner: Learner, hyper: Hyper, eparams: P.EpisodeParams, state: TrainState, q: jax.Array,
           learn: bool) -> tuple[TrainState, RoundMetrics, jax.Array]:
    e_n = q.shape[0]
    key, key_ep = jax.random.split(state.key)
    state = state._replace(key=key)
    keys = jax.random.split(key_ep, e_n)
    eparams_pi = eparams._replace(scheduler=state.policy)
    carry = jax.vmap(lambda qe: P.init_carry(learner.pipe, eparams_pi, qe[0]))(q)
    seg_s = learner.segment * learner.pipe.slot_s

    def body(rc: RoundCarry, j):
        start = (j * learner.segment).astype(jnp.int32)
        ep_carry, seg, out = collect(learner, rc.state.policy, eparams, keys, q, rc.episodes, start)
        if learn:
            st, um = update(learner, hyper, rc.state, seg)
        else:
            st, um = rc.state, jax.tree_util.tree_map(lambda _: jnp.zeros((), jnp.float32),
                                                      UpdateMetrics(*([0.0] * len(UpdateMetrics._fields))))
        rate = jnp.mean(jnp.sum(out.send, axis=(1, 2)).astype(jnp.float32)) / seg_s
        ys = (um, rate, jnp.mean(out.e), out.e, jnp.mean(out.horizon.astype(jnp.float32), axis=(0, 1)))
        return RoundCarry(st, ep_carry), ys

    rc, (um, rates, errs, e_all, hor) = jax.lax.scan(body, RoundCarry(state, carry), jnp.arange(learner.num_segments))
    errors = jnp.moveaxis(e_all, 0, 1).reshape(e_n, -1)  # [E, T]
    packets = jnp.sum(rc.episodes.packets, axis=-1).astype(jnp.float32)
    seconds = learner.pipe.num_slots * learner.pipe.slot_s
    level = learner.lcfg.cvar_level
    metrics = RoundMetrics(um, packets / seconds, jnp.mean(errors, axis=-1), kpi.cvar(errors, level), rates, errs,
                           jnp.mean(hor, axis=0))
    return rc.state, metrics, errors


# ------------------------------------------------------------------------------------------ the driver


@functools.lru_cache(maxsize=16)
def _round_program(learner: Learner):
    """The compiled round, vmapped over seeds (``hyper``, ``state``, ``q`` batched; cached per learner)."""
    return jax.jit(jax.vmap(functools.partial(run_round, learner), in_axes=(0, None, 0, 0)))


@functools.lru_cache(maxsize=16)
def _eval_program(learner: Learner):
    return jax.jit(jax.vmap(functools.partial(_eval_round, learner), in_axes=(0, None, 0, 0)))


def _trajectories(cfg: Config, key: jax.Array, batch: int) -> jax.Array:
    return sources.episodes(cfg, key, batch).q.astype(jnp.float32)


def save_policy(path: str | Path, policy: PolicyParams, cfg: Config, meta: dict | None = None) -> Path:
    """One ``.npz``: the policy's leaves with their key paths, the bounds and the full config as JSON;
    written to a temporary file and renamed."""
    path = Path(path)
    flat, _ = jax.tree_util.tree_flatten_with_path(policy)
    arrays = {f"leaf_{i:04d}": np.asarray(v) for i, (_, v) in enumerate(flat)}
    arrays["paths"] = np.array(json.dumps([jax.tree_util.keystr(k) for k, _ in flat]))
    arrays["config"] = np.array(json.dumps(to_dict(cfg), sort_keys=True))
    arrays["meta"] = np.array(json.dumps(meta or {}, sort_keys=True))
    return write_npz_atomic(path, arrays)


def load_policy(path: str | Path) -> tuple[PolicyParams, Config]:
    """Read a :func:`save_policy` file back: ``(PolicyParams, Config)``."""
    path = Path(path)
    data = open_npz(path, "policy checkpoint")
    with data:
        if "paths" not in data.files or "config" not in data.files:
            raise ValueError(f"{path} is not a policy checkpoint (keys {data.files})")
        cfg = _config_from_dict(json.loads(str(data["config"])))
        paths = json.loads(str(data["paths"]))
        leaves = [jnp.asarray(data[f"leaf_{i:04d}"]) for i in range(len(paths))]
    learner_pcfg = policy_config(cfg.learn, cfg.system)
    template = PolicyParams(rl.policy_init(jax.random.key(0), learner_pcfg),
                            rl.MinMax(jnp.zeros(base_dim(cfg.system.num_joints, cfg.learn.use_jacobian)),
                                      jnp.ones(base_dim(cfg.system.num_joints, cfg.learn.use_jacobian))))
    treedef = jax.tree_util.tree_structure(template)
    want = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_flatten_with_path(template)[0]]
    if want != paths:
        raise ValueError(f"{path}: the stored policy does not match its config")
    return jax.tree_util.tree_unflatten(treedef, leaves), cfg


def _config_from_dict(d: dict) -> Config:
    return Config().replace(**d)


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def train(cfg: Config, out: str | Path, variant: str = "cppo", seeds: int | None = None, progress: bool = True,
          command: str = "", hyper: Hyper | None = None, run_names: list[str] | None = None,
          run_seeds: list[int] | None = None, time_limit_s: float | None = None) -> dict:
    """Train runs of ``variant`` in one program, vmapped over runs, and evaluate each; one MCAP per run,
    ``OUT/<variant>/<run name>.mcap`` (default names ``seed<k>``), and the final policies beside them.

    By default the runs are ``seeds`` seeds (``learn.seeds``) with the config's hyperparameters. A sweep
    passes ``hyper`` with a leading run axis ``[n]`` (one :class:`Hyper` per run), ``run_names`` and
    ``run_seeds`` (the seed index of each run: equal seeds share their random numbers across points).
    With ``time_limit_s``, training stops after the first round that ends past that many seconds; the
    policies are then saved and evaluated as at the end (the summary's ``episodes`` says how far it got).
    Returns a summary."""
    from xsys_jax.progress import Progress

    cfg = variant_config(cfg, variant)
    lcfg = cfg.learn
    out = Path(out) / variant
    learner, pred_params = make_learner(cfg)
    e_n = lcfg.parallel_episodes
    rounds = lcfg.episodes // e_n
    if hyper is not None and jnp.ndim(hyper.gamma_c) == 1:
        n_seeds = int(hyper.gamma_c.shape[0])
        hyper_s = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), hyper)
    else:
        n_seeds = lcfg.seeds if seeds is None else int(seeds)
        one = Hyper.of(lcfg) if hyper is None else hyper
        hyper_s = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n_seeds,) + jnp.shape(a)), one)
    names = run_names or [f"seed{s}" for s in range(n_seeds)]
    seeds_of = list(run_seeds) if run_seeds is not None else list(range(n_seeds))
    if len(names) != n_seeds or len(seeds_of) != n_seeds:
        raise ValueError(f"train: {n_seeds} runs need as many run names and seeds (got {len(names)}, {len(seeds_of)})")
    eparams = P.EpisodeParams(P.system_params(cfg.system), (), pred_params)

    root = jax.random.key(cfg.seed)
    key_bounds, key_seeds = jax.random.split(root)
    bounds = fit_bounds(learner, _trajectories(cfg, key_bounds, min(8, e_n)))
    seed_keys = jax.random.split(key_seeds, max(seeds_of) + 1)[jnp.asarray(seeds_of)]
    states = jax.vmap(lambda k: init_state(learner, k, bounds))(seed_keys)

    mesh = sharding.run_mesh(n_seeds, lcfg.devices)
    if mesh.devices.size > 1:  # the runs split over the devices; jit partitions the vmapped program
        states, hyper_s, seed_keys = sharding.shard_runs((states, hyper_s, seed_keys), mesh)
        eparams = sharding.replicate(eparams, mesh)
    round_fn = _round_program(learner)
    traj_fn = _trajectory_program(cfg, e_n)

    gammas = np.asarray(hyper_s.gamma_c, float)
    hyper_host = _host(hyper_s)._asdict()
    writers = [logs.RunWriter(out / f"{names[s]}.mcap",
                              config=dict(to_dict(cfg), hyper={k: float(v[s]) for k, v in hyper_host.items()}),
                              metadata={"command": command, "variant": variant, "seed": str(seeds_of[s]),
                                        "device": jax.devices()[0].device_kind, "platform": jax.default_backend(),
                                        "devices": sharding.describe(mesh)})
               for s in range(n_seeds)]
    budgets = gammas / (1.0 - lcfg.gamma)
    budget = float(budgets[0])
    device = jax.devices()[0].device_kind
    seg_eps = 1.0 / learner.num_segments
    t0 = time.perf_counter()
    history = []
    episodes_done = 0
    bar = Progress(lcfg.episodes, f"train {variant}", unit="ep") if progress else None
    select = (Selection(learner, cfg, states.policy, eparams, hyper_s, seed_keys, budgets, e_n)
              if lcfg.select_episodes else None)
    try:
        for r in range(rounds):
            keys = jax.vmap(lambda k: jax.random.fold_in(k, r))(seed_keys)
            q = traj_fn(keys)
            states, m = round_fn(hyper_s, eparams, states, q)
            m = _host(m)
            for s in range(n_seeds):
                u = jax.tree_util.tree_map(lambda a: a[s], m.update)
                for j in range(learner.num_segments):
                    writers[s].write("/train", dict(
                        episode=(r + (j + 1) * seg_eps) * e_n, update=r * learner.num_segments + j + 1,
                        packet_rate_hz=float(m.segment_packet_rate_hz[s, j]), mean_error=float(m.segment_mean_error[s, j]),
                        cvar=float(u.cvar[j]), cvar_threshold=float(budgets[s]), v=float(u.v[j]), lam=float(u.lam[j]),
                        mean_cost_return=float(u.mean_cost_return[j]), constraint_ok=bool(u.constraint_ok[j] > 0.5),
                        loss_policy=float(u.loss_policy[j]), loss_reward_critic=float(u.loss_reward_critic[j]),
                        loss_cost_critic=float(u.loss_cost_critic[j]), entropy=float(u.entropy[j]),
                        approx_kl=float(u.approx_kl[j]), clip_frac=float(u.clip_frac[j]),
                        statistic=float(u.statistic[j]),
                    ))
                writers[s].write("/train/episodes", dict(
                    episode=(r + 1) * e_n, packet_rate_hz=float(np.mean(m.packet_rate_hz[s])),
                    mean_error=float(np.mean(m.mean_error[s])), error_cvar=float(np.mean(m.error_cvar[s])),
                    cvar=float(np.mean(m.update.cvar[s])), cvar_threshold=float(budgets[s]),
                    constraint_ok=bool(np.mean(m.update.cvar[s] if lcfg.constraint == "cvar"
                                               else m.update.mean_cost_return[s]) <= budgets[s]),
                    mean_horizon=m.mean_horizon[s].tolist(), wall_s=time.perf_counter() - t0, device=device,
                ))
                writers[s].flush()
            row = dict(packet_rate_hz=float(np.mean(m.packet_rate_hz)), mean_error=float(np.mean(m.mean_error)),
                       cvar=float(np.mean(m.update.cvar)))
            history.append(row)
            if bar is not None:
                bar.update(e_n, pkt_s=row["packet_rate_hz"], err=row["mean_error"], cvar=row["cvar"],
                           limit=budget)
            episodes_done = (r + 1) * e_n
            stop = time_limit_s is not None and r + 1 < rounds and time.perf_counter() - t0 > time_limit_s
            if select is not None and ((r + 1) % lcfg.select_every == 0 or r + 1 == rounds or stop):
                select.validate(r, states, writers)
                for w in writers:
                    w.flush()
            if stop:
                if bar is not None:
                    bar.close()
                    bar = None
                print(f"train {variant}: time limit of {time_limit_s:g} s reached after {episodes_done} of "
                      f"{rounds * e_n} episodes; saving and evaluating the policies as they are", file=sys.stderr)
                break
        if bar is not None:
            bar.close()
        train_s = time.perf_counter() - t0
        last = states
        if select is not None:  # the output is each seed's chosen snapshot; the last iterate is kept beside it
            if progress and lcfg.select_confirm and select.snapshots:
                print(f"confirming the validated snapshots on {lcfg.select_confirm} fresh episodes per try, "
                      "each run's cheapest first", file=sys.stderr)
            select.confirm(last, writers)
            states = select.output(last)
        for s in range(n_seeds):  # the policies first: an evaluation cut short leaves them
            meta = {"command": command, "variant": variant, "seed": seeds_of[s], "run": names[s]}
            pol = jax.tree_util.tree_map(lambda a: a[s], states.policy)
            if select is not None:
                meta["selected_episode"] = int(select.episode[s])
                save_policy(out / f"{names[s]}_last_policy.npz", jax.tree_util.tree_map(lambda a: a[s], last.policy),
                            cfg, {k: v for k, v in meta.items() if k != "selected_episode"})
            save_policy(out / f"{names[s]}_policy.npz", pol, cfg, meta)
        if progress:
            print(f"evaluating the final policies on {lcfg.eval_episodes} fresh episodes per run", file=sys.stderr)
        results = evaluate(learner, cfg, states, eparams, hyper_s, seed_keys, writers, budgets)
        if select is not None and lcfg.eval_episodes:  # the last iterates on the same episodes
            keys = jax.vmap(lambda k: jax.random.fold_in(k, 10**6))(seed_keys)
            m, q_c = _rollout_fresh(learner, cfg, last, eparams, hyper_s, keys, lcfg.eval_episodes)
            for s in range(n_seeds):
                results[s].update({f"last_{k}": v for k, v in _seed_result(lcfg, m, q_c, s, budgets[s]).items()
                                   if k != "constraint_budget"})
                results[s]["selected_episode"] = int(select.episode[s])
        for s in range(n_seeds):
            writers[s].write("/summary", dict(train_wall_s=train_s, device=device, episodes=episodes_done,
                                              **results[s]))
    finally:
        for w in writers:
            w.close()
    return dict(variant=variant, seeds=n_seeds, episodes=episodes_done, episodes_asked=rounds * e_n,
                train_wall_s=train_s, eval=results, out=str(out), device=jax.devices()[0].device_kind)


def evaluate(learner: Learner, cfg: Config, states: TrainState, eparams, hyper_s, seed_keys, writers,
             budgets) -> list[dict]:
    """``eval_episodes`` fresh episodes per seed with the final (sampled) policy: ``/eval`` messages and
    a per-seed result (packet rate, mean error, slot CVaR, the constraint statistic against its budget)."""
    lcfg = cfg.learn
    n_ev = lcfg.eval_episodes
    if n_ev == 0:
        return [dict() for _ in writers]
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 10**6))(seed_keys)
    m, q_c = _rollout_fresh(learner, cfg, states, eparams, hyper_s, keys, n_ev)
    results = []
    for s, w in enumerate(writers):
        budget = float(budgets[s])
        for k in range(n_ev):
            w.write("/eval", dict(episode=k, packet_rate_hz=float(m.packet_rate_hz[s, k]),
                                  mean_error=float(m.mean_error[s, k]), cvar=float(m.error_cvar[s, k]),
                                  mean_horizon=m.mean_horizon[s].tolist()))
        results.append(_seed_result(lcfg, m, q_c, s, budget))
        w.write("/eval/cost_returns", dict(q_c=np.quantile(q_c[s], np.linspace(0, 1, 201)).tolist(), budget=budget))
    return results


def _rollout_fresh(learner: Learner, cfg: Config, states: TrainState, eparams, hyper_s, keys, n: int):
    """``n`` episodes per seed drawn from ``keys [S]``, run by ``states``' policies without learning:
    the round's metrics and every decision's cost return ``[S, ...]``, on the host."""
    q = _trajectory_program(cfg, n)(keys)
    return _host(_eval_program(learner)(hyper_s, eparams, states, q))


_TRAJECTORY_PROGRAMS: dict = {}


def _trajectory_program(cfg: Config, n: int):
    """``keys [S] -> [S, n, T, 7]``: ``n`` episodes per seed, compiled once per count and the config's
    system and trajectory sections (all that the episodes depend on)."""
    key = (cfg.system, cfg.trajectory, n)
    if key not in _TRAJECTORY_PROGRAMS:
        if len(_TRAJECTORY_PROGRAMS) >= 16:
            _TRAJECTORY_PROGRAMS.pop(next(iter(_TRAJECTORY_PROGRAMS)))
        _TRAJECTORY_PROGRAMS[key] = jax.jit(jax.vmap(lambda k: _trajectories(cfg, k, n)))
    return _TRAJECTORY_PROGRAMS[key]


def _seed_result(lcfg: LearnConfig, m, q_c, s: int, budget: float) -> dict:
    qc = q_c[s]
    stat = float(rl.cvar_sorted(jnp.asarray(qc), lcfg.cvar_tail)) if lcfg.constraint == "cvar" else float(np.mean(qc))
    return dict(packet_rate_hz=float(np.mean(m.packet_rate_hz[s])), mean_error=float(np.mean(m.mean_error[s])),
                error_cvar=float(np.mean(m.error_cvar[s])), constraint_statistic=stat,
                constraint_budget=float(budget), constraint_ok=bool(stat <= budget),
                p_cost_return_within_budget=float(np.mean(qc <= budget)))


def statistic_spread(lcfg: LearnConfig, q_c: np.ndarray, confidence: float, rng: np.random.Generator,
                     resamples: int = 200, per_episode: int = 1000) -> float:
    """How far the constraint statistic of cost returns ``q_c [episodes, K]`` may be above its estimate:
    ``quantile_confidence - median`` of its bootstrap over whole episodes (0 for ``confidence`` 0 or a
    single episode). Consecutive returns overlap, so each episode is thinned to ``per_episode`` of them."""
    n = q_c.shape[0]
    if confidence <= 0.0 or n < 2:
        return 0.0
    x = q_c[:, :: max(1, q_c.shape[1] // per_episode)]
    picks = x[rng.integers(0, n, (resamples, n))].reshape(resamples, -1)  # [B, n K']
    if lcfg.constraint == "cvar":
        k = max(1, int(math.ceil(lcfg.cvar_tail * picks.shape[1] * (1.0 - 1e-6))))  # as rl.cvar_sorted
        boot = -np.mean(np.partition(-picks, k - 1, axis=1)[:, :k], axis=1)
    else:
        boot = np.mean(picks, axis=1)
    return float(max(0.0, np.quantile(boot, confidence) - np.median(boot)))


def _where_runs(mask, new, old):
    """Per run (the leading axis of every leaf): ``new`` where ``mask``, else ``old``."""
    keep = jnp.asarray(mask)
    return jax.tree_util.tree_map(lambda n, o: jnp.where(keep.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, old)


class Selection:
    """CRPO's output rule as ``learn.select_episodes`` configures it: each seed's best validated policy
    so far (lowest packet rate among those whose validation statistic was within the margin). With
    ``select_confirm`` every qualifying snapshot is kept, and the output is the cheapest one that also
    passes a second validation on as many independent episodes (the winner's curse of picking the
    cheapest of many noisy validations)."""

    def __init__(self, learner: Learner, cfg: Config, policy, eparams, hyper_s, seed_keys, budgets, e_n: int):
        self.learner, self.cfg, self.eparams, self.hyper_s = learner, cfg, eparams, hyper_s
        self.seed_keys, self.e_n = seed_keys, e_n
        self.limits = np.asarray(budgets, float) * (1.0 - cfg.learn.select_margin)
        self.policy = policy
        self.rate = np.full(len(budgets), np.inf)
        self.episode = np.full(len(budgets), -1, int)
        self.snapshots: list[tuple[int, object, np.ndarray, np.ndarray]] = []  # (episode, policy, qualified, rate)

    def _bounds(self, states: TrainState, salt: int, n: int, rng_seed: int):
        """Per seed: the result over ``n`` fresh episodes (keys folded with ``salt``) and the upper bound."""
        lcfg = self.cfg.learn
        keys = jax.vmap(lambda k: jax.random.fold_in(k, salt))(self.seed_keys)
        m, q_c = _rollout_fresh(self.learner, self.cfg, states, self.eparams, self.hyper_s, keys, n)
        res = [_seed_result(lcfg, m, q_c, s, self.limits[s]) for s in range(len(self.limits))]
        stat = np.array([x["constraint_statistic"] for x in res])
        spread = np.array([statistic_spread(lcfg, q_c[s].reshape(n, -1), lcfg.select_confidence,
                                            np.random.default_rng([rng_seed, s])) for s in range(len(res))])
        return res, stat, stat + spread

    def validate(self, r: int, states: TrainState, writers) -> None:
        """Validate the policies after round ``r`` (``(r + 1) e_n`` episodes of experience); keep the better
        (with ``select_confirm``: keep every qualifying snapshot for :meth:`confirm`)."""
        lcfg = self.cfg.learn
        res, stat, bound = self._bounds(states, 2 * 10**6 + r, lcfg.select_episodes, r)
        rate = np.array([x["packet_rate_hz"] for x in res])
        ok = bound <= self.limits
        better = ok if lcfg.select_confirm else ok & (rate < self.rate)
        episode = (r + 1) * self.e_n
        for s, w in enumerate(writers):
            w.write("/select", dict(episode=episode, packet_rate_hz=res[s]["packet_rate_hz"],
                                    mean_error=res[s]["mean_error"], statistic=float(stat[s]),
                                    upper_bound=float(bound[s]), limit=float(self.limits[s]), chosen=bool(better[s])))
        if lcfg.select_confirm:
            if ok.any():
                self.snapshots.append((episode, states.policy, ok, rate))
            return
        if better.any():
            self.policy = _where_runs(better, states.policy, self.policy)
            self.rate = np.where(better, rate, self.rate)
            self.episode = np.where(better, episode, self.episode)

    def confirm(self, states: TrainState, writers) -> None:
        """``select_confirm``: each seed's qualifying snapshots, cheapest (on validation) first, are run on
        fresh, independent episodes until one's upper bound is again within the limit; ``/confirm`` logs
        every try. A seed none of whose snapshots confirms keeps its last iterate."""
        lcfg = self.cfg.learn
        if not lcfg.select_confirm or not self.snapshots:
            return
        n_s = len(self.limits)
        rates = np.stack([np.where(q, r, np.inf) for _, _, q, r in self.snapshots])  # [N, S]
        order = np.argsort(rates, axis=0, kind="stable")  # each seed's candidates, cheapest first
        tries = np.zeros(n_s, int)
        stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[p for _, p, _, _ in self.snapshots])
        for j in range(len(self.snapshots)):
            idx = order[np.minimum(tries, len(self.snapshots) - 1), np.arange(n_s)]
            pending = (self.episode < 0) & np.isfinite(rates[idx, np.arange(n_s)])
            if not pending.any():
                break
            pol = jax.tree_util.tree_map(lambda a: a[jnp.asarray(idx), jnp.arange(n_s)], stacked)
            res, stat, bound = self._bounds(states._replace(policy=pol), 3 * 10**6 + j, lcfg.select_confirm,
                                            10**6 + j)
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
                self.rate = np.where(passed, rates[idx, np.arange(n_s)], self.rate)
                self.episode = np.where(passed, [self.snapshots[i][0] for i in idx], self.episode)
            tries = tries + pending

    def output(self, states: TrainState) -> TrainState:
        """The states with each seed's chosen policy (its last iterate where no snapshot qualified)."""
        found = jnp.asarray(self.episode >= 0)
        pol = jax.tree_util.tree_map(lambda sel, last: jnp.where(found.reshape((-1,) + (1,) * (last.ndim - 1)), sel, last),
                                     self.policy, states.policy)
        return states._replace(policy=pol)


def cost_returns(errors: jax.Array, gamma: float, decide_every: int = 1, drop_tail: int = 0) -> jax.Array:
    """The long-term cost ``Q_c(t) = sum_k gamma^k c(t + k)`` at every decision of episodes ``errors [E, T]``
    (``c`` the per-decision mean error), by a reverse scan truncated at the episode's end; the last
    ``drop_tail`` decisions, whose sums the end cuts short, are left out. Returns ``[E * (T / d - drop_tail)]``."""
    e_n = errors.shape[0]
    c = errors.reshape(e_n, -1, decide_every).mean(axis=-1).T  # [T/d, E]
    zeros = jnp.zeros_like(c)
    _, ret = rl.gae(c, zeros, jnp.zeros((e_n,), c.dtype), gamma, 1.0)
    keep = ret.shape[0] - drop_tail
    return ret[:keep].T.reshape(-1)


def _eval_round(learner: Learner, hyper: Hyper, eparams, state: TrainState, q: jax.Array):
    """Evaluation episodes without learning: the round's metrics and every decision's discounted cost
    return (the long-term cost of Fig. 9; the last ``5 / (1 - gamma)`` decisions left out when the
    episode is long enough, their sums being cut short by its end)."""
    _, m, errors = _round(learner, hyper, eparams, state, q, False)
    d = learner.cfg.system.decide_every
    n_dec = errors.shape[1] // d
    tail = int(5.0 / (1.0 - learner.lcfg.gamma))
    drop = tail if n_dec > 4 * tail else 0
    return m, cost_returns(errors, learner.lcfg.gamma, d, drop)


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
    print(f"xsys_jax train: variant {args.variant}, {args.seeds or cfg.learn.seeds} seeds x {cfg.learn.episodes} episodes "
          f"of {cfg.system.episode_ms / 1000:g} s, predictor {cfg.learn.predictor}, JAX on {jax.default_backend()}")
    res = train(cfg, out, args.variant, seeds=args.seeds, command=command, time_limit_s=args.time_limit)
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
    if rates and "last_packet_rate_hz" in res["eval"][0]:  # the output is a validated snapshot
        n_sel = sum(r["selected_episode"] >= 0 for r in res["eval"])
        ok_last = sum(r["last_constraint_ok"] for r in res["eval"])
        print(f"  (validated snapshots in {n_sel}/{len(rates)} seeds; the last iterates: "
              f"{np.mean([r['last_packet_rate_hz'] for r in res['eval']]):.1f} packets/s, held in {ok_last}/{len(rates)})")
    print(f"wrote {out / args.variant}/seed*.mcap\nwrote {fig}\nwrote {out / (args.variant + '_summary.json')}")
    return 0


def main_evaluate(args, cfg_cli: Config) -> int:
    from xsys_jax.system import trace
    from xsys_jax.config import apply_overrides

    policy, cfg = load_policy(args.policy)
    cfg = apply_overrides(cfg, args.overrides)
    learner, pred_params = make_learner(cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    eparams = P.EpisodeParams(P.system_params(cfg.system), policy, pred_params)
    q = _trajectories(cfg, jax.random.key(cfg.seed + 12345), args.episodes)
    rows = []
    with logs.RunWriter(out / "evaluate.mcap", config=to_dict(cfg), metadata={"policy": str(args.policy)}) as log:
        for k in range(args.episodes):
            kin = kinematics.along_trajectory(q[k], backend=learner.backend, with_jacobian=cfg.learn.use_jacobian)
            summary, trace = trace.run_traced(learner.pipe, eparams, jax.random.key(k), q[k], kin)
            trace.log_episode(log, f"episode{k}", learner.pipe, summary, trace, np.asarray(q[k]), kin)
            rows.append((float(summary.packet_rate_hz), float(summary.mean_error), float(summary.cvar)))
            print(f"  episode {k}: {rows[-1][0]:.1f} packets/s, mean error {rows[-1][1]:.4f}, CVaR {rows[-1][2]:.4f}")
    print(f"wrote {out / 'evaluate.mcap'}")
    return 0
