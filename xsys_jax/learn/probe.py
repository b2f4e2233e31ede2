"""A probe problem for the learner's update, with no pipeline: small enough to train in seconds, with a
known answer.

One joint; each step a state ``s`` in {0, 1} ("important") is drawn at random. Not sending costs ``s``;
sending costs nothing and loses the step's reward ``r = 1 - x``. Unconstrained, the best policy never
sends (reward 1, cost 0.5 per step); with ``gamma = 0.9`` and ``gamma_c = 0.1`` (CVaR of Q_c <= 1) the
budget needs ``p(send | s = 1)`` of about 0.97 or more, so the best feasible policy sends when ``s = 1``
only (reward near 0.5). :data:`PROBE` starts it feasible but wasteful (``p = 0.99``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from xsys_jax.config import LearnConfig, SystemConfig
from xsys_jax.learn import cppo, rl
from xsys_jax.learn.policy import init_policy

__all__ = ["PROBE", "learner", "initial_state", "segment", "train", "measure"]

PROBE = LearnConfig(gamma=0.9, gamma_c=0.1, cvar_steps=100, cvar_step_size=0.01, constraint_margin=0.1,
                    lr_actor=3e-3, lr_reward_critic=3e-3, lr_cost_critic=3e-3, update_epochs=2, entropy_coef=0.0,
                    horizon_bins=2, hidden=16, max_grad_norm=1.0, init_send_prob=0.99,
                    send_head="logit")
"""The learner the probe is solved with (the budget, step sizes and a wasteful start)."""


def learner(lcfg: LearnConfig = PROBE, decisions: int = 64) -> cppo.Learner:
    """A learner of the 1-d probe state with segments of ``decisions`` steps; it has no pipeline, which
    :func:`xsys_jax.learn.cppo.update` does not need."""
    h = lcfg.hidden
    pcfg = rl.PolicyConfig(state_dim=1, num_joints=1, num_bins=lcfg.horizon_bins, hidden=(h, h), branch_hidden=h)
    return cppo.Learner(SystemConfig(), lcfg.program(), "chain", None, pcfg, decisions)


def initial_state(learner: cppo.Learner, key: jax.Array, send_prob: float | None = None,
                  small_head: bool = True, episodes: int = 32) -> cppo.TrainState:
    """A fresh training state on the probe (as :func:`xsys_jax.learn.cppo.init_state` makes one, for a
    state in [0, 1]). ``small_head`` starts the critics near zero; ``episodes`` sizes the pool."""
    prog = learner.program
    send_prob = prog.init_send_prob if send_prob is None else send_prob
    key_pi, key_r, key_c = jax.random.split(key, 3)
    policy = init_policy(key_pi, learner.pcfg, rl.MinMax(jnp.zeros(1), jnp.ones(1)), send_prob)
    head = cppo._small_head if small_head else (lambda c: c)
    critics = [head(rl.value_init(k, 1, (prog.hidden, prog.hidden))) for k in (key_r, key_c)]
    opt = cppo._optimiser(1.0, prog.max_grad_norm)
    opt_policy = cppo._policy_optimiser(1.0, prog.max_grad_norm, prog.two_branch).init(policy.net)
    pool = None
    if prog.cvar_pool > 1:
        pool = jnp.zeros((prog.cvar_pool, episodes * (learner.decisions - learner.skipped)), jnp.float32)
    zero = jnp.zeros((), jnp.float32)
    return cppo.TrainState(policy, *critics, opt_policy, opt.init(critics[0]), opt.init(critics[1]), zero, zero, key,
                           jnp.zeros((), jnp.int32), pool)


def segment(pcfg: rl.PolicyConfig, policy, key: jax.Array, e: int = 32, l: int = 64) -> cppo.Segment:
    """``e`` episodes of ``l`` steps of the probe under ``policy``."""
    key_s, key_a = jax.random.split(key)
    s = jax.random.bernoulli(key_s, 0.5, (e, l + 1, 1)).astype(jnp.float32)
    send_logits, horizon_logits = rl.policy_apply(policy.net, pcfg, s[:, :l])
    send, bins = rl.sample_action(key_a, send_logits, horizon_logits)
    x = send[..., 0].astype(jnp.float32)
    return cppo.Segment(s[:, :l], send, bins, 1.0 - x, (1.0 - x) * s[:, :l, 0], s[:, l])


def train(learner: cppo.Learner, hyper: cppo.Hyper, state: cppo.TrainState, key: jax.Array,
          updates: int) -> tuple[cppo.TrainState, cppo.UpdateMetrics]:
    """``updates`` updates, each on a fresh segment (32 episodes x the learner's decisions), in one
    ``lax.scan``: the final state and every update's metrics ``[updates]``."""

    def step(st, k):
        return cppo.update(learner, hyper, st, segment(learner.pcfg, st.policy, k, l=learner.decisions))

    return jax.lax.scan(step, state, jax.random.split(key, updates))


def measure(learner: cppo.Learner, policy, key: jax.Array) -> tuple[float, float]:
    """The policy's mean reward and the CVaR of its cost returns over 256 episodes of 200 steps."""
    seg = segment(learner.pcfg, policy, key, e=256, l=200)
    q_c = cppo.cost_returns(seg.cost, learner.program.gamma, 1, drop_tail=50)
    return float(jnp.mean(seg.reward)), float(rl.cvar_sorted(q_c, learner.program.cvar_tail))
