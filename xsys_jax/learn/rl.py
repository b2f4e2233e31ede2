"""The building blocks of the C-PPO learner (paper section III, Algorithm 1; docs/design.md section 4).

Everything here is a pure, un-jitted function of arrays; the training loop jits and ``vmap``s it (over
seeds and over hyperparameters that do not fix shapes). There is no Python control flow on array
values: the switches are ``jnp.where``, the loops ``lax.scan`` / ``lax.fori_loop``. Shapes are given
as ``[T, B]`` (time, batch), ``[N]`` (a flat minibatch), ``[...]`` (any leading shape), ``I`` (the
scheduled joints) and ``NB`` (the horizon bins).

Pieces, in the order of the algorithm. Equations are cited as docs/design.md numbers them (CVaR eq. 12, the
CRPO switch eq. 15) and, to be unambiguous, by their label in the paper's LaTeX source:

* **Advantages** -- :func:`gae`, generalised advantage estimation (Schulman et al. 2016) of the
  advantage functions ``A_r = Q_r - V_r`` and ``A_c = Q_c - V_c`` (``eq: advantage`` and its cost
  twin). One function serves reward and cost: it only sees a ``[T, B]`` signal and its critic's values.
* **CVaR** (eq. 12, ``CVaR``; Rockafellar & Uryasev 2000). With ``alpha`` the *tail fraction* (0.05
  for the paper's 95 % level; the paper writes ``1 - alpha`` for the same number),
  ``CVaR_alpha[Q_c] = min_v  v + E[(Q_c - v)^+] / alpha`` (:func:`cvar_objective`). The threshold
  ``v`` follows ``gradient descent``: ``K`` subgradient steps
  ``v <- v - beta * (1 - P[Q_c > v] / alpha)`` from its previous value
  (:func:`cvar_threshold_update`); the CVaR is the objective evaluated at the final ``v``
  (:func:`cvar_update`). :func:`cvar_sorted` is the plain reference: the mean of the worst
  ``ceil(alpha N)`` samples.
* **Policy losses** -- :func:`ppo_surrogate` is PPO's clipped objective (``vf new``);
  :func:`crpo_policy_loss` is the CRPO switch of Algorithm 1 / eq. 15 (``vf cost``, ``pu_s``): the
  reward objective while ``CVaR <= Gamma_c / (1 - gamma)``, the cost objective otherwise;
  :func:`lagrangian_policy_loss` and :func:`lagrange_update` are the PPO-Lagrangian peer;
  :func:`value_loss` trains both critics; :func:`normalise` standardises advantages per minibatch;
  :func:`ratio_metrics` gives the approximate KL and the clip fraction.
* **Action distribution** (``eq:sampling``, ``eq:prediction``). Per scheduled joint ``i``: a
  Bernoulli ``x_i`` (send or not) with logit ``send_logits[..., i]`` and a categorical over ``NB``
  horizon bins with logits ``horizon_logits[..., i, :]``, all independent given the state, so
  ``log pi(a|s)`` is the sum over joints of both log-probabilities (:func:`action_log_prob`,
  :func:`action_entropy`, :func:`sample_action`). Bin ``b`` means the horizon
  ``z = round((b + 1) H / NB)`` slots, evenly spaced over ``1..H`` (:func:`bin_to_horizon`);
  ``NB = H`` is the paper's categorical over every ``z`` in ``1..H``, a smaller ``NB`` a coarser grid
  with a smaller output layer.
* **Networks** (Fig. 3). :func:`policy_init` / :func:`policy_apply` build the two-branch policy (two
  shared tanh feature layers, then a scheduling branch and a horizon branch) or, with
  ``PolicyConfig(two_branch=False)``, the fully connected network of the W2B ablation;
  :func:`value_init` / :func:`value_apply` are the critics ``V_r`` and ``V_c``.
* **State normalisation** -- :class:`MinMax`, :func:`minmax_fit`, :func:`minmax_apply`: per-feature
  min-max scaling to ``[0, 1]`` with bounds from the training trajectories (section III-B-1).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from xsys_jax import nn

__all__ = [
    "gae",
    "cvar_objective",
    "cvar_subgradient",
    "cvar_threshold_update",
    "cvar_update",
    "cvar_sorted",
    "normalise",
    "ppo_surrogate",
    "ratio_metrics",
    "crpo_policy_loss",
    "lagrangian_policy_loss",
    "lagrange_update",
    "value_loss",
    "sample_action",
    "action_log_prob",
    "send_log_prob",
    "send_entropy",
    "action_entropy",
    "bin_to_horizon",
    "horizon_to_bin",
    "PolicyConfig",
    "policy_init",
    "policy_apply",
    "value_init",
    "value_apply",
    "MinMax",
    "minmax_fit",
    "minmax_apply",
]

NetParams = dict[str, list[dict[str, jax.Array]]]  # policy_init output: layer lists by name

# ----------------------------------------------------------------------------------------------- GAE


def gae(
    rewards: jax.Array,
    values: jax.Array,
    bootstrap: jax.Array,
    gamma: float | jax.Array,
    lam: float | jax.Array,
    dones: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation, by a reverse ``lax.associative_scan`` over time.

    Args:
      rewards: ``[T, B]``, the per-step signal (the reward ``r`` or the cost ``c``).
      values: ``[T, B]``, the critic's ``V(s_t)``.
      bootstrap: ``[B]``, ``V(s_T)``, the value of the state after the last step.
      gamma: discount; lam: the GAE ``lambda`` (scalars; arrays may be swept by ``vmap``).
      dones: optional ``[T, B]`` bool, True where the episode ended after step ``t``: the value after
        it is not bootstrapped and the advantage does not flow back across it.

    Returns:
      ``(advantages [T, B], returns [T, B])`` with ``returns = advantages + values`` (the critic's
      regression target). With ``m_t = 1 - done_t``:
      ``delta_t = r_t + gamma m_t V(s_{t+1}) - V(s_t)``, ``A_t = delta_t + gamma lam m_t A_{t+1}``.

    The recursion is linear, ``A_t = b_t + a_t A_{t+1}`` with ``a_t = gamma lam m_t`` and ``b_t = delta_t``,
    and affine maps compose associatively (``(a, b)`` after ``(a', b')`` is ``(a a', b + a b')``), so it
    is evaluated in ``log2 T`` parallel steps rather than ``T`` sequential ones; the sums are the same up
    to float rounding.
    """
    rewards = jnp.asarray(rewards)
    values = jnp.asarray(values, rewards.dtype)
    bootstrap = jnp.asarray(bootstrap, rewards.dtype)
    if dones is None:
        not_done = jnp.ones_like(rewards)
    else:
        not_done = 1.0 - jnp.asarray(dones, rewards.dtype)
    gamma = jnp.asarray(gamma, rewards.dtype)
    lam = jnp.asarray(lam, rewards.dtype)
    next_values = jnp.concatenate([values[1:], bootstrap[None]], axis=0)
    delta = rewards + gamma * not_done * next_values - values

    def compose(later, earlier):  # the map of the earlier steps applied after the later ones'
        a_l, b_l = later
        a_e, b_e = earlier
        return a_e * a_l, b_e + a_e * b_l

    _, advantages = lax.associative_scan(compose, (gamma * lam * not_done, delta), reverse=True)
    return advantages, advantages + values


