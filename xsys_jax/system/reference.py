"""A plain NumPy reference of the cross-system pipeline of ``docs/pipeline.md``.

This module is written for reading, not for speed: one Python loop over the slots, float64 NumPy
throughout, lists where the JAX implementation keeps fixed-size rings, and every step of the spec in
its own clearly labelled block, in the spec's order (1 delivery, 2 prediction, 3 decision, 4 network,
5 control, 6 rendering, 7 KPI, 8 twin). It is an independent implementation of the same document as
``xsys_jax.system.pipeline`` (it shares nothing with it but the config and the D-H forward kinematics of
``xsys_jax.system.model``), so that comparing the two finds bugs in either.

Public functions:

* :func:`rotmat_to_quat` -- Shepperd's method, ``w >= 0``.
* :func:`queue_capacity` -- the ring size ``C`` per joint.
* :func:`refresh_slots` -- the display refresh schedule, computed exactly with fractions.
* :func:`reconstruct` -- eq. (1), the reconstruction of one joint on a window.
* :func:`pose_error` -- the KPI ``e`` for one pair of poses.
* :func:`reference_episode` -- a whole episode, per-slot arrays and episode scalars.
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


def _check_inputs(cfg, q, zeta, u, predictor, scheduler, horizon, period, threshold):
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
    if scheduler not in SCHEDULERS:
        raise ValueError(f"scheduler must be one of {SCHEDULERS}, got {scheduler!r}")
    if not 1 <= int(horizon) <= cfg.h:
        raise ValueError(f"horizon must be in 1..H = 1..{cfg.h}, got {horizon}")
    if int(period) < 1:
        raise ValueError(f"period must be at least 1, got {period}")
    if threshold < 0:
        raise ValueError(f"threshold must be >= 0, got {threshold}")
    return q, zeta, u, T


def _simulate(cfg, q, zeta, u, predictor, scheduler, horizon, period, threshold, capacity, stop_at=None):
    """The slot loop. With ``stop_at = t0`` it returns the receiver's sample lists right after step 1
    (delivery) of slot ``t0``; otherwise the dict of :func:`reference_episode`."""
    q, zeta, u, T = _check_inputs(cfg, q, zeta, u, predictor, scheduler, horizon, period, threshold)
    I = cfg.num_joints
    H = cfg.h
    horizon = int(horizon)
    period = int(period)
    threshold = float(threshold)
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
    # Sender
    last_sent = q0[:I].copy()  # deadband memory
    # deadband_linear memory: the two newest samples *sent* (lost ones included: the arm cannot know)
    sent_s1 = np.full(I, -1, dtype=np.int64)
    sent_v1 = np.zeros(I)
    sent_s2 = np.full(I, -1, dtype=np.int64)
    sent_v2 = np.zeros(I)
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

    # ---- outputs ------------------------------------------------------------------------------
    out_send = np.zeros((T, I), dtype=np.int64)
    out_z = np.zeros((T, I), dtype=np.int64)
    out_theta = np.zeros((T, I))
    out_omega = np.zeros((T, I))
    out_u = np.zeros((T, I))
    out_target = np.zeros((T, I))
    out_forecast = np.zeros((T, I))
    out_disp_pos = np.zeros((T, 3))
    out_disp_quat = np.zeros((T, 4))
    out_e = np.zeros(T)
    out_r = np.zeros(T)
    out_received = np.zeros((T, I), dtype=np.int64)
    out_newest = np.zeros((T, I), dtype=np.int64)
    out_delay = np.zeros((T, I), dtype=np.int64)
    out_lost = np.zeros((T, I), dtype=bool)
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
            if scheduler == "every_slot":
                send[:] = 1
            elif scheduler == "periodic":
                if t % period == 0:
                    send[:] = 1
            elif scheduler == "deadband":
                for i in range(I):
                    if abs(q[t, i] - last_sent[i]) >= threshold:
                        send[i] = 1
                        last_sent[i] = q[t, i]
            else:  # deadband_linear: send when q leaves the line through the two newest sent samples
                for i in range(I):
                    if sent_s1[i] < 0:
                        guess = q0[i]
                    elif sent_s2[i] < 0:
                        guess = sent_v1[i]
                    else:
                        slope = (sent_v1[i] - sent_v2[i]) / (sent_s1[i] - sent_s2[i])
                        guess = sent_v1[i] + slope * (t - sent_s1[i])
                    if abs(q[t, i] - guess) >= threshold:
                        send[i] = 1
                        sent_s2[i], sent_v2[i] = sent_s1[i], sent_v1[i]
                        sent_s1[i], sent_v1[i] = t, q[t, i]
            z[:] = horizon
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
    return _simulate(cfg, q, zeta, u, predictor, scheduler, horizon, period, threshold, capacity)


def reference_window(cfg: SystemConfig, q, zeta, u, predictor: str, scheduler: str, t0: int, **kw) -> np.ndarray:
    """``[W_p, I]``: each joint's reconstruction over ``[t0 - W_p, t0 - 1]`` right after step 1 of slot ``t0``.

    The episode runs as :func:`reference_episode` (same arguments, ``kw`` = horizon, period,
    threshold, capacity) up to and including the delivery of slot ``t0``.
    """
    kw = {"horizon": 1, "period": 1, "threshold": 0.0, "capacity": None, **kw}
    q0, samples = _simulate(
        cfg, q, zeta, u, predictor, scheduler, kw["horizon"], kw["period"], kw["threshold"], kw["capacity"], stop_at=int(t0)
    )
    w_p = cfg.w_p
    return np.stack([reconstruct(samples[i], int(t0), w_p, q0[i]) for i in range(cfg.num_joints)], axis=1)
