"""The C-PPO building blocks (xsys_jax.learn.rl) against plain Python / NumPy references, hand-worked values
and the invariants the training loop relies on (the CRPO switch, jit and vmap)."""

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax import nn
from xsys_jax.learn import rl

_RNG = np.random.default_rng(0)

# The library is un-jitted; the tests jit it, because on a small CPU every eager op costs a compilation
# of its own (the file would take twice as long).
_gae = jax.jit(rl.gae)
_cvar_update = jax.jit(rl.cvar_update, static_argnames=("steps",))
_crpo = jax.jit(rl.crpo_policy_loss)
_policy_apply = jax.jit(rl.policy_apply, static_argnums=(1,))
_policy_init = jax.jit(rl.policy_init, static_argnums=(1,))
_log_prob = jax.jit(rl.action_log_prob)
_entropy = jax.jit(rl.action_entropy)
_b2h = jax.jit(rl.bin_to_horizon, static_argnums=(1, 2))
_h2b = jax.jit(rl.horizon_to_bin, static_argnums=(1, 2))
_minmax_fit = jax.jit(rl.minmax_fit)
_minmax_apply = jax.jit(rl.minmax_apply)
_lagrangian = jax.jit(rl.lagrangian_policy_loss)
_lagrange_update = jax.jit(rl.lagrange_update)
_value_apply = jax.jit(rl.value_apply)


# ----------------------------------------------------------------------------------------------- GAE


def _gae_loop(rewards, values, bootstrap, gamma, lam, dones=None):
    """cleanrl's double loop over batch and (reversed) time, in float64."""
    t_len, batch = rewards.shape
    dones = np.zeros((t_len, batch), bool) if dones is None else dones
    adv = np.zeros((t_len, batch))
    for b in range(batch):
        last = 0.0
        for t in reversed(range(t_len)):
            next_value = bootstrap[b] if t == t_len - 1 else values[t + 1, b]
            mask = 0.0 if dones[t, b] else 1.0
            delta = rewards[t, b] + gamma * mask * next_value - values[t, b]
            last = delta + gamma * lam * mask * last
            adv[t, b] = last
    return adv, adv + values


@pytest.mark.parametrize("with_dones", [False, True])
def test_gae_matches_python_loop(with_dones):
    t_len, batch = 17, 4
    rewards = _RNG.normal(size=(t_len, batch)).astype(np.float32)
    values = _RNG.normal(size=(t_len, batch)).astype(np.float32)
    bootstrap = _RNG.normal(size=(batch,)).astype(np.float32)
    dones = (_RNG.uniform(size=(t_len, batch)) < 0.2) if with_dones else None
    if with_dones:
        assert dones.any()
    adv, ret = _gae(rewards, values, bootstrap, 0.97, 0.9, dones)
    adv_ref, ret_ref = _gae_loop(
        rewards.astype(np.float64), values.astype(np.float64), bootstrap.astype(np.float64), 0.97, 0.9, dones
    )
    assert adv.shape == ret.shape == (t_len, batch)
    np.testing.assert_allclose(adv, adv_ref, atol=1e-5)
    np.testing.assert_allclose(ret, ret_ref, atol=1e-5)


