"""The C-PPO learner (xsys_jax.learn.cppo): the state the policy sees, the recomputed transitions against the
rollout, the long-term cost against a Python loop, the constrained learner on a probe problem, the
variants as configs, determinism and the checkpoint round trip."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.learn import cppo, rl
from xsys_jax.system import kinematics, network
from xsys_jax import logs
from xsys_jax.config import Config, ConfigError, LearnConfig, load_config

TINY = ["system.episode_ms=2500", "learn.segment_ms=500", "learn.parallel_episodes=2", "learn.episodes=4",
        "learn.seeds=2", "learn.predictor=linear", "learn.cvar_steps=20", "learn.eval_episodes=1",
        "learn.horizon_bins=10", "learn.hidden=16", "learn.update_epochs=1"]


def test_state_features_against_numpy():
    lcfg = LearnConfig(feature_since_last=True, feature_deviation=True, feature_extrapolation=True,
                       deviation_scale_rad=0.1)
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, 7).astype(np.float32)
    jac = rng.normal(size=(6, 7)).astype(np.float32)
    lo = rng.uniform(-2, -1, 35).astype(np.float32)
    hi = lo + rng.uniform(1, 3, 35).astype(np.float32)
    last_slot = np.array([-1, 3, 90, 100, 0], np.int32)
    last_value = np.array([0.0, 0.5, -0.5, 0.2, 0.9], np.float32)
    prev_slot = np.array([-1, -1, 80, 40, -1], np.int32)
    prev_value = np.array([0.0, 0.5, -0.4, 0.5, 0.9], np.float32)
    st = cppo.SchedState(jnp.asarray(last_slot), jnp.asarray(last_value), jnp.ones(5, jnp.int32),
                         jnp.asarray(prev_slot), jnp.asarray(prev_value))
    t = jnp.asarray(100, jnp.int32)
    got = np.asarray(cppo.state_features(lcfg, 50, rl.MinMax(jnp.asarray(lo), jnp.asarray(hi)), jnp.asarray(q),
                                         jnp.asarray(jac), t, st))
    raw = np.concatenate([q[:5], jac[:, :5].reshape(-1)])
    base = np.clip((raw - lo) / (hi - lo), 0, 1)
    age = np.array([1.0, 1.0, 10 / 50, 0.0, 1.0])  # never sent -> 1; 97 slots -> clipped at 1
    dev = 0.5 + 0.5 * np.clip((q[:5] - last_value) / 0.1, -1, 1)
    # the line through the last two sent samples, at t = 100 (hand-worked per joint)
    line = np.array([0.0,                       # none sent: the initial value held
                     0.5,                       # one sent: held
                     -0.5 + (-0.1 / 10) * 10,   # slope -0.01 per slot, 10 slots on
                     0.2,                       # sent at t itself
                     0.9])
    ext = 0.5 + 0.5 * np.clip((q[:5] - line) / 0.1, -1, 1)
    np.testing.assert_allclose(got, np.concatenate([base, age, dev, ext]), atol=1e-6)
    assert cppo.state_dim(lcfg, 5) == got.shape[0] == 50
    assert cppo.state_dim(LearnConfig(use_jacobian=False), 5) == 5 + 3 * 5
    paper = LearnConfig(use_jacobian=False, feature_since_last=False, feature_deviation=False,
                        feature_extrapolation=False)
    assert cppo.state_dim(paper, 5) == 5


def test_cost_returns_against_a_python_loop():
    rng = np.random.default_rng(1)
    e = rng.uniform(0, 0.1, (3, 40)).astype(np.float32)
    gamma, d = 0.9, 2
    got = np.asarray(cppo.cost_returns(jnp.asarray(e), gamma, d, drop_tail=5)).reshape(3, -1)
    c = e.reshape(3, 20, 2).mean(-1)
    want = np.zeros_like(c)
    for b in range(3):
        acc = 0.0
        for t in reversed(range(20)):
            acc = c[b, t] + gamma * acc
            want[b, t] = acc
    np.testing.assert_allclose(got, want[:, :15], rtol=1e-5)


def test_variants_are_configs_of_one_learner():
    cfg = Config()
    assert cppo.variant_config(cfg, "cppo").learn == cfg.learn
    wdk = cppo.variant_config(cfg, "wdk").learn
    assert (wdk.two_branch, wdk.use_jacobian, wdk.constraint) == (False, False, "mean")
    assert cppo.variant_config(cfg, "ppo_lagrangian").learn.algorithm == "lagrangian"
    with pytest.raises(ConfigError, match="unknown variant"):
        cppo.variant_config(cfg, "nope")


def test_impossible_learner_configs_are_refused():
    with pytest.raises(ConfigError, match="segment_ms"):
        load_config(None, ["system.episode_ms=3000", "learn.segment_ms=700"]).check_learner()
    with pytest.raises(ConfigError, match="horizon_bins"):
        cppo.make_learner(load_config(None, ["learn.horizon_bins=600"]))
    with pytest.raises(ConfigError, match="multiple of parallel_episodes"):
        load_config(None, ["learn.episodes=10", "learn.parallel_episodes=4"])
    for override, message in (("learn.algorithm=sac", "algorithm"), ("learn.cvar_pool=0", "learn.cvar_pool = 0"),
                              ("learn.cost_lr_scale=0", "learn.cost_lr_scale = 0.0"),
                              ("learn.select_every=0", "learn.select_every = 0"),
                              ("learn.select_margin=1", "learn.select_margin = 1.0"),
                              ("learn.select_confidence=1", "learn.select_confidence = 1.0"),
                              ("learn.select_episodes=-1", "learn.select_episodes = -1"),
                              ("learn.select_confirm=2", "needs select_episodes"),
                              ("learn.select_confirm=-1", "learn.select_confirm = -1")):
        with pytest.raises(ConfigError, match=message):
            load_config(None, [override])


# --- the probe problem ---------------------------------------------------------------------------------
# One joint; each step a state s in {0, 1} ("important") is drawn at random. Not sending costs s; sending
# costs nothing and loses the step's reward r = 1 - x. Unconstrained, the best policy never sends (reward
# 1, cost 0.5 per step); the budget (gamma = 0.9, CVaR of Q_c <= 1) needs p(send | s = 1) >= 0.97 or so, so the
# best feasible policy sends when s = 1 only (reward near 0.5). It starts feasible but wasteful (p = 0.99).


def _probe_segment(pcfg, policy, key, e=32, l=64):
    key_s, key_a = jax.random.split(key)
    s = jax.random.bernoulli(key_s, 0.5, (e, l + 1, 1)).astype(jnp.float32)
    send_l, hor_l = rl.policy_apply(policy.net, pcfg, s[:, :l])
    send, bins = rl.sample_action(key_a, send_l, hor_l)
    reward = 1.0 - send[..., 0].astype(jnp.float32)
    cost = (1.0 - send[..., 0].astype(jnp.float32)) * s[:, :l, 0]
    return cppo.Segment(s[:, :l], send, bins, reward, cost, s[:, l])


def _probe_state(lcfg, pcfg, key, small_head=False, outputs=1):
    """A fresh learner on the 1-d probe state; ``small_head`` starts the critics near zero (as
    ``cppo.init_state``), ``outputs`` is their number of values (one per joint with joint credit)."""
    bounds = rl.MinMax(jnp.zeros(1), jnp.ones(1))
    head = cppo._small_head if small_head else (lambda c: c)
    st = cppo.TrainState(cppo.init_policy(key, pcfg, bounds, lcfg.init_send_prob),
                         *[head(rl.value_init(k, 1, (16, 16), outputs)) for k in jax.random.split(key, 2)],
                         None, None, None, jnp.zeros(()), jnp.zeros(()), key, jnp.zeros((), jnp.int32), jnp.zeros(()))
    opt = cppo._adam(1.0, 1.0)
    return st._replace(opt_policy=opt.init(st.policy.net), opt_r=opt.init(st.critic_r), opt_c=opt.init(st.critic_c))


def test_constraint_statistic_is_taken_over_monte_carlo_cost_returns():
    """Q_c(t) = sum_k gamma^k c(t + k) to the segment's end, V_c(boot) discounted past it (a Python loop),
    less the last cvar_skip_end / (1 - gamma) decisions; the lambda-returns the critic learns from differ
    whenever V_c is not exact."""
    gamma, l = 0.9, 30
    pcfg = rl.PolicyConfig(state_dim=1, num_joints=1, num_bins=2, hidden=(16, 16), branch_hidden=16)
    seg = _probe_segment(pcfg, cppo.init_policy(jax.random.key(2), pcfg, rl.MinMax(jnp.zeros(1), jnp.ones(1)), 0.5),
                         jax.random.key(3), e=4, l=l)
    got = {}
    for kind, skip_end in (("monte_carlo", 0.0), ("monte_carlo", 1.0), ("lambda", 0.0)):
        lcfg = LearnConfig(gamma=gamma, cvar_returns=kind, cvar_skip_end=skip_end, cvar_steps=10, horizon_bins=2,
                           hidden=16, minibatch=8, minibatches=1, update_epochs=1)
        st = _probe_state(lcfg, pcfg, jax.random.key(4))
        _, m = cppo.update_step(lcfg, pcfg, cppo.Hyper.of(lcfg), st, seg)
        got[kind, skip_end] = float(m.mean_cost_return)
    boot = np.asarray(rl.value_apply(st.critic_c, seg.boot)) / (1 - gamma)
    cost = np.asarray(seg.cost, np.float64)
    ret = np.zeros_like(cost)
    for e in range(cost.shape[0]):
        g = boot[e]
        for t in reversed(range(l)):
            g = cost[e, t] + gamma * g
            ret[e, t] = g
    assert got["monte_carlo", 0.0] == pytest.approx(ret.mean(), rel=1e-5)
    assert got["monte_carlo", 1.0] == pytest.approx(ret[:, : l - 10].mean(), rel=1e-5)  # 1 / (1 - 0.9) = 10 left out
    assert abs(got["lambda", 0.0] - ret.mean()) > 1e-3


def test_an_update_reads_the_hyperparameters_from_hyper_alone():
    """Learners that differ only in the Hyper fields share their compiled programs, which is right only if
    the update never reads those fields from the config: with one Hyper, an update under a config whose
    Hyper fields are all off their defaults is bit-identical to one under the config with them reset."""
    pcfg = rl.PolicyConfig(state_dim=1, num_joints=1, num_bins=4, hidden=(16, 16), branch_hidden=16)
    seg = _probe_segment(pcfg, cppo.init_policy(jax.random.key(2), pcfg, rl.MinMax(jnp.zeros(1), jnp.ones(1)), 0.5),
                         jax.random.key(3), e=4, l=32)
    step = jax.jit(cppo.update_step, static_argnums=(0, 1))
    for algorithm in ("cppo", "lagrangian"):
        lcfg = LearnConfig(gamma=0.9, algorithm=algorithm, cvar_steps=2, horizon_bins=4, hidden=16, minibatch=128,
                           minibatches=1, update_epochs=2, gamma_c=0.07, cvar_step_size=0.01, lr_actor=1e-3,
                           lr_reward_critic=2e-3, lr_cost_critic=5e-4, entropy_coef=0.02, lagrange_lr=0.1,
                           cvar_smoothing=0.5, horizon_entropy_coef=0.03, target_kl=0.02, horizon_lr_scale=0.5,
                           constraint_margin=0.1, cost_lr_scale=2.0)
        program = cppo._program_learn(lcfg)
        assert all(getattr(program, f) != getattr(lcfg, f) for f in cppo.HYPER_FIELDS)
        hyper = cppo.Hyper.of(lcfg)
        st = _probe_state(lcfg, pcfg, jax.random.key(4))
        a = step(lcfg, pcfg, hyper, st, seg)
        b = step(program, pcfg, hyper, st, seg)
        raw = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x  # noqa: E731
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
            np.testing.assert_array_equal(np.asarray(raw(x)), np.asarray(raw(y)))


@pytest.mark.parametrize("algorithm", ["cppo", "lagrangian"])
def test_reward_steps_leave_the_horizon_branch_alone(algorithm):
    """The reward does not depend on the horizons, so with ``reward_ratio_sends_only`` a reward step (the
    constraint met) gives the horizon branch's own parameters exactly zero gradient, entropy bonus
    included: Adam leaves them bit-identical. A cost step, or the whole action's ratio, moves them."""
    pcfg = rl.PolicyConfig(state_dim=1, num_joints=1, num_bins=4, hidden=(16, 16), branch_hidden=16)
    policy = cppo.init_policy(jax.random.key(2), pcfg, rl.MinMax(jnp.zeros(1), jnp.ones(1)), 0.5)
    seg = _probe_segment(pcfg, policy, jax.random.key(3), e=4, l=32)
    step = jax.jit(cppo.update_step, static_argnums=(0, 1))

    def moved(sends_only, gamma_c, lam=0.0):
        lcfg = LearnConfig(gamma=0.9, algorithm=algorithm, reward_ratio_sends_only=sends_only, entropy_coef=0.01,
                           cvar_steps=2, horizon_bins=4, hidden=16, minibatch=64, minibatches=2, update_epochs=1)
        st = _probe_state(lcfg, pcfg, jax.random.key(4))._replace(policy=policy, lam=jnp.asarray(lam))
        hyper = cppo.Hyper.of(lcfg)._replace(gamma_c=jnp.asarray(gamma_c, jnp.float32))  # traced: one compile
        new, _ = step(lcfg, pcfg, hyper, st, seg)
        diff = lambda a, b: max(float(jnp.max(jnp.abs(x - y)))  # noqa: E731
                                for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
        return diff(new.policy.net["horizon"], policy.net["horizon"]), diff(new.policy.net["send"], policy.net["send"])

    if algorithm == "cppo":  # a huge budget: a reward step; a tiny one: a cost step
        reward_step, cost_step = moved(True, 1e3), moved(True, 1e-6)
    else:  # PPO-Lagrangian: the cost term is weighted by the multiplier, so lam = 0 is a pure reward step
        reward_step, cost_step = moved(True, 1e3, lam=0.0), moved(True, 1e3, lam=1.0)
    whole_action = moved(False, 1e3)
    assert reward_step[0] == 0.0 and reward_step[1] > 1e-4
    assert cost_step[0] > 1e-4
    assert whole_action[0] > 1e-4


def _probe_step(sends_only=True, **kw):
    lcfg = LearnConfig(gamma=0.9, reward_ratio_sends_only=sends_only, cvar_steps=2, horizon_bins=4, hidden=16,
                       minibatch=64, minibatches=2, update_epochs=1, **kw)
    pcfg = rl.PolicyConfig(state_dim=1, num_joints=1, num_bins=4, hidden=(16, 16), branch_hidden=16)
    policy = cppo.init_policy(jax.random.key(2), pcfg, rl.MinMax(jnp.zeros(1), jnp.ones(1)), 0.5)
    seg = _probe_segment(pcfg, policy, jax.random.key(3), e=4, l=32)
    st = _probe_state(lcfg, pcfg, jax.random.key(4))._replace(policy=policy)
    return lcfg, pcfg, seg, st, jax.jit(cppo.update_step, static_argnums=(0, 1))


def _max_diff(a, b):
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_constraint_statistic_is_a_moving_average_over_updates():
    """statistic_1 = x_1, statistic_k = rho statistic_(k-1) + (1 - rho) x_k, with x_k each update's own CVaR
    estimate (a Python loop over the reported values); rho = 0 gives the estimates themselves."""
    lcfg, pcfg, seg, st0, step = _probe_step()
    for rho in (0.0, 0.8):
        hyper = cppo.Hyper.of(lcfg)._replace(cvar_smoothing=jnp.asarray(rho, jnp.float32))
        st, raw, smoothed = st0, [], []
        for k in range(4):
            seg_k = seg._replace(cost=seg.cost * (1.0 + k))  # a different estimate each update
            st, m = step(lcfg, pcfg, hyper, st, seg_k)
            raw.append(float(m.cvar))
            smoothed.append(float(m.statistic))
        want = [raw[0]]
        for x in raw[1:]:
            want.append(rho * want[-1] + (1.0 - rho) * x)
        np.testing.assert_allclose(smoothed, want, rtol=1e-5)
        assert float(st.statistic) == smoothed[-1]
    assert len(set(np.round(raw, 4))) == 4


def test_crpo_switch_acts_on_the_smoothed_statistic():
    """A batch whose own CVaR is within a huge budget, after updates that put the moving average over it:
    with rho = 0.99 the update is a cost step (it trains the horizon branch); with rho = 0, a reward step
    (with send-only ratios it leaves that branch bit-identical)."""
    lcfg, pcfg, seg, st, step = _probe_step(gamma_c=10.0, entropy_coef=0.01)  # budget 100
    st = st._replace(statistic=jnp.asarray(1e3, jnp.float32), updates=jnp.asarray(5, jnp.int32))
    for rho, cost_step in ((0.99, True), (0.0, False)):
        hyper = cppo.Hyper.of(lcfg)._replace(cvar_smoothing=jnp.asarray(rho, jnp.float32))
        new, m = step(lcfg, pcfg, hyper, st, seg)
        assert float(m.cvar) < 100.0
        assert (float(m.statistic) > 100.0) == cost_step
        assert (_max_diff(new.policy.net["horizon"], st.policy.net["horizon"]) > 0.0) == cost_step


def test_crpo_switch_steers_under_the_margin_below_the_budget():
    """The learner's target is (1 - margin) budget (a traced Hyper leaf, so a sweep can vmap it): with the
    budget at twice the batch's CVaR, margin 0 takes a reward step (the horizon branch stays bit-identical)
    and margin 0.9, a target at a fifth of the CVaR, a cost step."""
    lcfg, pcfg, seg, st, step = _probe_step(gamma_c=1.0, entropy_coef=0.01)
    _, m = step(lcfg, pcfg, cppo.Hyper.of(lcfg), st, seg)
    gamma_c = 2.0 * float(m.cvar) * (1.0 - lcfg.gamma)
    for margin, cost_step in ((0.0, False), (0.9, True)):
        hyper = cppo.Hyper.of(lcfg)._replace(gamma_c=jnp.asarray(gamma_c, jnp.float32),
                                             constraint_margin=jnp.asarray(margin, jnp.float32))
        new, m2 = step(lcfg, pcfg, hyper, st, seg)
        assert float(m2.constraint_ok) == 1.0  # within the budget itself either way
        assert (_max_diff(new.policy.net["horizon"], st.policy.net["horizon"]) > 0.0) == cost_step

def test_constraint_statistic_pools_the_last_updates_cost_returns():
    """cvar_pool = 3: the first update fills the pool with its own returns, later ones overwrite it as a
    ring; the statistic is the CVaR objective over the pool at the new v, an upper bound on the pool's
    sorted-tail CVaR. A zero, frozen cost critic makes the returns the discounted sums to the segment's end."""
    lcfg, pcfg, seg, st, step = _probe_step(cvar_pool=3)
    zero_head = lambda c: {"mlp": c["mlp"][:-1] + [jax.tree_util.tree_map(jnp.zeros_like, c["mlp"][-1])]}  # noqa: E731
    skip = min(round(lcfg.cvar_skip_end / (1 - lcfg.gamma)), 32 // 2)
    e = seg.reward.shape[0]
    hyper = cppo.Hyper.of(lcfg)._replace(lr_cost_critic=jnp.zeros((), jnp.float32))
    st = st._replace(critic_c=zero_head(st.critic_c),
                     pool=jnp.zeros((3, cppo.constraint_samples(lcfg, e, 32)), jnp.float32))
    policy = st.policy
    refs = []
    for k in range(4):
        seg_k = _probe_segment(pcfg, policy, jax.random.key(10 + k), e=e, l=32)
        ref = cppo.cost_returns(seg_k.cost, lcfg.gamma, 1, drop_tail=skip)  # [E * L'] episode-major
        refs.append(np.asarray(ref).reshape(e, -1).T.reshape(-1))       # the update's time-major order
        st, m = step(lcfg, pcfg, hyper, st, seg_k)
        if k == 0:
            for row in np.asarray(st.pool):
                np.testing.assert_allclose(row, refs[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(st.pool), np.stack([refs[3], refs[1], refs[2]]), rtol=1e-5, atol=1e-6)
    pooled = jnp.asarray(np.concatenate([refs[3], refs[1], refs[2]]))
    assert math.isclose(float(m.cvar), float(rl.cvar_objective(m.v, pooled, lcfg.cvar_tail)), rel_tol=1e-5)
    assert float(m.cvar) >= float(rl.cvar_sorted(pooled, lcfg.cvar_tail)) - 1e-5
    # a state without a pool of the right shape is refused, naming the option
    with pytest.raises(ValueError, match="cvar_pool"):
        step(lcfg, pcfg, hyper, st._replace(pool=None), seg)

def test_cost_lr_scale_scales_the_cost_steps_alone():
    """One minibatch, one epoch: Adam's first step is linear in its scale, so a cost step (tiny budget)
    with cost_lr_scale = 2 moves every policy parameter exactly twice as far; a reward step (huge
    budget) is bit-identical whatever the scale, and the critics never change with it."""
    pcfg = rl.PolicyConfig(state_dim=1, num_joints=1, num_bins=4, hidden=(16, 16), branch_hidden=16)
    lcfg = LearnConfig(gamma=0.9, cvar_steps=2, horizon_bins=4, hidden=16, minibatch=64, minibatches=1, update_epochs=1)
    policy = cppo.init_policy(jax.random.key(2), pcfg, rl.MinMax(jnp.zeros(1), jnp.ones(1)), 0.5)
    seg = _probe_segment(pcfg, policy, jax.random.key(3), e=4, l=32)
    st = _probe_state(lcfg, pcfg, jax.random.key(4))._replace(policy=policy)
    step = jax.jit(cppo.update_step, static_argnums=(0, 1))

    def moved(gamma_c, scale):
        hyper = cppo.Hyper.of(lcfg)._replace(gamma_c=jnp.asarray(gamma_c, jnp.float32),
                                             cost_lr_scale=jnp.asarray(scale, jnp.float32))
        new, _ = step(lcfg, pcfg, hyper, st, seg)
        sub = lambda a, b: jax.tree_util.tree_map(lambda x, y: np.asarray(x) - np.asarray(y), a, b)  # noqa: E731
        return sub(new.policy.net, policy.net), new.critic_c

    (c1, cc1), (c2, cc2) = moved(1e-6, 1.0), moved(1e-6, 2.0)
    for a, b in zip(jax.tree_util.tree_leaves(c1), jax.tree_util.tree_leaves(c2)):
        np.testing.assert_allclose(b, 2.0 * a, rtol=1e-4, atol=1e-9)
    assert max(float(np.max(np.abs(a))) for a in jax.tree_util.tree_leaves(c1)) > 1e-5
    assert _max_diff(cc1, cc2) == 0.0
    (r1, _), (r2, _) = moved(1e3, 1.0), moved(1e3, 2.0)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(r1), jax.tree_util.tree_leaves(r2)))

def test_horizon_entropy_coef_alone_moves_the_horizons_when_cost_advantages_vanish():
    """A cost step on a batch without cost (zero cost advantages): the horizon branch's only gradient is its
    entropy bonus, so horizon_entropy_coef = 0 leaves it bit-identical and a positive one raises the
    horizons' entropy. (The cost critic is zeroed, so the cost advantages are exactly 0.)"""
    lcfg, pcfg, seg, st, step = _probe_step(gamma_c=1.0, entropy_coef=0.0)
    seg = seg._replace(cost=jnp.zeros_like(seg.cost))
    st = st._replace(statistic=jnp.asarray(1e3, jnp.float32), updates=jnp.asarray(5, jnp.int32),
                     critic_c=jax.tree_util.tree_map(jnp.zeros_like, st.critic_c))
    ent = lambda net: float(jnp.mean(rl.action_entropy(*rl.policy_apply(net, pcfg, seg.states.reshape(-1, 1)), True)))  # noqa: E731
    for coef in (0.0, 0.5):
        hyper = cppo.Hyper.of(lcfg)._replace(cvar_smoothing=jnp.asarray(0.99, jnp.float32),
                                             horizon_entropy_coef=jnp.asarray(coef, jnp.float32))
        new, m = step(lcfg, pcfg, hyper, st, seg)
        assert float(m.statistic) > 10.0  # a cost step
        moved = _max_diff(new.policy.net["horizon"], st.policy.net["horizon"])
        if coef == 0.0:
            assert moved == 0.0
        else:
            assert moved > 0.0 and ent(new.policy.net) > ent(st.policy.net) + 1e-4


def test_target_kl_stops_the_policy_after_the_first_minibatch_that_passes_it():
    """A tiny target_kl: the first minibatch starts at the behaviour policy (KL 0) and steps; the second
    sees KL > 1.5 target and stops, so the policy equals one minibatch's step (minibatches = 1, same
    permutation). The critics go on: they match the run without the cap. target_kl = 0 takes every step."""
    lcfg, pcfg, seg, st, step = _probe_step(gamma_c=10.0, entropy_coef=0.01)
    lcfg1 = dataclasses.replace(lcfg, minibatches=1)
    base = cppo.Hyper.of(lcfg)
    capped, _ = step(lcfg, pcfg, base._replace(target_kl=jnp.asarray(1e-12, jnp.float32)), st, seg)
    one, _ = step(lcfg1, pcfg, base, st, seg)
    free, _ = step(lcfg, pcfg, base, st, seg)
    assert _max_diff(capped.policy.net, one.policy.net) == 0.0
    assert _max_diff(capped.opt_policy, one.opt_policy) == 0.0
    assert _max_diff(free.policy.net, one.policy.net) > 0.0
    assert _max_diff(capped.critic_r, free.critic_r) == 0.0 and _max_diff(capped.critic_c, free.critic_c) == 0.0


def test_horizon_lr_scale_scales_the_horizon_branch_step_alone():
    """A cost step in one minibatch: horizon_lr_scale = 0.25 moves the horizon branch by exactly a quarter
    of the unscaled step, 0 leaves it bit-identical; the trunk, the send branch and the Adam moments are the
    unscaled run's (the scale acts on Adam's step, not on the gradient, which Adam would normalise away)."""
    lcfg, pcfg, seg, st, step = _probe_step(gamma_c=1.0, entropy_coef=0.01)
    lcfg = dataclasses.replace(lcfg, minibatches=1)
    st = st._replace(statistic=jnp.asarray(1e3, jnp.float32), updates=jnp.asarray(5, jnp.int32))
    base = cppo.Hyper.of(lcfg)._replace(cvar_smoothing=jnp.asarray(0.99, jnp.float32))
    runs = {k: step(lcfg, pcfg, base._replace(horizon_lr_scale=jnp.asarray(k, jnp.float32)), st, seg)[0]
            for k in (1.0, 0.25, 0.0)}
    delta = lambda new: jax.tree_util.tree_map(lambda a, b: a - b, new.policy.net["horizon"], st.policy.net["horizon"])  # noqa: E731
    full, quarter = delta(runs[1.0]), delta(runs[0.25])
    assert _max_diff(full, jax.tree_util.tree_map(jnp.zeros_like, full)) > 1e-5  # a cost step moves it
    for a, b in zip(jax.tree_util.tree_leaves(quarter), jax.tree_util.tree_leaves(full)):
        np.testing.assert_allclose(np.asarray(a), 0.25 * np.asarray(b), rtol=0, atol=1e-7)  # float32 differences of ~0.3
    assert _max_diff(runs[0.0].policy.net["horizon"], st.policy.net["horizon"]) == 0.0
    for k in (0.25, 0.0):
        for part in ("trunk", "send"):
            assert _max_diff(runs[k].policy.net[part], runs[1.0].policy.net[part]) == 0.0
        assert _max_diff(runs[k].opt_policy, runs[1.0].opt_policy) == 0.0


def test_constrained_learner_on_a_probe_problem(constraint="cvar", updates=300):
    """The start sends almost always and sits near the budget; the optimum (send at s = 1 only) is well
    inside it and reached in about 50 updates."""
    lcfg = LearnConfig(gamma=0.9, gamma_c=0.1, cvar_steps=100, cvar_step_size=0.01, init_send_prob=0.99, constraint_margin=0.1,
                       constraint=constraint, lr_actor=3e-3, lr_reward_critic=3e-3, lr_cost_critic=3e-3,
                       update_epochs=2, entropy_coef=0.0, lagrange_lr=0.05, horizon_bins=2, hidden=16,
                       max_grad_norm=1.0)
    pcfg = rl.PolicyConfig(state_dim=1, num_joints=1, num_bins=2, hidden=(16, 16), branch_hidden=16)
    hyper = cppo.Hyper.of(lcfg)
    st = _probe_state(lcfg, pcfg, jax.random.key(0), small_head=True)

    @jax.jit
    def step(st, k):
        seg = _probe_segment(pcfg, st.policy, k)
        st, m = cppo.update_step(lcfg, pcfg, hyper, st, seg)
        return st, (m, jnp.mean(seg.reward))

    def measure(policy, k):
        seg = _probe_segment(pcfg, policy, k, e=256, l=200)
        q_c = cppo.cost_returns(seg.cost, lcfg.gamma, 1, drop_tail=50)
        stat = rl.cvar_sorted(q_c, lcfg.cvar_tail) if constraint == "cvar" else jnp.mean(q_c)
        return float(jnp.mean(seg.reward)), float(stat)

    budget = lcfg.gamma_c / (1 - lcfg.gamma)
    r0, cvar0 = measure(st.policy, jax.random.key(99))
    assert cvar0 <= budget and r0 < 0.05  # feasible, wasteful start
    for k in jax.random.split(jax.random.key(1), updates):
        st, _ = step(st, k)
    r1, cvar1 = measure(st.policy, jax.random.key(100))
    assert cvar1 <= budget, (r1, cvar1, budget)
    assert r1 > r0 + 0.3, (r0, r1)  # the optimum is 0.5
    # the policy learned *where* to send: almost always at s = 1, rarely at s = 0
    p = jax.nn.sigmoid(rl.policy_apply(st.policy.net, pcfg, jnp.array([[0.0], [1.0]]))[0][:, 0])
    assert p[1] > 0.95 and p[0] < 0.5, p



def test_joint_shares_split_the_error_by_first_order_contribution():
    """w_i = |q_i - theta_i| (omega_p ||J_p[:, i]|| + omega_r ||J_r[:, i]|| / 2), shares w_i / sum w times e,
    by hand on a 3-joint Jacobian; equal shares where no joint is off."""
    jac = np.zeros((6, 4))
    jac[:3, 0] = [3.0, 4.0, 0.0]          # ||J_p|| = 5
    jac[3:, 1] = [0.0, 0.0, 2.0]          # ||J_r|| = 2
    jac[:3, 2], jac[3:, 2] = [1.0, 0, 0], [0, 2.0, 0]  # 1 and 2
    jac[:, 3] = 7.0                        # a fourth column that is not scheduled
    q = np.array([0.1, 0.2, 0.3, 9.0])
    theta = np.array([0.1 - 0.2, 0.2 + 0.5, 0.3 - 1.0])
    e = 0.6
    w = np.array([0.2 * 0.5 * 5.0, 0.5 * 0.25 * 2.0, 1.0 * (0.5 * 1.0 + 0.25 * 2.0)])  # 0.5, 0.25, 1.0
    got = cppo.joint_shares(jnp.asarray(e), jnp.asarray(q), jnp.asarray(theta), jnp.asarray(jac), 0.5, 0.5)
    np.testing.assert_allclose(np.asarray(got), e * w / w.sum(), rtol=1e-6)
    assert math.isclose(float(jnp.sum(got)), e, rel_tol=1e-6)
    same = cppo.joint_shares(jnp.asarray(e), jnp.asarray(q), jnp.asarray(q[:3]), jnp.asarray(jac), 0.5, 0.5)
    np.testing.assert_allclose(np.asarray(same), np.full(3, e / 3), rtol=1e-6)


def test_joint_log_probs_against_numpy():
    """Each joint's term log Bernoulli(x_i) + x_i log Categorical(b_i); their sum is action_log_prob."""
    rng = np.random.default_rng(0)
    sl, hl = rng.normal(size=(5, 3)), rng.normal(size=(5, 3, 4))
    send, bins = rng.random((5, 3)) < 0.5, rng.integers(0, 4, (5, 3))
    p = 1.0 / (1.0 + np.exp(-sl))
    logsm = hl - np.log(np.exp(hl).sum(-1, keepdims=True))
    ref = np.where(send, np.log(p), np.log(1 - p)) + send * np.take_along_axis(logsm, bins[..., None], -1)[..., 0]
    got = rl.joint_log_probs(jnp.asarray(sl), jnp.asarray(hl), jnp.asarray(send), jnp.asarray(bins), True)
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-5, atol=1e-6)
    whole = rl.action_log_prob(jnp.asarray(sl), jnp.asarray(hl), jnp.asarray(send), jnp.asarray(bins), True)
    np.testing.assert_allclose(np.asarray(whole), ref.sum(-1), rtol=1e-5, atol=1e-6)


