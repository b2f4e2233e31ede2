"""The one typed, frozen configuration of the whole system (DESIGN.md section 2).

Every default of the paper's Table II lives here, in units named in each field. An experiment names only
what it changes, either in Python::

    cfg = Config().replace(system=dict(n_c_ms=4))

or from a TOML file plus ``key=value`` overrides, as the CLI does::

    cfg = load_config("experiments/my.toml", ["system.delay_std_ms=2", "learn.gamma=0.995"])

Configs are frozen dataclasses, hashable, so they can be closed over by jitted code as static values.
Every constructor validates, so an impossible config (``n_c_ms = 0``, ``h_ms > w_p_ms``, a negative delay
standard deviation, ...) never exists: it raises :class:`ConfigError` naming the field and the reason.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

__all__ = [
    "ConfigError",
    "SystemConfig",
    "LearnConfig",
    "SyntheticConfig",
    "TrajectoryConfig",
    "Config",
    "load_config",
    "apply_overrides",
    "to_dict",
]


class ConfigError(ValueError):
    """An impossible or malformed configuration value. The message names the field."""


def _pd_spectral_radius(kp: float, kd: float, period_s: float) -> float:
    """Spectral radius of the twin's closed loop over one control period (docs/pipeline.md)."""
    import numpy as np

    a = np.array([[1 - kp * period_s**2 / 2, period_s - kd * period_s**2 / 2], [-kp * period_s, 1 - kd * period_s]])
    return float(np.max(np.abs(np.linalg.eigvals(a))))


def _is_int_multiple(value: float, step: float) -> bool:
    ratio = value / step
    return abs(ratio - round(ratio)) < 1e-9


class _Validated:
    """Mixin: run ``_validate`` after the dataclass ``__init__`` and offer ``replace``."""

    _section: str = ""

    def __post_init__(self) -> None:
        _check_types(self)
        self._validate()

    def _validate(self) -> None:  # pragma: no cover - overridden
        """Each section checks its own fields (raising :class:`ConfigError` via :meth:`_fail`)."""

    def _fail(self, field: str, why: str) -> None:
        name = f"{self._section}.{field}" if self._section else field
        raise ConfigError(f"config {name} = {getattr(self, field)!r}: {why}")

    def replace(self, **changes: Any):
        return dataclasses.replace(self, **changes)