# ---------------------------------------------------------------------------------------------- CVaR


def cvar_objective(v: jax.Array, samples: jax.Array, alpha: float | jax.Array) -> jax.Array:
    """The Rockafellar--Uryasev function of eq. 12, ``v + mean((samples - v)^+) / alpha``.

    ``v`` ``[]`` (a threshold), ``samples`` ``[N]`` (e.g. the batch's cost returns), ``alpha`` the tail
    fraction. Returns ``[]``. Its minimum over ``v`` is the CVaR; for ``alpha N`` an integer ``k`` it is
    attained at the ``k``-th largest sample (the empirical value-at-risk) and equals the mean of the ``k``
    largest samples.
    """
    samples = jnp.asarray(samples)
    v = jnp.asarray(v, samples.dtype)
    return v + jnp.mean(jax.nn.relu(samples - v)) / alpha


def cvar_subgradient(v: jax.Array, samples: jax.Array, alpha: float | jax.Array) -> jax.Array:
    """A subgradient of :func:`cvar_objective` in ``v``: ``1 - mean(samples > v) / alpha``, ``[]``."""
    samples = jnp.asarray(samples)
    v = jnp.asarray(v, samples.dtype)
    tail = jnp.mean((samples > v).astype(samples.dtype))
    return 1.0 - tail / alpha


