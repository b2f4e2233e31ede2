"""The digital twin at the server: PD control (paper eq. 4) and 60 Hz rendering (eq. 5).

Control (docs/pipeline.md steps 5 and 8). Every ``N_c`` slots the twin's acceleration is set to
``u = kp (theta* - theta) + kd (omega* - omega)`` (1/s^2 times rad, 1/s times rad/s) and held; every slot
the joint-space double integrator advances exactly under it, ``theta += omega dt + u dt^2 / 2``,
``omega += u dt``. Over a control period ``T_c`` with a fixed target this is ``x_{k+1} = A x_k`` on
``x = (theta - theta*, omega)`` (:func:`closed_loop`).

Rendering (step 6). Refresh ``k`` is at slot ``ceil(k * 1000 / (render_hz * slot_ms))``, computed with
exact fractions (1000 / 60 is not an integer); a captured frame is displayed ``L`` refreshes later.
"""

from __future__ import annotations

from fractions import Fraction
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.config import SystemConfig

__all__ = ["Twin", "Display", "init", "control", "advance", "closed_loop", "refresh_mask", "init_display", "capture"]


class Twin(NamedTuple):
    """Attributes: theta ``[I]`` (rad), omega ``[I]`` (rad/s), u ``[I]`` held acceleration (rad/s^2)."""

    theta: jax.Array
    omega: jax.Array
    u: jax.Array


def init(theta0: jax.Array) -> Twin:
    z = jnp.zeros_like(theta0)
    return Twin(theta0, z, z)


def control(tw: Twin, target: jax.Array, target_velocity: jax.Array, kp, kd) -> Twin:
    return tw._replace(u=kp * (target - tw.theta) + kd * (target_velocity - tw.omega))


def advance(tw: Twin, dt: float) -> Twin:
    return tw._replace(theta=tw.theta + tw.omega * dt + 0.5 * tw.u * dt * dt, omega=tw.omega + tw.u * dt)


def closed_loop(kp: float, kd: float, period_s: float) -> np.ndarray:
    """The 2x2 matrix A of one control period on (theta - theta*, omega), fixed target, omega* = 0."""
    t = period_s
    return np.array([[1 - kp * t * t / 2, t - kd * t * t / 2], [-kp * t, 1 - kd * t]])


def refresh_mask(cfg: SystemConfig, num_slots: int) -> np.ndarray:
    """``[num_slots]`` bool: True at refresh slots ``ceil(k * 1000 / (render_hz * slot_ms))``."""
    period = Fraction(1000) / (Fraction(cfg.render_hz).limit_denominator(10**6) * Fraction(cfg.slot_ms).limit_denominator(10**6))
    mask = np.zeros(num_slots, bool)
    k = 0
    while True:
        slot = -((-k * period.numerator) // period.denominator)  # ceil(k * period), exactly
        if slot >= num_slots:
            break
        mask[slot] = True
        k += 1
    return mask


class Display(NamedTuple):
    """Attributes: frames_pos ``[L+1, 3]``, frames_quat ``[L+1, 4]`` (oldest first); pos ``[3]``,
    quat ``[4]``, the pose on screen."""

    frames_pos: jax.Array
    frames_quat: jax.Array
    pos: jax.Array
    quat: jax.Array


def init_display(pos: jax.Array, quat: jax.Array, latency_frames: int) -> Display:
    n = latency_frames + 1
    return Display(jnp.broadcast_to(pos, (n, 3)), jnp.broadcast_to(quat, (n, 4)), pos, quat)


def capture(disp: Display, pos: jax.Array, quat: jax.Array) -> Display:
    """A refresh: push the new frame; show the one captured L refreshes ago."""
    fp = jnp.concatenate([disp.frames_pos[1:], pos[None, :]], axis=0)
    fq = jnp.concatenate([disp.frames_quat[1:], quat[None, :]], axis=0)
    return Display(fp, fq, fp[0], fq[0])