def _two_joint_segment(pcfg, policy, key, e=32, l=64):
    """Joint 0's sends remove the cost at s = 1; joint 1's sends change nothing. Shares: all on joint 0."""
    key_s, key_a = jax.random.split(key)
    s = jax.random.bernoulli(key_s, 0.5, (e, l + 1, 1)).astype(jnp.float32)
    send_l, hor_l = rl.policy_apply(policy.net, pcfg, s[:, :l])
    send, bins = rl.sample_action(key_a, send_l, hor_l)
    x = send.astype(jnp.float32)
    cost = (1.0 - x[..., 0]) * s[:, :l, 0]
    cost_j = jnp.stack([cost, jnp.zeros_like(cost)], axis=-1)
    return cppo.Segment(s[:, :l], send, bins, 1.0 - jnp.mean(x, -1), cost, s[:, l], (1.0 - x) / 2.0, cost_j)


def test_joint_credit_learns_which_joint_matters_on_a_probe_problem(updates=200):
    """Two joints, one of which matters: with per-joint credit the learner stops the idle joint's sends,
    keeps the other sending where it removes the cost, and holds the constraint."""
    lcfg = LearnConfig(gamma=0.9, gamma_c=0.1, cvar_steps=100, cvar_step_size=0.01, init_send_prob=0.99,
                       constraint_margin=0.1, lr_actor=3e-3, lr_reward_critic=3e-3, lr_cost_critic=3e-3,
                       update_epochs=2, entropy_coef=0.0, horizon_bins=2, hidden=16, max_grad_norm=1.0,
                       joint_credit=True)
    pcfg = rl.PolicyConfig(state_dim=1, num_joints=2, num_bins=2, hidden=(16, 16), branch_hidden=16)
    hyper = cppo.Hyper.of(lcfg)
    st = _probe_state(lcfg, pcfg, jax.random.key(0), small_head=True, outputs=2)
    assert rl.value_apply(st.critic_c, jnp.zeros((3, 1))).shape == (3, 2)

    @jax.jit
    def step(st, k):
        st, m = cppo.update_step(lcfg, pcfg, hyper, st, _two_joint_segment(pcfg, st.policy, k))
        return st, m

    for k in jax.random.split(jax.random.key(1), updates):
        st, m = step(st, k)
    seg = _two_joint_segment(pcfg, st.policy, jax.random.key(100), e=256, l=200)
    q_c = cppo.cost_returns(seg.cost, lcfg.gamma, 1, drop_tail=50)
    assert float(rl.cvar_sorted(q_c, lcfg.cvar_tail)) <= lcfg.gamma_c / (1 - lcfg.gamma)
    p = np.asarray(jax.nn.sigmoid(rl.policy_apply(st.policy.net, pcfg, jnp.array([[0.0], [1.0]]))[0]))
    assert p[1, 0] > 0.95, p                   # joint 0 keeps sending where it matters
    assert p[0, 1] < 0.1 and p[1, 1] < 0.1, p  # joint 1: never
    # the start is about 0.01; 0.5 with joint 1 silent; 0.75 once joint 0 sends at s = 1 alone, which both
    # this and the whole-action learner find after 300-600 updates (2 seeds each), more than a test affords
    assert float(jnp.mean(seg.reward)) > 0.45