def _check_types(obj: Any) -> None:
    """Reject values of the wrong type (a string where a number is expected, a float for an int)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        hint = hints[f.name]
        name = f"{obj._section}.{f.name}" if obj._section else f.name
        if hint is bool:
            ok = isinstance(value, bool)
        elif hint is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif hint is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if ok and not math.isfinite(value):
                raise ConfigError(f"config {name} = {value!r}: must be a finite number")
            if ok and isinstance(value, int):
                object.__setattr__(obj, f.name, float(value))
        elif hint is str:
            ok = isinstance(value, str)
        else:
            continue
        if not ok:
            raise ConfigError(f"config {name} = {value!r}: expected {hint.__name__}, got {type(value).__name__}")


@dataclasses.dataclass(frozen=True)
class SystemConfig(_Validated):
    """The cross-system pipeline (DESIGN.md sections 2 and 3). Times in milliseconds.

    Attributes:
      slot_ms: t_s, the slot length (ms). Every other time must be a whole number of slots.
      num_joints: I, the scheduled joints (Panda joints 1..I); 5 as in the paper, 7 = all.
      episode_ms: episode length (ms); 50 s = 50,000 slots.
      w_l_ms: W_l, the reconstruction window (ms).
      w_p_ms: W_p, the predictor's input length (ms).
      h_ms: H, the predictor's output length (ms); the horizon z_i is in 1..H slots.
      decide_every: slots between policy decisions (1 = every slot, as in the paper).
      predict_every: slots between predictor runs (1 = every slot, as in the paper).
      n_c_ms: N_c, the control interval (ms).
      render_hz: display refresh rate (Hz); refreshes at slots ceil(k * 1000 / render_hz).
      render_latency_frames: extra display latency in frames (0 or more).
      delay_mean_ms, delay_std_ms: Gaussian packet delay N(mean, std) (ms), rounded, at least 1 slot.
      loss_prob: probability a packet is lost.
      queue_capacity: in-flight packet slots per joint; 0 = derived from the delay law.
      omega_pos, omega_rot: omega_1, omega_2, weights of position (m) and quaternion distance in e(t).
      kp, kd: PD gains of the joint-space twin (1/s^2 and 1/s); the discrete closed loop must be stable.
      twin_model: "double_integrator" (the default: per-joint PD on a joint-space double integrator, pure
        JAX) or "mjx" (the Panda's rigid-body dynamics stepped with MJX under computed-torque PD; slow on
        a CPU).
    """

    _section = "system"

    slot_ms: float = 1.0
    num_joints: int = 5
    episode_ms: float = 50_000.0
    w_l_ms: float = 2000.0
    w_p_ms: float = 2000.0
    h_ms: float = 500.0
    decide_every: int = 1
    predict_every: int = 1
    n_c_ms: float = 2.0
    render_hz: float = 60.0
    render_latency_frames: int = 0
    delay_mean_ms: float = 10.0
    delay_std_ms: float = 1.0
    loss_prob: float = 0.0
    queue_capacity: int = 0
    omega_pos: float = 0.5
    omega_rot: float = 0.5
    kp: float = 1.0e4
    kd: float = 200.0
    twin_model: str = "double_integrator"

    def _validate(self) -> None:
        if self.slot_ms <= 0:
            self._fail("slot_ms", "the slot length must be positive")
        if not 1 <= self.num_joints <= 7:
            self._fail("num_joints", "the Panda has 7 joints: schedule 1..7 of them")
        for name in ("episode_ms", "w_l_ms", "w_p_ms", "h_ms", "n_c_ms"):
            value = getattr(self, name)
            if value <= 0:
                self._fail(name, "must be positive")
            if not _is_int_multiple(value, self.slot_ms):
                self._fail(name, f"must be a whole number of slots of {self.slot_ms} ms")
        if self.h_ms > self.w_p_ms:
            self._fail("h_ms", f"the prediction horizon H may not exceed the predictor input W_p = {self.w_p_ms} ms")
        if self.w_p_ms > self.w_l_ms:
            self._fail("w_p_ms", f"the predictor input W_p may not exceed the reconstruction window W_l = {self.w_l_ms} ms")
        if self.w_l_ms >= self.episode_ms:
            self._fail("w_l_ms", f"the reconstruction window must be shorter than the episode ({self.episode_ms} ms)")
        if self.decide_every < 1:
            self._fail("decide_every", "must be at least 1 slot")
        if self.predict_every < 1:
            self._fail("predict_every", "must be at least 1 slot")
        if self.render_hz <= 0:
            self._fail("render_hz", "must be positive")
        if self.render_hz * self.slot_ms / 1000.0 > 1.0:
            self._fail("render_hz", f"cannot refresh more often than once per slot ({1000.0 / self.slot_ms} Hz)")
        if self.render_latency_frames < 0:
            self._fail("render_latency_frames", "must be 0 or more")
        if self.delay_mean_ms < 0:
            self._fail("delay_mean_ms", "a delay cannot be negative")
        if self.delay_std_ms < 0:
            self._fail("delay_std_ms", "a standard deviation cannot be negative")
        if not 0.0 <= self.loss_prob < 1.0:
            self._fail("loss_prob", "must be in [0, 1)")
        if self.queue_capacity < 0:
            self._fail("queue_capacity", "must be 0 (derived) or positive")
        if self.omega_pos < 0 or self.omega_rot < 0:
            self._fail("omega_pos" if self.omega_pos < 0 else "omega_rot", "error weights cannot be negative")
        if self.omega_pos + self.omega_rot <= 0:
            self._fail("omega_pos", "at least one error weight must be positive")
        if self.kp <= 0:
            self._fail("kp", "the proportional gain must be positive")
        if self.kd < 0:
            self._fail("kd", "the derivative gain cannot be negative")
        if self.twin_model not in ("double_integrator", "mjx"):
            self._fail("twin_model", 'must be "double_integrator" or "mjx"')
        radius = _pd_spectral_radius(self.kp, self.kd, self.n_c_ms / 1000.0)
        if radius >= 1.0:
            self._fail("kp", f"with kd = {self.kd} and N_c = {self.n_c_ms} ms the discrete PD twin is unstable "
                             f"(spectral radius {radius:.3f} >= 1); lower kp or kd, or shorten N_c")

    # Derived sizes, in slots. These fix array shapes, so they are static.
    def slots(self, ms: float) -> int:
        return int(round(ms / self.slot_ms))

    @property
    def episode_slots(self) -> int:
        return self.slots(self.episode_ms)

    @property
    def w_l(self) -> int:
        return self.slots(self.w_l_ms)

    @property
    def w_p(self) -> int:
        return self.slots(self.w_p_ms)

    @property
    def h(self) -> int:
        return self.slots(self.h_ms)

    @property
    def n_c(self) -> int:
        return self.slots(self.n_c_ms)

    @property
    def packets_per_second_all(self) -> float:
        """Packet rate of the baseline framework: every scheduled joint every slot."""
        return self.num_joints * 1000.0 / self.slot_ms


@dataclasses.dataclass(frozen=True)
class LearnConfig(_Validated):
    """C-PPO (DESIGN.md section 4; paper Table II, learning setup).

    Attributes:
      gamma: discount factor.
      lr_actor, lr_reward_critic, lr_cost_critic: Adam learning rates.
      minibatch: PPO minibatch size (transitions).
      clip_eps: PPO clip ratio epsilon.
      cvar_steps: K, (sub)gradient steps on the CVaR threshold v per policy update.
      cvar_step_size: beta, the step size of v.
      cvar_level: confidence level 1 - alpha of the CVaR (0.95 = mean of the worst 5 %).
      gamma_c: Gamma_c, the per-slot error budget; the constraint is CVaR <= Gamma_c / (1 - gamma).
      cvar_returns: the cost-return samples the constraint statistic is taken over: "monte_carlo" (the
        discounted sum of each transition's costs to the segment's end, V_c bootstrapped only there: the
        Q_c(t) the evaluation measures) or "lambda" (the cost critic's GAE lambda-returns, whose tail is
        shrunk towards V_c's mean: on an H100 their CVaR read 1.9 while the evaluation measured 3.4).
      cvar_skip_end: with Monte Carlo returns, those of each segment's last ``cvar_skip_end / (1 - gamma)``
        decisions (at most half the segment), which lean on V_c's bootstrap, are left out of the samples.
      cvar_gradient: what the cost side of the update descends when the constraint is the CVaR: "tail"
        (the cost advantages of the transitions whose cost return is at or above the threshold v, the
        others weighted 0: the CVaR's policy gradient, which is the mean cost's gradient over the tail
        alone) or "mean" (every transition's cost advantage: the mean cost's gradient, which lowers the
        CVaR only as far as the tail moves with the mean). Measured on the CPU (2 seeds x 96 episodes of
        10 s, results/cppo-cpu-checks/): "tail" ends at 4,500 packets/s, horizons near 200 ms and a mean
        error of 0.05, "mean" at 68 packets/s and 0.0097.
      constraint_margin: the learner steers the statistic under ``(1 - margin) Gamma_c / (1 - gamma)``, a
        little inside the budget, because its per-update estimate is noisy and CRPO oscillates about the
        line it is given; the budget itself (reported, and checked at evaluation) is unchanged.
      cvar_pool: the constraint statistic is taken over the cost-return samples of the last ``cvar_pool``
        updates together (1: each update's own, the paper). One update's 5 % tail holds few independent
        events, so its estimate is noisy and, being the mean of the worst few, biased low; CRPO acts on
        its sign, so the learner settles where the *median* estimate meets the target while the true CVaR
        is near the *mean* estimate, well above it (CPU, margin 0.45: the estimates' mean 2.4 with 57 % of
        them under the target of 1.1; the evaluated CVaR 2.9). The first update fills the whole pool.
      cvar_smoothing: rho, the weight of the past in an exponential moving average of the constraint
        statistic over updates (``s_k = rho s_(k-1) + (1 - rho) x_k``, the first update's ``x_1`` alone);
        the CRPO switch and the Lagrange multiplier act on ``s_k``. 0: each update's own estimate (the
        paper). A segment's cost returns overlap, so one update holds few independent tail samples: on an
        H100 (80 episodes x 400 ms per update) the estimate swung between 0.8 and 4.4 from one update to the
        next while the policy barely moved, and CRPO took reward steps on the low draws. Measured on an H100
        (results/sweep-paper/: 5 seeds x 800 episodes of 50 s, 16 evaluation episodes each): rho = 0.9
        held the budget in 3 of 5 seeds (CVaR 1.93 on average, 63.5 packets/s), rho = 0 in none (2.50,
        37.6 packets/s). But the average lags: the switch then cycles (cost steps for ~10 updates, then
        a few large reward steps), and on the probe problem of tests/test_cppo.py rho = 0.9 needs about
        450 updates where rho = 0 needs 50, and its final policy (700 updates) was over the budget. So
        the default stays the paper's 0.
      algorithm: "cppo" (the CRPO switch of Algorithm 1), "lagrangian" (PPO-Lagrangian, a multiplier on
        the constrained statistic) or "ppo" (unconstrained: reward only).
      constraint: the statistic of the cost returns held under the budget: "cvar" (the paper) or "mean"
        (the WCVaR ablation).
      two_branch: the paper's two-branch policy (False: one fully connected network, the W2B ablation).
      use_jacobian: the Jacobian in the state (False: joint angles only, the WJM ablation).
      feature_since_last, feature_deviation: extra state features (not in the paper; on by default, off
        in the ``cppo_paper_state`` variant): slots since each joint's last packet (over H) and each
        joint's deviation from its last sent value. The paper's state cannot tell when the server is wrong.
      feature_extrapolation: a third extra feature: each joint's deviation from the line through its last
        two sent samples (what a linearly extrapolating server shows; the predictive deadband's test).
      deviation_scale_rad: the deviation features' scale (rad): they map [-scale, scale] onto [0, 1].
      horizon_bins: the horizon branch's categories, evenly spaced horizons round((b + 1) H / bins) slots.
      hidden: width of the policy's and critics' hidden layers.
      gae_lambda: GAE's lambda, for reward and cost alike.
      update_epochs: passes over each update's batch.
      target_kl: early stopping of the policy's passes (Stable-Baselines3's rule): once a minibatch's
        approximate KL from the behaviour policy exceeds 1.5 target_kl, the policy is left as it is for
        the rest of the update (the critics go on). 0: off, the paper. On an H100 a reward step moved the
        policy about 20x as far as a cost step (approx. KL 0.015 against 0.0007); a cap makes them
        comparable. Not yet measured at paper scale.
      horizon_lr_scale: the horizon branch's Adam step as a fraction of the rest of the policy's (1: the
        paper; 0: the horizons stay at their initial ones, though the shared trunk still moves). Adam's
        step does not shrink with the gradient, so the cost steps' mostly-noise gradient walks the
        horizons at full speed; on an H100 about one seed in ten jumped from 10 to over 100 ms within
        125 updates. The W2B network has no separate horizon branch: it ignores this.
      cost_lr_scale: CRPO's cost steps take a policy step this many times its reward steps' (1: the paper).
        The cost advantages are mostly noise, so at equal learning rates a cost step moves the policy
        about a tenth as far as a reward step (approx. KL 0.0003 against 0.003, CPU) and a run of reward
        steps can cut the packet rate further than the cost steps bring it back.
      entropy_coef: weight of the policy's entropy bonus (with ``reward_ratio_sends_only``, of the sends'
        entropy alone; the horizons' is weighted by ``horizon_entropy_coef``).
      horizon_entropy_coef: with ``reward_ratio_sends_only``, the weight of the horizons' entropy bonus
        (in CRPO's cost steps; PPO-Lagrangian scales it by lambda / (1 + lambda)). It pulls the horizon
        branch towards uniform, whose mean horizon is 250 ms; in the cost steps it is the only steady
        force on that branch, since the cost advantages are mostly noise.
      max_grad_norm: gradient clipping (global norm) of every network.
      init_send_prob: the untrained policy's send probability per joint and slot; 0.01 is 50 packets/s
        for 5 joints, the paper's starting point (its 8 packets/s are "83.3 % less than at the start").
      init_horizon_ms, init_horizon_logit: the untrained horizon branch favours the bin nearest
        ``init_horizon_ms`` by this logit (6: probability 0.89 of 50 bins); 0 ms = uniform. A uniform
        start spreads z over 1..500 ms, where most choices are far off the useful 5..30 ms and the first
        hundreds of episodes go into finding them.
      horizon_with_packet: a joint's horizon z changes only when it sends: z travels with the packet (the
        paper: "the prediction horizon needs to be transmitted to the server"), and the server applies it
        from the slot it is sent. False: z is redrawn for every joint every decision, as if the server
        could read it without a packet. Then one slot's z drives the twin for a single control step, and
        its effect on the cost is far below the noise of the returns: measured, the correlation between
        a slot's horizon and its cost advantage was 0.01, and C-PPO's horizons drifted.
      reward_ratio_sends_only: the reward side of the update takes its PPO ratio over the sends' probability
        alone, leaving the horizons out. The reward (the load saved) and the state do not depend on z, so
        the reward advantage carries no information about it: with the whole action's ratio, every reward
        step moves the horizon branch at random. Measured on an H100 with it off: the mean horizon drifted
        from 10 to 26-35 ms in some seeds, the error rose, and the cost steps answered with bursts of
        several hundred packets/s. The cost side always uses the whole action (z changes the error), and
        the horizons' entropy bonus is weighted like the cost term (CRPO: only in cost steps; Lagrangian:
        by lam / (1 + lam)), since the entropy alone would pull them towards uniform (a 250 ms mean).
      joint_credit: credit each joint's decisions with its own reward and cost instead of the whole
        action's. The reward splits exactly, ``r = sum_i (1 - x_i) / I``; the cost ``e(t)`` is apportioned
        to the joints by their first-order share of the pose error, ``w_i = |q_i - theta_i| (omega_pos
        ||J_p[:, i]|| + omega_rot ||J_r[:, i]|| / 2)`` (``theta`` the twin, ``J`` the arm's Jacobian), so
        that the shares sum to ``e(t)``. Both critics then predict one value per joint, GAE runs per joint,
        and the PPO objectives take one ratio per joint (each joint's send and horizon) with that joint's
        advantages. The constraint statistic is still the CVaR of the whole cost's returns. Off: the
        paper's single advantage for the whole action, where a joint's send is credited with the other
        joints' errors and sends.
      minibatches: minibatches of ``minibatch`` transitions per epoch, drawn without replacement from the
        update's batch (0 = every transition once per epoch). Consecutive slots are nearly identical
        states, so a sample of a long segment carries most of its information at a fraction of the cost.
      lagrange_lr: step size of the Lagrange multiplier (algorithm="lagrangian").
      predictor: the server's predictor during training and evaluation: "linear", "hold" or
        "attention" (the shipped checkpoint).
      parallel_episodes: episodes rolled out side by side per seed (the batch of one update is
        parallel_episodes x segment_ms / slot_ms transitions).
      segment_ms: slots (ms) rolled out between two updates. The defaults (80 x 400 ms) give the paper's
        32,000 transitions per update and 1,250 updates in 800 episodes in 10 rounds; 32 x 1000 ms, the
        same batch in 25 rounds, took 1.6x as long per episode on an H100 (C-PPO, 10 seeds: 4.5 against
        7.0 episodes/s, compilation included; two H100s on two days; results/ablation-h100-wide/), since a
        wider batch costs the GPU little more per slot.
      episodes: episodes of experience per seed (the training length); a multiple of parallel_episodes.
      seeds: independent training runs, vmapped in one program.
      select_episodes: CRPO's output rule (Xu et al. 2021 return an iterate drawn from those that met the
        constraint, not the last one). With a positive count, after every ``select_every`` rounds each
        seed's current policy is validated on this many fresh episodes (its CVaR of Q_c as the final
        evaluation takes it), and the run's output is the validated policy of lowest packet rate whose
        statistic was within ``(1 - select_margin)`` of the budget; the last iterate is still evaluated
        and reported beside it (``last_*`` in the summary). A seed with no such snapshot outputs its last
        iterate. 0: the last iterate (the paper's Algorithm 1). CRPO's switch oscillates about its target
        and its per-update statistic is noisy, so the last iterate lands on either side of the budget.
        Measured on the CPU (8 seeds x 192 episodes of 10 s, results/cppo-cpu-checks/): 4-6 of 8 seeds
        held against 1-4 for the last iterates of the same runs, but in one run 5 against 7: the cheapest
        qualifying snapshot is partly a lucky draw of its validation episodes.
      select_every: rounds between two validations (the last round is always validated).
      select_margin: a snapshot qualifies when its validation statistic's upper bound (below) is at most
        ``(1 - margin)`` times the budget.
      select_confidence: the upper bound is the statistic plus the spread of its bootstrap over the
        validation episodes up to this quantile (``q_conf - median`` of 200 resamples of whole episodes);
        0: the statistic itself. The cheapest snapshot whose few validation episodes happened to be mild
        is otherwise the one picked: on the CPU one policy's CVaR of Q_c over 4 episodes of 10 s had a
        standard deviation of 0.33 at a mean of 1.6 (10 draws), and picked by the point estimate with a
        margin of 0.1, the chosen snapshots measured 1.1-1.8 on validation and 1.6-3.4 on fresh episodes.
      select_confirm: the guard against that luck: with a positive count every qualifying snapshot is
        kept, and after training each seed's, cheapest first, is validated again on this many fresh,
        independent episodes until one's upper bound is again within the limit (a ``/confirm`` message
        per try); a seed none of whose snapshots confirms outputs its last iterate. 0: no second validation.
        On the CPU (the pool of 10 and target_kl 0.001; 4 x 8 seeds x 192 episodes of 10 s) the confirmed
        outputs held 31/32 seeds and the last iterates 17/32; in the 24 where it was measured, validation
        alone held 16.
      eval_episodes: evaluation episodes of the final policy per seed (cheap on a GPU, where they run side
        by side; each seed's CVaR of Q_c rests on these episodes' overlapping cost returns, and a single
        50 s episode's error CVaR varied by a factor of up to 2 between episodes of one policy on an H100).
      devices: how many of the visible devices the runs (seeds, sweep points) are split over (0: all;
        the largest count that divides the number of runs is used). Results do not depend on it.
    """

    _section = "learn"

    gamma: float = 0.99
    lr_actor: float = 3e-4
    lr_reward_critic: float = 3e-4
    lr_cost_critic: float = 3e-4
    minibatch: int = 256
    clip_eps: float = 0.2
    cvar_steps: int = 500
    cvar_step_size: float = 2e-3
    cvar_level: float = 0.95
    gamma_c: float = 0.02
    cvar_returns: str = "monte_carlo"
    cvar_skip_end: float = 2.0
    cvar_gradient: str = "mean"
    constraint_margin: float = 0.15
    cvar_smoothing: float = 0.0
    cvar_pool: int = 1
    algorithm: str = "cppo"
    constraint: str = "cvar"
    two_branch: bool = True
    use_jacobian: bool = True
    feature_since_last: bool = True
    feature_deviation: bool = True
    feature_extrapolation: bool = True
    deviation_scale_rad: float = 0.01
    horizon_bins: int = 50
    hidden: int = 64
    gae_lambda: float = 0.95
    update_epochs: int = 2
    entropy_coef: float = 1e-3
    horizon_entropy_coef: float = 1e-3
    target_kl: float = 0.0
    horizon_lr_scale: float = 1.0
    cost_lr_scale: float = 1.0
    max_grad_norm: float = 0.5
    init_send_prob: float = 0.01
    init_horizon_ms: float = 10.0
    init_horizon_logit: float = 6.0
    minibatches: int = 16
    horizon_with_packet: bool = True
    reward_ratio_sends_only: bool = True
    joint_credit: bool = False
    lagrange_lr: float = 0.05
    predictor: str = "attention"
    parallel_episodes: int = 80
    segment_ms: float = 400.0
    episodes: int = 800
    seeds: int = 10
    eval_episodes: int = 16
    select_episodes: int = 0
    select_every: int = 1
    select_margin: float = 0.0
    select_confidence: float = 0.9
    select_confirm: int = 0
    devices: int = 0

    def _validate(self) -> None:
        if self.cvar_returns not in ("monte_carlo", "lambda"):
            self._fail("cvar_returns", 'must be "monte_carlo" or "lambda"')
        if self.cvar_gradient not in ("tail", "mean"):
            self._fail("cvar_gradient", 'must be "tail" or "mean"')
        if self.cvar_skip_end < 0.0:
            self._fail("cvar_skip_end", "must be 0 or more")
        if not 0.0 <= self.constraint_margin < 1.0:
            self._fail("constraint_margin", "must be in [0, 1)")
        if self.cost_lr_scale <= 0.0:
            self._fail("cost_lr_scale", "must be positive")
        if self.cvar_pool < 1:
            self._fail("cvar_pool", "must be at least 1 (updates whose cost returns are pooled)")
        if not 0.0 <= self.cvar_smoothing < 1.0:
            self._fail("cvar_smoothing", "must be in [0, 1)")
        if self.algorithm not in ("cppo", "lagrangian", "ppo"):
            self._fail("algorithm", 'must be "cppo", "lagrangian" or "ppo"')
        if self.constraint not in ("cvar", "mean"):
            self._fail("constraint", 'must be "cvar" or "mean"')
        if self.predictor not in ("linear", "hold", "attention"):
            self._fail("predictor", 'must be "linear", "hold" or "attention"')
        if self.init_horizon_ms < 0:
            self._fail("init_horizon_ms", "must be 0 (uniform) or positive")
        if self.minibatches < 0:
            self._fail("minibatches", "must be 0 (all) or positive")
        for name in ("horizon_bins", "hidden", "update_epochs", "parallel_episodes", "episodes", "seeds"):
            if getattr(self, name) < 1:
                self._fail(name, "must be at least 1")
        if self.eval_episodes < 0:
            self._fail("eval_episodes", "must be 0 or more")
        if self.select_episodes < 0:
            self._fail("select_episodes", "must be 0 (the last iterate) or more")
        if self.select_every < 1:
            self._fail("select_every", "must be at least 1 (rounds between validations)")
        if not 0.0 <= self.select_margin < 1.0:
            self._fail("select_margin", "must be in [0, 1)")
        if not 0.0 <= self.select_confidence < 1.0:
            self._fail("select_confidence", "must be in [0, 1) (0: the point estimate)")
        if self.select_confirm < 0:
            self._fail("select_confirm", "must be 0 (no second validation) or more")
        if self.select_confirm and not self.select_episodes:
            self._fail("select_confirm", "confirms validated snapshots: needs select_episodes > 0")
        if self.devices < 0:
            self._fail("devices", "must be 0 (all visible) or more")
        if self.episodes % self.parallel_episodes:
            self._fail("episodes", f"must be a multiple of parallel_episodes = {self.parallel_episodes}")
        if self.segment_ms <= 0:
            self._fail("segment_ms", "must be positive")
        if not 0.0 <= self.gae_lambda <= 1.0:
            self._fail("gae_lambda", "must be in [0, 1]")
        if not 0.0 < self.init_send_prob < 1.0:
            self._fail("init_send_prob", "must be in (0, 1)")
        for name in ("entropy_coef", "horizon_entropy_coef", "target_kl", "horizon_lr_scale", "lagrange_lr"):
            if getattr(self, name) < 0:
                self._fail(name, "must be 0 or more")
        for name in ("max_grad_norm", "deviation_scale_rad"):
            if getattr(self, name) <= 0:
                self._fail(name, "must be positive")
        if not 0.0 < self.gamma < 1.0:
            self._fail("gamma", "the discount must be in (0, 1)")
        for name in ("lr_actor", "lr_reward_critic", "lr_cost_critic", "cvar_step_size"):
            if getattr(self, name) <= 0:
                self._fail(name, "must be positive")
        if self.minibatch < 1:
            self._fail("minibatch", "must be at least 1")
        if not 0.0 < self.clip_eps < 1.0:
            self._fail("clip_eps", "must be in (0, 1)")
        if self.cvar_steps < 0:
            self._fail("cvar_steps", "must be 0 or more")
        if not 0.0 < self.cvar_level < 1.0:
            self._fail("cvar_level", "must be in (0, 1)")
        if self.gamma_c <= 0:
            self._fail("gamma_c", "the error budget must be positive")

    @property
    def cvar_tail(self) -> float:
        """alpha, the tail fraction (0.05 for the 95 % CVaR)."""
        return 1.0 - self.cvar_level


@dataclasses.dataclass(frozen=True)
class SyntheticConfig(_Validated):
    """The synthetic human-teleoperation generator (DESIGN.md section 6).

    Attributes:
      move_min_s, move_max_s: range of a point-to-point movement's duration (s), before the
        velocity-limit stretch.
      pause_prob: probability that a movement is followed by a pause.
      pause_min_s, pause_max_s: range of a pause's duration (s).
      range_fraction: targets are drawn within this fraction of each joint's range around the
        nominal pose ("comfortable range").
      move_prob: probability that a given joint takes part in a movement.
      velocity_fraction: movements are stretched so that no joint exceeds this fraction of its
        velocity limit (and the same fraction of its acceleration limit).
      tremor_rad: amplitude of the physiological tremor (rad); 0 turns it off.
      tremor_hz_min, tremor_hz_max: tremor frequency band (Hz).
      noise_rad: encoder noise standard deviation (rad); 0 turns it off.
      quantum_rad: encoder quantisation step (rad); 0 turns it off.
      margin_rad: distance kept from every joint limit (rad).
    """

    _section = "trajectory.synthetic"

    move_min_s: float = 0.5
    move_max_s: float = 2.5
    pause_prob: float = 0.5
    pause_min_s: float = 0.1
    pause_max_s: float = 1.5
    range_fraction: float = 0.35
    move_prob: float = 0.8
    velocity_fraction: float = 0.5
    tremor_rad: float = 5e-4
    tremor_hz_min: float = 8.0
    tremor_hz_max: float = 12.0
    noise_rad: float = 2e-5
    quantum_rad: float = 1.2e-5
    margin_rad: float = 0.05

    def _validate(self) -> None:
        if self.move_min_s <= 0:
            self._fail("move_min_s", "must be positive")
        if self.move_max_s < self.move_min_s:
            self._fail("move_max_s", f"must be at least move_min_s = {self.move_min_s}")
        if not 0.0 <= self.pause_prob <= 1.0:
            self._fail("pause_prob", "must be a probability in [0, 1]")
        if self.pause_min_s < 0:
            self._fail("pause_min_s", "must be 0 or more")
        if self.pause_max_s < self.pause_min_s:
            self._fail("pause_max_s", f"must be at least pause_min_s = {self.pause_min_s}")
        if not 0.0 < self.range_fraction <= 1.0:
            self._fail("range_fraction", "must be in (0, 1]")
        if not 0.0 <= self.move_prob <= 1.0:
            self._fail("move_prob", "must be a probability in [0, 1]")
        if not 0.0 < self.velocity_fraction <= 1.0:
            self._fail("velocity_fraction", "must be in (0, 1]")
        for name in ("tremor_rad", "noise_rad", "quantum_rad", "margin_rad"):
            if getattr(self, name) < 0:
                self._fail(name, "must be 0 or more")
        if self.tremor_hz_min <= 0 or self.tremor_hz_max < self.tremor_hz_min:
            self._fail("tremor_hz_max", "need 0 < tremor_hz_min <= tremor_hz_max")
        if self.margin_rad >= 0.5:
            self._fail("margin_rad", "a margin this large leaves no range for joint 6")


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig(_Validated):
    """Where the real arm's trajectory comes from (DESIGN.md section 6).

    Attributes:
      source: "synthetic" (the embedded default), "human" (the shipped ADL recordings) or "file".
      path: a CSV, NPY or MCAP file when ``source = "file"``.
      units: "rad" or "deg", the angle unit of a user file.
      synthetic: the generator's parameters.
    """

    _section = "trajectory"

    source: str = "synthetic"
    path: str = ""
    units: str = "rad"
    synthetic: SyntheticConfig = dataclasses.field(default_factory=SyntheticConfig)

    def _validate(self) -> None:
        if self.source not in ("synthetic", "human", "file"):
            self._fail("source", 'must be "synthetic", "human" or "file"')
        if self.source == "file" and not self.path:
            self._fail("path", 'source = "file" needs a path to a CSV, NPY or MCAP file')
        if self.units not in ("rad", "deg"):
            self._fail("units", 'must be "rad" or "deg"')


@dataclasses.dataclass(frozen=True)
class Config(_Validated):
    """The whole configuration: the system, the learner and the trajectory source.

    Attributes:
      seed: the root PRNG seed of a run.
      kinematics_backend: "auto" (MJX on GPU, brax on CPU), "mjx" or "brax".
    """

    system: SystemConfig = dataclasses.field(default_factory=SystemConfig)
    learn: LearnConfig = dataclasses.field(default_factory=LearnConfig)
    trajectory: TrajectoryConfig = dataclasses.field(default_factory=TrajectoryConfig)
    seed: int = 0
    kinematics_backend: str = "auto"

    def _validate(self) -> None:
        if self.kinematics_backend not in ("auto", "mjx", "brax"):
            self._fail("kinematics_backend", 'must be "auto", "mjx" or "brax"')

    def check_learner(self) -> None:
        """The learner's fit to the system (checked when training starts, so that a short episode for
        other uses is not refused): whole segments per episode, no more horizon bins than horizons."""
        sysc, lrn = self.system, self.learn
        if not _is_int_multiple(lrn.segment_ms, sysc.slot_ms):
            raise ConfigError(f"learn.segment_ms={lrn.segment_ms}: must be a whole number of slots of {sysc.slot_ms} ms")
        if not _is_int_multiple(sysc.episode_ms, lrn.segment_ms) or lrn.segment_ms > sysc.episode_ms:
            raise ConfigError(f"learn.segment_ms={lrn.segment_ms}: an episode of system.episode_ms={sysc.episode_ms} "
                              "must be a whole number of segments")
        if lrn.horizon_bins > sysc.h:
            raise ConfigError(f"learn.horizon_bins={lrn.horizon_bins}: more bins than horizons "
                              f"(H = {sysc.h} slots)")

    def replace(self, **changes: Any) -> "Config":
        """Replace fields; a section may be given as a dict of its own changes."""
        resolved = {}
        for name, value in changes.items():
            current = getattr(self, name, None)
            if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
                value = _replace_nested(current, value, name)
            resolved[name] = value
        return _replace_checked(self, resolved, "")


def _replace_checked(obj: Any, changes: Mapping[str, Any], prefix: str) -> Any:
    names = {f.name for f in dataclasses.fields(obj)}
    for key in changes:
        if key not in names:
            where = f"{prefix}." if prefix else ""
            raise ConfigError(f"config has no field {where}{key}; known: {', '.join(sorted(names))}")
    return dataclasses.replace(obj, **changes)


def _replace_nested(obj: Any, changes: Mapping[str, Any], prefix: str) -> Any:
    resolved = {}
    for key, value in changes.items():
        current = getattr(obj, key, None)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            value = _replace_nested(current, value, f"{prefix}.{key}")
        resolved[key] = value
    return _replace_checked(obj, resolved, prefix)


def to_dict(cfg: Any) -> dict[str, Any]:
    """The resolved config as plain nested dicts (for logs and the /config topic)."""
    return dataclasses.asdict(cfg)


def _parse_value(text: str, current: Any, key: str) -> Any:
    text = text.strip()
    if isinstance(current, bool):
        low = text.lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"override {key}={text}: expected true or false")
    if isinstance(current, int):
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"override {key}={text}: expected an integer") from None
    if isinstance(current, float):
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"override {key}={text}: expected a number") from None
    if isinstance(current, str):
        return text.strip('"').strip("'")
    raise ConfigError(f"override {key}: {key} is a section, give one of its fields (e.g. {key}.<field>=...)")


def apply_overrides(cfg: Config, overrides: Sequence[str]) -> Config:
    """Apply ``section.field=value`` strings (as given on the command line) to a config."""
    changes: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key=value, e.g. system.n_c_ms=4")
        key, text = item.split("=", 1)
        key = key.strip()
        node: Any = cfg
        parts = key.split(".")
        for part in parts:
            if not dataclasses.is_dataclass(node) or part not in {f.name for f in dataclasses.fields(node)}:
                raise ConfigError(f"override {key}: no such config field ({part!r})")
            node = getattr(node, part)
        value = _parse_value(text, node, key)
        target = changes
        for part in parts[:-1]:
            target = target.setdefault(part, {})
        target[parts[-1]] = value
    return cfg.replace(**changes)


def load_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> Config:
    """A config from an optional TOML file (sections [system], [learn], [trajectory], ...) and overrides."""
    cfg = Config()
    if path is not None:
        path = Path(path)
        try:
            with path.open("rb") as f:
                data = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist") from None
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"config file {path} is not valid TOML: {err}") from None
        try:
            cfg = cfg.replace(**data)
        except ConfigError as err:
            raise ConfigError(f"{path}: {err}") from None
        except TypeError as err:
            raise ConfigError(f"{path}: {err}") from None
    return apply_overrides(cfg, overrides)
