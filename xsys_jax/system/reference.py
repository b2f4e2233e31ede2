"""A plain NumPy reference of the cross-system pipeline of ``docs/pipeline.md``.

This module is written for reading, not for speed: one Python loop over the slots, float64 NumPy
throughout, lists where the JAX implementation keeps fixed-size rings, and every step of the spec in
its own clearly labelled block, in the spec's order (1 delivery, 2 prediction, 3 decision, 4 network,
5 control, 6 rendering, 7 KPI, 8 twin). It is an independent implementation of the same document as
``xsys_jax.system.pipeline`` (it shares nothing with it but the config and the D-H forward kinematics of
``xsys_jax.system.model``), so that comparing the two finds bugs in either.

Public names:

* :func:`rotmat_to_quat` -- Shepperd's method, ``w >= 0``.
* :func:`queue_capacity` -- the ring size ``C`` per joint.
* :func:`refresh_slots` -- the display refresh schedule, computed exactly with fractions.
* :func:`reconstruct` -- eq. (1), the reconstruction of one joint on a window.
* :func:`pose_error` -- the KPI ``e`` for one pair of poses.
* :class:`Stepper` -- an episode whose decisions an outside agent makes, one call per decision slot
  (:class:`Observation` in, :class:`StepReport` out).
* :func:`reference_episode` -- a whole episode with a built-in scheduler, per-slot arrays and episode
  scalars (the :class:`Stepper` loop).
* :func:`reference_window` -- what a window-reading predictor sees at slot ``t0``.

Choices made where ``docs/pipeline.md`` leaves room (each also noted where it is applied):

* Delay mean and std in slots are ``delay_mean_ms / slot_ms`` and ``delay_std_ms / slot_ms``
  (not rounded).
* ``clipped_delays`` counts only packets that were not lost and whose unclipped delay
  ``floor(mean + std zeta + 0.5)`` exceeds ``d_max``; a delay raised to the minimum of 1 slot is
  not counted.
* ``packets`` counts packets *sent* (``sum send``), lost ones included.
* The refresh schedule reads ``render_hz`` and ``slot_ms`` as the decimals they print as
  (``Fraction(repr(x))``), so ``slot_ms = 0.1`` is exactly 1/10.
* CVaR uses ``ceil(T / 20)`` computed on integers (``ceil(0.05 T)`` exactly).
* The control target is ``tau_hat(t1 + z)`` literally, with ``t1`` the slot of the newest
  prediction (not ``t + z``); the two differ only when ``predict_every > 1``.
* ``deadband_linear`` extrapolates through the two newest samples *sent* (lost ones included) and
  compares at the current slot ``t``, before this slot's send.
* A capacity ``C < 2`` (possible through ``queue_capacity = 1``) leaves no legal delay
  (``d_max = 0``, but a packet never arrives in its own slot) and is rejected.
"""

from __future__ import annotations

import bisect
import math
from fractions import Fraction
from typing import NamedTuple

import numpy as np

from xsys_jax.config import SystemConfig
from xsys_jax.system.model import NUM_JOINTS, dh_forward

__all__ = [
    "PREDICTORS",
    "SCHEDULERS",
    "rotmat_to_quat",
    "queue_capacity",
    "refresh_slots",
    "reconstruct",
    "pose_error",
    "Observation",
    "StepReport",
    "Stepper",
    "reference_episode",
    "reference_window",
]

PREDICTORS = ("hold", "linear")
SCHEDULERS = ("every_slot", "periodic", "deadband", "deadband_linear")


# ---------------------------------------------------------------------------------------------------
# Small pieces
# ---------------------------------------------------------------------------------------------------


