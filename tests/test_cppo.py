"""The learner (xsys_jax.learn): the configuration's three parts, the state the policy sees, one update
of Algorithm 1 on a probe problem (the constraint statistic, the CRPO switch, the optimiser's states, early
stopping), the constrained learner on that problem, the transitions recomputed against the rollout, one
end-to-end training, training stopped (by its own stop, a non-finite value or SIGKILL) and resumed bit for
bit, and the checkpoint round trip."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax import logs
from xsys_jax.config import Config, ConfigError, LearnConfig, LearnProgram, SystemConfig, load_config
from xsys_jax.learn import checkpoint, cppo, policy as pol, policy_kernel, probe, rl, selection, train
from xsys_jax.learn.cppo import Stream
from xsys_jax.learn.selection import Runs, trajectories
from xsys_jax.system import pipeline as P
from xsys_jax.learn.variants import variant_config
from xsys_jax.system import network

from conftest import load_experiment

TINY = ["system.episode_ms=2500", "learn.segment_ms=500", "learn.parallel_episodes=2", "learn.episodes=4",
        "learn.seeds=2", "learn.predictor=linear", "learn.cvar_steps=20", "learn.eval_episodes=1",
        "learn.horizon_bins=10", "learn.hidden=16", "learn.update_epochs=1", "learn.cvar_pool=2"]
# the same program with the output rule on: what train() runs when it selects (validation inside the round)
TRAIN = TINY + ["learn.select_episodes=1", "learn.select_confirm=1", "learn.calibrate_episodes=1", "learn.gamma_c=0.05"]


# --- the configuration ----------------------------------------------------------------------------------


def test_every_learner_field_is_in_one_part_and_the_parts_are_generated_from_it():
    """Each field is program, sweep or run; Hyper holds the sweep fields and the sweep grid reads the same
    names; the program part holds no other field, so compiled code cannot read a sweep or run field."""
    parts = {f.name: f.metadata.get("part") for f in dataclasses.fields(LearnConfig)}
    assert set(parts.values()) == {"program", "sweep", "run"}
    assert all(f.metadata.get("doc") for f in dataclasses.fields(LearnConfig))
    assert cppo.Hyper._fields == LearnConfig.names("sweep")
    assert tuple(LearnProgram.__dataclass_fields__) == LearnConfig.names("program")
    assert load_experiment("sweep").HYPER == LearnConfig.names("sweep")
    lc = LearnConfig(lr_actor=1e-3, seeds=3, hidden=32)
    prog = lc.program()
    assert prog.hidden == 32 and not hasattr(prog, "lr_actor") and not hasattr(prog, "seeds")
    assert prog == LearnConfig(hidden=32).program() and hash(prog) == hash(LearnConfig(hidden=32).program())
    hyper = cppo.hyper_of(lc)
    assert float(hyper.lr_actor) == pytest.approx(1e-3) and hyper.lr_actor.dtype == jnp.float32


def test_variants_are_configs_of_one_learner():
    cfg = Config()
    assert variant_config(cfg, "cppo").learn == cfg.learn
    wdk = variant_config(cfg, "wdk").learn
    assert (wdk.two_branch, wdk.use_jacobian, wdk.constraint) == (False, False, "mean")
    assert variant_config(cfg, "ppo_lagrangian").learn.algorithm == "lagrangian"
    paper = variant_config(cfg, "cppo_paper").learn
    assert (paper.send_state, paper.send_head) == (False, "logit")
    assert variant_config(cfg, "cppo_logit").learn.send_head == "logit"
    with pytest.raises(ConfigError, match="unknown variant"):
        variant_config(cfg, "nope")


def test_impossible_learner_configs_are_refused():
    with pytest.raises(ConfigError, match="segment_ms"):
        load_config(None, ["system.episode_ms=3000", "learn.segment_ms=700"]).check_learner()
    with pytest.raises(ConfigError, match="horizon_bins"):
        cppo.make_learner(load_config(None, ["learn.horizon_bins=600"]))
    with pytest.raises(ConfigError, match="multiple of parallel_episodes"):
        load_config(None, ["learn.episodes=10", "learn.parallel_episodes=4"])
    for override, message in (("learn.algorithm=sac", "algorithm"), ("learn.cvar_pool=0", "learn.cvar_pool = 0"),
                              ("learn.select_confidence=1", "learn.select_confidence = 1.0"),
                              ("learn.select_episodes=-1", "learn.select_episodes = -1"),
                              ("learn.select_confirm=2", "needs select_episodes"),
                              ("learn.select_confirm=-1", "learn.select_confirm = -1"),
                              ("learn.joint_credit=true", "no such config field"),
                              ("learn.send_state=false", "needs send_state")):
        with pytest.raises(ConfigError, match=message):
            load_config(None, [override])
    with pytest.raises(ConfigError, match='calibrate_episodes = 8: shifts the trigger head.s threshold'):
        load_config(None, ["learn.send_head=logit", "learn.calibrate_episodes=8"])


# --- the policy's state ---------------------------------------------------------------------------------


def test_state_features_against_numpy():
    prog = LearnConfig(deviation_scale_rad=0.1).program()
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, 7).astype(np.float32)
    jac = rng.normal(size=(6, 7)).astype(np.float32)
    lo = rng.uniform(-2, -1, 35).astype(np.float32)
    hi = lo + rng.uniform(1, 3, 35).astype(np.float32)
    last_slot = np.array([-1, 3, 90, 100, 0], np.int32)
    last_value = np.array([0.0, 0.5, -0.5, 0.2, 0.9], np.float32)
    prev_slot = np.array([-1, -1, 80, 40, -1], np.int32)
    prev_value = np.array([0.0, 0.5, -0.4, 0.5, 0.9], np.float32)
    st = pol.SchedState(jnp.asarray(last_slot), jnp.asarray(last_value), jnp.ones(5, jnp.int32),
                        jnp.asarray(prev_slot), jnp.asarray(prev_value))
    got = np.asarray(pol.state_features(prog, SystemConfig(), rl.MinMax(jnp.asarray(lo), jnp.asarray(hi)),
                                        jnp.asarray(q), jnp.asarray(jac), jnp.asarray(100, jnp.int32), st))
    raw = np.concatenate([q[:5], jac[:, :5].reshape(-1)])
    base = np.clip((raw - lo) / (hi - lo), 0, 1)
    age = np.array([1.0, 97 / 500, 10 / 500, 0.0, 100 / 500])  # never sent -> 1; else slots over H = 500
    # the line through the last two sent samples, at t = 100 (hand-worked per joint)
    line = np.array([0.0,                       # none sent: the initial value held
                     0.5,                       # one sent: held
                     -0.5 + (-0.1 / 10) * 10,   # slope -0.01 per slot, 10 slots on
                     0.2,                       # sent at t itself
                     0.9])
    signed = q[:5] - line
    d = np.abs(signed)
    dev = np.log10((d + 1e-6) / 0.1)
    w = 0.5 * np.linalg.norm(jac[:3, :5], axis=0) + 0.25 * np.linalg.norm(jac[3:, :5], axis=0)  # omega 0.5 each
    pose = 0.5 * np.linalg.norm(jac[:3, :5] @ signed) + 0.25 * np.linalg.norm(jac[3:, :5] @ signed)
    u = np.log10((np.minimum(pose, 2.0 * w * d) + 1e-7) / prog.init_threshold)  # the pose trigger's input
    assert np.any(pose < 2.0 * w * d) and np.any(pose > 2.0 * w * d)  # both sides of the min are exercised
    np.testing.assert_allclose(got, np.concatenate([base, age, dev, u]), atol=1e-5)
    assert pol.state_dim(prog, 5) == got.shape[0] == 50
    assert pol.state_dim(LearnConfig(use_jacobian=False).program(), 5) == 5 + 3 * 5
    assert pol.state_dim(LearnConfig(use_jacobian=False, send_state=False, send_head="logit").program(), 5) == 5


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


# --- the probe problem (xsys_jax.learn.probe) -----------------------------------------------------------


_STEP = jax.jit(cppo.update, static_argnums=0)


def _probe(l=32, **kw):
    lcfg = LearnConfig(gamma=0.9, cvar_steps=2, horizon_bins=4, hidden=16, minibatch=64, minibatches=2,
                       update_epochs=1, **kw)
    learner = probe.learner(lcfg, l)
    st = probe.initial_state(learner, jax.random.key(4), send_prob=0.5, small_head=False, episodes=4)
    seg = probe.segment(learner.pcfg, st.policy, jax.random.key(3), e=4, l=l)
    return lcfg, learner, seg, st


def _max_diff(a, b):
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_constraint_statistic_is_taken_over_monte_carlo_cost_returns():
    """Q_c(t) = sum_k gamma^k c(t + k) to the segment's end, V_c(boot) discounted past it (a Python loop),
    less the last cvar_skip_end / (1 - gamma) decisions: 2 / 0.1 = 20, at most half the segment's 32."""
    lcfg, learner, seg, st = _probe()
    _, m = _STEP(learner, cppo.hyper_of(lcfg), st, seg)
    boot = np.asarray(rl.value_apply(st.critic_c, seg.boot)) / (1 - lcfg.gamma)
    cost = np.asarray(seg.cost, np.float64)
    ret = np.zeros_like(cost)
    for e in range(cost.shape[0]):
        g = boot[e]
        for t in reversed(range(32)):
            g = cost[e, t] + lcfg.gamma * g
            ret[e, t] = g
    assert learner.skipped == 16
    assert float(m.mean_cost_return) == pytest.approx(ret[:, :16].mean(), rel=1e-5)