_CVAR_UNROLL = 10  # steps per loop iteration: the same arithmetic, a tenth of the loop's sequential iterations


def cvar_threshold_update(
    v: jax.Array,
    samples: jax.Array,
    alpha: float | jax.Array,
    beta: float | jax.Array,
    steps: int,
) -> jax.Array:
    """The paper's ``gradient descent`` update: ``steps`` (a static int, the paper's ``K``) subgradient steps
    ``v <- v - beta * (1 - mean(samples > v) / alpha)`` from ``v`` ``[]``, by ``lax.fori_loop``.

    ``samples [N]``. Returns the new threshold ``[]``. Below the ``(1 - alpha)`` quantile the step moves
    ``v`` up (by at most ``beta (1 / alpha - 1)``), above it down (by at most ``beta``), and it shrinks
    near the quantile, so ``v`` settles within about ``beta`` of the empirical value-at-risk.
    """
    samples = jnp.asarray(samples)
    v = jnp.asarray(v, samples.dtype)
    beta = jnp.asarray(beta, samples.dtype)

    def body(_, v_k):
        return v_k - beta * cvar_subgradient(v_k, samples, alpha)

    return lax.fori_loop(0, int(steps), body, v, unroll=_CVAR_UNROLL if int(steps) % _CVAR_UNROLL == 0 else 1)


def cvar_update(
    v: jax.Array,
    samples: jax.Array,
    alpha: float | jax.Array,
    beta: float | jax.Array,
    steps: int,
) -> tuple[jax.Array, jax.Array]:
    """The CVaR step of Algorithm 1 (lines 7-9): :func:`cvar_threshold_update` then
    :func:`cvar_objective` at the new threshold. ``v`` ``[]``, ``samples [N]``; returns
    ``(v_new [], cvar [])``. The objective is an upper bound on the true CVaR for every ``v`` and is
    flat at the minimiser, so a ``v`` within ``beta`` of it gives the CVaR to second order."""
    v_new = cvar_threshold_update(v, samples, alpha, beta, steps)
    return v_new, cvar_objective(v_new, samples, alpha)


def cvar_sorted(samples: jax.Array, alpha: float | jax.Array) -> jax.Array:
    """The plain reference: the mean of the worst (largest) ``k = ceil(alpha N)`` of ``samples [N]``
    (at least one), ``[]``. It equals the minimum of :func:`cvar_objective` when ``alpha N`` is an
    integer. ``alpha`` may be traced; ``alpha N`` is shrunk by a relative 1e-6 before the ceiling so that
    a float rounding just above an integer (``0.05 * 2000`` in float32) does not add a sample."""
    samples = jnp.asarray(samples)
    n = samples.shape[0]
    k = jnp.clip(jnp.ceil(jnp.asarray(alpha, jnp.float32) * n * (1.0 - 1e-6)), 1, n)
    worst_first = -jnp.sort(-samples)
    in_tail = jnp.arange(n, dtype=jnp.float32) < k
    return jnp.sum(jnp.where(in_tail, worst_first, jnp.zeros_like(worst_first))) / k.astype(samples.dtype)


# -------------------------------------------------------------------------------------- policy losses


def normalise(adv: jax.Array, eps: float = 1e-8) -> jax.Array:
    """Per-minibatch advantage standardisation ``(adv - mean) / (std + eps)`` over all elements of
    ``adv [...]``; same shape. (Standard PPO practice, as Stable-Baselines3, which the paper used.)"""
    adv = jnp.asarray(adv)
    return (adv - jnp.mean(adv)) / (jnp.std(adv) + eps)


def _ratio(logp_new: jax.Array, logp_old: jax.Array) -> jax.Array:
    return jnp.exp(logp_new - logp_old)