def _shepperd(m: np.ndarray) -> np.ndarray:
    """One 3x3 rotation matrix to a unit quaternion (w, x, y, z) with w >= 0, Shepperd's method.

    The largest of 4w^2, 4x^2, 4y^2, 4z^2 (equivalently of trace, m00, m11, m22) is taken from the
    diagonal, so the square root is of a number >= 1 and the divisions are well conditioned.
    """
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    choices = [trace, m[0, 0], m[1, 1], m[2, 2]]
    k = int(np.argmax(choices))
    if k == 0:
        w = 0.5 * math.sqrt(1.0 + trace)
        f = 0.25 / w
        x = (m[2, 1] - m[1, 2]) * f
        y = (m[0, 2] - m[2, 0]) * f
        z = (m[1, 0] - m[0, 1]) * f
    elif k == 1:
        x = 0.5 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        f = 0.25 / x
        w = (m[2, 1] - m[1, 2]) * f
        y = (m[0, 1] + m[1, 0]) * f
        z = (m[0, 2] + m[2, 0]) * f
    elif k == 2:
        y = 0.5 * math.sqrt(1.0 - m[0, 0] + m[1, 1] - m[2, 2])
        f = 0.25 / y
        w = (m[0, 2] - m[2, 0]) * f
        x = (m[0, 1] + m[1, 0]) * f
        z = (m[1, 2] + m[2, 1]) * f
    else:
        z = 0.5 * math.sqrt(1.0 - m[0, 0] - m[1, 1] + m[2, 2])
        f = 0.25 / z
        w = (m[1, 0] - m[0, 1]) * f
        x = (m[0, 2] + m[2, 0]) * f
        y = (m[1, 2] + m[2, 1]) * f
    quat = np.array([w, x, y, z], dtype=np.float64)
    if quat[0] < 0:
        quat = -quat
    return quat