@pytest.mark.parametrize("algorithm", ["cppo", "lagrangian"])
def test_reward_steps_leave_the_horizon_branch_alone(algorithm):
    """The reward does not depend on the horizons, so a reward step (the constraint met) gives the horizon
    branch's own parameters exactly zero gradient, entropy bonus included: they stay bit-identical. A cost
    step moves them."""
    lcfg, learner, seg, st = _probe(algorithm=algorithm, entropy_coef=0.01)

    def moved(gamma_c, lam=0.0):
        hyper = cppo.hyper_of(lcfg)._replace(gamma_c=jnp.asarray(gamma_c, jnp.float32))  # traced: one compile
        new, _ = _STEP(learner, hyper, st._replace(lam=jnp.asarray(lam, jnp.float32)), seg)
        return _max_diff(new.policy.net["horizon"], st.policy.net["horizon"]), _max_diff(new.policy.net["send"],
                                                                                        st.policy.net["send"])

    if algorithm == "cppo":  # a huge budget: a reward step; a tiny one: a cost step
        reward_step, cost_step = moved(1e3), moved(1e-6)
    else:  # PPO-Lagrangian: the cost term is weighted by the multiplier, so lam = 0 is a pure reward step
        reward_step, cost_step = moved(1e3, lam=0.0), moved(1e3, lam=1.0)
    assert reward_step[0] == 0.0 and reward_step[1] > 1e-4
    assert cost_step[0] > 1e-4


def test_a_reward_step_after_cost_steps_leaves_the_horizon_branch_alone():
    """The horizon branch has an Adam state of its own that reward steps do not step: after a cost step
    (which moves the branch and fills its moments), a reward step still leaves the branch and its Adam
    state bit-identical, while the rest of the policy moves. With one Adam state for the whole policy, the
    cost step's moments would carry the branch on through the reward step."""
    lcfg, learner, seg, st = _probe(entropy_coef=0.01)
    tiny_budget = cppo.hyper_of(lcfg)._replace(gamma_c=jnp.asarray(1e-6, jnp.float32))
    huge_budget = cppo.hyper_of(lcfg)._replace(gamma_c=jnp.asarray(1e3, jnp.float32))
    after_cost, m1 = _STEP(learner, tiny_budget, st, seg)
    assert float(m1.reward_step) == 0.0
    assert _max_diff(after_cost.policy.net["horizon"], st.policy.net["horizon"]) > 1e-4
    after_reward, m2 = _STEP(learner, huge_budget, after_cost, seg)
    assert float(m2.reward_step) == 1.0
    assert _max_diff(after_reward.policy.net["horizon"], after_cost.policy.net["horizon"]) == 0.0
    assert _max_diff(after_reward.policy.net["send"], after_cost.policy.net["send"]) > 1e-5
    adam = lambda st: st.opt_policy[1]  # noqa: E731  (clipping, then Adam per top-level key)
    assert _max_diff(adam(after_reward)["horizon"], adam(after_cost)["horizon"]) == 0.0
    assert _max_diff(adam(after_reward)["send"], adam(after_cost)["send"]) > 0.0