def ppo_surrogate(
    logp_new: jax.Array, logp_old: jax.Array, adv: jax.Array, clip_eps: float | jax.Array
) -> jax.Array:
    """PPO's clipped objective (the paper's ``vf new``), to be *maximised*:
    ``mean(min(r A, clip(r, 1 - eps, 1 + eps) A))`` with ``r = exp(logp_new - logp_old)``.
    ``logp_new, logp_old, adv: [N]``; returns ``[]``."""
    ratio = _ratio(logp_new, logp_old)
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    return jnp.mean(jnp.minimum(ratio * adv, clipped * adv))


def ratio_metrics(
    logp_new: jax.Array, logp_old: jax.Array, clip_eps: float | jax.Array
) -> dict[str, jax.Array]:
    """Diagnostics of the probability ratio ``r = exp(logp_new - logp_old)`` (``[N]`` inputs, ``[]``
    outputs): ``approx_kl = mean((r - 1) - log r)``, the low-variance non-negative estimator of
    ``KL(pi_old || pi_new)`` on samples from ``pi_old``; ``clip_frac``, the fraction of samples with
    ``|r - 1| > eps``."""
    log_ratio = logp_new - logp_old
    ratio = jnp.exp(log_ratio)
    return {
        "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
        "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(ratio.dtype)),
    }