def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` to quaternions ``[..., 4]`` (w, x, y, z), canonical ``w >= 0``."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"expected [..., 3, 3] rotation matrices, got shape {r.shape}")
    flat = r.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4), dtype=np.float64)
    for n in range(flat.shape[0]):
        out[n] = _shepperd(flat[n])
    return out.reshape(r.shape[:-2] + (4,))


def queue_capacity(cfg: SystemConfig) -> int:
    """``C``: ``cfg.queue_capacity`` if set (> 0), else ``max(2, ceil(mean + 6 std) + 1)`` in slots."""
    if cfg.queue_capacity > 0:
        return int(cfg.queue_capacity)
    mean = cfg.delay_mean_ms / cfg.slot_ms
    std = cfg.delay_std_ms / cfg.slot_ms
    return max(2, math.ceil(mean + 6.0 * std) + 1)


def _decimal(x: float) -> Fraction:
    """A config number as the decimal it prints as (60.0 -> 60, 0.1 -> 1/10), exactly."""
    return Fraction(repr(float(x)))


def refresh_slots(cfg: SystemConfig, T: int) -> np.ndarray:
    """``[T]`` bool: True at the display refresh slots ``ceil(k * 1000 / (render_hz * slot_ms))``.

    Computed with exact fractions: at 60 Hz and 1 ms the period is exactly 50/3 slots, so refresh
    k = 3 is at exactly slot 50 (a float product could land on 50.000000000000007 and give 51).
    """
    period = Fraction(1000) / (_decimal(cfg.render_hz) * _decimal(cfg.slot_ms))
    if period < 1:
        raise ValueError(f"render period {period} slots is shorter than one slot")
    out = np.zeros(T, dtype=bool)
    k = 0
    while True:
        slot = math.ceil(k * period)
        if slot >= T:
            break
        out[slot] = True
        k += 1
    return out


def reconstruct(samples, t0: int, w_l: int, init_value: float) -> np.ndarray:
    """Eq. (1): one joint's reconstruction on the grid ``s = t0 - w_l .. t0 - 1``, ``[w_l]``.

    Args:
      samples: the ``(stamp, value)`` pairs received so far, in any order; every stamp <= t0 - 1,
        no stamp twice.
      t0: the current slot.
      w_l: the window length (slots).
      init_value: the value with no sample at all (the initial pose ``q(0)_i``).

    Per grid point ``s``:

    * no sample: ``init_value``;
    * ``s > s1`` (past the newest stamp): ``v1 + g (s - s1)`` with ``g`` the slope of the two newest
      samples (0 with a single sample);
    * otherwise, with ``a`` the largest stamp ``<= s`` and ``b`` the smallest stamp ``>= s``:
      ``v_a`` if ``a == b``, else the linear interpolation between them; if no stamp ``<= s``
      exists, the value of the oldest sample (a hold backwards).

    Samples older than the window still serve as the left anchor ``a``.
    """
    out = np.empty(w_l, dtype=np.float64)
    if len(samples) == 0:
        out[:] = float(init_value)
        return out

    ordered = sorted((int(s), float(v)) for s, v in samples)
    stamps = [s for s, _ in ordered]
    values = [v for _, v in ordered]
    if len(set(stamps)) != len(stamps):
        raise ValueError("reconstruct: a stamp occurs twice")
    if stamps[-1] > t0 - 1:
        raise ValueError(f"reconstruct: stamp {stamps[-1]} is not older than t0 = {t0}")

    s1, v1 = stamps[-1], values[-1]
    if len(ordered) >= 2:
        s2, v2 = stamps[-2], values[-2]
        g = (v1 - v2) / (s1 - s2)
    else:
        g = 0.0

    for j in range(w_l):
        s = t0 - w_l + j
        if s > s1:
            out[j] = v1 + g * (s - s1)
            continue
        # index of the smallest stamp >= s (exists, since s <= s1)
        ib = bisect.bisect_left(stamps, s)
        b, vb = stamps[ib], values[ib]
        if b == s:
            out[j] = vb  # a == b
            continue
        if ib == 0:
            out[j] = values[0]  # no stamp <= s: hold the oldest sample
            continue
        a, va = stamps[ib - 1], values[ib - 1]  # the largest stamp < s (hence <= s)
        out[j] = va + (vb - va) * (s - a) / (b - a)
    return out


def pose_error(cfg: SystemConfig, p, o, p_disp, o_disp) -> float:
    """Step 7: ``omega_pos ||p - p_disp|| + omega_rot min(||o - o_disp||, ||o + o_disp||)``."""
    p, o, p_disp, o_disp = (np.asarray(x, dtype=np.float64) for x in (p, o, p_disp, o_disp))
    pos = np.linalg.norm(p - p_disp)
    rot = min(np.linalg.norm(o - o_disp), np.linalg.norm(o + o_disp))
    return float(cfg.omega_pos * pos + cfg.omega_rot * rot)


def _pose(q7: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flange (position [3], quaternion [4]) of one 7-joint configuration."""
    pos, rot = dh_forward(np.asarray(q7, dtype=np.float64))
    return pos.copy(), rotmat_to_quat(rot)


class _Forecast:
    """The newest prediction, made at slot ``t1``: ``tau_hat_i(n) = v_i + g_i (n - s_i)``.

    ``n`` is an absolute slot. ``hold`` and the no-sample case have ``g = 0``. ``velocity`` is in rad/s.
    """

    def __init__(self, t1: int, v: np.ndarray, g: np.ndarray, s: np.ndarray, dt: float):
        self.t1 = t1
        self.v = v  # rad
        self.g = g  # rad per slot
        self.s = s  # the stamp the line is anchored at (int)
        self.velocity = g / dt  # rad/s

    def value(self, n: np.ndarray) -> np.ndarray:
        """``tau_hat(n)`` per joint, ``n [I]`` absolute slots."""
        return self.v + self.g * (n - self.s)


# ---------------------------------------------------------------------------------------------------
# The episode
# ---------------------------------------------------------------------------------------------------


class Observation(NamedTuple):
    """What a scheduler sees at a decision slot (step 3 of ``docs/pipeline.md``).

    Attributes:
      t: the slot (int).
      q: ``[7]`` the real arm's joint angles at ``t`` (rad), a copy. The Jacobian ``J(q(t))`` is a function
        of it (:func:`xsys_jax.system.model.dh_jacobian`); a scheduler keeps whatever else it needs itself.
    """

    t: int
    q: np.ndarray


class StepReport(NamedTuple):
    """What one :meth:`Stepper.step` ran: the decision slot and the slots before the next one.

    Attributes:
      first: the decision slot.
      e: ``[n]`` the KPI ``e`` of slots ``first .. first + n - 1``.
      packets: the packets sent at the decision slot (``sum send``, lost ones included).
    """

    first: int
    e: np.ndarray
    packets: int


def _check_arrays(cfg, q, zeta, u, predictor):
    """``(q, zeta, u, T)`` as float64 arrays, or ValueError naming the input of the wrong shape or value."""
    q = np.asarray(q, dtype=np.float64)
    zeta = np.asarray(zeta, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    I = cfg.num_joints
    if q.ndim != 2 or q.shape[1] != NUM_JOINTS or q.shape[0] < 1:
        raise ValueError(f"q must be [T, 7], got {q.shape}")
    T = q.shape[0]
    if zeta.shape != (T, I) or u.shape != (T, I):
        raise ValueError(f"zeta and u must be [T, I] = [{T}, {I}], got {zeta.shape} and {u.shape}")
    if predictor not in PREDICTORS:
        raise ValueError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    return q, zeta, u, T


def _check_scheduler(cfg, scheduler, horizon, period, threshold):
    """ValueError for a built-in scheduler's name or parameter out of range."""
    if scheduler not in SCHEDULERS:
        raise ValueError(f"scheduler must be one of {SCHEDULERS}, got {scheduler!r}")
    if not 1 <= int(horizon) <= cfg.h:
        raise ValueError(f"horizon must be in 1..H = 1..{cfg.h}, got {horizon}")
    if int(period) < 1:
        raise ValueError(f"period must be at least 1, got {period}")
    if threshold < 0:
        raise ValueError(f"threshold must be >= 0, got {threshold}")


def _check_action(send, horizon, num_joints: int, h: int, t: int) -> tuple[np.ndarray, np.ndarray]:
    """One decision as ``(send [I] int64 in {0, 1}, horizon [I] int64 in 1..H)``, fresh arrays, or
    ValueError saying what is wrong with it (``t`` is the slot, for the message)."""
    send = np.asarray(send)
    horizon = np.asarray(horizon)
    if send.shape != (num_joints,):
        raise ValueError(f"slot {t}: send must be [I] = [{num_joints}] (one bit per scheduled joint), "
                         f"got shape {send.shape}")
    if horizon.shape != (num_joints,):
        raise ValueError(f"slot {t}: horizon must be [I] = [{num_joints}] (slots, one per scheduled joint), "
                         f"got shape {horizon.shape}")
    if not (send.dtype == bool or np.issubdtype(send.dtype, np.integer)) or not np.all((send == 0) | (send == 1)):
        raise ValueError(f"slot {t}: send must be bools or the integers 0 and 1, got {send.tolist()}")
    if not np.issubdtype(horizon.dtype, np.integer) or not np.all((1 <= horizon) & (horizon <= h)):
        raise ValueError(f"slot {t}: horizon must be integers in 1..H = 1..{h}, got {horizon.tolist()}")
    return send.astype(np.int64), horizon.astype(np.int64)


def _outputs(T: int, I: int) -> dict[str, np.ndarray]:
    """The per-slot outputs the slot loop fills, zeroed, by their names in :func:`reference_episode`."""
    return {
        "send": np.zeros((T, I), dtype=np.int64),
        "z": np.zeros((T, I), dtype=np.int64),
        "theta": np.zeros((T, I)),
        "omega": np.zeros((T, I)),
        "u_ctrl": np.zeros((T, I)),
        "target": np.zeros((T, I)),
        "forecast_value": np.zeros((T, I)),
        "disp_pos": np.zeros((T, 3)),
        "disp_quat": np.zeros((T, 4)),
        "e": np.zeros(T),
        "r": np.zeros(T),
        "received": np.zeros((T, I), dtype=np.int64),
        "newest_stamp": np.zeros((T, I), dtype=np.int64),
        "delay": np.zeros((T, I), dtype=np.int64),
        "lost": np.zeros((T, I), dtype=bool),
    }


def _slot_loop(cfg, q, zeta, u, predictor, capacity, out, stop_at=None):
    """The slot loop, a generator. Inputs as checked by :func:`_check_arrays`; ``out`` is :func:`_outputs`,
    filled slot by slot.

    At every decision slot (``t % decide_every == 0``) it yields the :class:`Observation` and is sent the
    decision ``(send [I], horizon [I])`` back, as :func:`_check_action` returns it. It returns the dict of
    :func:`reference_episode`; with ``stop_at = t0``, ``(q(0), the receiver's sample lists)`` right after
    step 1 (delivery) of slot ``t0`` instead."""
    T = q.shape[0]
    I = cfg.num_joints
    H = cfg.h
    dt = cfg.slot_ms / 1000.0  # s
    n_c = cfg.n_c
    L = cfg.render_latency_frames
    C = int(capacity) if capacity is not None else queue_capacity(cfg)
    if C < 2:
        raise ValueError(f"queue capacity C = {C}: need C >= 2 (d_max = C - 1 >= 1 slot)")
    d_max = C - 1
    delay_mean = cfg.delay_mean_ms / cfg.slot_ms  # slots
    delay_std = cfg.delay_std_ms / cfg.slot_ms  # slots
    q0 = q[0].copy()

    # The real pose P(t), once, outside the loop.
    real_pos, real_rot = dh_forward(q)
    real_pos = np.array(real_pos, dtype=np.float64)
    real_quat = rotmat_to_quat(real_rot)
    refresh = refresh_slots(cfg, T)

    # ---- initial state ------------------------------------------------------------------------
    # Sender: the scheduler keeps its own state; the loop keeps the horizon in force.
    z = np.ones(I, dtype=np.int64)  # 1 before the first decision
    # Network: the packets in flight (stamp, value, arrival) per joint, and the ring it models.
    in_flight: list[list[tuple[int, float, int]]] = [[] for _ in range(I)]
    ring: list[list[int | None]] = [[None] * C for _ in range(I)]  # stamp held by each ring entry
    # Receiver: every sample received (sorted by stamp), and the spec's (s1, v1, s2, v2).
    samples: list[list[tuple[int, float]]] = [[] for _ in range(I)]
    s1 = np.full(I, -1, dtype=np.int64)
    v1 = np.zeros(I)
    s2 = np.full(I, -1, dtype=np.int64)
    v2 = np.zeros(I)
    n_received = np.zeros(I, dtype=np.int64)
    # Forecast: replaced at slot 0 (always a prediction slot).
    forecast = _Forecast(0, q0[:I].copy(), np.zeros(I), np.zeros(I, dtype=np.int64), dt)
    # Twin
    theta = q0[:I].copy()
    omega = np.zeros(I)
    u_ctrl = np.zeros(I)
    target = q0[:I].copy()
    target_vel = np.zeros(I)
    # Display: all captured frames; the initial frame is FK(q(0)).
    initial_frame = _pose(q0)
    frames: list[tuple[np.ndarray, np.ndarray]] = []
    p_disp, o_disp = initial_frame

    # ---- outputs (views of ``out``) -----------------------------------------------------------
    out_send, out_z, out_theta, out_omega = out["send"], out["z"], out["theta"], out["omega"]
    out_u, out_target, out_forecast = out["u_ctrl"], out["target"], out["forecast_value"]
    out_disp_pos, out_disp_quat, out_e, out_r = out["disp_pos"], out["disp_quat"], out["e"], out["r"]
    out_received, out_newest, out_delay, out_lost = out["received"], out["newest_stamp"], out["delay"], out["lost"]
    clipped = 0

    for t in range(T):
        out_theta[t] = theta
        out_omega[t] = omega

        # ---- 1. Delivery ------------------------------------------------------------------------
        for i in range(I):
            arriving = [pkt for pkt in in_flight[i] if pkt[2] == t]
            in_flight[i] = [pkt for pkt in in_flight[i] if pkt[2] != t]
            assert all(pkt[2] > t for pkt in in_flight[i]), "a packet's arrival slot was missed"
            for stamp, value, _arrival in arriving:
                assert stamp < t, "a packet arrived in the slot it was sent"
                entry = stamp % C
                assert ring[i][entry] == stamp, "ring entry does not hold the packet delivered"
                ring[i][entry] = None  # freed
                bisect.insort(samples[i], (stamp, value))  # kept sorted by stamp
                n_received[i] += 1
            # (s1, v1, s2, v2) <- the two largest stamps among the old (s1, s2) and the arrivals.
            pool = [(int(s1[i]), float(v1[i])), (int(s2[i]), float(v2[i]))]
            pool += [(stamp, value) for stamp, value, _ in arriving]
            pool = sorted((c for c in pool if c[0] >= 0), reverse=True)
            pool += [(-1, 0.0), (-1, 0.0)]
            (s1[i], v1[i]), (s2[i], v2[i]) = pool[0], pool[1]
            # Check: the incremental pair is the two newest of everything received.
            newest = samples[i][-2:][::-1]
            assert [int(s1[i]), int(s2[i])][: len(newest)] == [s for s, _ in newest]
            assert [float(v1[i]), float(v2[i])][: len(newest)] == [v for _, v in newest]

        if stop_at is not None and t == stop_at:
            return q0, samples

        # ---- 2. Prediction ----------------------------------------------------------------------
        if t % cfg.predict_every == 0:
            v = np.where(s1 >= 0, v1, q0[:I])  # no sample yet: the initial pose
            anchor = np.where(s1 >= 0, s1, 0)
            if predictor == "hold":
                g = np.zeros(I)
            else:  # linear: the slope of the two newest samples, 0 with fewer than two
                g = np.zeros(I)
                for i in range(I):
                    if s1[i] >= 0 and s2[i] >= 0:
                        g[i] = (v1[i] - v2[i]) / (s1[i] - s2[i])
            forecast = _Forecast(t, v.copy(), g, anchor.astype(np.int64), dt)

        # ---- 3. Decision ------------------------------------------------------------------------
        send = np.zeros(I, dtype=np.int64)
        if t % cfg.decide_every == 0:
            send[:], z[:] = yield Observation(t, q[t].copy())
        assert np.all((1 <= z) & (z <= H))
        out_send[t] = send
        out_z[t] = z
        out_forecast[t] = forecast.value(forecast.t1 + z)

        # ---- 4. Network -------------------------------------------------------------------------
        for i in range(I):
            if not send[i]:
                continue
            if u[t, i] < cfg.loss_prob:
                out_lost[t, i] = True
                continue
            d_raw = math.floor(delay_mean + delay_std * zeta[t, i] + 0.5)
            if d_raw > d_max:
                clipped += 1
            d = min(max(d_raw, 1), d_max)
            out_delay[t, i] = d
            entry = t % C
            assert ring[i][entry] is None, f"ring entry {entry} of joint {i} is busy at slot {t}"
            ring[i][entry] = t
            in_flight[i].append((t, float(q[t, i]), t + d))
            assert len(in_flight[i]) <= C, f"joint {i} has more than C = {C} packets in flight"

        # ---- 5. Control -------------------------------------------------------------------------
        if t % n_c == 0:
            target = forecast.value(forecast.t1 + z)
            target_vel = forecast.velocity.copy()
            u_ctrl = cfg.kp * (target - theta) + cfg.kd * (target_vel - omega)
        out_u[t] = u_ctrl
        out_target[t] = target

        # ---- 6. Rendering -----------------------------------------------------------------------
        if refresh[t]:
            frames.append(_pose(np.concatenate([theta, q[t, I:]])))
            k = len(frames) - 1  # this refresh's index
            p_disp, o_disp = frames[k - L] if k - L >= 0 else initial_frame
        out_disp_pos[t] = p_disp
        out_disp_quat[t] = o_disp

        # ---- 7. KPI -----------------------------------------------------------------------------
        out_e[t] = pose_error(cfg, real_pos[t], real_quat[t], p_disp, o_disp)
        out_r[t] = 1.0 - send.sum() / I

        # ---- 8. Twin ----------------------------------------------------------------------------
        theta = theta + omega * dt + u_ctrl * dt**2 / 2.0
        omega = omega + u_ctrl * dt

        out_received[t] = n_received
        out_newest[t] = s1

    if stop_at is not None:
        raise ValueError(f"t0 = {stop_at} is not a slot of this episode (T = {T})")

    packets = int(out_send.sum())
    n_tail = (T + 19) // 20  # ceil(0.05 T), on integers
    worst = np.sort(out_e)[::-1][:n_tail]
    return {
        "send": out_send,
        "z": out_z,
        "theta": out_theta,
        "omega": out_omega,
        "u_ctrl": out_u,
        "target": out_target,
        "forecast_value": out_forecast,
        "disp_pos": out_disp_pos,
        "disp_quat": out_disp_quat,
        "real_pos": real_pos,
        "real_quat": real_quat,
        "e": out_e,
        "r": out_r,
        "received": out_received,
        "newest_stamp": out_newest,
        "delay": out_delay,
        "lost": out_lost,
        "refresh": refresh,
        "packets": packets,
        "packet_rate_hz": packets / (T * cfg.slot_ms / 1000.0),
        "mean_error": float(out_e.mean()),
        "error_cvar": float(worst.mean()),
        "mean_reward": float(out_r.mean()),
        "clipped_delays": int(clipped),
        "capacity": C,
    }


class Stepper:
    """One episode of ``docs/pipeline.md`` whose decisions (step 3) come from outside, one call per
    decision slot::

        stepper = Stepper(cfg, q, zeta, u, "linear")
        while not stepper.done:
            obs = stepper.observation            # Observation(t, q [7])
            stepper.step(send, horizon)          # send [I] in {0, 1}, horizon [I] in 1..H (slots)
        stepper.result                           # the dict of reference_episode

    The decision slots are ``t % decide_every == 0`` (slot 0 is one); a :meth:`step` runs the rest of
    the decision slot, every slot before the next decision slot (sending nothing, the horizon kept) and
    steps 1-2 of that slot. :func:`reference_episode` is this loop with a built-in scheduler.

    Args:
      cfg, q, zeta, u, predictor, capacity: as :func:`reference_episode`.

    Attributes:
      observation: the :class:`Observation` of the current decision slot (None once done).
      result: the dict of :func:`reference_episode` once done (None before).
      num_slots: ``T``.
    """

    def __init__(self, cfg: SystemConfig, q, zeta, u, predictor: str, capacity: int | None = None):
        q, zeta, u, T = _check_arrays(cfg, q, zeta, u, predictor)
        self.cfg = cfg
        self.num_slots = T
        self._out = _outputs(T, cfg.num_joints)
        self._loop = _slot_loop(cfg, q, zeta, u, predictor, capacity, self._out)
        self.observation: Observation | None = None
        self.result: dict | None = None
        self._resume(None)

    @property
    def done(self) -> bool:
        """True once all ``T`` slots ran."""
        return self.result is not None

    def _resume(self, action) -> None:
        try:
            self.observation = next(self._loop) if action is None else self._loop.send(action)
        except StopIteration as stop:
            self.observation, self.result = None, stop.value

    def step(self, send, horizon) -> StepReport:
        """Decide the current decision slot: ``send [I]`` (bools or 0/1), ``horizon [I]`` (integers in
        1..H, the horizon z of every joint from this slot on). Raises ValueError for an action of the
        wrong shape or out of range (the episode is left where it was) and RuntimeError once done."""
        if self.done:
            raise RuntimeError(f"the episode is over: all {self.num_slots} slots ran")
        t = self.observation.t
        action = _check_action(send, horizon, self.cfg.num_joints, self.cfg.h, t)
        self._resume(action)
        end = self.num_slots if self.done else self.observation.t
        return StepReport(t, self._out["e"][t:end].copy(), int(action[0].sum()))


def _builtin_scheduler(cfg: SystemConfig, name: str, q0: np.ndarray, horizon, period, threshold):
    """The scheduler ``name`` of :data:`SCHEDULERS` as a function ``Observation -> (send [I], horizon [I])``
    (int64), called at every decision slot, with its own memory (step 3 of ``docs/pipeline.md``)."""
    I = cfg.num_joints
    horizon = int(horizon)
    period = int(period)
    threshold = float(threshold)
    last_sent = q0[:I].copy()  # deadband memory
    # deadband_linear memory: the two newest samples *sent* (lost ones included: the arm cannot know)
    sent_s1 = np.full(I, -1, dtype=np.int64)
    sent_v1 = np.zeros(I)
    sent_s2 = np.full(I, -1, dtype=np.int64)
    sent_v2 = np.zeros(I)

    def act(obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        t, q_t = obs.t, obs.q
        send = np.zeros(I, dtype=np.int64)
        if name == "every_slot":
            send[:] = 1
        elif name == "periodic":
            if t % period == 0:
                send[:] = 1
        elif name == "deadband":
            for i in range(I):
                if abs(q_t[i] - last_sent[i]) >= threshold:
                    send[i] = 1
                    last_sent[i] = q_t[i]
        else:  # deadband_linear: send when q leaves the line through the two newest sent samples
            for i in range(I):
                if sent_s1[i] < 0:
                    guess = q0[i]
                elif sent_s2[i] < 0:
                    guess = sent_v1[i]
                else:
                    slope = (sent_v1[i] - sent_v2[i]) / (sent_s1[i] - sent_s2[i])
                    guess = sent_v1[i] + slope * (t - sent_s1[i])
                if abs(q_t[i] - guess) >= threshold:
                    send[i] = 1
                    sent_s2[i], sent_v2[i] = sent_s1[i], sent_v1[i]
                    sent_s1[i], sent_v1[i] = t, q_t[i]
        return send, np.full(I, horizon, dtype=np.int64)

    return act


def _drive(loop, act):
    """Runs the generator ``loop`` of :func:`_slot_loop`, each decision from ``act``, to its end; its
    return value."""
    try:
        obs = next(loop)
        while True:
            obs = loop.send(act(obs))
    except StopIteration as stop:
        return stop.value


def reference_episode(
    cfg: SystemConfig,
    q,
    zeta,
    u,
    predictor: str,
    scheduler: str,
    horizon: int = 1,
    period: int = 1,
    threshold: float = 0.0,
    capacity: int | None = None,
) -> dict:
    """One episode of ``docs/pipeline.md``, slot by slot.

    Args:
      cfg: the system config (``T = len(q)`` may be shorter than ``cfg.episode_slots``).
      q: ``[T, 7]`` the real arm's joint angles (rad).
      zeta: ``[T, I]`` standard normal draws (delay); u: ``[T, I]`` uniform draws in [0, 1) (loss).
      predictor: "hold" or "linear".
      scheduler: "every_slot", "periodic" (every ``period`` slots), "deadband" or "deadband_linear"
        (both with ``threshold`` rad).
      horizon: the fixed horizon z (1..H) every decision returns for every joint.
      capacity: ``C`` instead of :func:`queue_capacity`.

    Returns a dict. Per slot: ``send``, ``z`` (after step 3), ``theta``, ``omega`` (twin state at the
    start of the slot), ``u_ctrl``, ``target`` (after step 5), ``forecast_value`` (``tau_hat(t1 + z)``
    after step 3), ``disp_pos``, ``disp_quat`` (after step 6), ``real_pos``, ``real_quat``, ``e``, ``r``,
    ``received`` (packets received per joint up to and including the slot), ``newest_stamp`` (``s1``
    after step 1, -1 for none), ``delay`` (slots, 0 if not sent or lost), ``lost``, ``refresh``.
    Scalars: ``packets``, ``packet_rate_hz``, ``mean_error``, ``error_cvar``, ``mean_reward``,
    ``clipped_delays``, ``capacity``.
    """
    q, zeta, u, _ = _check_arrays(cfg, q, zeta, u, predictor)
    _check_scheduler(cfg, scheduler, horizon, period, threshold)
    stepper = Stepper(cfg, q, zeta, u, predictor, capacity)
    act = _builtin_scheduler(cfg, scheduler, q[0], horizon, period, threshold)
    while not stepper.done:
        stepper.step(*act(stepper.observation))
    return stepper.result


def reference_window(cfg: SystemConfig, q, zeta, u, predictor: str, scheduler: str, t0: int, **kw) -> np.ndarray:
    """``[W_p, I]``: each joint's reconstruction over ``[t0 - W_p, t0 - 1]`` right after step 1 of slot ``t0``.

    The episode runs as :func:`reference_episode` (same arguments, ``kw`` = horizon, period,
    threshold, capacity) up to and including the delivery of slot ``t0``.
    """
    kw = {"horizon": 1, "period": 1, "threshold": 0.0, "capacity": None, **kw}
    q, zeta, u, T = _check_arrays(cfg, q, zeta, u, predictor)
    _check_scheduler(cfg, scheduler, kw["horizon"], kw["period"], kw["threshold"])
    act = _builtin_scheduler(cfg, scheduler, q[0], kw["horizon"], kw["period"], kw["threshold"])
    loop = _slot_loop(cfg, q, zeta, u, predictor, kw["capacity"], _outputs(T, cfg.num_joints), stop_at=int(t0))
    q0, samples = _drive(loop, act)
    w_p = cfg.w_p
    return np.stack([reconstruct(samples[i], int(t0), w_p, q0[i]) for i in range(cfg.num_joints)], axis=1)