def test_crpo_switch_steers_under_the_margin_below_the_budget():
    """The learner's target is (1 - margin) budget (a traced Hyper leaf): with the budget at twice the
    batch's CVaR, margin 0 takes a reward step (the horizon branch stays bit-identical) and margin 0.9, a
    target at a fifth of the CVaR, a cost step. Both are within the budget itself, and the metrics say
    which step was taken: ``within_budget`` is not ``reward_step``."""
    lcfg, learner, seg, st = _probe(gamma_c=1.0, entropy_coef=0.01)
    _, m = _STEP(learner, cppo.hyper_of(lcfg), st, seg)
    gamma_c = 2.0 * float(m.cost_cvar) * (1.0 - lcfg.gamma)
    for margin, cost_step in ((0.0, False), (0.9, True)):
        hyper = cppo.hyper_of(lcfg)._replace(gamma_c=jnp.asarray(gamma_c, jnp.float32),
                                             constraint_margin=jnp.asarray(margin, jnp.float32))
        new, m2 = _STEP(learner, hyper, st, seg)
        assert float(m2.within_budget) == 1.0
        assert float(m2.reward_step) == (0.0 if cost_step else 1.0)
        assert (_max_diff(new.policy.net["horizon"], st.policy.net["horizon"]) > 0.0) == cost_step