def crpo_policy_loss(
    logp_new: jax.Array,
    logp_old: jax.Array,
    adv_r: jax.Array,
    adv_c: jax.Array,
    cvar: jax.Array,
    budget: float | jax.Array,
    clip_eps: float | jax.Array,
    logp_reward_new: jax.Array | None = None,
    logp_reward_old: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The CRPO switch of Algorithm 1 / eq. 15 (``vf cost``, ``pu_s``), as a loss to *minimise*, for
    ``jax.value_and_grad(..., has_aux=True)``.

    Args:
      logp_new, logp_old: ``[N]``, ``log pi(a|s)`` under the parameters being trained and under those
        that collected the data.
      adv_r, adv_c: ``[N]``, reward and cost advantages (normalised by the caller if wanted).
      cvar: ``[]``, the CVaR from :func:`cvar_update`; budget: ``[]``, ``Gamma_c / (1 - gamma)``.
      clip_eps: the PPO clip ``epsilon``.
      logp_reward_new, logp_reward_old: ``[N]``, the log-probabilities the reward side's ratio is taken
        over, if not the whole action's (:func:`send_log_prob`: the reward depends on the sends alone).

    Returns:
      ``(loss [], metrics)``. While ``cvar <= budget`` the loss is ``-ppo_surrogate(A_r)`` (maximise
      the reward objective L_r); otherwise it is ``-ppo_surrogate(-A_c)``. Both are computed and one is
      picked with ``jnp.where``, so the switch may be a traced value (its gradient flows only through the
      chosen branch).

    On the cost side. The paper says "minimise ``L_c = min(r A_c, clip(r) A_c)``", but the ``min`` is PPO's
    *pessimistic* bound only for a quantity being maximised: descending it would keep pushing ``r`` up
    without limit on actions with ``A_c < 0`` (the unclipped term is the smaller one there), an
    optimistic, unbounded step. The pessimistic bound for a cost is
    ``max(r A_c, clip(r) A_c) = -min(r (-A_c), clip(r) (-A_c))``, so minimising it is maximising the
    clipped objective with ``-A_c``: the CRPO update is one PPO step on the reward ``-c``, with the same
    trust region as on the reward side.

    Metrics: ``constraint_ok`` (float32, 1.0 when the reward side was taken), ``loss_reward``,
    ``loss_cost`` (both branches' losses), ``approx_kl`` and ``clip_frac`` (see
    :func:`ratio_metrics`).
    """
    lr_new = logp_new if logp_reward_new is None else logp_reward_new
    lr_old = logp_old if logp_reward_old is None else logp_reward_old
    loss_reward = -ppo_surrogate(lr_new, lr_old, adv_r, clip_eps)
    loss_cost = -ppo_surrogate(logp_new, logp_old, -adv_c, clip_eps)
    ok = jnp.asarray(cvar) <= jnp.asarray(budget)
    loss = jnp.where(ok, loss_reward, loss_cost)
    metrics = {
        "constraint_ok": ok.astype(jnp.float32),
        "loss_reward": loss_reward,
        "loss_cost": loss_cost,
        **ratio_metrics(logp_new, logp_old, clip_eps),
    }
    return loss, metrics


def lagrangian_policy_loss(
    logp_new: jax.Array,
    logp_old: jax.Array,
    adv_r: jax.Array,
    adv_c: jax.Array,
    lam: jax.Array,
    clip_eps: float | jax.Array,
    logp_reward_new: jax.Array | None = None,
    logp_reward_old: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """PPO-Lagrangian (Ray et al. 2019), the standard constrained-RL peer: the loss
    ``-ppo_surrogate((A_r - lam A_c) / (1 + lam))``; the ``1 / (1 + lam)`` keeps the advantage's scale
    bounded as the multiplier grows. ``logp_new, logp_old, adv_r, adv_c: [N]``, ``lam`` ``[]`` (>= 0).
    With ``logp_reward_new, logp_reward_old`` (as in :func:`crpo_policy_loss`) the reward and the cost
    terms are two clipped surrogates, each over its own ratio:
    ``-(ppo_surrogate(A_r; logp_reward) + ppo_surrogate(-lam A_c; logp)) / (1 + lam)``.

    Returns ``(loss [], metrics)`` like :func:`crpo_policy_loss`, so the two are interchangeable in the
    training loop; metrics: ``lam``, ``approx_kl``, ``clip_frac``.
    """
    lam = jnp.asarray(lam, jnp.asarray(adv_r).dtype)
    if logp_reward_new is None:
        adv = (adv_r - lam * adv_c) / (1.0 + lam)
        loss = -ppo_surrogate(logp_new, logp_old, adv, clip_eps)
    else:
        loss = -(ppo_surrogate(logp_reward_new, logp_reward_old, adv_r, clip_eps)
                 + ppo_surrogate(logp_new, logp_old, -lam * adv_c, clip_eps)) / (1.0 + lam)
    return loss, {"lam": lam, **ratio_metrics(logp_new, logp_old, clip_eps)}


def lagrange_update(
    lam: jax.Array,
    constraint_value: jax.Array,
    budget: float | jax.Array,
    lr: float | jax.Array,
) -> jax.Array:
    """Projected dual ascent on the multiplier: ``max(0, lam + lr (constraint_value - budget))``, ``[]``
    (``constraint_value`` e.g. the CVaR or the mean cost return, ``budget`` ``Gamma_c / (1 - gamma)``)."""
    lam = jnp.asarray(lam)
    violation = jnp.asarray(constraint_value, lam.dtype) - jnp.asarray(budget, lam.dtype)
    step = jnp.asarray(lr, lam.dtype) * violation
    return jnp.maximum(lam + step, jnp.zeros_like(lam))


def value_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
    """The critics' regression loss ``0.5 mean((pred - target)^2)``; ``pred, target: [N]``, returns ``[]``."""
    return 0.5 * jnp.mean(jnp.square(pred - target))


# --------------------------------------------------------------------------------- action distribution


def sample_action(
    key: jax.Array, send_logits: jax.Array, horizon_logits: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Draw the joint action: ``send ~ Bernoulli(sigmoid(send_logits))`` and ``bin ~
    Categorical(softmax(horizon_logits))``, independently per joint (and per leading index).

    ``send_logits [..., I]``, ``horizon_logits [..., I, NB]``. Returns ``(send [..., I] bool,
    bin [..., I] int32)``; map bins to horizons with :func:`bin_to_horizon`.
    """
    key_send, key_bin = jax.random.split(key)
    uniform = jax.random.uniform(key_send, send_logits.shape, send_logits.dtype)
    send = uniform < jax.nn.sigmoid(send_logits)
    bins = jax.random.categorical(key_bin, horizon_logits, axis=-1).astype(jnp.int32)
    return send, bins


def action_log_prob(
    send_logits: jax.Array, horizon_logits: jax.Array, send: jax.Array, bins: jax.Array,
    horizon_when_sent: bool = False,
) -> jax.Array:
    """``log pi(a|s) = sum_i [log Bernoulli(send_i) + log Categorical(bin_i)]``, ``[...]``.

    ``send_logits [..., I]``, ``horizon_logits [..., I, NB]``, ``send [..., I]`` bool, ``bins [..., I]``
    int. ``log sigmoid(+-l)`` and ``log_softmax`` keep it finite for any finite logits. With
    ``horizon_when_sent`` a joint's horizon is drawn only when it sends (it travels with the packet), so
    its term counts only there: ``sum_i [log Bernoulli(send_i) + send_i log Categorical(bin_i)]``.
    """
    log_p_bins = jax.nn.log_softmax(horizon_logits, axis=-1)
    index = jnp.asarray(bins, jnp.int32)[..., None]
    chosen = lax.broadcasted_iota(jnp.int32, log_p_bins.shape, log_p_bins.ndim - 1) == index  # a select, not a gather
    log_p_bin = jnp.sum(jnp.where(chosen, log_p_bins, 0.0), axis=-1)
    if horizon_when_sent:
        log_p_bin = jnp.where(jnp.asarray(send, bool), log_p_bin, 0.0)
    return jnp.sum(_send_log_probs(send_logits, send) + log_p_bin, axis=-1)


def _send_log_probs(send_logits: jax.Array, send: jax.Array) -> jax.Array:
    """``log Bernoulli(send_i)`` per joint, ``[..., I]``."""
    return jnp.where(jnp.asarray(send, bool), jax.nn.log_sigmoid(send_logits), jax.nn.log_sigmoid(-send_logits))


def send_log_prob(send_logits: jax.Array, send: jax.Array) -> jax.Array:
    """``sum_i log Bernoulli(send_i)``, ``[...]``: the scheduling branch's part of :func:`action_log_prob`
    (``send_logits [..., I]``, ``send [..., I]`` bool), without the horizons' terms."""
    return jnp.sum(_send_log_probs(send_logits, send), axis=-1)


def send_entropy(send_logits: jax.Array) -> jax.Array:
    """The sends' part of :func:`action_entropy`: ``sum_i`` of the Bernoulli entropies, ``[...]``."""
    p_send = jax.nn.sigmoid(send_logits)
    h = -(p_send * jax.nn.log_sigmoid(send_logits) + (1.0 - p_send) * jax.nn.log_sigmoid(-send_logits))
    return jnp.sum(h, axis=-1)


def action_entropy(send_logits: jax.Array, horizon_logits: jax.Array, horizon_when_sent: bool = False) -> jax.Array:
    """The entropy of the joint action, ``[...]``: the sum over joints of the Bernoulli entropy
    ``-(p log p + (1 - p) log(1 - p))`` and the categorical entropy ``-sum_b p_b log p_b`` (terms with
    ``p_b = 0`` count 0). ``send_logits [..., I]``, ``horizon_logits [..., I, NB]``. With
    ``horizon_when_sent`` the categorical term is weighted by ``p`` (the horizon is drawn only on a send)."""
    log_p = jax.nn.log_softmax(horizon_logits, axis=-1)
    p = jnp.exp(log_p)
    h_bins = -jnp.sum(jnp.where(p > 0, p * log_p, jnp.zeros_like(p)), axis=-1)
    if horizon_when_sent:
        h_bins = jax.nn.sigmoid(send_logits) * h_bins
    return send_entropy(send_logits) + jnp.sum(h_bins, axis=-1)


def bin_to_horizon(bins: jax.Array, num_bins: int, h: int) -> jax.Array:
    """Bin ``b`` in ``0..NB-1`` -> horizon ``z = round((b + 1) h / NB)`` slots, clipped to ``[1, h]``,
    int32, same shape as ``bins``. The ``NB`` horizons are evenly spaced over ``1..h`` and the last bin is
    ``h``; ``NB = h`` gives ``z = b + 1`` exactly (the paper's categorical over every horizon). Rounding
    is half to even (``jnp.round``)."""
    z = jnp.round((jnp.asarray(bins, jnp.float32) + 1.0) * (float(h) / float(num_bins)))
    return jnp.clip(z, 1, h).astype(jnp.int32)


def horizon_to_bin(horizon: jax.Array, num_bins: int, h: int) -> jax.Array:
    """The inverse of :func:`bin_to_horizon`: horizon ``z`` (slots) -> the nearest bin
    ``round(z NB / h) - 1``, clipped to ``[0, NB - 1]``, int32. ``horizon_to_bin(bin_to_horizon(b)) = b``
    for ``NB <= h``, and ``bin_to_horizon(horizon_to_bin(z)) = z`` for every grid horizon ``z``."""
    b = jnp.round(jnp.asarray(horizon, jnp.float32) * (float(num_bins) / float(h))) - 1.0
    return jnp.clip(b, 0, num_bins - 1).astype(jnp.int32)


# -------------------------------------------------------------------------------------------- networks

_HIDDEN_SCALE = math.sqrt(2.0)
_POLICY_HEAD_SCALE = 0.01
_VALUE_HEAD_SCALE = 1.0


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """The policy network's static shape (hashable: it may be closed over or passed as a static
    argument to ``jit``).

    Attributes:
      state_dim: size of the (normalised) state vector.
      num_joints: ``I``, the scheduled joints.
      num_bins: ``NB``, horizon bins per joint (see :func:`bin_to_horizon`).
      hidden: widths of the shared feature layers (the paper's two layers).
      branch_hidden: width of each branch's hidden layer (and of W2B's extra layer).
      two_branch: True for the two-branch network of Fig. 3; False for the fully connected W2B ablation.
      trigger_index: -1 for the paper's send head (the send outputs are the logits); else the send
        logits are ``sharpness (state[..., k : k + I] - out)`` with ``k = trigger_index``: a soft
        threshold ``out`` (the send outputs, state-dependent) on those ``I`` state features.
      sharpness: the soft threshold's slope.
    """

    state_dim: int
    num_joints: int
    num_bins: int
    hidden: tuple[int, ...] = (64, 64)
    branch_hidden: int = 64
    two_branch: bool = True
    trigger_index: int = -1
    sharpness: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(w) for w in self.hidden))
        for name in ("state_dim", "num_joints", "num_bins", "branch_hidden"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PolicyConfig.{name} must be at least 1, got {getattr(self, name)}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"PolicyConfig.hidden needs at least one positive width, got {self.hidden}")
        if self.trigger_index >= 0 and self.trigger_index + self.num_joints > self.state_dim:
            raise ValueError(f"PolicyConfig.trigger_index={self.trigger_index}: the trigger features need "
                             f"{self.num_joints} entries of the state ({self.state_dim})")

    @property
    def num_logits(self) -> int:
        """``I + I NB``: the send logits and the horizon logits."""
        return self.num_joints * (1 + self.num_bins)