# --- the learner on the pipeline ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny():
    cfg = load_config(None, TINY)
    learner, pred = cppo.make_learner(cfg)
    return cfg, learner, pred


def test_learners_differing_only_in_the_drivers_fields_share_their_programs(tiny):
    """How long, how many seeds, how evaluated and selected, and the Hyper fields (array arguments): the
    compiled programs never read these from the config, so a learner that differs in them alone is equal
    (and reuses the compiled round); a network field is not."""
    cfg, learner, _ = tiny
    lc = cfg.learn
    other = cfg.replace(learn=dataclasses.replace(lc, episodes=3 * lc.parallel_episodes, seeds=5, eval_episodes=7,
                                                  select_episodes=2, select_every=3, select_margin=0.4,
                                                  select_confirm=3, devices=1, gamma_c=2 * lc.gamma_c,
                                                  lr_actor=2 * lc.lr_actor, target_kl=0.01))
    la, lb = cppo.make_learner(other)[0], cppo.make_learner(cfg)[0]
    assert la == learner == lb and hash(la) == hash(learner)
    assert cppo._round_program(la) is cppo._round_program(learner)
    assert la.cfg.learn.episodes == 3 * lc.parallel_episodes  # the learner still carries its own config
    wider = cppo.make_learner(cfg.replace(learn=dataclasses.replace(lc, hidden=lc.hidden + 1)))[0]
    assert wider != learner and cppo._round_program(wider) is not cppo._round_program(learner)