def test_constraint_statistic_pools_the_last_updates_cost_returns():
    """cvar_pool = 3: the first update fills the pool with its own returns, later ones overwrite it as a
    ring; the statistic is the CVaR objective over the pool at the new v, an upper bound on the pool's
    sorted-tail CVaR. A zero, frozen cost critic makes the returns the discounted sums to the segment's end."""
    lcfg, learner, seg, st = _probe(cvar_pool=3)
    zero_head = lambda c: {"mlp": c["mlp"][:-1] + [jax.tree_util.tree_map(jnp.zeros_like, c["mlp"][-1])]}  # noqa: E731
    e = seg.reward.shape[0]
    hyper = cppo.hyper_of(lcfg)._replace(lr_cost_critic=jnp.zeros((), jnp.float32))
    st = st._replace(critic_c=zero_head(st.critic_c))
    refs = []
    for k in range(4):
        seg_k = probe.segment(learner.pcfg, st.policy, jax.random.key(10 + k), e=e, l=32)
        ref = cppo.cost_returns(seg_k.cost, lcfg.gamma, 1, drop_tail=learner.skipped)  # [E * L'] episode-major
        refs.append(np.asarray(ref).reshape(e, -1).T.reshape(-1))                     # the update's time-major order
        before = st
        st, m = _STEP(learner, hyper, st, seg_k)
        # each critic steps at its own rate: the cost critic's zero rate freezes it, the reward critic moves
        assert _max_diff(st.critic_c, before.critic_c) == 0.0 and _max_diff(st.critic_r, before.critic_r) > 0.0
        if k == 0:
            for row in np.asarray(st.pool):
                np.testing.assert_allclose(row, refs[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(st.pool), np.stack([refs[3], refs[1], refs[2]]), rtol=1e-5, atol=1e-6)
    pooled = jnp.asarray(np.concatenate([refs[3], refs[1], refs[2]]))
    assert math.isclose(float(m.cost_cvar), float(rl.cvar_objective(m.v, pooled, lcfg.cvar_tail)), rel_tol=1e-5)
    assert float(m.cost_cvar) >= float(rl.cvar_sorted(pooled, lcfg.cvar_tail)) - 1e-5


def test_target_kl_stops_the_policy_after_the_first_minibatch_that_passes_it():
    """A tiny target_kl: the first minibatch starts at the behaviour policy (KL 0) and steps; the second
    sees KL > 1.5 target and stops, so the policy equals one minibatch's step (minibatches = 1, same
    permutation). The critics go on: they match the run without the cap. target_kl = 0 takes every step."""
    lcfg, learner, seg, st = _probe(gamma_c=10.0, entropy_coef=0.01)
    one_learner = probe.learner(dataclasses.replace(lcfg, minibatches=1), 32)
    base = cppo.hyper_of(lcfg)
    capped, _ = _STEP(learner, base._replace(target_kl=jnp.asarray(1e-12, jnp.float32)), st, seg)
    one, _ = _STEP(one_learner, base, st, seg)
    free, _ = _STEP(learner, base, st, seg)
    # bit for bit on the CPU; a GPU's two programs (one and two minibatches) may sum in another order
    tol = 0.0 if jax.default_backend() == "cpu" else 1e-6
    assert _max_diff(capped.policy.net, one.policy.net) <= tol
    assert _max_diff(capped.opt_policy, one.opt_policy) <= tol
    assert _max_diff(free.policy.net, one.policy.net) > 1e-5  # 3.0e-4 on the CPU: the second minibatch's step
    assert _max_diff(capped.critic_r, free.critic_r) <= tol and _max_diff(capped.critic_c, free.critic_c) <= tol


def test_constrained_learner_on_a_probe_problem():
    """The start sends almost always and sits near the budget; the optimum (send at s = 1 only) is well
    inside it and reached in about 50 updates."""
    learner = probe.learner()
    st = probe.initial_state(learner, jax.random.key(0))
    r0, cvar0 = probe.measure(learner, st.policy, jax.random.key(99))
    budget = probe.PROBE.gamma_c / (1 - probe.PROBE.gamma)
    assert cvar0 <= budget and r0 < 0.05  # feasible, wasteful start
    st, _ = jax.jit(probe.train, static_argnums=(0, 4))(learner, cppo.hyper_of(probe.PROBE), st, jax.random.key(1), 300)
    r1, cvar1 = probe.measure(learner, st.policy, jax.random.key(100))
    assert cvar1 <= budget, (r1, cvar1, budget)
    assert r1 > r0 + 0.3, (r0, r1)  # the optimum is 0.5
    # the policy learned *where* to send: almost always at s = 1, rarely at s = 0
    p = jax.nn.sigmoid(rl.policy_apply(st.policy.net, learner.pcfg, jnp.array([[0.0], [1.0]]))[0][:, 0])
    assert p[1] > 0.95 and p[0] < 0.5, p


# --- the learner on the pipeline ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny():
    cfg = load_config(None, TINY)
    learner, pred = cppo.make_learner(cfg)
    return cfg, learner, pred


def test_learners_differing_only_in_sweep_and_run_fields_share_their_programs(tiny):
    """A learner is built from the system, the program part and the kinematics backend alone, so learners
    whose configs differ in sweep or run fields (or the seed, or the trajectory source) are equal and
    share the compiled round; a program field makes another program."""
    cfg, learner, _ = tiny
    lc = cfg.learn
    other = cfg.replace(seed=3, learn=dataclasses.replace(lc, episodes=3 * lc.parallel_episodes, seeds=5, eval_episodes=7,
                                                          select_episodes=2, select_confirm=3, devices=1,
                                                          gamma_c=2 * lc.gamma_c, lr_actor=2 * lc.lr_actor,
                                                          target_kl=0.01))
    la = cppo.make_learner(other)[0]
    assert la == learner and hash(la) == hash(learner)
    assert train._round_program(la) is train._round_program(learner)
    wider = cppo.make_learner(cfg.replace(learn=dataclasses.replace(lc, hidden=lc.hidden + 1)))[0]
    assert wider != learner and train._round_program(wider) is not train._round_program(learner)


@pytest.mark.slow  # a learner of its own (another init_send_prob) to compile; the training tests run the kept states
def test_recomputed_states_are_those_the_policy_acted_on(tiny):
    """collect() recomputes each decision's state after the rollout; the actions the scheduler sampled
    inside the rollout must be exactly what the policy gives on those states with the slot's key."""
    cfg, _, pred = tiny
    cfg = cfg.replace(learn=dataclasses.replace(cfg.learn, init_send_prob=0.05))
    learner, pred = cppo.make_learner(cfg)
    q = trajectories(cfg, jax.random.key(3), 2)
    bounds = pol.fit_bounds(learner.program, cfg.system, learner.backend, q)
    st = cppo.init_state(learner, jax.random.key(4), bounds)
    ep = P.EpisodeParams(P.system_params(cfg.system), pol.acting(st.policy), pred)
    keys = jax.random.split(jax.random.key(5), 2)
    carry = jax.vmap(lambda qe: P.init_carry(learner.pipe, ep, qe[0]))(q)
    start = jnp.asarray(learner.segment, jnp.int32)
    step = jax.jit(lambda c, s: cppo.collect(learner, st.policy, ep, keys, q, c, s))  # one compile, two segments
    for j in range(2):  # two segments, so the scheduler state carries across a segment boundary
        carry, seg, out = step(carry, start * j)
    t = j * learner.segment + np.arange(learner.segment)
    pol_keys = jax.vmap(lambda k: jax.vmap(lambda tt: network.noise(k, tt, 5).key)(jnp.asarray(t)))(keys)
    # the logits as the rollout computes them (the fused kernel on a GPU, rl.policy_apply elsewhere)
    send_l, hor_l = jax.vmap(jax.vmap(lambda s: policy_kernel.policy_logits(st.policy.net, learner.pcfg, s)))(seg.states)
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


def _recording_tries(monkeypatch, shapes: list) -> None:
    """Runs.run_tries, recording the (episodes, tries) of each evaluation call in ``shapes``."""
    run_tries = Runs.run_tries
    monkeypatch.setattr(Runs, "run_tries", lambda self, tries, stream, index, n: shapes.append((n, len(tries)))
                        or run_tries(self, tries, stream, index, n))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One training with the output rule, three rounds (TRAIN, 6 episodes): the run the training test reads
    and the one the resumed run must end as. Returns the config, the run's folder, train's summary and
    the (episodes, tries) of its evaluation calls."""
    cfg = load_config(None, TRAIN + ["learn.episodes=6"])
    out, shapes = tmp_path_factory.mktemp("trained"), []
    with pytest.MonkeyPatch.context() as mp:
        _recording_tries(mp, shapes)
        whole = train.train(cfg, out, "cppo", progress=False)
    return cfg, out / "cppo", whole, shapes


def test_training_is_deterministic_and_logged(trained, tmp_path, monkeypatch):
    cfg, a, _, shapes = trained
    shapes = list(shapes)
    _recording_tries(monkeypatch, shapes)  # and the calls of this test's own runs
    # every evaluation program run after the last round is one that training compiles ahead on a GPU: on the
    # CPU one try per call; side by side, the validation and confirmation's, the calibration's three offsets
    # and the final evaluation's four tries (output sampled and greedy, last iterate, trained snapshot)
    side_by_side = jax.default_backend() != "cpu"  # Runs.batch_tries' default
    assert sorted(set(shapes)) == sorted(train.shapes_after_training(cfg.learn, True, side_by_side))
    assert train.shapes_after_training(cfg.learn, True, False) == [(1, 1)]
    assert train.shapes_after_training(cfg.learn, True) == [(1, 1), (1, 3), (1, 4)]
    ta = logs.read_run(a / "seed1.mcap").table("/train")
    assert len(ta["episode"]) == cfg.learn.episodes // cfg.learn.parallel_episodes * 5  # updates
    # the two seeds differ
    r0 = logs.read_run(a / "seed0.mcap").table("/train")
    assert not np.array_equal(r0["packet_rate_hz"], ta["packet_rate_hz"])
    # episodes of experience advance to the configured total; the budget is Gamma_c / (1 - gamma); the
    # logged step kind is the switch's (statistic against (1 - margin) budget), not the budget test
    assert ta["episode"][-1] == pytest.approx(cfg.learn.episodes)
    budget = cfg.learn.gamma_c / (1 - cfg.learn.gamma)
    assert ta["budget"][0] == pytest.approx(budget)
    target = budget * (1 - cfg.learn.constraint_margin)
    np.testing.assert_array_equal(ta["reward_step"], (ta["statistic"] <= target).astype(float))
    np.testing.assert_array_equal(ta["within_budget"], ta["statistic"] <= budget)
    back, cfg2 = pol.load_policy(a / "seed1_policy.npz")
    assert cfg2 == cfg and back.bounds.lo.shape == (35,)
    # the calibrated offset: the largest of the three largest passing the first set that passed the second
    run = logs.read_run(a / "seed1.mcap")
    # the output rule validated the initial policy (episode 0) and the policy after each round
    np.testing.assert_array_equal(run.table("/select")["episode"],
                                  cfg.learn.parallel_episodes * np.arange(cfg.learn.episodes // cfg.learn.parallel_episodes + 1))
    # the output's tries, or the initial policy's where its calibration won (on the same episodes)
    won = run.messages["/summary"][-1]["calibrated_start"]
    # the calibrated trained snapshot is evaluated beside the output on the same episodes: the output itself
    # (to the bit) where the start did not win
    for s in range(2):
        summ = logs.read_run(a / f"seed{s}.mcap").messages["/summary"][-1]
        same = [summ[k] == summ["trained_" + k] for k in ("packet_rate_hz", "mean_error", "constraint_statistic")]
        assert all(same) if not summ["calibrated_start"] else not all(same), summ
    # the first set: the offsets from 0 up, the first twelve always, three more while some run passed the
    # largest tried
    grid = np.asarray(selection.CALIBRATION_OFFSETS)
    for topic in ("/calibrate", "/calibrate/start"):
        tables = [logs.read_run(a / f"seed{s}.mcap").table(topic) for s in range(2)]
        tried = [t["offset"][t["set"] == 0] for t in tables]
        n = len(tried[0])
        np.testing.assert_allclose(tried[1], tried[0])
        np.testing.assert_allclose(tried[0], grid[:n])
        assert n >= 12 and n % 3 == 0
        passed = np.stack([t["passed"][t["set"] == 0] for t in tables])  # [run, offset]
        assert n == len(grid) or not passed[:, -1].any()
        assert all(passed[:, lo - 1].any() for lo in range(12, n, 3))  # each chunk past the twelfth
    start = run.table("/calibrate/start")
    cal = start if won else run.table("/calibrate")
    first = cal["set"] == 0
    np.testing.assert_array_equal(cal["passed"], cal["upper_bound"] <= cal["limit"])
    top = sorted(cal["offset"][first][cal["passed"][first]], reverse=True)[:3]
    second = {o: p for o, p in zip(cal["offset"][~first], cal["passed"][~first])}
    want = max([o for o in top if second[o]], default=0.0)
    assert run.messages["/summary"][-1]["threshold_offset"] == pytest.approx(want)
    # scheduler.py --recalibrate on the trajectories training calibrated on: it undoes the saved offsets and
    # repeats training's calibration try for try, so it chooses the same offsets and evaluates the same outputs
    rows, _ = load_experiment("scheduler").evaluate_outputs(cfg, "cppo", a, 2, recalibrate=True)
    for s in range(2):
        logged = logs.read_run(a / f"seed{s}.mcap")
        summary = logged.messages["/summary"][-1]
        assert rows[s]["threshold_offset"] == pytest.approx(summary["threshold_offset"])
        chose = logged.messages["/calibrate/start" if summary["calibrated_start"] else "/calibrate"]
        tries = [(m["offset"], m["set"], m["passed"]) for m in chose]
        assert [(m["offset"], m["set"], m["passed"]) for m in rows[s]["calibration"]] == tries
        np.testing.assert_allclose([m["packet_rate_hz"] for m in rows[s]["calibration"]],
                                   [m["packet_rate_hz"] for m in chose], rtol=1e-6)
        # the saved trained snapshot, calibrated again as training calibrated it, evaluates as training's
        # own trained_* on the same episodes
        meta = pol.policy_meta(a / f"seed{s}_trained_policy.npz")
        assert meta["threshold_offset"] == pytest.approx(rows[s]["trained_threshold_offset"])
        assert not meta["calibrated_start"]
        for k in ("packet_rate_hz", "mean_error", "constraint_statistic"):
            assert rows[s]["trained_" + k] == pytest.approx(summary["trained_" + k], rel=1e-6)
    # a time limit already passed stops after the first round, then saves and evaluates: the same first round
    # again (training is deterministic)
    c = train.train(cfg, tmp_path / "c", "cppo", progress=False, time_limit_s=0.0)
    e_n = cfg.learn.parallel_episodes
    assert c["episodes"] == e_n and c["episodes_asked"] == cfg.learn.episodes
    rc = logs.read_run(tmp_path / "c/cppo/seed1.mcap")
    tc = rc.table("/train")
    assert len(tc["episode"]) == 5 and rc.messages["/summary"][-1]["episodes"] == e_n
    for k in ("packet_rate_hz", "mean_error", "cost_cvar", "v", "loss_policy", "reward_step"):
        np.testing.assert_array_equal(tc[k], ta[k][:5])
    assert (tmp_path / "c/cppo/seed1_policy.npz").exists()


# --- stopping and resuming (after the training test: the same programs) -------------------------------


def _leaves(path):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(pol.load_policy(path)[0])]


def _same_run(a: Path, b: Path, seeds: int):
    """The same output and last policies, the same /summary and the same training log, wall times aside."""
    for s in range(seeds):
        for name in (f"seed{s}_policy.npz", f"seed{s}_last_policy.npz"):
            for x, y in zip(_leaves(a / name), _leaves(b / name), strict=True):
                np.testing.assert_array_equal(x, y)
        ra, rb = logs.read_run(a / f"seed{s}.mcap"), logs.read_run(b / f"seed{s}.mcap")
        assert ra.complete and rb.complete
        drop = ("wall_s", "train_wall_s")
        for topic in ("/train", "/train/episodes", "/select", "/confirm", "/eval", "/summary"):
            ma = [{k: v for k, v in m.items() if k not in drop} for m in ra.messages.get(topic, [])]
            mb = [{k: v for k, v in m.items() if k not in drop} for m in rb.messages.get(topic, [])]
            assert ma == mb, topic


def test_a_run_stopped_after_each_round_and_resumed_ends_as_an_uninterrupted_one(trained, tmp_path):
    cfg, whole_dir, whole, _ = trained  # the uninterrupted run
    for k in (1, 2):  # stop after round 1, resume and stop after round 2, resume to the end
        part = train.train(cfg, tmp_path / "parts", "cppo", progress=False, resume=k > 1, stop_after=k,
                           checkpoint_name="ck.npz")
        assert part["stopped_after"] == k
        assert logs.read_run(tmp_path / "parts/cppo/seed0.mcap").table("/train")["update"][-1] == 5 * k
        assert (tmp_path / "parts/cppo/ck.npz").exists() and not (tmp_path / "parts/cppo/checkpoint.npz").exists()
    rest = train.train(cfg, tmp_path / "parts", "cppo", progress=False, resume=True, checkpoint_name="ck.npz")
    assert [r["constraint_statistic"] for r in rest["eval"]] == [r["constraint_statistic"] for r in whole["eval"]]
    _same_run(whole_dir, tmp_path / "parts/cppo", cfg.learn.seeds)
    # one name per quantity: no bare "cvar" anywhere in a run's log (error_cvar, cost_cvar, statistic)
    run = logs.read_run(whole_dir / "seed0.mcap")
    keys = {k for msgs in run.messages.values() for m in msgs for k in m}
    assert "cvar" not in keys and {"error_cvar", "cost_cvar", "constraint_statistic"} <= keys
    # another config cannot resume from this checkpoint
    other = cfg.replace(learn=dataclasses.replace(cfg.learn, lr_actor=1e-3))
    with pytest.raises(checkpoint.CheckpointMismatch, match="learn.lr_actor: 0.0003 in the checkpoint, 0.001 now"):
        train.train(other, tmp_path / "parts", "cppo", progress=False, resume=True, checkpoint_name="ck.npz")


def test_a_non_finite_value_stops_training_in_its_round_naming_it(tmp_path):
    cfg = load_config(None, TRAIN + ["learn.lr_actor=1e30", "learn.lr_reward_critic=1e30", "learn.lr_cost_critic=1e30"])
    with pytest.raises(train.NonFiniteError) as info:
        train.train(cfg, tmp_path / "nan", "cppo", progress=False)
    msg = str(info.value)
    assert "stopped in round 1" in msg and "is not finite" in msg and "of run seed" in msg
    assert "update" in msg
    run = logs.read_run(tmp_path / "nan/cppo/seed0.mcap")  # the log up to the stop, closed properly
    assert run.complete and len(run.messages["/train"]) == 5
    assert not (tmp_path / "nan/cppo/checkpoint.npz").exists()  # none was good


def _rounds_done(ckpt: Path) -> int:
    if not ckpt.exists():
        return 0
    with np.load(ckpt) as data:
        return json.loads(str(data["meta"]))["rounds_done"]


def _cli(out: Path, resume: bool) -> list[str]:
    return [sys.executable, "-m", "xsys_jax", "train", "--out", str(out), *TRAIN, "learn.episodes=12",
            *(["--resume"] if resume else [])]


@pytest.mark.slow
def test_sigkill_at_random_points_then_resume_is_bit_identical(tmp_path):
    """The CLI run (6 rounds) killed with SIGKILL four times at random moments (during start-up and
    compilation, or just after a new checkpoint: in the next rounds, their validation or their logs, or
    the evaluation after the last), resumed each time, then let finish; against one run never killed."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    subprocess.run(_cli(tmp_path / "whole", False), check=True, env=env, capture_output=True)
    rng = random.Random(0)
    ckpt = tmp_path / "killed/cppo/checkpoint.npz"
    kills, resume, rounds_at_kill = 0, False, []
    while True:
        proc = subprocess.Popen(_cli(tmp_path / "killed", resume), env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        if kills < 4:
            seen = ckpt.stat().st_mtime_ns if ckpt.exists() else 0
            # with every round done no checkpoint follows: the kill lands in start-up or the evaluation
            if rng.random() < 0.25 or _rounds_done(ckpt) == 6:
                time.sleep(rng.uniform(1.0, 10.0))  # start-up, compilation or the log's replay
            else:
                while proc.poll() is None and (not ckpt.exists() or ckpt.stat().st_mtime_ns == seen):
                    time.sleep(0.02)
                time.sleep(rng.uniform(0.0, 0.6))
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                kills += 1
                rounds_at_kill.append(_rounds_done(ckpt))
                resume = True
                continue
        assert proc.wait() == 0
        break
    assert kills == 4, kills
    print("rounds done at each kill:", rounds_at_kill)
    _same_run(tmp_path / "whole/cppo", tmp_path / "killed/cppo", 2)


def test_a_validating_round_is_a_round_and_an_evaluation_in_one_scan(tiny):
    """(After the training test, whose validating round and evaluation programs it reuses.) run_round_validating
    steps the validation episodes (the starting policy, no learning) in the same slot scan as the round's:
    its training state and metrics are run_round's, and its validation is what eval_round gives for the
    starting policy on those episodes."""
    from xsys_jax.learn.selection import _eval_program

    cfg, learner, pred = tiny
    s_n, e_n = cfg.learn.seeds, cfg.learn.parallel_episodes
    # the episodes two at a time: the program the other tests draw their two episodes with
    q = jnp.concatenate([trajectories(cfg, k, 2) for k in jax.random.split(jax.random.key(11), s_n * (e_n + 1) // 2)])
    q = q.reshape(s_n, e_n + 1, -1, 7)
    bounds = pol.fit_bounds(learner.program, cfg.system, learner.backend, q[0, :e_n])  # as train() fits them
    st = jax.vmap(lambda k: cppo.init_state(learner, k, bounds))(jax.random.split(jax.random.key(12), s_n))
    hyper = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (s_n,)), cppo.hyper_of(cfg.learn))
    ep = P.EpisodeParams(P.system_params(cfg.system), (), pred)
    q_t, q_v, key_v = q[:, :e_n], q[:, e_n:], jax.random.split(jax.random.key(13), s_n)
    st_b, m_b, (m_v, q_cv) = train._validating_round_program(learner)(hyper, ep, st, q_t, q_v, key_v)
    st_a, m_a = train._round_program(learner)(hyper, ep, st, q_t)
    m_e, q_ce = _eval_program(learner)(hyper, ep, st, q_v, key_v, jnp.zeros(s_n, bool))
    np.testing.assert_array_equal(jax.random.key_data(st_a.key), jax.random.key_data(st_b.key))
    for a, b in zip(jax.tree_util.tree_leaves((st_a._replace(key=()), m_a)),
                    jax.tree_util.tree_leaves((st_b._replace(key=()), m_b))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(m_v.packet_rate_hz, m_e.packet_rate_hz)  # the same sends
    np.testing.assert_allclose(q_cv, q_ce, rtol=1e-5)
    np.testing.assert_allclose(m_v.mean_error, m_e.mean_error, rtol=1e-5)
    assert not np.allclose(st_b.policy.net["send"][0]["w"], st.policy.net["send"][0]["w"])  # it learned


def test_initial_states_in_one_program_are_the_op_by_op_ones(tiny):
    """train() fits the bounds and makes every run's fresh learner in one compiled program
    (cppo.init_states): the same bounds and states, bit for bit, as fit_bounds and init_state run op by op."""
    cfg, learner, _ = tiny
    q = trajectories(cfg, jax.random.key(1), 2)
    keys = cppo.stream_keys(jax.random.split(jax.random.key(0), 3), Stream.INIT)
    bounds = pol.fit_bounds(learner.program, cfg.system, learner.backend, q)
    states = jax.vmap(lambda k: cppo.init_state(learner, k, bounds))(keys)
    raw = lambda t: [np.asarray(jax.random.key_data(a) if jnp.issubdtype(a.dtype, jax.dtypes.prng_key) else a)  # noqa: E731
                     for a in jax.tree_util.tree_leaves(t)]
    got = cppo.init_states(learner, q, keys)
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure((bounds, states))
    for a, b in zip(raw((bounds, states)), raw(got)):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a[0], a[1]) for a in raw(got[1].policy.net))  # each run its own draws


def test_stream_keys_are_distinct_and_fresh_episodes_ignore_the_training_key(tiny):
    """(After the validating-round test: the same evaluation program.) Validation, confirmation and evaluation draw their episodes and noise from streams of their own: the
    result does not depend on the training state's key (which the next training round splits), and two
    streams, or two rounds of one, give different episodes."""
    cfg, learner, pred = tiny
    seed_keys = jax.random.split(jax.random.key(0), 2)
    keys = {(s, i): np.asarray(jax.random.key_data(cppo.stream_keys(seed_keys, s, i)))
            for s in Stream for i in (0, 1)}
    flat = [k.tobytes() for ks in keys.values() for k in ks]
    assert len(set(flat)) == len(flat)  # every stream, index and seed its own key
    bounds = pol.fit_bounds(learner.program, cfg.system, learner.backend, trajectories(cfg, jax.random.key(1), 2))
    states = jax.vmap(lambda k: cppo.init_state(learner, k, bounds))(cppo.stream_keys(seed_keys, Stream.INIT))
    hyper = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (2,)), cppo.hyper_of(cfg.learn))
    runs = Runs(learner, cfg, P.EpisodeParams(P.system_params(cfg.system), (), pred), hyper, seed_keys,
                np.full(2, 2.0), batch_tries=False)
    other_key = states._replace(key=jax.random.split(jax.random.key(9), 2))
    # two tries per call, as the final evaluation makes them (sampled and greedy), side by side in one
    # program as on a GPU, and one call per try as on the CPU: the same results
    side = dataclasses.replace(runs, batch_tries=True)
    (m, q_c), (m2, q_c2) = side.fresh_many([(states, False), (other_key, False)], Stream.VALIDATE, 0, 1)
    np.testing.assert_array_equal(q_c, q_c2)
    np.testing.assert_array_equal(m.packet_rate_hz, m2.packet_rate_hz)
    (m1, q_c1), _ = runs.fresh_many([(states, False), (other_key, False)], Stream.VALIDATE, 0, 1)
    np.testing.assert_array_equal(m1.packet_rate_hz, m.packet_rate_hz)  # the same sends
    np.testing.assert_allclose(q_c1, q_c, rtol=2e-5)  # to float rounding: XLA's arithmetic for 2 runs, not 4
    (_, q_c3), (m_g, _) = side.fresh_many([(states, False), (states, True)], Stream.VALIDATE, 1, 1)
    assert not np.array_equal(q_c, q_c3)
    # greedy, the untrained trigger head sends where the pose trigger at init_threshold does; sampled,
    # the sigmoid's tail sends besides: more packets
    assert 0 < float(np.sum(m_g.packet_rate_hz)) < float(np.sum(m.packet_rate_hz))