def policy_init(key: jax.Array, cfg: PolicyConfig) -> NetParams:
    """The policy's parameters, a dict of :func:`xsys_jax.nn.mlp_init` layer lists (arrays only).

    Two-branch: ``{"trunk": state_dim -> hidden..., "send": hidden[-1] -> branch_hidden -> I,
    "horizon": hidden[-1] -> branch_hidden -> I NB}``. W2B: ``{"mlp": state_dim -> hidden... ->
    branch_hidden -> I + I NB}``. Orthogonal kernels, ``sqrt(2)`` on hidden layers and ``0.01`` on the
    output layers (so the initial policy is near uniform), zero biases.
    """
    hidden_init = nn.orthogonal(_HIDDEN_SCALE)
    head_init = nn.orthogonal(_POLICY_HEAD_SCALE)
    trunk_sizes = (cfg.state_dim, *cfg.hidden)
    if not cfg.two_branch:
        sizes = (*trunk_sizes, cfg.branch_hidden, cfg.num_logits)
        return {"mlp": nn.mlp_init(key, sizes, w_init=hidden_init, final_w_init=head_init)}
    key_trunk, key_send, key_horizon = jax.random.split(key, 3)
    width = cfg.hidden[-1]
    return {
        "trunk": nn.mlp_init(key_trunk, trunk_sizes, w_init=hidden_init),
        "send": nn.mlp_init(
            key_send, (width, cfg.branch_hidden, cfg.num_joints), w_init=hidden_init, final_w_init=head_init
        ),
        "horizon": nn.mlp_init(
            key_horizon,
            (width, cfg.branch_hidden, cfg.num_joints * cfg.num_bins),
            w_init=hidden_init,
            final_w_init=head_init,
        ),
    }


