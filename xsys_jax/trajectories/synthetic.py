"""Synthetic human teleoperation of the Panda (docs/design.md section 6), pure JAX, seeded and vmappable.

A person moving a teleoperated arm makes a sequence of point-to-point movements between postures,
with pauses between some of them. Each movement is a minimum-jerk profile (Flash & Hogan, 1985)

    q(t) = q_from + (q_to - q_from) * s(u),   s(u) = 10 u^3 - 15 u^4 + 6 u^5,   u = (t - t_k) / D_k,

whose peaks are  |dq/dt| = 1.875 |dq| / D,  |d2q/dt2| = 5.7735 |dq| / D^2 (10/sqrt(3)),  |d3q/dt3| = 60 |dq| / D^3.
A movement's duration D_k is drawn from U(move_min_s, move_max_s) and then stretched, if needed, so that
every joint stays within ``velocity_fraction`` of its velocity, acceleration and jerk limits. Targets are
drawn within ``range_fraction`` of each joint's half-range around the nominal pose, and at least
``margin_rad`` inside the limits; each joint takes part in a movement with probability ``move_prob``.
On top come physiological tremor (two sinusoids in 8-12 Hz with a slow amplitude envelope), Gaussian
encoder noise and quantisation to the encoder's step. Joints past ``num_moving`` stay at the nominal pose
(the paper schedules joints 1..5; the wrist joints 6 and 7 do not move).

Everything is a pure function of the key, with the sizes (``num_slots``, ``num_moving``) and the
:class:`~xsys_jax.config.SyntheticConfig` static, so ``jax.vmap(generate, in_axes=(0, None, ...))`` over
keys gives a batch of fresh trajectories.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.system import model as panda
from xsys_jax.config import SyntheticConfig
from xsys_jax.trajectories.types import RATE_HZ, Trajectory

__all__ = [
    "MJ_PEAK_VEL",
    "MJ_PEAK_ACC",
    "MJ_PEAK_JERK",
    "Plan",
    "min_jerk",
    "target_box",
    "plan",
    "evaluate",
    "generate",
    "generate_batch",
]

# Peaks of s(u) = 10u^3 - 15u^4 + 6u^5 and its derivatives over u in [0, 1].
MJ_PEAK_VEL = 1.875  # s'(1/2)
MJ_PEAK_ACC = 10.0 / math.sqrt(3.0)  # |s''| at u = 1/2 -+ sqrt(3)/6
MJ_PEAK_JERK = 60.0  # |s'''| at u = 0 and 1


def min_jerk(u: jax.Array) -> jax.Array:
    """Minimum-jerk position profile s(u) for u in [0, 1] (clipped outside)."""
    u = jnp.clip(u, 0.0, 1.0)
    return u**3 * (10.0 + u * (-15.0 + 6.0 * u))


class Plan(NamedTuple):
    """The movement plan of one trajectory.

    Attributes:
      start_s: start time of each movement ``[K]`` (s); movement k runs over [start, start + duration].
      duration_s: duration of each movement ``[K]`` (s).
      q_from, q_to: posture at the start and end of each movement ``[K, 7]`` (rad).
      tremor_hz, tremor_phase: tremor frequencies (Hz) and phases (rad) ``[2, 7]``.
      envelope_hz, envelope_phase: the tremor amplitude envelope's frequency ``[7]`` (Hz) and phase.
    """

    start_s: jax.Array
    duration_s: jax.Array
    q_from: jax.Array
    q_to: jax.Array
    tremor_hz: jax.Array
    tremor_phase: jax.Array
    envelope_hz: jax.Array
    envelope_phase: jax.Array


def target_box(cfg: SyntheticConfig, num_moving: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds ``[7]`` of the targets; zero-width for the joints that do not move."""
    lim = panda.limits()
    half = 0.5 * (lim.q_max - lim.q_min)
    lo = np.maximum(lim.q_min + cfg.margin_rad, panda.NOMINAL_POSE - cfg.range_fraction * half)
    hi = np.minimum(lim.q_max - cfg.margin_rad, panda.NOMINAL_POSE + cfg.range_fraction * half)
    moving = np.arange(panda.NUM_JOINTS) < num_moving
    lo = np.where(moving, lo, panda.NOMINAL_POSE)
    hi = np.where(moving, hi, panda.NOMINAL_POSE)
    return lo, hi


def max_movements(num_slots: int, cfg: SyntheticConfig) -> int:
    """Movements needed to cover ``num_slots`` even if every one is as short as possible."""
    return int(math.ceil(num_slots / RATE_HZ / cfg.move_min_s)) + 1


def _min_duration(delta: jax.Array, cfg: SyntheticConfig) -> jax.Array:
    """Shortest duration ``[K]`` (s) keeping minimum-jerk moves of ``delta [K, 7]`` inside the limits."""
    lim = panda.limits()
    f = cfg.velocity_fraction
    d = jnp.abs(delta)
    d_vel = MJ_PEAK_VEL * d / (f * lim.qd_max[None, :])
    d_acc = jnp.sqrt(MJ_PEAK_ACC * d / (f * lim.qdd_max[None, :]))
    d_jerk = jnp.cbrt(MJ_PEAK_JERK * d / (f * lim.qddd_max[None, :]))
    return jnp.max(jnp.maximum(jnp.maximum(d_vel, d_acc), d_jerk), axis=-1)