@pytest.mark.slow  # a compile of its own, on the suite's longest file
def test_a_fresh_program_compiled_ahead_is_not_compiled_again(tiny, caplog):
    """Runs.compile_fresh (which training runs in a thread while its rounds run on a GPU) compiles the
    evaluation programs of k tries of n episodes and their episodes' programs, each shape in a thread of
    its own, and a later Runs.fresh_many of each shape finds them compiled."""
    import logging

    cfg, learner, pred = tiny
    seed_keys = jax.random.split(jax.random.key(0), 2)
    bounds = pol.fit_bounds(learner.program, cfg.system, learner.backend, trajectories(cfg, jax.random.key(1), 2))
    states = jax.vmap(lambda k: cppo.init_state(learner, k, bounds))(cppo.stream_keys(seed_keys, Stream.INIT))
    hyper = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (2,)), cppo.hyper_of(cfg.learn))
    runs = Runs(learner, cfg, P.EpisodeParams(P.system_params(cfg.system), (), pred), hyper, seed_keys,
                np.full(2, 2.0), batch_tries=True)  # as on a GPU
    drawn = []  # whether each draw of episodes during compile_fresh made values: none should

    def episodes(*a):
        q, key = Runs.episodes(runs, *a)
        drawn.append(not isinstance(q, jax.core.Tracer))
        return q, key

    runs.episodes = episodes
    compiled = lambda name: [r.message for r in caplog.records if f"Compiling jit({name})" in r.message]  # noqa: E731
    jax.config.update("jax_log_compiles", True)  # globally: a context would hold in this thread alone
    try:
        with caplog.at_level(logging.WARNING):
            runs.compile_fresh(states, [(3, 2), (2, 3)])  # shapes no other test uses
            assert len(compiled("eval_round")) == 2
            assert drawn == [False, False]  # traced for their shapes, not run
            del runs.episodes
            draws = len(compiled("draw"))  # the episodes' programs, lowered from shapes (unless compiled before)
            (m, q_c), _ = runs.fresh_many([(states, False), (states, True)], Stream.VALIDATE, 2, 3)
            (m3, _), _, _ = runs.fresh_many([(states, False)] * 3, Stream.VALIDATE, 2, 2)
            assert len(compiled("eval_round")) == 2 and len(compiled("draw")) == draws
    finally:
        jax.config.update("jax_log_compiles", False)
    assert m.packet_rate_hz.shape == (2, 3) and np.isfinite(q_c).all()
    assert m3.packet_rate_hz.shape == (2, 2)