def test_recomputed_states_are_those_the_policy_acted_on(tiny):
    """collect() recomputes each decision's state after the rollout; the actions the scheduler sampled
    inside the rollout must be exactly what the policy gives on those states with the slot's key."""
    cfg, _, pred = tiny
    cfg = cfg.replace(learn=dataclasses.replace(cfg.learn, feature_since_last=True, feature_deviation=True,
                                                feature_extrapolation=True,
                                                init_send_prob=0.05))
    learner, pred = cppo.make_learner(cfg)
    q = cppo._trajectories(cfg, jax.random.key(3), 2)
    bounds = cppo.fit_bounds(learner, q)
    st = cppo.init_state(learner, jax.random.key(4), bounds)
    from xsys_jax.system import pipeline as P

    ep = P.EpisodeParams(P.system_params(cfg.system), st.policy, pred)
    keys = jax.random.split(jax.random.key(5), 2)
    carry = jax.vmap(lambda qe: P.init_carry(learner.pipe, ep, qe[0]))(q)
    start = jnp.asarray(learner.segment, jnp.int32)
    step = jax.jit(lambda c, s: cppo.collect(learner, st.policy, ep, keys, q, c, s))  # one compile, two segments
    for j in range(2):  # two segments, so the scheduler state carries across a segment boundary
        carry, seg, out = step(carry, start * j)
    t = j * learner.segment + np.arange(learner.segment)
    pol_keys = jax.vmap(lambda k: jax.vmap(lambda tt: network.noise(k, tt, 5).key)(jnp.asarray(t)))(keys)
    send_l, hor_l = rl.policy_apply(st.policy.net, learner.pcfg, seg.states)
    resend, rebins = jax.vmap(jax.vmap(rl.sample_action))(pol_keys, send_l, hor_l)
    assert np.asarray(seg.send).any() and not np.asarray(seg.send).all()
    np.testing.assert_array_equal(np.asarray(resend), np.asarray(seg.send))
    sent = np.asarray(seg.send)
    np.testing.assert_array_equal(np.asarray(rebins)[sent], np.asarray(seg.bins)[sent])
    # a joint's horizon changes only when it sends (z travels with the packet)
    z = np.asarray(out.horizon)
    changed = np.concatenate([np.zeros_like(z[:, :1]), z[:, 1:] != z[:, :-1]], axis=1).astype(bool)
    assert not np.any(changed & ~sent)
    np.testing.assert_allclose(np.asarray(seg.cost), np.asarray(out.e), rtol=1e-6)