def policy_apply(
    params: NetParams, cfg: PolicyConfig, state: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """``state [..., state_dim]`` -> ``(send_logits [..., I], horizon_logits [..., I, NB])``; tanh after
    every hidden layer, linear output layers; with ``cfg.trigger_index >= 0`` the send outputs are
    thresholds on the trigger features (see :class:`PolicyConfig`)."""
    lead = state.shape[:-1]
    if cfg.two_branch:
        features = nn.mlp_apply(params["trunk"], state, final_activation=jnp.tanh)
        send_logits = nn.mlp_apply(params["send"], features)
        horizon_flat = nn.mlp_apply(params["horizon"], features)
    else:
        logits = nn.mlp_apply(params["mlp"], state)
        send_logits = logits[..., : cfg.num_joints]
        horizon_flat = logits[..., cfg.num_joints :]
    if cfg.trigger_index >= 0:
        u = state[..., cfg.trigger_index : cfg.trigger_index + cfg.num_joints]
        send_logits = cfg.sharpness * (u - send_logits)
    return send_logits, horizon_flat.reshape(lead + (cfg.num_joints, cfg.num_bins))


def value_init(key: jax.Array, state_dim: int, hidden: tuple[int, ...] = (64, 64), outputs: int = 1) -> dict[str, list]:
    """A critic ``state_dim -> hidden... -> outputs``: ``{"mlp": layers}``, orthogonal ``sqrt(2)`` hidden
    kernels, ``1.0`` on the output kernel, zero biases. ``outputs > 1``: one value per component of a
    signal that splits into parts (per joint)."""
    sizes = (int(state_dim), *(int(w) for w in hidden), int(outputs))
    layers = nn.mlp_init(
        key, sizes, w_init=nn.orthogonal(_HIDDEN_SCALE), final_w_init=nn.orthogonal(_VALUE_HEAD_SCALE)
    )
    return {"mlp": layers}


def value_apply(params: dict[str, list], state: jax.Array) -> jax.Array:
    """``state [..., state_dim]`` -> ``V(s) [...]`` (tanh hidden layers, linear output), or ``[..., K]``
    for a critic of ``K > 1`` outputs."""
    out = nn.mlp_apply(params["mlp"], state)
    return out[..., 0] if params["mlp"][-1]["w"].shape[-1] == 1 else out


# ------------------------------------------------------------------------------- state normalisation


class MinMax(NamedTuple):
    """Per-feature min-max bounds, stored with the policy. Attributes: ``lo [D]``, ``hi [D]``
    (``hi > lo``, in the state's own units: rad for angles, m/rad or 1/rad for Jacobian entries)."""

    lo: jax.Array
    hi: jax.Array


def minmax_fit(x: jax.Array, margin: float = 0.0) -> MinMax:
    """Bounds from data ``x [N, D]`` (any leading shape ``[..., D]``; reduced over all but the last
    axis): ``lo = min - margin w``, ``hi = max + margin w`` with ``w = max - min`` (``margin`` a fraction
    of the range, e.g. 0.05 to leave room for states a little outside the training data). A constant
    feature (``w = 0``) gets width 1 centred on its value, so it maps to 0.5."""
    x = jnp.asarray(x)
    flat = x.reshape((-1, x.shape[-1]))
    lo, hi = jnp.min(flat, axis=0), jnp.max(flat, axis=0)
    width = hi - lo
    degenerate = width <= 0
    centre = 0.5 * (lo + hi)
    lo = jnp.where(degenerate, centre - 0.5, lo)
    hi = jnp.where(degenerate, centre + 0.5, hi)
    width = hi - lo
    return MinMax(lo=lo - margin * width, hi=hi + margin * width)


def minmax_apply(bounds: MinMax, x: jax.Array) -> jax.Array:
    """``clip((x - lo) / (hi - lo), 0, 1)`` per feature: ``x [..., D]`` -> ``[..., D]``."""
    x = jnp.asarray(x)
    shape = (1,) * (x.ndim - 1) + bounds.lo.shape
    lo = bounds.lo.reshape(shape).astype(x.dtype)
    hi = bounds.hi.reshape(shape).astype(x.dtype)
    return jnp.clip((x - lo) / (hi - lo), 0.0, 1.0)