def test_gae_gamma_one_lambda_one_by_hand():
    # gamma = lambda = 1: the return is the plain reward-to-go plus the bootstrap.
    # r = [1, 2, 3], V = [0.5, 1, 1.5], V(s_T) = 2:
    #   returns = [1+2+3+2, 2+3+2, 3+2] = [8, 7, 5]; advantages = returns - V = [7.5, 6, 3.5].
    rewards = jnp.array([[1.0], [2.0], [3.0]])
    values = jnp.array([[0.5], [1.0], [1.5]])
    bootstrap = jnp.array([2.0])
    adv, ret = _gae(rewards, values, bootstrap, 1.0, 1.0, None)
    np.testing.assert_allclose(ret[:, 0], [8.0, 7.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(adv[:, 0], [7.5, 6.0, 3.5], atol=1e-6)
    # An episode ends after step 1: returns = [1+2, 2, 3+2] = [3, 2, 5], nothing crosses the boundary.
    dones = jnp.array([[False], [True], [False]])
    adv, ret = _gae(rewards, values, bootstrap, 1.0, 1.0, dones)
    np.testing.assert_allclose(ret[:, 0], [3.0, 2.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(adv[:, 0], [2.5, 1.0, 3.5], atol=1e-6)
    # lambda = 0: one-step TD errors, delta_t = r_t + gamma V_{t+1} - V_t = [1+1-0.5, 2+1.5-1, 3+2-1.5].
    adv, _ = _gae(rewards, values, bootstrap, 1.0, 0.0, None)
    np.testing.assert_allclose(adv[:, 0], [1.5, 2.5, 3.5], atol=1e-6)


# ---------------------------------------------------------------------------------------------- CVaR


def _normal_samples(n=2000, seed=1):
    return np.random.default_rng(seed).normal(size=n).astype(np.float32)


def test_cvar_sorted_against_numpy():
    x = _RNG.normal(size=30).astype(np.float32)
    for alpha in (0.05, 0.1, 0.5, 1.0, 0.01):
        k = max(1, math.ceil(alpha * 30 - 1e-9))
        expect = np.sort(x.astype(np.float64))[::-1][:k].mean()
        np.testing.assert_allclose(rl.cvar_sorted(jnp.asarray(x), alpha), expect, rtol=1e-6, atol=1e-6)
    # alpha * N = 100 exactly: the worst 100 of 2000 (float32 rounding must not make it 101).
    s = _normal_samples()
    np.testing.assert_allclose(rl.cvar_sorted(jnp.asarray(s), 0.05), np.sort(s)[-100:].mean(), rtol=1e-6)


def test_cvar_objective_minimum_is_sorted_cvar():
    samples = jnp.asarray(_normal_samples())
    alpha = 0.05
    reference = float(rl.cvar_sorted(samples, alpha))
    objective = jax.jit(jax.vmap(rl.cvar_objective, in_axes=(0, None, None)), static_argnums=(2,))
    # The convex piecewise-linear objective has its kinks at the samples, so its minimum over v is its
    # minimum over the samples; it is attained at the 100th largest (alpha N = 100).
    at_samples = np.asarray(objective(samples, samples, alpha))
    np.testing.assert_allclose(at_samples.min(), reference, rtol=1e-4)
    var = np.sort(np.asarray(samples))[-100]
    np.testing.assert_allclose(rl.cvar_objective(var, samples, alpha), reference, rtol=1e-4)
    # ... and every other v, on a dense grid, is no lower (the objective is an upper bound of the CVaR).
    grid = jnp.linspace(-3.0, 4.0, 1401)
    assert np.asarray(objective(grid, samples, alpha)).min() >= reference * (1 - 1e-5)
    # Hand-worked: samples [0, 1, 2, 3], alpha = 0.5 -> the mean of the worst two is 2.5;
    # at v = 2: 2 + (0 + 0 + 0 + 1) / 4 / 0.5 = 2.5; at v = 0: 0 + 6 / 4 / 0.5 = 3.
    four = jnp.array([0.0, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(rl.cvar_objective(2.0, four, 0.5), 2.5, atol=1e-6)
    np.testing.assert_allclose(rl.cvar_objective(0.0, four, 0.5), 3.0, atol=1e-6)
    np.testing.assert_allclose(rl.cvar_sorted(four, 0.5), 2.5, atol=1e-6)


def test_cvar_threshold_step_by_hand():
    # samples [0, 1, 2, 3], alpha = 0.5, v = 0.5: P[x > v] = 0.75, subgradient 1 - 0.75 / 0.5 = -0.5,
    # so one step of beta = 0.1 moves v to 0.5 + 0.05 = 0.55. Zero steps leave v alone.
    four = jnp.array([0.0, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(rl.cvar_subgradient(0.5, four, 0.5), -0.5, atol=1e-7)
    np.testing.assert_allclose(rl.cvar_threshold_update(0.5, four, 0.5, 0.1, 1), 0.55, atol=1e-6)
    np.testing.assert_allclose(rl.cvar_threshold_update(0.5, four, 0.5, 0.1, 0), 0.5, atol=0)
    # Two steps: at 0.55 the subgradient is still -0.5 -> 0.6.
    np.testing.assert_allclose(rl.cvar_threshold_update(0.5, four, 0.5, 0.1, 2), 0.6, atol=1e-6)


def test_cvar_threshold_update_converges_to_quantile():
    samples = jnp.asarray(_normal_samples())
    alpha, beta, steps = 0.05, 1e-2, 2000
    # From v = 0 the step is beta (P[x > v] / alpha - 1) ~ 9 beta; near the 95 % quantile q the error
    # contracts by (1 - beta f(q) / alpha) ~ 0.979 per step, so 2000 steps converge well within beta.
    v, cvar = _cvar_update(jnp.float32(0.0), samples, alpha, beta, steps=steps)
    q = np.quantile(np.asarray(samples, np.float64), 1 - alpha)
    assert abs(float(v) - q) < 3 * beta
    reference = float(rl.cvar_sorted(samples, alpha))
    np.testing.assert_allclose(cvar, reference, rtol=1e-3)
    assert float(cvar) >= reference * (1 - 1e-6)  # the RU objective bounds the CVaR from above
    # The paper's defaults (K = 500, beta = 2e-3) from a warm start near the quantile stay there.
    v_k, cvar_k = _cvar_update(v, samples, alpha, 2e-3, steps=500)
    assert abs(float(v_k) - q) < 3 * beta
    np.testing.assert_allclose(cvar_k, reference, rtol=1e-3)


def test_cvar_update_vmaps_over_batches():
    samples = jnp.asarray(np.random.default_rng(3).exponential(size=(3, 400)).astype(np.float32))
    v0 = jnp.array([0.0, 1.0, 5.0])
    batched = jax.jit(jax.vmap(rl.cvar_update, in_axes=(0, 0, None, None, None)), static_argnums=(4,))
    v, cvar = batched(v0, samples, 0.05, 1e-2, 300)
    for i in range(3):
        v_i, cvar_i = _cvar_update(v0[i], samples[i], 0.05, 1e-2, steps=300)
        np.testing.assert_allclose(v[i], v_i, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(cvar[i], cvar_i, rtol=1e-6, atol=1e-6)


# -------------------------------------------------------------------------------------- policy losses


def _surrogate_np(logp_new, logp_old, adv, eps):
    r = np.exp(np.asarray(logp_new, np.float64) - np.asarray(logp_old, np.float64))
    adv = np.asarray(adv, np.float64)
    return np.mean(np.minimum(r * adv, np.clip(r, 1 - eps, 1 + eps) * adv))


def test_ppo_surrogate_by_hand():
    # eps = 0.2. (r, A) -> min(r A, clip(r) A):
    #   (1.5, +1) -> min(1.5, 1.2) = 1.2     (clipped above)
    #   (1.5, -1) -> min(-1.5, -1.2) = -1.5  (unclipped: a bad action made likelier is not forgiven)
    #   (0.5, +1) -> min(0.5, 0.8) = 0.5     (unclipped)
    #   (0.5, -1) -> min(-0.5, -0.8) = -0.8  (clipped below)
    #   (1.0, +2) -> 2
    # mean = (1.2 - 1.5 + 0.5 - 0.8 + 2) / 5 = 0.28.
    r = jnp.array([1.5, 1.5, 0.5, 0.5, 1.0])
    adv = jnp.array([1.0, -1.0, 1.0, -1.0, 2.0])
    logp_old = jnp.array([-1.0, -2.0, -0.5, -3.0, -1.5])
    logp_new = logp_old + jnp.log(r)
    np.testing.assert_allclose(rl.ppo_surrogate(logp_new, logp_old, adv, 0.2), 0.28, atol=1e-6)
    # d/d logp_new of r A is r A where the unclipped term is the min, 0 where clipping holds it:
    grad = jax.grad(rl.ppo_surrogate)(logp_new, logp_old, adv, 0.2)
    np.testing.assert_allclose(grad, np.array([0.0, -1.5, 0.5, 0.0, 2.0]) / 5, atol=1e-6)


def test_crpo_switch_losses_match_hand_values():
    n = 64
    logp_old = jnp.asarray(_RNG.normal(size=n).astype(np.float32) - 2.0)
    logp_new = logp_old + jnp.asarray(_RNG.normal(scale=0.3, size=n).astype(np.float32))
    adv_r = jnp.asarray(_RNG.normal(size=n).astype(np.float32))
    adv_c = jnp.asarray(_RNG.normal(size=n).astype(np.float32))
    budget, eps = 2.0, 0.2
    want_r = -_surrogate_np(logp_new, logp_old, adv_r, eps)
    want_c = -_surrogate_np(logp_new, logp_old, -np.asarray(adv_c), eps)
    assert abs(want_r - want_c) > 1e-2  # the two sides are distinguishable
    for cvar, want, ok in ((1.0, want_r, 1.0), (2.0, want_r, 1.0), (2.5, want_c, 0.0)):
        loss, metrics = _crpo(logp_new, logp_old, adv_r, adv_c, cvar, budget, eps)
        np.testing.assert_allclose(loss, want, rtol=1e-5, atol=1e-6)
        assert float(metrics["constraint_ok"]) == ok
        np.testing.assert_allclose(metrics["loss_reward"], want_r, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(metrics["loss_cost"], want_c, rtol=1e-5, atol=1e-6)
    # Ratio metrics against NumPy.
    r = np.exp(np.asarray(logp_new, np.float64) - np.asarray(logp_old, np.float64))
    np.testing.assert_allclose(metrics["approx_kl"], np.mean(r - 1 - np.log(r)), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(metrics["clip_frac"], np.mean(np.abs(r - 1) > eps), atol=1e-6)


@jax.jit
def _neg_loss_grad_jit(logp_new, adv_r, adv_c, cvar):
    f = lambda lp: -rl.crpo_policy_loss(lp, jnp.zeros(1), adv_r, adv_c, cvar, 1.0, 0.2)[0]
    return jax.grad(f)(logp_new)


def _neg_loss_grad(logp_new, adv_r, adv_c, cvar):
    """d(-loss)/d logp_new for one sample, budget 1 (the ascent direction on log pi(a|s))."""
    return float(_neg_loss_grad_jit(logp_new, adv_r, adv_c, jnp.float32(cvar))[0])


def test_crpo_gradients_point_the_right_way():
    at = jnp.zeros(1)  # r = 1
    # Reward side (cvar < budget): a positive A_r makes the action likelier; A_c is ignored.
    np.testing.assert_allclose(_neg_loss_grad(at, jnp.array([1.0]), jnp.array([5.0]), 0.5), 1.0, atol=1e-6)
    np.testing.assert_allclose(_neg_loss_grad(at, jnp.array([-1.0]), jnp.array([5.0]), 0.5), -1.0, atol=1e-6)
    # Cost side (cvar > budget): a costly action (A_c > 0) is made less likely, a cheap one likelier,
    # whatever A_r says.
    np.testing.assert_allclose(_neg_loss_grad(at, jnp.array([9.0]), jnp.array([1.0]), 1.5), -1.0, atol=1e-6)
    np.testing.assert_allclose(_neg_loss_grad(at, jnp.array([9.0]), jnp.array([-1.0]), 1.5), 1.0, atol=1e-6)
    # Pessimistic clipping on the cost side: a cheap action (A_c = -1) already at r = 1.5 > 1 + eps gets
    # no further push (loss = -min(1.5 * 1, 1.2 * 1) = -1.2, flat in r); the optimistic form
    # min(r A_c, clip(r) A_c) would keep descending along r A_c = -1.5.
    lp = jnp.log(jnp.array([1.5]))
    loss, _ = _crpo(lp, jnp.zeros(1), jnp.zeros(1), -jnp.ones(1), 1.5, 1.0, 0.2)
    np.testing.assert_allclose(loss, -1.2, atol=1e-6)
    np.testing.assert_allclose(_neg_loss_grad(lp, jnp.zeros(1), -jnp.ones(1), 1.5), 0.0, atol=1e-7)
    # A costly action (A_c = +1) already at r = 0.5 < 1 - eps: -min(0.5 * -1, 0.8 * -1) = 0.8, flat.
    lp = jnp.log(jnp.array([0.5]))
    loss, _ = _crpo(lp, jnp.zeros(1), jnp.zeros(1), jnp.ones(1), 1.5, 1.0, 0.2)
    np.testing.assert_allclose(loss, 0.8, atol=1e-6)
    np.testing.assert_allclose(_neg_loss_grad(lp, jnp.zeros(1), jnp.ones(1), 1.5), 0.0, atol=1e-7)


def test_crpo_switch_under_vmap_over_cvar():
    logp_old = jnp.zeros(8)
    logp_new = jnp.asarray(_RNG.normal(scale=0.1, size=8).astype(np.float32))
    adv_r = jnp.asarray(_RNG.normal(size=8).astype(np.float32))
    adv_c = jnp.asarray(_RNG.normal(size=8).astype(np.float32))
    cvars = jnp.array([0.0, 3.0, 1.0])
    losses, metrics = jax.jit(
        jax.vmap(rl.crpo_policy_loss, in_axes=(None, None, None, None, 0, None, None))
    )(logp_new, logp_old, adv_r, adv_c, cvars, 1.0, 0.2)
    want_r = -_surrogate_np(logp_new, logp_old, adv_r, 0.2)
    want_c = -_surrogate_np(logp_new, logp_old, -np.asarray(adv_c), 0.2)
    np.testing.assert_allclose(losses, [want_r, want_c, want_r], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(metrics["constraint_ok"], [1.0, 0.0, 1.0])


def test_normalise():
    x = jnp.asarray(_RNG.normal(loc=3.0, scale=5.0, size=(32, 4)).astype(np.float32))
    y = np.asarray(rl.normalise(x), np.float64)
    assert y.shape == (32, 4)
    np.testing.assert_allclose(y.mean(), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.std(), 1.0, atol=1e-5)
    np.testing.assert_allclose(rl.normalise(jnp.ones(5)), np.zeros(5), atol=1e-6)  # finite when std = 0


def test_send_parts_of_log_prob_and_entropy_against_numpy():
    logits = _RNG.normal(scale=3.0, size=(6, 5)).astype(np.float32)
    send = _RNG.random((6, 5)) < 0.3
    p = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    want_lp = np.sum(np.where(send, np.log(p), np.log(1.0 - p)), axis=-1)
    want_h = np.sum(-(p * np.log(p) + (1.0 - p) * np.log(1.0 - p)), axis=-1)
    np.testing.assert_allclose(rl.send_log_prob(jnp.asarray(logits), jnp.asarray(send)), want_lp, rtol=1e-5)
    np.testing.assert_allclose(rl.send_entropy(jnp.asarray(logits)), want_h, rtol=1e-5)
    # with one horizon bin the whole action's terms reduce to the sends'
    one_bin = jnp.zeros((6, 5, 1))
    np.testing.assert_allclose(rl.action_log_prob(jnp.asarray(logits), one_bin, jnp.asarray(send), jnp.zeros((6, 5))),
                               want_lp, rtol=1e-5)
    np.testing.assert_allclose(rl.action_entropy(jnp.asarray(logits), one_bin), want_h, rtol=1e-5)


def test_split_lagrangian_loss_against_hand_values():
    logp_old = jnp.zeros(4)
    logp_new = jnp.log(jnp.array([1.5, 0.5, 1.0, 1.1]))
    logp_send_new = jnp.log(jnp.array([1.1, 0.9, 1.3, 0.7]))
    a_r, a_c, lam, eps = jnp.array([1.0, -1.0, 2.0, 0.5]), jnp.array([0.5, 1.0, -1.0, 2.0]), 0.5, 0.2
    loss, _ = rl.lagrangian_policy_loss(logp_new, logp_old, a_r, a_c, lam, eps, logp_send_new, logp_old)

    def surrogate(ratio, adv):
        return np.mean(np.minimum(ratio * adv, np.clip(ratio, 1 - eps, 1 + eps) * adv))

    want = -(surrogate(np.array([1.1, 0.9, 1.3, 0.7]), np.asarray(a_r))
             + surrogate(np.array([1.5, 0.5, 1.0, 1.1]), -lam * np.asarray(a_c))) / (1 + lam)
    assert float(loss) == pytest.approx(want, rel=1e-5)


def test_lagrangian_loss_and_update():
    n = 16
    logp_old = jnp.zeros(n)
    logp_new = jnp.asarray(_RNG.normal(scale=0.3, size=n).astype(np.float32))
    adv_r = jnp.asarray(_RNG.normal(size=n).astype(np.float32))
    adv_c = jnp.asarray(_RNG.normal(size=n).astype(np.float32))
    for lam in (0.0, 0.5, 4.0):
        loss, metrics = _lagrangian(logp_new, logp_old, adv_r, adv_c, lam, 0.2)
        mixed = (np.asarray(adv_r, np.float64) - lam * np.asarray(adv_c, np.float64)) / (1 + lam)
        np.testing.assert_allclose(loss, -_surrogate_np(logp_new, logp_old, mixed, 0.2), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(metrics["lam"], lam)
    # lam = 0 is the plain reward objective, i.e. CRPO's reward side.
    crpo_loss, _ = _crpo(logp_new, logp_old, adv_r, adv_c, 0.0, 1.0, 0.2)
    lagrangian_loss, _ = _lagrangian(logp_new, logp_old, adv_r, adv_c, 0.0, 0.2)
    np.testing.assert_allclose(lagrangian_loss, crpo_loss, atol=1e-7)
    # Dual ascent: 0.1 + 0.5 (3 - 2) = 0.6; 0.1 + 1 (1 - 2) = -0.9 -> projected to 0; 0 stays 0 when met.
    np.testing.assert_allclose(_lagrange_update(0.1, 3.0, 2.0, 0.5), 0.6, atol=1e-6)
    np.testing.assert_allclose(_lagrange_update(0.1, 1.0, 2.0, 1.0), 0.0, atol=0)
    np.testing.assert_allclose(_lagrange_update(0.0, 1.9, 2.0, 10.0), 0.0, atol=0)


def test_value_loss_by_hand():
    # 0.5 * mean([1^2, 2^2]) = 1.25
    np.testing.assert_allclose(rl.value_loss(jnp.array([1.0, 2.0]), jnp.array([0.0, 4.0])), 1.25, atol=1e-7)
    g = jax.grad(rl.value_loss)(jnp.array([1.0, 2.0]), jnp.array([0.0, 4.0]))
    np.testing.assert_allclose(g, [0.5, -1.0], atol=1e-7)  # (pred - target) / N


# --------------------------------------------------------------------------------- action distribution


def _log_sigmoid_np(x):
    return -np.logaddexp(0.0, -x)


def _log_softmax_np(x):
    m = x.max(axis=-1, keepdims=True)
    return x - m - np.log(np.exp(x - m).sum(axis=-1, keepdims=True))


def test_action_log_prob_and_entropy_against_numpy():
    lead, num_joints, num_bins = (4, 3), 5, 7
    send_logits = _RNG.normal(scale=2.0, size=lead + (num_joints,)).astype(np.float32)
    horizon_logits = _RNG.normal(scale=2.0, size=lead + (num_joints, num_bins)).astype(np.float32)
    send = _RNG.uniform(size=lead + (num_joints,)) < 0.5
    bins = _RNG.integers(0, num_bins, size=lead + (num_joints,)).astype(np.int32)

    sl, hl = send_logits.astype(np.float64), horizon_logits.astype(np.float64)
    # log p(send) = log sigmoid(l) if sent else log(1 - sigmoid(l)) = log sigmoid(-l).
    log_send = np.where(send, _log_sigmoid_np(sl), _log_sigmoid_np(-sl))
    log_bins = np.take_along_axis(_log_softmax_np(hl), bins[..., None], axis=-1)[..., 0]
    want_logp = (log_send + log_bins).sum(axis=-1)
    p = 1.0 / (1.0 + np.exp(-sl))
    h_send = -(p * np.log(p) + (1 - p) * np.log(1 - p))
    q = np.exp(_log_softmax_np(hl))
    h_bins = -(q * np.log(q)).sum(axis=-1)
    want_entropy = (h_send + h_bins).sum(axis=-1)

    logp = _log_prob(send_logits, horizon_logits, send, bins)
    entropy = _entropy(send_logits, horizon_logits)
    assert logp.shape == entropy.shape == lead
    np.testing.assert_allclose(logp, want_logp, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(entropy, want_entropy, rtol=1e-5, atol=1e-5)


def test_action_log_prob_is_normalised_and_stable():
    # Two joints, three bins: the probabilities of all 2^2 * 3^2 = 36 joint actions sum to 1.
    send_logits = jnp.array([0.7, -1.3])
    horizon_logits = jnp.array([[0.1, 2.0, -1.0], [0.0, 0.0, 3.0]])
    actions = list(itertools.product([False, True], [False, True], range(3), range(3)))
    send = jnp.array([[a, b] for a, b, _, _ in actions])
    bins = jnp.array([[c, d] for _, _, c, d in actions], jnp.int32)
    logp = _log_prob(
        jnp.broadcast_to(send_logits, (36, 2)), jnp.broadcast_to(horizon_logits, (36, 2, 3)), send, bins
    )
    np.testing.assert_allclose(jnp.sum(jnp.exp(logp)), 1.0, atol=1e-6)
    # Extreme logits stay finite: the near-certain action has log-probability ~0, the other ~-logit.
    sl = jnp.array([60.0, -60.0])
    hl = jnp.array([[1e4, 0.0, -1e4], [-1e4, -1e4, 0.0]])
    logp_likely = _log_prob(sl, hl, jnp.array([True, False]), jnp.array([0, 2]))
    logp_unlikely = _log_prob(sl, hl, jnp.array([False, False]), jnp.array([0, 2]))
    np.testing.assert_allclose(logp_likely, 0.0, atol=1e-6)
    np.testing.assert_allclose(logp_unlikely, -60.0, rtol=1e-6)
    entropy = _entropy(sl, hl)
    assert np.isfinite(entropy) and 0.0 <= float(entropy) < 1e-6
    # Uniform logits: entropy = I (log 2 + log NB).
    uniform = _entropy(jnp.zeros(2), jnp.zeros((2, 3)))
    np.testing.assert_allclose(uniform, 2 * (math.log(2) + math.log(3)), rtol=1e-6)


def test_sample_action_frequencies_match_probabilities():
    n, num_joints, num_bins = 20000, 3, 4
    send_logits = jnp.array([-1.0, 0.0, 2.0])
    horizon_logits = jnp.array([[0.0, 1.0, 2.0, -1.0], [0.0, 0.0, 0.0, 0.0], [3.0, -2.0, 0.5, 0.0]])
    sample = jax.jit(rl.sample_action)
    send, bins = sample(
        jax.random.key(7),
        jnp.broadcast_to(send_logits, (n, num_joints)),
        jnp.broadcast_to(horizon_logits, (n, num_joints, num_bins)),
    )
    assert send.shape == bins.shape == (n, num_joints)
    assert send.dtype == jnp.bool_ and bins.dtype == jnp.int32
    p_send = 1.0 / (1.0 + np.exp(-np.asarray(send_logits, np.float64)))
    freq = np.asarray(send).mean(axis=0)
    assert np.all(np.abs(freq - p_send) < 4 * np.sqrt(p_send * (1 - p_send) / n))
    p_bins = np.exp(_log_softmax_np(np.asarray(horizon_logits, np.float64)))
    bins = np.asarray(bins)
    assert bins.min() >= 0 and bins.max() < num_bins
    freq_bins = np.stack([(bins == b).mean(axis=0) for b in range(num_bins)], axis=-1)  # [I, NB]
    assert np.all(np.abs(freq_bins - p_bins) < 4 * np.sqrt(p_bins * (1 - p_bins) / n) + 1e-12)
    # Different keys give different draws; the same key the same draws.
    again, _ = sample(jax.random.key(7), jnp.broadcast_to(send_logits, (n, num_joints)),
                      jnp.broadcast_to(horizon_logits, (n, num_joints, num_bins)))
    np.testing.assert_array_equal(again, send)


def test_bin_to_horizon():
    h = 500
    # num_bins == h: z = bin + 1 exactly, and back.
    b = jnp.arange(h)
    np.testing.assert_array_equal(_b2h(b, h, h), np.arange(1, h + 1))
    np.testing.assert_array_equal(_h2b(jnp.arange(1, h + 1), h, h), np.arange(h))
    # 10 bins over 1..500: 50, 100, ..., 500 (the last bin is H); int32.
    z = _b2h(jnp.arange(10), 10, h)
    assert z.dtype == jnp.int32
    np.testing.assert_array_equal(z, np.arange(1, 11) * 50)
    # One bin: always H. More bins than horizons: clipped to [1, h].
    np.testing.assert_array_equal(_b2h(jnp.zeros(1, jnp.int32), 1, h), [h])
    z = np.asarray(_b2h(jnp.arange(8), 8, 3))
    assert z.min() >= 1 and z.max() == 3 and np.all(np.diff(z) >= 0)
    # Round trips: bins -> horizons -> bins for NB <= h; grid horizons -> bins -> horizons always.
    for num_bins, hh in ((10, 500), (7, 500), (64, 500), (3, 5), (500, 500), (8, 3)):
        grid = _b2h(jnp.arange(num_bins), num_bins, hh)
        np.testing.assert_array_equal(_b2h(_h2b(grid, num_bins, hh), num_bins, hh), grid)
        if num_bins <= hh:
            np.testing.assert_array_equal(_h2b(grid, num_bins, hh), np.arange(num_bins))
            assert np.all(np.diff(np.asarray(grid)) > 0)  # distinct, increasing horizons
    # Off-grid horizons go to the nearest bin: 10 bins over 500, z = 74 -> bin 0 (50), 76 -> bin 1 (100).
    np.testing.assert_array_equal(_h2b(jnp.array([1, 74, 76, 500, 9999]), 10, h), [0, 0, 1, 9, 9])


# -------------------------------------------------------------------------------------------- networks

_STATE_DIM = 5 + 30  # I joint angles + a 6 x I Jacobian
_TWO = rl.PolicyConfig(state_dim=_STATE_DIM, num_joints=5, num_bins=10)
_W2B = rl.PolicyConfig(state_dim=_STATE_DIM, num_joints=5, num_bins=10, two_branch=False)


@functools.lru_cache(maxsize=None)
def _params(cfg, seed):
    """One seed's policy parameters, built by the jitted init (the orthogonal init's QR is costly to
    compile, so each config compiles once and the tests share the result)."""
    return _policy_init(jax.random.key(seed), cfg)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _n_params(cfg):
    """The parameter count from the shapes alone (``eval_shape``: nothing is computed)."""
    shapes = jax.eval_shape(functools.partial(rl.policy_init, cfg=cfg), jax.random.key(0))
    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(shapes))


@pytest.mark.parametrize("cfg", [_TWO, _W2B], ids=["two_branch", "w2b"])
def test_policy_shapes_finite_and_batch_consistent(cfg):
    params = _params(cfg, 0)
    leaves = jax.tree_util.tree_leaves(params)
    assert all(isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating) for x in leaves)
    states = jnp.asarray(_RNG.uniform(size=(2, 6, _STATE_DIM)).astype(np.float32))
    send_logits, horizon_logits = _policy_apply(params, cfg, states)
    assert send_logits.shape == (2, 6, 5)
    assert horizon_logits.shape == (2, 6, 5, 10)
    assert np.all(np.isfinite(send_logits)) and np.all(np.isfinite(horizon_logits))
    # 0.01-scaled output layers: the initial policy is close to uniform but not constant.
    assert float(jnp.max(jnp.abs(send_logits))) < 0.2 and float(jnp.max(jnp.abs(horizon_logits))) < 0.2
    assert float(jnp.std(horizon_logits)) > 1e-4
    # A batch gives the same as single states, one at a time; and the outputs depend on the state.
    single = jax.jit(jax.vmap(jax.vmap(lambda s: rl.policy_apply(params, cfg, s))))
    send_v, horizon_v = single(states)
    np.testing.assert_allclose(send_logits, send_v, atol=1e-6)
    np.testing.assert_allclose(horizon_logits, horizon_v, atol=1e-6)
    assert float(jnp.max(jnp.abs(horizon_logits[0, 0] - horizon_logits[1, 5]))) > 1e-6
    assert float(jnp.max(jnp.abs(send_logits[0, 0] - send_logits[1, 5]))) > 1e-6


def test_policy_layout_and_initialisation():
    hash(_TWO)  # hashable, so it can be a static argument
    assert rl.PolicyConfig(_STATE_DIM, 5, 10, hidden=[64, 64]) == _TWO  # lists are stored as tuples
    with pytest.raises(ValueError):
        rl.PolicyConfig(state_dim=0, num_joints=5, num_bins=10)
    params = _params(_TWO, 0)
    assert [l["w"].shape for l in params["trunk"]] == [(_STATE_DIM, 64), (64, 64)]
    assert [l["w"].shape for l in params["send"]] == [(64, 64), (64, 5)]
    assert [l["w"].shape for l in params["horizon"]] == [(64, 64), (64, 50)]
    # Orthogonal init: W W^T = 2 I on the wide input kernel [35, 64], W^T W = 2 I on the square one,
    # W^T W = 0.01^2 I on the tall send head [64, 5]; zero biases.
    w = np.asarray(params["trunk"][0]["w"], np.float64)
    np.testing.assert_allclose(w @ w.T, 2.0 * np.eye(_STATE_DIM), atol=1e-4)
    w = np.asarray(params["trunk"][1]["w"], np.float64)
    np.testing.assert_allclose(w.T @ w, 2.0 * np.eye(64), atol=1e-4)
    w = np.asarray(params["send"][1]["w"], np.float64)
    np.testing.assert_allclose(w.T @ w, 1e-4 * np.eye(5), atol=1e-8)
    assert all(np.all(l["b"] == 0) for l in params["trunk"] + params["send"] + params["horizon"])
    w2b = _params(_W2B, 0)
    assert [l["w"].shape for l in w2b["mlp"]] == [(_STATE_DIM, 64), (64, 64), (64, 64), (64, 55)]
    w = np.asarray(w2b["mlp"][-1]["w"], np.float64)  # [64, 55]: tall, orthonormal columns * 0.01
    np.testing.assert_allclose(w.T @ w, 1e-4 * np.eye(55), atol=1e-8)


@pytest.mark.parametrize("num_bins", [10, 50, 500])
def test_two_branch_and_w2b_have_comparable_sizes(num_bins):
    n_two = _n_params(rl.PolicyConfig(_STATE_DIM, 5, num_bins))
    n_w2b = _n_params(rl.PolicyConfig(_STATE_DIM, 5, num_bins, two_branch=False))
    # By hand for 10 bins: trunk 35*64+64 + 64*64+64 = 6464; branches 2 * (64*64+64) + 64*5+5 + 64*50+50
    # = 11895 -> 18359; W2B: 6464 + 4160 + 64*55+55 = 14199.
    if num_bins == 10:
        assert (n_two, n_w2b) == (18359, 14199)
        assert n_two == nn.count_params(_params(_TWO, 0)) and n_w2b == nn.count_params(_params(_W2B, 0))
    assert 1 / 1.5 <= n_two / n_w2b <= 1.5


@pytest.mark.parametrize("cfg", [_TWO, _W2B], ids=["two_branch", "w2b"])
def test_policy_vmaps_over_seeds(cfg):
    seeds = (0, 1, 2)
    states = jnp.asarray(_RNG.uniform(size=(7, _STATE_DIM)).astype(np.float32))
    loop = [_params(cfg, s) for s in seeds]
    if cfg.two_branch:
        # vmap over the init itself: the same parameters as the loop, seed by seed.
        keys = jax.vmap(jax.random.key)(jnp.asarray(seeds))
        # eager vmap, as the trainer initialises its seeds (a jitted, vmapped QR can hang XLA:CPU late in a
        # long test session)
        params = jax.vmap(lambda k: rl.policy_init(k, cfg))(keys)
        for i, p_i in enumerate(loop):
            for a, b in zip(jax.tree_util.tree_leaves(p_i), jax.tree_util.tree_leaves(params)):
                np.testing.assert_allclose(b[i], a, atol=1e-6)
    else:
        params = _stack(loop)  # (the vmapped init is covered above; its QR is slow to compile)
    apply_many = jax.jit(jax.vmap(rl.policy_apply, in_axes=(0, None, None)), static_argnums=(1,))
    send_logits, horizon_logits = apply_many(params, cfg, states)
    assert send_logits.shape == (3, 7, 5) and horizon_logits.shape == (3, 7, 5, 10)
    for i, p_i in enumerate(loop):
        s_i, h_i = _policy_apply(p_i, cfg, states)
        np.testing.assert_allclose(send_logits[i], s_i, atol=1e-6)
        np.testing.assert_allclose(horizon_logits[i], h_i, atol=1e-6)
    assert float(jnp.max(jnp.abs(horizon_logits[0] - horizon_logits[1]))) > 1e-6  # seeds differ


_value_init = jax.jit(rl.value_init, static_argnums=(1, 2))


def test_value_network():
    keys = jax.random.split(jax.random.key(3), 3)
    critics = [_value_init(k, _STATE_DIM, (32, 32)) for k in keys]
    params = critics[0]
    assert [l["w"].shape for l in params["mlp"]] == [(_STATE_DIM, 32), (32, 32), (32, 1)]
    w = np.asarray(params["mlp"][-1]["w"], np.float64)
    np.testing.assert_allclose(w.T @ w, [[1.0]], atol=1e-5)  # unit-scale orthogonal output kernel
    states = jnp.asarray(_RNG.uniform(size=(4, 9, _STATE_DIM)).astype(np.float32))
    values = _value_apply(params, states)
    assert values.shape == (4, 9) and np.all(np.isfinite(values))
    # By hand for one state: tanh(tanh(s W0 + b0) W1 + b1) W2 + b2.
    s = np.asarray(states[1, 2], np.float64)
    layers = [{k: np.asarray(v, np.float64) for k, v in l.items()} for l in params["mlp"]]
    x = np.tanh(s @ layers[0]["w"] + layers[0]["b"])
    x = np.tanh(x @ layers[1]["w"] + layers[1]["b"])
    np.testing.assert_allclose(values[1, 2], (x @ layers[2]["w"] + layers[2]["b"])[0], rtol=1e-5, atol=1e-6)
    # vmap over three critics (e.g. seeds) equals a loop.
    batched = jax.jit(jax.vmap(rl.value_apply, in_axes=(0, None)))(_stack(critics), states)
    for i, c in enumerate(critics):
        np.testing.assert_allclose(batched[i], _value_apply(c, states), atol=1e-6)


# ------------------------------------------------------------------------------- state normalisation


def test_minmax_bounds_and_clipping():
    x = _RNG.normal(size=(200, 4)).astype(np.float32) * np.array([1.0, 10.0, 0.1, 1.0], np.float32)
    x[:, 3] = 2.5  # a constant feature
    bounds = _minmax_fit(jnp.asarray(x))
    assert isinstance(bounds, rl.MinMax)
    np.testing.assert_allclose(bounds.lo[:3], x[:, :3].min(axis=0), atol=0)
    np.testing.assert_allclose(bounds.hi[:3], x[:, :3].max(axis=0), atol=0)
    np.testing.assert_allclose([bounds.lo[3], bounds.hi[3]], [2.0, 3.0], atol=1e-6)  # width 1, centred
    y = np.asarray(_minmax_apply(bounds, jnp.asarray(x)))
    assert y.shape == x.shape and y.min() >= 0.0 and y.max() <= 1.0
    np.testing.assert_allclose(y[:, :3].min(axis=0), 0.0, atol=1e-6)
    np.testing.assert_allclose(y[:, :3].max(axis=0), 1.0, atol=1e-6)
    np.testing.assert_allclose(y[:, 3], 0.5, atol=1e-6)
    want = (x[:, :3] - x[:, :3].min(axis=0)) / (x[:, :3].max(axis=0) - x[:, :3].min(axis=0))
    np.testing.assert_allclose(y[:, :3], want, atol=1e-6)
    # Outside the training range: clipped to [0, 1]; any leading shape.
    far = jnp.stack([jnp.asarray(x.min(axis=0) - 5.0), jnp.asarray(x.max(axis=0) + 5.0)])[None]  # [1, 2, 4]
    np.testing.assert_allclose(_minmax_apply(bounds, far)[0], [[0, 0, 0, 0], [1, 1, 1, 1]], atol=0)
    # A margin widens the range by that fraction on each side: the data then spans [m/(1+2m), (1+m)/(1+2m)].
    y = np.asarray(_minmax_apply(_minmax_fit(jnp.asarray(x), margin=0.1), jnp.asarray(x)))
    np.testing.assert_allclose(y[:, :3].min(axis=0), 0.1 / 1.2, atol=1e-6)
    np.testing.assert_allclose(y[:, :3].max(axis=0), 1.1 / 1.2, atol=1e-6)