def test_joint_credit_segment_splits_reward_and_cost_by_joint(tiny):
    """With joint credit the segment carries per-joint rewards (1 - x_i) / I and per-joint costs, the
    pose error split by joint_shares on the twin's angles and the arm's Jacobian; both sum to the whole."""
    cfg, _, _ = tiny
    cfg = cfg.replace(learn=dataclasses.replace(cfg.learn, joint_credit=True, use_jacobian=False, init_send_prob=0.05))
    learner, pred = cppo.make_learner(cfg)
    q = cppo._trajectories(cfg, jax.random.key(3), 2)
    st = cppo.init_state(learner, jax.random.key(4), cppo.fit_bounds(learner, q))
    from xsys_jax.system import pipeline as P

    ep = P.EpisodeParams(P.system_params(cfg.system), st.policy, pred)
    carry = jax.vmap(lambda qe: P.init_carry(learner.pipe, ep, qe[0]))(q)
    keys = jax.random.split(jax.random.key(5), 2)
    _, seg, out = jax.jit(lambda c: cppo.collect(learner, st.policy, ep, keys, q, c, jnp.int32(0)))(carry)
    n_j = cfg.system.num_joints
    np.testing.assert_allclose(np.asarray(seg.reward_joint),
                               (1.0 - np.asarray(seg.send, np.float32)) / n_j, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(seg.reward_joint.sum(-1)), np.asarray(seg.reward), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(seg.cost_joint.sum(-1)), np.asarray(seg.cost), rtol=1e-4, atol=1e-8)
    kin = kinematics.along_trajectory(q[:, : learner.segment], backend=learner.backend, with_jacobian=True)
    ref = cppo.joint_shares(out.e, q[:, : learner.segment], out.theta, kin.jac, cfg.system.omega_pos, cfg.system.omega_rot)
    np.testing.assert_allclose(np.asarray(seg.cost_joint), np.asarray(ref), rtol=1e-4, atol=1e-8)
    assert float(jnp.min(seg.cost_joint)) >= 0.0 and float(jnp.max(seg.cost_joint)) > 0.0
    # the critics predict one value per joint; an update on the segment keeps everything finite
    assert rl.value_apply(st.critic_c, seg.states).shape == seg.cost_joint.shape
    st2, m = jax.jit(lambda s_, g: cppo.update(learner, cppo.Hyper.of(cfg.learn), s_, g))(st, seg)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves((st2._replace(key=None), m)))
    assert _max_diff(st2.policy.net, st.policy.net) > 0.0

