"""The one typed, frozen configuration of the whole system (docs/design.md section 2).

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
import difflib
import re
import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

from xsys_jax.errors import UserError

__all__ = [
    "ConfigError",
    "SystemConfig",
    "LearnConfig",
    "LearnProgram",
    "SyntheticConfig",
    "TrajectoryConfig",
    "Config",
    "load_config",
    "apply_overrides",
    "to_dict",
]


class ConfigError(UserError):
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
    """The cross-system pipeline (docs/design.md sections 2 and 3). Times in milliseconds.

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


def _part(part: str, meaning: str):
    """A field declarer of one part of :class:`LearnConfig`: ``declare(default, doc)``."""

    def declare(default: Any, doc: str) -> Any:
        return dataclasses.field(default=default, metadata={"part": part, "doc": doc})

    declare.__doc__ = f"A learner field that {meaning}."
    return declare


program = _part("program", "changes the compiled program (a shape or a branch)")
sweep = _part("sweep", "reaches the compiled program only as an array leaf of ``Hyper``: sweepable")
run = _part("run", "only the host driver reads (how long, how many runs, how validated)")


@dataclasses.dataclass(frozen=True)
class LearnConfig(_Validated):
    """C-PPO (docs/design.md section 4; paper Table II, learning setup), one ``[learn]`` section.

    Every field is one of three parts, named where it is declared: ``program`` fields change the compiled
    program (:meth:`program` gives them as a :class:`LearnProgram`, the hashable key of a compiled
    learner); ``sweep`` fields reach the program only as the array leaves of
    :class:`xsys_jax.learn.cppo.Hyper`, so that runs differing in them share one program and can be
    ``vmap``ped; ``run`` fields are read by the host driver alone. Each field's meaning is its ``doc``.
    """

    _section = "learn"

    # the algorithm and its ablations
    algorithm: str = program("cppo", '"cppo" (the CRPO switch of Algorithm 1), "lagrangian" (PPO-Lagrangian) or '
                                     '"ppo" (unconstrained, reward only)')
    constraint: str = program("cvar", 'the statistic of the cost returns held under the budget: "cvar" (the paper) '
                                      'or "mean" (the WCVaR ablation)')
    two_branch: bool = program(True, "the paper's two-branch policy; False: one fully connected network (W2B)")
    use_jacobian: bool = program(True, "the Jacobian in the state; False: joint angles only (WJM)")
    send_state: bool = program(True, "add each joint's send state to the paper's: slots since its last packet, "
                                     "its deviation from the server's linear extrapolation and the pose trigger's "
                                     "input u_i (the smaller of all joints' first-order pose error together "
                                     "and twice joint i's share of it), both on log scales")
    send_head: str = program("trigger", '"trigger": joint i sends with probability sigmoid(kappa (u_i - '
                                        'theta_i(s))), u_i the log10 of the pose trigger\'s input over '
                                        'init_threshold and theta_i(s) the send branch (needs send_state); '
                                        '"logit": the send branch is the logit itself (the paper)')
    trigger_sharpness: float = program(100.0, "kappa, per decade of u_i")
    init_threshold: float = program(5e-3, "the untrained trigger's threshold: the pose trigger's (units of "
                                          "e(t))")
    deviation_scale_rad: float = program(0.01, "the deviation feature is log10(|deviation| / scale)")
    predictor: str = program("attention", 'the server\'s predictor: "linear", "hold" or "attention" (the shipped '
                                          'checkpoint)')
    # the networks
    horizon_bins: int = program(50, "the horizon branch's categories, horizons round((b + 1) H / bins) slots")
    hidden: int = program(64, "width of the policy's and the critics' two hidden layers")
    init_send_prob: float = program(0.01, "the untrained logit head's send probability per joint and slot")
    init_horizon_ms: float = program(10.0, "the untrained horizon branch favours the bin nearest this (0: uniform)")
    init_horizon_logit: float = program(10.0, "by this logit (10: probability 0.998 of 50 bins)")
    # PPO
    gamma: float = program(0.99, "the discount factor")
    gae_lambda: float = program(0.95, "GAE's lambda, for reward and cost alike")
    clip_eps: float = program(0.2, "PPO's clip ratio epsilon")
    max_grad_norm: float = program(0.5, "global-norm gradient clipping of every network")
    update_epochs: int = program(2, "passes over each update's batch")
    minibatch: int = program(256, "transitions per minibatch")
    minibatches: int = program(16, "minibatches per pass, drawn without replacement (0: the whole batch)")
    parallel_episodes: int = program(80, "episodes rolled out side by side per run")
    segment_ms: float = program(400.0, "slots (ms) rolled out between two updates")
    lr_actor: float = sweep(3e-4, "Adam step size of the policy")
    lr_reward_critic: float = sweep(3e-4, "Adam step size of the reward critic")
    lr_cost_critic: float = sweep(3e-4, "Adam step size of the cost critic")
    entropy_coef: float = sweep(1e-3, "weight of the entropy bonus (the horizons' is weighted as the cost term)")
    target_kl: float = sweep(0.0, "an update's policy passes stop once a minibatch's approximate KL from the "
                                  "behaviour policy passes 1.5 target_kl (0: never)")
    # the constraint
    gamma_c: float = sweep(0.02, "Gamma_c, the per-slot error budget: the statistic is held under "
                                 "Gamma_c / (1 - gamma)")
    constraint_margin: float = sweep(0.15, "the learner steers the statistic under (1 - margin) x the budget")
    cvar_level: float = program(0.95, "the CVaR's confidence level 1 - alpha (0.95: the mean of the worst 5 %)")
    cvar_steps: int = program(500, "K, subgradient steps on the CVaR threshold v per update")
    cvar_step_size: float = sweep(2e-3, "beta, the step size of v")
    cvar_skip_end: float = program(2.0, "the Monte Carlo cost returns of a segment's last cvar_skip_end / (1 - "
                                        "gamma) decisions (at most half), mostly bootstrap, are left out")
    cvar_pool: int = program(1, "the statistic is taken over the cost returns of the last cvar_pool updates "
                                "together (1: each update's own, the paper)")
    lagrange_lr: float = sweep(0.05, "step size of the Lagrange multiplier (algorithm = lagrangian)")
    # the run
    episodes: int = run(800, "episodes of experience per run; a multiple of parallel_episodes")
    seeds: int = run(10, "independent training runs, vmapped in one program")
    eval_episodes: int = run(16, "fresh episodes on which each run's output is evaluated")
    select_episodes: int = run(0, "the output rule: each run's initial policy and its policy after every round "
                                  "are validated on this many fresh episodes (0: the output is the last iterate)")
    select_confidence: float = run(0.9, "a snapshot qualifies when its statistic plus its bootstrap spread to "
                                        "this quantile is within the budget (0: the statistic alone)")
    select_confirm: int = run(0, "the qualifying snapshots, cheapest first, are validated again on this many "
                                 "independent episodes; the first that passes is the output (0: no second test)")
    calibrate_episodes: int = run(0, "the output's trigger threshold is raised by the largest offset of "
                                     "selection.CALIBRATION_OFFSETS (decades) that holds the budget on this many "
                                     "fresh episodes and again on as many others; with select_episodes the initial "
                                     "policy, calibrated alike, replaces it where it sends less (0: not calibrated; "
                                     "needs send_head = \"trigger\")")
    devices: int = run(0, "visible devices the runs are split over (0: all)")

    def _validate(self) -> None:
        choices = {"algorithm": ("cppo", "lagrangian", "ppo"), "constraint": ("cvar", "mean"),
                   "predictor": ("linear", "hold", "attention"),
                   "send_head": ("trigger", "logit")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                self._fail(name, "must be " + " or ".join(f'"{a}"' for a in allowed))
        for name in ("horizon_bins", "hidden", "update_epochs", "minibatch", "parallel_episodes", "episodes",
                     "seeds", "cvar_pool"):
            if getattr(self, name) < 1:
                self._fail(name, "must be at least 1")
        for name in ("minibatches", "cvar_steps", "eval_episodes", "select_episodes", "select_confirm", "devices",
                     "calibrate_episodes",
                     "entropy_coef", "target_kl", "lagrange_lr", "cvar_skip_end", "init_horizon_ms"):
            if getattr(self, name) < 0:
                self._fail(name, "must be 0 or more")
        for name in ("lr_actor", "lr_reward_critic", "lr_cost_critic", "cvar_step_size", "max_grad_norm",
                     "deviation_scale_rad", "segment_ms", "gamma_c", "trigger_sharpness", "init_threshold"):
            if getattr(self, name) <= 0:
                self._fail(name, "must be positive")
        for name in ("gamma", "clip_eps", "cvar_level", "init_send_prob"):
            if not 0.0 < getattr(self, name) < 1.0:
                self._fail(name, "must be in (0, 1)")
        for name in ("constraint_margin", "select_confidence"):
            if not 0.0 <= getattr(self, name) < 1.0:
                self._fail(name, "must be in [0, 1)")
        if not 0.0 <= self.gae_lambda <= 1.0:
            self._fail("gae_lambda", "must be in [0, 1]")
        if self.send_head == "trigger" and not self.send_state:
            self._fail("send_head", '"trigger" reads the send state: needs send_state = true (or send_head = "logit")')
        if self.calibrate_episodes and self.send_head != "trigger":
            self._fail("calibrate_episodes", 'shifts the trigger head\'s threshold: needs send_head = "trigger"')
        if self.select_confirm and not self.select_episodes:
            self._fail("select_confirm", "confirms validated snapshots: needs select_episodes > 0")
        if self.episodes % self.parallel_episodes:
            self._fail("episodes", f"must be a multiple of parallel_episodes = {self.parallel_episodes}")

    @classmethod
    def names(cls, part: str) -> tuple[str, ...]:
        """The fields of one part ("program", "sweep" or "run"), in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.metadata.get("part") == part)

    def program(self) -> "LearnProgram":
        """The fields that change the compiled program: equal for learners that share one."""
        return LearnProgram(**{name: getattr(self, name) for name in LearnProgram.__dataclass_fields__})

    @property
    def cvar_tail(self) -> float:
        """alpha, the tail fraction (0.05 for the 95 % CVaR)."""
        return 1.0 - self.cvar_level


LearnProgram = dataclasses.make_dataclass(
    "LearnProgram",
    [(f.name, f.type, dataclasses.field(default=f.default, metadata=f.metadata))
     for f in dataclasses.fields(LearnConfig) if f.metadata["part"] == "program"],
    frozen=True, namespace={"cvar_tail": LearnConfig.cvar_tail, "__module__": __name__},
)
LearnProgram.__doc__ = """The ``program`` part of a :class:`LearnConfig` (frozen, hashable): what a compiled learner
is built from. It has no ``sweep`` or ``run`` field, so compiled code cannot read one by mistake."""


@dataclasses.dataclass(frozen=True)
class SyntheticConfig(_Validated):
    """The synthetic human-teleoperation generator (docs/design.md section 6).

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
    """Where the real arm's trajectory comes from (docs/design.md section 6).

    Attributes:
      source: "synthetic" (the embedded default), "human" (the shipped ADL recordings) or "file".
      path: a CSV, NPY or MCAP file when ``source = "file"``; one shorter than the episodes asked for is
        tiled back and forth, with a warning.
      units: "rad" or "deg", the angle unit of a user file.
      topic: the JointState topic of an MCAP file ("": ``/joint_states``, or else every
        ``/episode_<k>/joint_states`` of a file written by ``generate --episodes N``, in order, or else
        the file's only JointState topic).
      episode: with an MCAP file written by ``generate --episodes N``, read only its episode k (``-1``: all).
      synthetic: the generator's parameters.
    """

    _section = "trajectory"

    source: str = "synthetic"
    path: str = ""
    units: str = "rad"
    topic: str = ""
    episode: int = -1
    synthetic: SyntheticConfig = dataclasses.field(default_factory=SyntheticConfig)

    def _validate(self) -> None:
        if self.source not in ("synthetic", "human", "file"):
            self._fail("source", 'must be "synthetic", "human" or "file"')
        if self.source == "file" and not self.path:
            self._fail("path", 'source = "file" needs a path to a CSV, NPY or MCAP file')
        if self.units not in ("rad", "deg"):
            self._fail("units", 'must be "rad" or "deg"')
        if self.episode < -1:
            self._fail("episode", "must be an episode number (0, 1, ...) or -1 (all)")
        if self.topic and self.episode >= 0:
            self._fail("episode", "give trajectory.topic or trajectory.episode, not both")


@dataclasses.dataclass(frozen=True)
class Config(_Validated):
    """The whole configuration: the system, the learner and the trajectory source.

    Attributes:
      seed: the root PRNG seed of a run.
      kinematics_backend: "chain" (the default), "mjx" or "brax".
    """

    system: SystemConfig = dataclasses.field(default_factory=SystemConfig)
    learn: LearnConfig = dataclasses.field(default_factory=LearnConfig)
    trajectory: TrajectoryConfig = dataclasses.field(default_factory=TrajectoryConfig)
    seed: int = 0
    kinematics_backend: str = "chain"

    def _validate(self) -> None:
        if self.kinematics_backend not in ("chain", "mjx", "brax"):
            self._fail("kinematics_backend", 'must be "chain", "mjx" or "brax"')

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
            close = _closest(key, names)
            hint = f" (did you mean {where}{close}?)" if close else ""
            raise ConfigError(f"config has no field {where}{key}{hint}; known: {', '.join(sorted(names))}")
    return dataclasses.replace(obj, **changes)


def _closest(key: str, names) -> str | None:
    """The known name a mistyped ``key`` most likely meant, if any is close."""
    close = difflib.get_close_matches(key, sorted(names), n=1, cutoff=0.6)
    return close[0] if close else None


def _replace_nested(obj: Any, changes: Mapping[str, Any], prefix: str) -> Any:
    resolved = {}
    for key, value in changes.items():
        current = getattr(obj, key, None)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            value = _replace_nested(current, value, f"{prefix}.{key}")
        resolved[key] = value
    return _replace_checked(obj, resolved, prefix)


def _meanings(cls) -> dict[str, str]:
    """Field name -> the first sentence of its entry in the class docstring's ``Attributes:`` block
    (an entry may name several fields: ``kp, kd: ...``)."""
    doc = (cls.__doc__ or "").split("Attributes:", 1)
    out: dict[str, str] = {}
    if len(doc) < 2:
        return out
    lines = [ln for ln in doc[1].splitlines() if ln.strip()]
    indent = len(lines[0]) - len(lines[0].lstrip()) if lines else 0
    names, text = None, []
    for line in lines + [" " * indent + "end: ."]:
        entry = re.match(r"^ {%d}([a-z_][a-z0-9_, ]*): ?(.*)$" % indent, line)
        if entry:
            if names:
                first = re.split(r"(?<=[a-z0-9)\]])[.;] ", " ".join(text) + " ", maxsplit=1)[0].strip().rstrip(".")
                out.update({n: first for n in names})
            names, text = [n.strip() for n in entry.group(1).split(",")], [entry.group(2).strip()]
        elif names:
            text.append(line.strip())
    return out


def describe(cfg: Any = None, prefix: str = "") -> list[tuple[str, Any, str]]:
    """Every config key as ``(dotted key, value, meaning)``, depth first (``python -m xsys_jax config``);
    ``value`` is ``cfg``'s (default: the defaults); the meaning is the first sentence of the field's ``doc``
    or of its docstring entry."""
    cfg = Config() if cfg is None else cfg
    meaning = _meanings(type(cfg))
    rows = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            rows += describe(value, f"{prefix}{f.name}.")
        else:
            doc = f.metadata.get("doc") or meaning.get(f.name, "")
            first = re.split(r"(?<=[a-z0-9)\]])[.;] ", doc + " ", maxsplit=1)[0].strip().rstrip(".")
            rows.append((prefix + f.name, value, first))
    return rows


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
                names = {f.name for f in dataclasses.fields(node)} if dataclasses.is_dataclass(node) else ()
                close = _closest(part, names)
                hint = f" (did you mean {'.'.join(parts[: parts.index(part)] + [close])}?)" if close else ""
                raise ConfigError(f"override {key}: no such config field ({part!r}){hint}")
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