def test_policy_checkpoint_round_trip(tiny, tmp_path):
    cfg, learner, _ = tiny
    bounds = rl.MinMax(jnp.arange(35.0), jnp.arange(35.0) + 2.0)
    p = pol.init_policy(jax.random.key(7), learner.pcfg, bounds, 0.3)
    path = pol.save_policy(tmp_path / "p.npz", p, cfg, {"note": "x", "threshold_offset": 0.25})
    back, cfg2 = pol.load_policy(path)
    assert cfg2 == cfg and pol.policy_meta(path) == {"note": "x", "threshold_offset": 0.25}
    for x, y in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    d = pol.state_dim(cfg.learn.program(), cfg.system.num_joints)
    s = jnp.full((d,), 0.5)
    np.testing.assert_array_equal(np.asarray(rl.policy_apply(back.net, learner.pcfg, s)[0]),
                                  np.asarray(rl.policy_apply(p.net, learner.pcfg, s)[0]))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(pol.PolicyError, match="bad.npz"):
        pol.load_policy(tmp_path / "bad.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(pol.PolicyError, match="not a policy checkpoint"):
        pol.load_policy(tmp_path / "other.npz")


def test_initial_policy_sends_rarely_and_favours_the_configured_horizon(tiny):
    cfg, learner, _ = tiny
    prog = learner.program
    b = pol.initial_horizon_bin(prog, cfg.system)
    grid = np.asarray(rl.bin_to_horizon(jnp.arange(prog.horizon_bins), prog.horizon_bins, cfg.system.h))
    assert grid[b] == min(grid, key=lambda z: abs(z - prog.init_horizon_ms))  # 50 slots: the first bin
    st = cppo.init_state(learner, jax.random.key(0), rl.MinMax(jnp.zeros(35), jnp.ones(35)))
    d, n_j = pol.state_dim(prog, cfg.system.num_joints), cfg.system.num_joints
    states = jax.random.uniform(jax.random.key(1), (64, d), minval=-1.0, maxval=1.0)
    s_l, h_l = rl.policy_apply(st.policy.net, learner.pcfg, states)
    # the trigger head starts at its threshold: logit kappa u, u the state's last block (|theta| < 0.05 decades)
    assert learner.pcfg.trigger_index == d - n_j
    np.testing.assert_allclose(np.asarray(s_l), prog.trigger_sharpness * np.asarray(states[:, -n_j:]),
                               atol=0.05 * prog.trigger_sharpness)
    logit_head = cppo.make_learner(cfg.replace(learn=dataclasses.replace(cfg.learn, send_head="logit")))[0]
    st_l = cppo.init_state(logit_head, jax.random.key(0), rl.MinMax(jnp.zeros(35), jnp.ones(35)))
    s_p = rl.policy_apply(st_l.policy.net, logit_head.pcfg, states)[0]
    np.testing.assert_allclose(np.asarray(jax.nn.sigmoid(s_p)), prog.init_send_prob, rtol=0.05)
    n_b = prog.horizon_bins
    want = math.exp(prog.init_horizon_logit) / (math.exp(prog.init_horizon_logit) + n_b - 1)
    np.testing.assert_allclose(np.asarray(jax.nn.softmax(h_l)[..., b]), want, atol=0.02)
    assert pol.initial_horizon_bin(LearnConfig(init_horizon_ms=0.0).program(), cfg.system) is None


@pytest.mark.parametrize("two_branch", [True, False])
def test_a_shifted_threshold_lowers_every_send_logit_by_kappa_times_the_offset(tiny, two_branch):
    """shift_threshold raises theta_i(s) by the offset for each run of a batch: the trigger head's logit
    kappa (u - theta - offset), the horizon logits unchanged, with two branches and with one network."""
    cfg, _, _ = tiny
    cfg = cfg.replace(learn=dataclasses.replace(cfg.learn, two_branch=two_branch))
    learner = cppo.make_learner(cfg)[0]
    d, n_j = pol.state_dim(learner.program, cfg.system.num_joints), cfg.system.num_joints
    keys = jax.random.split(jax.random.key(3), 2)
    runs = jax.vmap(lambda k: cppo.init_state(learner, k, rl.MinMax(jnp.zeros(35), jnp.ones(35))).policy)(keys)
    offset = jnp.asarray([0.0, 0.25])
    shifted = pol.shift_threshold(runs, offset, n_j)
    states = jax.random.uniform(jax.random.key(1), (16, d), minval=-1.0, maxval=1.0)
    for s in range(2):
        one = lambda p, s=s: jax.tree_util.tree_map(lambda a: a[s], p.net)  # noqa: E731
        s0, h0 = rl.policy_apply(one(runs), learner.pcfg, states)
        s1, h1 = rl.policy_apply(one(shifted), learner.pcfg, states)
        np.testing.assert_allclose(np.asarray(s1), np.asarray(s0) - learner.program.trigger_sharpness * float(offset[s]),
                                   rtol=1e-6, atol=1e-4)
        np.testing.assert_array_equal(np.asarray(h1), np.asarray(h0))
    # undone by the opposite offset (what scheduler.py --recalibrate does first)
    back = pol.shift_threshold(shifted, -offset, n_j)
    for x, y in zip(jax.tree_util.tree_leaves(back.net), jax.tree_util.tree_leaves(runs.net), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-7)


def test_calibration_tries_the_three_largest_offsets_that_passed_the_first_set():
    """Per run, the three largest offsets passing the first set, largest first (-1 past the last)."""
    from xsys_jax.learn.selection import _largest_passing

    passed = np.array([[1, 1, 0, 0], [1, 0, 0, 1], [0, 1, 0, 1], [1, 1, 0, 0], [0, 0, 0, 1]], bool)  # [K=5, S=4]
    np.testing.assert_array_equal(_largest_passing(passed, 3), [[3, 3, -1, 4], [1, 2, -1, 2], [0, 0, -1, 1]])