def test_training_is_deterministic_and_logged(tiny, tmp_path):
    cfg, *_ = tiny
    a = cppo.train(cfg, tmp_path / "a", "cppo", progress=False)
    b = cppo.train(cfg, tmp_path / "b", "cppo", progress=False)
    ra, rb = logs.read_run(tmp_path / "a/cppo/seed1.mcap"), logs.read_run(tmp_path / "b/cppo/seed1.mcap")
    ta, tb = ra.table("/train"), rb.table("/train")
    assert len(ta["episode"]) == cfg.learn.episodes // cfg.learn.parallel_episodes * 5  # updates
    for k in ("packet_rate_hz", "mean_error", "cvar", "v", "loss_policy"):
        np.testing.assert_array_equal(ta[k], tb[k])
    assert a["eval"] == b["eval"]
    # the two seeds differ
    r0 = logs.read_run(tmp_path / "a/cppo/seed0.mcap").table("/train")
    assert not np.array_equal(r0["packet_rate_hz"], ta["packet_rate_hz"])
    # episodes of experience advance to the configured total; the budget is Gamma_c / (1 - gamma)
    assert ta["episode"][-1] == pytest.approx(cfg.learn.episodes)
    assert ta["cvar_threshold"][0] == pytest.approx(cfg.learn.gamma_c / (1 - cfg.learn.gamma))
    pol, cfg2 = cppo.load_policy(tmp_path / "a/cppo/seed1_policy.npz")
    assert cfg2 == cfg and pol.bounds.lo.shape == (35,)
    # a time limit already passed stops after the first round: the same first round, then saved and evaluated
    c = cppo.train(cfg, tmp_path / "c", "cppo", progress=False, time_limit_s=0.0)
    e_n = cfg.learn.parallel_episodes
    assert c["episodes"] == e_n and c["episodes_asked"] == cfg.learn.episodes
    rc = logs.read_run(tmp_path / "c/cppo/seed1.mcap")
    tc = rc.table("/train")
    assert len(tc["episode"]) == 5 and rc.messages["/summary"][-1]["episodes"] == e_n
    np.testing.assert_array_equal(tc["packet_rate_hz"], ta["packet_rate_hz"][:5])
    assert (tmp_path / "c/cppo/seed1_policy.npz").exists()