def plan(key: jax.Array, num_slots: int, cfg: SyntheticConfig = SyntheticConfig(), num_moving: int = 5) -> Plan:
    """Draw the movement plan: targets, durations, pauses and tremor parameters."""
    num_moves = max_movements(num_slots, cfg)
    lo, hi = target_box(cfg, num_moving)
    lo, hi = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
    moving = jnp.arange(panda.NUM_JOINTS) < num_moving
    (key_start, key_target, key_move, key_dur, key_pause, key_pause_len, key_tremor_f, key_tremor_p,
     key_env_f, key_env_p) = jax.random.split(key, 10)

    q0 = lo + (hi - lo) * jax.random.uniform(key_start, (panda.NUM_JOINTS,))
    draws = lo[None, :] + (hi - lo)[None, :] * jax.random.uniform(key_target, (num_moves, panda.NUM_JOINTS))
    takes_part = jax.random.bernoulli(key_move, cfg.move_prob, (num_moves, panda.NUM_JOINTS)) & moving[None, :]

    def step(q_prev, inputs):
        draw, part = inputs
        q_next = jnp.where(part, draw, q_prev)
        return q_next, (q_prev, q_next)

    _, (q_from, q_to) = jax.lax.scan(step, q0, (draws, takes_part))

    wanted = jax.random.uniform(key_dur, (num_moves,), minval=cfg.move_min_s, maxval=cfg.move_max_s)
    duration = jnp.maximum(wanted, _min_duration(q_to - q_from, cfg))
    pause = jnp.where(
        jax.random.bernoulli(key_pause, cfg.pause_prob, (num_moves,)),
        jax.random.uniform(key_pause_len, (num_moves,), minval=cfg.pause_min_s, maxval=cfg.pause_max_s),
        0.0,
    )
    start = jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(duration + pause)[:-1]])

    tremor_hz = jax.random.uniform(
        key_tremor_f, (2, panda.NUM_JOINTS), minval=cfg.tremor_hz_min, maxval=cfg.tremor_hz_max
    )
    tremor_phase = jax.random.uniform(key_tremor_p, (2, panda.NUM_JOINTS), maxval=2 * jnp.pi)
    envelope_hz = jax.random.uniform(key_env_f, (panda.NUM_JOINTS,), minval=0.05, maxval=0.5)
    envelope_phase = jax.random.uniform(key_env_p, (panda.NUM_JOINTS,), maxval=2 * jnp.pi)
    return Plan(start, duration, q_from, q_to, tremor_hz, tremor_phase, envelope_hz, envelope_phase)


def evaluate(p: Plan, num_slots: int) -> jax.Array:
    """The noise-free, tremor-free posture ``[num_slots, 7]`` (rad) of a plan at 1 kHz."""
    t = jnp.arange(num_slots, dtype=jnp.float32) / RATE_HZ
    k = jnp.clip(jnp.searchsorted(p.start_s, t, side="right") - 1, 0, p.start_s.shape[0] - 1)
    u = (t - p.start_s[k]) / p.duration_s[k]
    s = min_jerk(u)[:, None]
    return p.q_from[k] + (p.q_to[k] - p.q_from[k]) * s


def _tremor(p: Plan, num_slots: int, amplitude: float) -> jax.Array:
    t = (jnp.arange(num_slots, dtype=jnp.float32) / RATE_HZ)[:, None]
    envelope = 0.5 + 0.5 * jnp.sin(2 * jnp.pi * p.envelope_hz[None, :] * t + p.envelope_phase[None, :])
    waves = jnp.sin(2 * jnp.pi * p.tremor_hz[0][None, :] * t + p.tremor_phase[0][None, :])
    waves = waves + jnp.sin(2 * jnp.pi * p.tremor_hz[1][None, :] * t + p.tremor_phase[1][None, :])
    return 0.5 * amplitude * envelope * waves  # |tremor| <= amplitude


@functools.partial(jax.jit, static_argnames=("num_slots", "cfg", "num_moving"))
def generate(
    key: jax.Array, num_slots: int, cfg: SyntheticConfig = SyntheticConfig(), num_moving: int = 5
) -> Trajectory:
    """One synthetic teleoperation trajectory: ``Trajectory(q [num_slots, 7])`` at 1 kHz."""
    key_plan, key_noise = jax.random.split(key)
    p = plan(key_plan, num_slots, cfg, num_moving)
    q = evaluate(p, num_slots)
    moving = (jnp.arange(panda.NUM_JOINTS) < num_moving)[None, :]
    if cfg.tremor_rad > 0:
        q = q + jnp.where(moving, _tremor(p, num_slots, cfg.tremor_rad), 0.0)
    if cfg.noise_rad > 0:
        q = q + jnp.where(moving, cfg.noise_rad * jax.random.normal(key_noise, q.shape), 0.0)
    if cfg.quantum_rad > 0:
        q = jnp.where(moving, jnp.round(q / cfg.quantum_rad) * cfg.quantum_rad, q)
    return Trajectory(q=q, source="synthetic", name="synthetic")


def generate_batch(
    key: jax.Array, batch: int, num_slots: int, cfg: SyntheticConfig = SyntheticConfig(), num_moving: int = 5
) -> Trajectory:
    """``batch`` independent trajectories, ``q [batch, num_slots, 7]``."""
    keys = jax.random.split(key, batch)
    return jax.vmap(lambda k: generate(k, num_slots, cfg, num_moving))(keys)