def _policy_leaves(path):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(cppo.load_policy(path)[0])]


def test_statistic_spread_is_a_bootstrap_over_whole_episodes():
    """The selection's upper bound: quantile - median of the statistic over resamples of whole episodes,
    against a plain loop; zero where the episodes cannot differ; linear in the returns' scale."""
    lcfg = LearnConfig()
    rng = np.random.default_rng(0)
    q = rng.gamma(2.0, 1.0, (6, 40)) * rng.uniform(0.5, 2.0, (6, 1))  # episodes of different severity
    got = cppo.statistic_spread(lcfg, q, 0.9, np.random.default_rng(5), resamples=50, per_episode=40)
    pick = np.random.default_rng(5).integers(0, 6, (50, 6))
    boot = []
    for row in pick:
        x = np.sort(np.concatenate([q[i] for i in row]))[::-1]
        boot.append(x[: int(np.ceil(0.05 * x.size))].mean())
    assert got == pytest.approx(np.quantile(boot, 0.9) - np.median(boot), rel=1e-12)
    assert got > 0.0
    assert cppo.statistic_spread(lcfg, 2.0 * q, 0.9, np.random.default_rng(5), 50, 40) == pytest.approx(2.0 * got)
    same = np.broadcast_to(q[:1], q.shape)
    assert cppo.statistic_spread(lcfg, same, 0.9, np.random.default_rng(5), 50, 40) == 0.0
    assert cppo.statistic_spread(lcfg, q, 0.0, np.random.default_rng(5)) == 0.0
    assert cppo.statistic_spread(lcfg, q[:1], 0.9, np.random.default_rng(5)) == 0.0
    # the mean constraint (WCVaR) bootstraps the mean; thinning keeps every k-th return of each episode
    mean = cppo.statistic_spread(dataclasses.replace(lcfg, constraint="mean"), q, 0.9, np.random.default_rng(5), 50, 20)
    b = [np.mean(q[row][:, ::2]) for row in pick]
    assert mean == pytest.approx(max(0.0, np.quantile(b, 0.9) - np.median(b)), rel=1e-12)


def test_validated_output_is_the_cheapest_snapshot_within_the_margin(tiny, tmp_path):
    """learn.select_episodes: after every round each seed's policy is validated on fresh episodes; the output
    is the snapshot of lowest validation packet rate among those within (1 - margin) of the budget: the very
    policy a run stopped at that round ends with. Without a qualifying snapshot the output is the last iterate."""
    cfg, *_ = tiny
    lc = cfg.learn
    sel = cfg.replace(learn=dataclasses.replace(lc, episodes=4 * lc.parallel_episodes, select_episodes=1,
                                                select_margin=0.5, gamma_c=0.2))
    res = cppo.train(sel, tmp_path / "sel", "cppo", progress=False)
    budget = 0.2 / (1 - lc.gamma)
    assert sorted(e["selected_episode"] > 0 for e in res["eval"]) == [True] * lc.seeds  # a loose budget: all qualify
    for s in range(lc.seeds):
        run = logs.read_run(tmp_path / f"sel/cppo/seed{s}.mcap")
        v = run.table("/select")
        np.testing.assert_array_equal(v["episode"], lc.parallel_episodes * np.arange(1, 5))
        np.testing.assert_allclose(v["limit"], 0.5 * budget, rtol=1e-6)
        np.testing.assert_array_equal(v["upper_bound"], v["statistic"])  # one validation episode: no spread
        ok = v["upper_bound"] <= v["limit"]
        best, chosen, picked = np.inf, [], -1  # the running choice, by hand
        for k in range(4):
            better = bool(ok[k] and v["packet_rate_hz"][k] < best)
            chosen.append(better)
            if better:
                best, picked = v["packet_rate_hz"][k], int(v["episode"][k])
        np.testing.assert_array_equal(v["chosen"], chosen)
        summ = run.messages["/summary"][-1]
        assert summ["selected_episode"] == picked == res["eval"][s]["selected_episode"]
        for k in ("packet_rate_hz", "constraint_statistic", "constraint_ok"):
            assert f"last_{k}" in summ
        sel_pol = _policy_leaves(tmp_path / f"sel/cppo/seed{s}_policy.npz")
        last_pol = _policy_leaves(tmp_path / f"sel/cppo/seed{s}_last_policy.npz")
        if picked < 0:  # nothing qualified: the last iterate, evaluated alike
            for a, b in zip(sel_pol, last_pol):
                np.testing.assert_array_equal(a, b)
            assert summ["packet_rate_hz"] == summ["last_packet_rate_hz"]
            continue
        # the chosen snapshot is what training stopped after `picked` episodes ends with
        short = cfg.replace(learn=dataclasses.replace(lc, episodes=picked, gamma_c=0.2))
        cppo.train(short, tmp_path / f"short{s}", "cppo", progress=False)
        ref = _policy_leaves(tmp_path / f"short{s}/cppo/seed{s}_policy.npz")
        for a, b in zip(sel_pol, ref):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    # an impossible margin leaves every seed its last iterate
    none = sel.replace(learn=dataclasses.replace(sel.learn, select_margin=0.999))
    res = cppo.train(none, tmp_path / "none", "cppo", progress=False)
    for s in range(lc.seeds):
        assert res["eval"][s]["selected_episode"] == -1
        for a, b in zip(_policy_leaves(tmp_path / f"none/cppo/seed{s}_policy.npz"),
                        _policy_leaves(tmp_path / f"none/cppo/seed{s}_last_policy.npz")):
            np.testing.assert_array_equal(a, b)
        assert res["eval"][s]["packet_rate_hz"] == res["eval"][s]["last_packet_rate_hz"]


def test_confirmed_output_is_the_cheapest_snapshot_passing_a_second_validation(tiny, tmp_path):
    """learn.select_confirm: every snapshot within the limit on validation is a candidate; after training
    the candidates are run again on fresh episodes, each seed's cheapest first, and the output is the first
    that passes again (the last iterate where none does). Checked against the /select and /confirm logs."""
    cfg, *_ = tiny
    lc = cfg.learn
    # gamma_c as in the test above (the same compiled programs); the limit 0.18 x budget is tight enough
    # that one seed's only candidate fails its second validation (3.75 against 3.6) and the other's passes
    sel = cfg.replace(learn=dataclasses.replace(lc, episodes=4 * lc.parallel_episodes, select_episodes=1,
                                                select_confirm=1, select_margin=0.82, gamma_c=0.2))
    res = cppo.train(sel, tmp_path / "conf", "cppo", progress=False)
    outcomes = []
    for s in range(lc.seeds):
        run = logs.read_run(tmp_path / f"conf/cppo/seed{s}.mcap")
        v = run.table("/select")
        np.testing.assert_array_equal(v["chosen"], v["upper_bound"] <= v["limit"])  # every qualifier kept
        cand = sorted(zip(v["packet_rate_hz"][v["chosen"]], v["episode"][v["chosen"]]))
        conf = run.messages.get("/confirm", [])
        outcomes += [c["passed"] for c in conf]
        # the tries: the candidates in order of validation packet rate, up to the first that passed
        n_try = next((k + 1 for k, c in enumerate(conf) if c["passed"]), len(cand))
        assert len(conf) == n_try
        for c, (rate, ep) in zip(conf, cand):
            assert c["episode"] == ep and c["validation_packet_rate_hz"] == pytest.approx(rate, rel=1e-12)
            assert c["passed"] == (c["upper_bound"] <= c["limit"])
        picked = conf[-1]["episode"] if conf and conf[-1]["passed"] else -1
        assert res["eval"][s]["selected_episode"] == picked == run.messages["/summary"][-1]["selected_episode"]
        sel_pol = _policy_leaves(tmp_path / f"conf/cppo/seed{s}_policy.npz")
        last_pol = _policy_leaves(tmp_path / f"conf/cppo/seed{s}_last_policy.npz")
        same = all(np.array_equal(a, b) for a, b in zip(sel_pol, last_pol))
        assert same == (picked < 0 or picked == 4 * lc.parallel_episodes)
    assert sorted(set(outcomes)) == [False, True]  # the budget is tight enough that a candidate fails


def test_policy_checkpoint_round_trip(tiny, tmp_path):
    cfg, learner, _ = tiny
    bounds = rl.MinMax(jnp.arange(35.0), jnp.arange(35.0) + 2.0)
    pol = cppo.init_policy(jax.random.key(7), learner.pcfg, bounds, 0.3)
    path = cppo.save_policy(tmp_path / "p.npz", pol, cfg, {"note": "x"})
    back, cfg2 = cppo.load_policy(path)
    assert cfg2 == cfg
    for x, y in zip(jax.tree_util.tree_leaves(pol), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    d = cppo.state_dim(cfg.learn, cfg.system.num_joints)
    p_send = jax.nn.sigmoid(rl.policy_apply(back.net, learner.pcfg, jnp.full((d,), 0.5))[0])
    np.testing.assert_allclose(np.asarray(p_send), 0.3, atol=0.02)  # the initial send probability
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(Exception, match="bad.npz"):
        cppo.load_policy(tmp_path / "bad.npz")


def test_initial_policy_sends_rarely_and_favours_the_configured_horizon(tiny):
    cfg, learner, _ = tiny
    lcfg = cfg.learn
    b = cppo.initial_horizon_bin(lcfg, cfg.system)
    grid = np.asarray(rl.bin_to_horizon(jnp.arange(lcfg.horizon_bins), lcfg.horizon_bins, cfg.system.h))
    assert grid[b] == min(grid, key=lambda z: abs(z - lcfg.init_horizon_ms))  # 50 slots: the first bin
    st = cppo.init_state(learner, jax.random.key(0), rl.MinMax(jnp.zeros(35), jnp.ones(35)))
    d = cppo.state_dim(lcfg, cfg.system.num_joints)
    s_l, h_l = rl.policy_apply(st.policy.net, learner.pcfg, jax.random.uniform(jax.random.key(1), (64, d)))
    np.testing.assert_allclose(np.asarray(jax.nn.sigmoid(s_l)), lcfg.init_send_prob, rtol=0.05)
    n_b = lcfg.horizon_bins
    want = math.exp(lcfg.init_horizon_logit) / (math.exp(lcfg.init_horizon_logit) + n_b - 1)
    np.testing.assert_allclose(np.asarray(jax.nn.softmax(h_l)[..., b]), want, atol=0.02)
    assert cppo.initial_horizon_bin(dataclasses.replace(lcfg, init_horizon_ms=0.0), cfg.system) is None
