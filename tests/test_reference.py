"""Hand-worked checks of the NumPy reference pipeline (xsys_jax.system.reference) against docs/pipeline.md.

The reference is what the JAX pipeline is compared with, so these tests check the reference itself
against values worked out by hand from the spec (no comparison with xsys_jax.system.pipeline here).
"""

import math

import numpy as np
import pytest

from xsys_jax.system import reference as R
from xsys_jax.config import SystemConfig
from xsys_jax.system.model import NOMINAL_POSE, dh_forward

Q0 = NOMINAL_POSE.copy()


def make_cfg(**kw):
    base = dict(episode_ms=2000.0, w_l_ms=200.0, w_p_ms=100.0, h_ms=50.0, delay_std_ms=0.0, delay_mean_ms=10.0)
    base.update(kw)
    return SystemConfig(**base)


def draws(T, I, seed=0):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((T, I)), rng.uniform(size=(T, I))


def constant_q(T):
    return np.tile(Q0, (T, 1))


def sine_q(T, amp=0.3, hz=0.7):
    t = np.arange(T)[:, None] / 1000.0
    phase = np.arange(7)
    return Q0 + amp * (np.sin(2 * np.pi * hz * t + phase) - np.sin(phase))  # q(0) = Q0


def ramp_q(T, slope=0.001, joints=slice(0, 7)):
    q = constant_q(T)
    q[:, joints] += slope * np.arange(T)[:, None]
    return q


def quat_to_rotmat(qt):
    w, x, y, z = qt
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def axis_angle(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


# ---------------------------------------------------------------------------------------------------
# Small pieces
# ---------------------------------------------------------------------------------------------------


def test_refresh_slots_60hz():
    cfg = make_cfg()
    ref = R.refresh_slots(cfg, 1000)
    slots = np.nonzero(ref)[0]
    # Period 1000 / 60 = 50/3 slots: ceil(0), ceil(16.67), ceil(33.33), ceil(50) = 50 exactly, ...
    assert slots[:7].tolist() == [0, 17, 34, 50, 67, 84, 100]
    # Refresh k is in 0..999 iff ceil(50k/3) <= 999 iff 50k/3 <= 999 iff k <= 59.94, so k = 0..59:
    # exactly 60 refreshes; refresh 60 lands on slot 1000 exactly (50*60/3 = 1000), just outside.
    assert ref.sum() == 60
    assert slots[-1] == math.ceil(59 * 50 / 3) == 984
    assert R.refresh_slots(cfg, 1001).sum() == 61
    # Every third refresh is on a multiple of 50 exactly (no float drift): 50, 100, ..., 950.
    assert all(ref[50 * m] for m in range(20))


def test_refresh_slots_decimal_slot():
    # slot 0.1 ms at 60 Hz: period 1000 / 6 = 166.67 slots; refresh 3 is exactly slot 500.
    cfg = SystemConfig(slot_ms=0.1)
    slots = np.nonzero(R.refresh_slots(cfg, 1001))[0]
    assert slots.tolist() == [0, 167, 334, 500, 667, 834, 1000]
    # 30 Hz at 1 ms: exactly every 100/3 slots -> 0, 34, 67, 100.
    assert np.nonzero(R.refresh_slots(make_cfg(render_hz=30.0), 101))[0].tolist() == [0, 34, 67, 100]


def test_queue_capacity():
    assert R.queue_capacity(SystemConfig()) == 17  # ceil(10 + 6) + 1
    assert R.queue_capacity(make_cfg(delay_mean_ms=10.0, delay_std_ms=0.0)) == 11
    assert R.queue_capacity(make_cfg(delay_mean_ms=2.5, delay_std_ms=0.25)) == 5  # ceil(4) + 1
    assert R.queue_capacity(make_cfg(delay_mean_ms=2.6, delay_std_ms=0.25)) == 6  # ceil(4.1) + 1
    assert R.queue_capacity(make_cfg(delay_mean_ms=0.0, delay_std_ms=0.0)) == 2  # max(2, 1)
    assert R.queue_capacity(make_cfg(queue_capacity=5)) == 5
    # delays in slots: 10 ms at 0.5 ms slots is 20 slots.
    assert R.queue_capacity(SystemConfig(slot_ms=0.5, delay_std_ms=0.0)) == 21


def test_rotmat_to_quat_branches():
    cases = [
        ([1, 2, 3], 0.3),  # trace largest
        ([1, 0.1, -0.2], np.pi - 0.01),  # m00 largest
        ([0.1, -1, 0.2], np.pi - 0.02),  # m11 largest
        ([0.2, 0.1, 1], np.pi - 0.03),  # m22 largest
        ([0, 0, 1], 0.0),
    ]
    for axis, angle in cases:
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        expect = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
        got = R.rotmat_to_quat(axis_angle(axis, angle))
        assert got[0] >= 0
        np.testing.assert_allclose(got, expect, atol=1e-13)
    # angle beyond pi: the canonical quaternion is the negated half-angle one.
    got = R.rotmat_to_quat(axis_angle([0, 0, 1], np.pi + 0.2))
    np.testing.assert_allclose(got, [np.sin(0.1), 0, 0, -np.cos(0.1)], atol=1e-13)
    # exactly pi about x: w = 0, either sign of (0, 1, 0, 0) is canonical.
    got = R.rotmat_to_quat(np.diag([1.0, -1.0, -1.0]))
    assert np.allclose(np.abs(got), [0, 1, 0, 0], atol=1e-15)


def test_rotmat_to_quat_batched_roundtrip():
    rng = np.random.default_rng(1)
    q = Q0 + rng.uniform(-1.5, 1.5, size=(4, 6, 7))
    _, rot = dh_forward(q)
    quat = R.rotmat_to_quat(rot)
    assert quat.shape == (4, 6, 4)
    assert np.all(quat[..., 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-14)
    for n in np.ndindex(4, 6):
        np.testing.assert_allclose(quat_to_rotmat(quat[n]), rot[n], atol=1e-14)


# ---------------------------------------------------------------------------------------------------
# Reconstruction (eq. 1)
# ---------------------------------------------------------------------------------------------------


def test_reconstruct_no_sample():
    np.testing.assert_array_equal(R.reconstruct([], 50, 5, 0.7), np.full(5, 0.7))


def test_reconstruct_one_sample_holds():
    # one sample (stamp 12, 2.0): g = 0 past it; before it, hold of the oldest (only) value.
    out = R.reconstruct([(12, 2.0)], 15, 6, init_value=-9.0)  # grid 9..14
    np.testing.assert_array_equal(out, np.full(6, 2.0))


def test_reconstruct_interpolation_and_out_of_order():
    samples = [(18, 3.0), (10, 1.0), (14, 2.0), (16, 0.0)]  # any order
    out = R.reconstruct(samples, 20, 12, init_value=99.0)  # grid 8..19
    expect = [
        1.0,  # s = 8: no stamp <= 8 -> oldest value (stamp 10)
        1.0,  # 9: same
        1.0,  # 10: exact sample
        1.25,  # 11: 1 + (2 - 1) * 1/4
        1.5,  # 12: midpoint of 10 and 14
        1.75,  # 13
        2.0,  # 14: exact
        1.0,  # 15: midpoint of (14, 2) and (16, 0)
        0.0,  # 16: exact
        1.5,  # 17: midpoint of (16, 0) and (18, 3)
        3.0,  # 18: newest
        4.5,  # 19: extrapolation with g = (3 - 0) / (18 - 16) = 1.5 per slot
    ]
    np.testing.assert_allclose(out, expect, rtol=0, atol=1e-15)
    shuffled = R.reconstruct(samples[::-1], 20, 12, init_value=99.0)
    np.testing.assert_array_equal(out, shuffled)


def test_reconstruct_extrapolation_two_samples():
    # (5, 1.0), (7, 2.0): slope 0.5 per slot; grid 3..11
    out = R.reconstruct([(7, 2.0), (5, 1.0)], 12, 9, init_value=0.0)
    expect = [1.0, 1.0, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]
    np.testing.assert_allclose(out, expect, atol=1e-15)


def test_reconstruct_old_anchor():
    # The window is 10..13; the sample at stamp 2 is older than the window but is the left anchor of
    # the interpolation towards stamp 12: s = 10 -> 0 + (1 - 0) * 8/10 = 0.8, s = 11 -> 0.9.
    out = R.reconstruct([(2, 0.0), (12, 1.0)], 14, 4, init_value=5.0)
    np.testing.assert_allclose(out, [0.8, 0.9, 1.0, 1.1], atol=1e-15)
    # Only samples older than the window: extrapolation from the two newest.
    out = R.reconstruct([(1, 0.0), (3, 1.0)], 10, 3, init_value=5.0)  # grid 7..9, g = 0.5
    np.testing.assert_allclose(out, [3.0, 3.5, 4.0], atol=1e-15)


def test_reconstruct_rejects_bad_samples():
    with pytest.raises(ValueError):
        R.reconstruct([(3, 1.0), (3, 2.0)], 10, 3, 0.0)
    with pytest.raises(ValueError):
        R.reconstruct([(10, 1.0)], 10, 3, 0.0)


# ---------------------------------------------------------------------------------------------------
# Network and receiver
# ---------------------------------------------------------------------------------------------------


def test_fixed_delay_stream():
    cfg = make_cfg(delay_mean_ms=10.0, delay_std_ms=0.0, loss_prob=0.0)
    T, I = 1500, cfg.num_joints
    q = sine_q(T)
    zeta, u = draws(T, I)
    out = R.reference_episode(cfg, q, zeta, u, "hold", "every_slot", horizon=3)
    t = np.arange(T)
    assert np.all(out["delay"] == 10)
    # Newest stamp at slot t is t - 10 (t >= 10), none before; received = stamps 0..t-10.
    np.testing.assert_array_equal(out["newest_stamp"][10:], np.repeat((t[10:] - 10)[:, None], I, 1))
    assert np.all(out["newest_stamp"][:10] == -1)
    np.testing.assert_array_equal(out["received"], np.repeat(np.maximum(t - 9, 0)[:, None], I, 1))
    # The hold forecast is the newest value: q(t - 10) exactly, q(0) before anything arrives.
    np.testing.assert_array_equal(out["forecast_value"][10:], q[:-10, :I])
    np.testing.assert_array_equal(out["forecast_value"][:10], np.tile(Q0[:I], (10, 1)))
    assert out["packets"] == T * I
    assert out["packet_rate_hz"] == pytest.approx(1000.0 * I, rel=1e-12)
    assert out["clipped_delays"] == 0
    assert not out["lost"].any()
    assert np.all(out["r"] == 0.0) and out["mean_reward"] == 0.0
    assert np.all(out["z"] == 3)


def test_delay_rounding_and_clipping():
    # mean 10, std 1 -> C = 17, d_max = 16. d = clip(floor(10 + zeta + 0.5), 1, 16).
    cfg = make_cfg(delay_mean_ms=10.0, delay_std_ms=1.0, num_joints=1)
    zs = [0.49, 0.5, -0.5, -0.51, 2.0, -20.0, 20.0, 5.5, 6.49, 7.0]
    expect = [10, 11, 10, 9, 12, 1, 16, 16, 16, 16]
    # clipped at d_max: 20 -> floor(30.5) = 30 and 7.0 -> floor(17.5) = 17. Not clipped: 5.5 ->
    # floor(16.0) = 16 and 6.49 -> floor(16.99) = 16 (= d_max), and -20 (raised to 1, not counted).
    clipped = 2
    T = 300
    zeta = np.zeros((T, 1))
    zeta[: len(zs), 0] = zs
    u = np.full((T, 1), 0.5)
    out = R.reference_episode(cfg, constant_q(T), zeta, u, "hold", "every_slot")
    assert out["capacity"] == 17
    assert out["delay"][: len(zs), 0].tolist() == expect
    assert out["clipped_delays"] == clipped


def test_small_capacity_clips_every_delay():
    # C = 3 -> d_max = 2: every 10-slot delay is clipped to 2; the ring never overflows.
    cfg = make_cfg(delay_mean_ms=10.0, delay_std_ms=0.0)
    T, I = 400, cfg.num_joints
    zeta, u = draws(T, I)
    out = R.reference_episode(cfg, sine_q(T), zeta, u, "hold", "every_slot", capacity=3)
    assert np.all(out["delay"] == 2)
    assert out["clipped_delays"] == T * I
    np.testing.assert_array_equal(out["newest_stamp"][2:, 0], np.arange(T - 2))
    with pytest.raises(ValueError):
        R.reference_episode(cfg, sine_q(T), zeta, u, "hold", "every_slot", capacity=1)


def test_loss():
    cfg = make_cfg(loss_prob=0.5, delay_mean_ms=10.0, delay_std_ms=2.0)
    T, I = 2000, cfg.num_joints
    zeta, u = draws(T, I, seed=3)
    out = R.reference_episode(cfg, sine_q(T), zeta, u, "hold", "every_slot")
    np.testing.assert_array_equal(out["lost"], u < 0.5)
    assert 0.45 < out["lost"].mean() < 0.55
    assert np.all(out["delay"][out["lost"]] == 0)
    assert np.all(out["delay"][~out["lost"]] >= 1)
    # every packet not lost arrives at t + d; the count by the last slot is those with t + d <= T - 1.
    arrives = (~out["lost"]) & (np.arange(T)[:, None] + out["delay"] <= T - 1)
    np.testing.assert_array_equal(out["received"][-1], arrives.sum(0))
    assert out["packets"] == T * I  # lost packets were sent


def test_random_delays_reorder_but_newest_is_max_stamp():
    cfg = make_cfg(delay_mean_ms=10.0, delay_std_ms=3.0)
    T, I = 800, cfg.num_joints
    zeta, u = draws(T, I, seed=4)
    out = R.reference_episode(cfg, sine_q(T), zeta, u, "hold", "every_slot")
    arrival = np.arange(T)[:, None] + out["delay"]
    for t in (50, 333, 799):
        for i in range(I):
            got = np.nonzero(arrival[:, i] <= t)[0]
            assert out["received"][t, i] == len(got)
            assert out["newest_stamp"][t, i] == got.max()
            assert out["forecast_value"][t, i] == sine_q(T)[got.max(), i]


# ---------------------------------------------------------------------------------------------------
# Schedulers
# ---------------------------------------------------------------------------------------------------


def test_deadband_ramp():
    # q_i(t) = q0_i + 0.001 t, delta = 0.0045, last starts at q(0). At t = 1..4 the gap is at most
    # 0.004 < 0.0045; at t = 5 it is 0.005 >= 0.0045: send, last = q(5). The same repeats, so joint i
    # sends at t = 5, 10, 15, ... and never at 0 (gap 0).
    cfg = make_cfg()
    T, I = 300, cfg.num_joints
    zeta, u = draws(T, I)
    out = R.reference_episode(cfg, ramp_q(T), zeta, u, "hold", "deadband", threshold=0.0045)
    t = np.arange(T)
    expect = ((t % 5 == 0) & (t > 0)).astype(int)
    np.testing.assert_array_equal(out["send"], np.repeat(expect[:, None], I, 1))
    assert out["packets"] == I * len(range(5, T, 5))
    np.testing.assert_allclose(out["r"], 1.0 - expect)


def test_deadband_non_monotone_and_zero_threshold():
    cfg = make_cfg(num_joints=1)
    T = 300
    q = constant_q(T)
    q[:7, 0] = [0.0, 0.003, 0.006, 0.004, 0.001, -0.002, -0.0036]
    q[7:, 0] = -0.0036
    # delta 0.0045: t=2 |0.006-0| send (last 0.006); t=3 0.002 no; t=4 |0.001-0.006| = 0.005 send
    # (last 0.001); t=5 0.003 no; t=6 0.0046 send (last -0.0036); then constant: no more.
    zeta, u = draws(T, 1)
    out = R.reference_episode(cfg, q, zeta, u, "hold", "deadband", threshold=0.0045)
    assert np.nonzero(out["send"][:, 0])[0].tolist() == [2, 4, 6]
    out0 = R.reference_episode(cfg, q, zeta, u, "hold", "deadband", threshold=0.0)
    assert np.all(out0["send"] == 1)  # |x| >= 0 always


def test_deadband_linear_ramp():
    # Ramp 0.001 rad/slot, delta 0.0045. Nothing sent: compare with q(0): first send at t = 5
    # (gap 0.005). One sent: hold q(5): next send at t = 10. Two sent (5, 10): the line through them
    # is the ramp itself, so the gap stays ~1e-16 and nothing more is sent.
    cfg = make_cfg()
    T, I = 300, cfg.num_joints
    zeta, u = draws(T, I)
    out = R.reference_episode(cfg, ramp_q(T), zeta, u, "hold", "deadband_linear", threshold=0.0045)
    for i in range(I):
        assert np.nonzero(out["send"][:, i])[0].tolist() == [5, 10]
    # A kink: the ramp turns round at t = 100 (slope -0.001 after). The line through (5, 10) predicts
    # q0 + 0.001 t; the gap |q - line| = 0.002 (t - 100) reaches 0.0045 at t = 103 (0.006): send;
    # the later sends (lines through ever newer pairs) are re-derived from the rule below.
    q = ramp_q(T)
    t = np.arange(T)
    q[:, :I] = Q0[:I] + 0.001 * np.where(t < 100, t, 200 - t)[:, None]
    out = R.reference_episode(cfg, q, zeta, u, "hold", "deadband_linear", threshold=0.0045)
    sends = np.nonzero(out["send"][:, 0])[0].tolist()
    assert sends[:3] == [5, 10, 103]
    # independent re-derivation of the remaining sends from the rule
    s, v, expect = [5, 10, 103], [q[5, 0], q[10, 0], q[103, 0]], [5, 10, 103]
    for tt in range(104, T):
        line = v[-1] + (v[-1] - v[-2]) / (s[-1] - s[-2]) * (tt - s[-1])
        if abs(q[tt, 0] - line) >= 0.0045:
            s.append(tt)
            v.append(q[tt, 0])
            expect.append(tt)
    assert sends == expect
    # lost packets still count as sent for the arm's line: the same sends with loss
    lossy = make_cfg(loss_prob=0.5)
    out_l = R.reference_episode(lossy, q, zeta, u, "hold", "deadband_linear", threshold=0.0045)
    np.testing.assert_array_equal(out_l["send"], out["send"])


def test_periodic():
    cfg = make_cfg()
    T, I = 300, cfg.num_joints
    zeta, u = draws(T, I)
    t = np.arange(T)
    out = R.reference_episode(cfg, sine_q(T), zeta, u, "hold", "periodic", period=7)
    np.testing.assert_array_equal(out["send"], np.repeat((t % 7 == 0)[:, None], I, 1).astype(int))
    assert out["packets"] == I * len(range(0, T, 7))
    # with decisions every 2 slots the period-3 sends happen only at t % 6 == 0
    cfg2 = make_cfg(decide_every=2)
    out = R.reference_episode(cfg2, sine_q(T), zeta, u, "hold", "periodic", period=3)
    np.testing.assert_array_equal(out["send"][:, 0], (t % 6 == 0).astype(int))
    out = R.reference_episode(cfg2, sine_q(T), zeta, u, "hold", "every_slot", horizon=4)
    np.testing.assert_array_equal(out["send"][:, 0], (t % 2 == 0).astype(int))
    assert np.all(out["z"] == 4)


# ---------------------------------------------------------------------------------------------------
# Predictors
# ---------------------------------------------------------------------------------------------------


def test_linear_predictor_on_ramp():
    # Ramp slope b = 0.001 rad/slot, fixed delay 10. From t = 11 on the two newest samples are t-10
    # and t-11, so the forecast tau_hat(t + z) = q0 + b (t + z) exactly; at t = 10 a single sample,
    # slope 0: q(0); before: q(0). The velocity is b / dt = 1 rad/s.
    cfg = make_cfg(num_joints=7)
    T, I, z = 200, 7, 6
    b = 0.001
    q = ramp_q(T, slope=b)
    zeta, u = draws(T, I)
    out = R.reference_episode(cfg, q, zeta, u, "linear", "every_slot", horizon=z)
    t = np.arange(T)
    np.testing.assert_allclose(out["forecast_value"][11:], Q0 + b * (t[11:, None] + z), atol=1e-12)
    np.testing.assert_array_equal(out["forecast_value"][:11], np.tile(Q0, (11, 1)))
    # control law at control slots, with omega* = b / dt = 1 rad/s from t = 11 on
    for tc in range(12, T, cfg.n_c):
        expect = cfg.kp * (out["target"][tc] - out["theta"][tc]) + cfg.kd * (1.0 - out["omega"][tc])
        np.testing.assert_allclose(out["u_ctrl"][tc], expect, rtol=1e-12, atol=1e-9)
    expect10 = cfg.kp * (out["target"][10] - out["theta"][10]) + cfg.kd * (0.0 - out["omega"][10])
    np.testing.assert_allclose(out["u_ctrl"][10], expect10, atol=1e-12)


def test_predict_every_freezes_forecast_at_t1():
    # predict_every = 5: the forecast made at t1 = t - t % 5 is tau_hat(t1 + z) between predictions.
    cfg = make_cfg(predict_every=5, num_joints=3)
    T, I, z, b = 200, 3, 4, 0.001
    q = ramp_q(T, slope=b)
    zeta, u = draws(T, I)
    out = R.reference_episode(cfg, q, zeta, u, "linear", "every_slot", horizon=z)
    t = np.arange(T)
    t1 = t - t % 5
    ok = t1 >= 11
    np.testing.assert_allclose(out["forecast_value"][ok], Q0[:I] + b * (t1[ok, None] + z), atol=1e-12)
    hold = R.reference_episode(cfg, q, zeta, u, "hold", "every_slot", horizon=z)
    ok = t1 >= 10
    np.testing.assert_array_equal(hold["forecast_value"][ok], q[t1[ok] - 10, :I])


# ---------------------------------------------------------------------------------------------------
# Twin
# ---------------------------------------------------------------------------------------------------


def matrix_a(cfg):
    tc = cfg.n_c * cfg.slot_ms / 1000.0
    kp, kd = cfg.kp, cfg.kd
    return np.array([[1 - kp * tc**2 / 2, tc - kd * tc**2 / 2], [-kp * tc, 1 - kd * tc]])


def test_matrix_a_eigenvalues_of_spec():
    ev = np.sort(np.linalg.eigvals(matrix_a(SystemConfig())).real)
    np.testing.assert_allclose(ev, [0.726, 0.854], atol=1e-3)


def test_twin_per_slot_zoh_and_control_law():
    cfg = make_cfg(delay_std_ms=2.0, n_c_ms=3.0)
    T, I = 600, cfg.num_joints
    zeta, u = draws(T, I, seed=5)
    out = R.reference_episode(cfg, sine_q(T), zeta, u, "hold", "every_slot", horizon=5)
    dt = cfg.slot_ms / 1000.0
    th, om, uc = out["theta"], out["omega"], out["u_ctrl"]
    np.testing.assert_allclose(th[1:], th[:-1] + om[:-1] * dt + uc[:-1] * dt**2 / 2, rtol=0, atol=1e-13)
    np.testing.assert_allclose(om[1:], om[:-1] + uc[:-1] * dt, rtol=0, atol=1e-11)
    for t in range(T):
        if t % 3 == 0:
            expect = cfg.kp * (out["target"][t] - th[t]) + cfg.kd * (0.0 - om[t])
            np.testing.assert_allclose(uc[t], expect, rtol=1e-12, atol=1e-9)
            np.testing.assert_array_equal(out["target"][t], out["forecast_value"][t])
        else:
            np.testing.assert_array_equal(uc[t], uc[t - 1])
            np.testing.assert_array_equal(out["target"][t], out["target"][t - 1])
    np.testing.assert_array_equal(th[0], Q0[:I])
    np.testing.assert_array_equal(om[0], 0.0)


def test_twin_recursion_matches_matrix_a():
    # hold predictor -> omega* = 0, so over each control period x_{k+1} = A x_k with
    # x = (theta - theta*_k, omega) and theta*_k the target set at the control slot k N_c.
    cfg = make_cfg(delay_std_ms=2.0)
    T, I = 600, cfg.num_joints
    zeta, u = draws(T, I, seed=6)
    out = R.reference_episode(cfg, sine_q(T), zeta, u, "hold", "every_slot", horizon=2)
    A = matrix_a(cfg)
    n = cfg.n_c
    for k in range(0, T - n, n):
        x = np.stack([out["theta"][k] - out["target"][k], out["omega"][k]])
        x_next = np.stack([out["theta"][k + n] - out["target"][k], out["omega"][k + n]])
        np.testing.assert_allclose(x_next, A @ x, rtol=0, atol=1e-11)


def test_twin_step_response_powers_of_a():
    # q(0) = q0, q(t >= 1) = q0 + 0.1 on joint 0; delay exactly 10. Stamp 1 arrives at slot 11, the
    # target becomes q0 + 0.1 at the next control slot, 12; until then theta = q0 exactly. From then
    # x_k = (theta - theta*, omega) at slot 12 + 2k is A^k (-0.1, 0).
    cfg = make_cfg()
    T, I = 400, cfg.num_joints
    q = constant_q(T)
    q[1:, 0] += 0.1
    zeta, u = draws(T, I)
    out = R.reference_episode(cfg, q, zeta, u, "hold", "every_slot", horizon=1)
    np.testing.assert_array_equal(out["theta"][:13], np.tile(Q0[:I], (13, 1)))
    assert np.all(out["target"][:12, 0] == Q0[0]) and np.all(out["target"][12:, 0] == Q0[0] + 0.1)
    A = matrix_a(cfg)
    x = np.array([-0.1, 0.0])
    for k in range((T - 12) // 2):
        t = 12 + 2 * k
        np.testing.assert_allclose(out["theta"][t, 0] - (Q0[0] + 0.1), x[0], rtol=0, atol=1e-13)
        np.testing.assert_allclose(out["omega"][t, 0], x[1], rtol=0, atol=1e-10)
        x = A @ x
    np.testing.assert_array_equal(out["theta"][:, 1:], np.tile(Q0[1:I], (T, 1)))


# ---------------------------------------------------------------------------------------------------
# Rendering and KPI
# ---------------------------------------------------------------------------------------------------


def test_constant_trajectory_zero_error():
    cfg = make_cfg(delay_std_ms=2.0, loss_prob=0.2, render_latency_frames=2)
    T, I = 500, cfg.num_joints
    zeta, u = draws(T, I, seed=7)
    for predictor in R.PREDICTORS:
        out = R.reference_episode(cfg, constant_q(T), zeta, u, predictor, "every_slot", horizon=5)
        np.testing.assert_array_equal(out["theta"], np.tile(Q0[:I], (T, 1)))
        assert np.max(np.abs(out["e"])) <= 1e-12
        assert out["mean_error"] <= 1e-12 and out["error_cvar"] <= 1e-12


def test_quaternion_sign_in_error():
    cfg = make_cfg(omega_pos=0.5, omega_rot=0.5)
    p = np.array([0.3, 0.1, 0.5])
    o = R.rotmat_to_quat(axis_angle([1, 2, 3], 0.9))
    assert R.pose_error(cfg, p, o, p, -o) == 0.0
    assert R.pose_error(cfg, p, o, p, o) == 0.0
    # Across the w = 0 boundary the canonical quaternions flip sign; e stays small (no jump near 1).
    eps = 1e-3
    a = R.rotmat_to_quat(axis_angle([0, 0, 1], np.pi - eps))
    b = R.rotmat_to_quat(axis_angle([0, 0, 1], np.pi + eps))
    assert np.linalg.norm(a - b) > 1.9  # the naive distance jumps
    assert R.pose_error(cfg, p, a, p, b) == pytest.approx(0.5 * 2 * np.sin(eps / 2), rel=1e-6)
    # position part: omega_pos * |dp|
    assert R.pose_error(cfg, p, o, p + [0, 0.3, 0.4], -o) == pytest.approx(0.25, abs=1e-15)


def test_rendering_latency_and_hold():
    L = 2
    cfg = make_cfg(delay_std_ms=2.0, render_latency_frames=L)
    T, I = 700, cfg.num_joints
    q = sine_q(T, amp=0.5, hz=2.0)
    zeta, u = draws(T, I, seed=8)
    out = R.reference_episode(cfg, q, zeta, u, "linear", "every_slot", horizon=10)
    refresh = np.nonzero(R.refresh_slots(cfg, T))[0]
    np.testing.assert_array_equal(np.nonzero(out["refresh"])[0], refresh)
    # frames captured at refresh slots: FK of [theta(t), q(t)[I:]]
    full = np.concatenate([out["theta"][refresh], q[refresh, I:]], axis=1)
    fpos, frot = dh_forward(full)
    fquat = R.rotmat_to_quat(frot)
    p0, r0 = dh_forward(Q0)
    o0 = R.rotmat_to_quat(r0)
    for t in range(T):
        k = np.searchsorted(refresh, t, side="right") - 1  # refreshes so far, minus one
        if k - L >= 0:
            ep, eo = fpos[k - L], fquat[k - L]
        else:
            ep, eo = p0, o0
        np.testing.assert_allclose(out["disp_pos"][t], ep, rtol=0, atol=1e-15)
        np.testing.assert_allclose(out["disp_quat"][t], eo, rtol=0, atol=1e-15)
        e = cfg.omega_pos * np.linalg.norm(out["real_pos"][t] - ep) + cfg.omega_rot * min(
            np.linalg.norm(out["real_quat"][t] - eo), np.linalg.norm(out["real_quat"][t] + eo)
        )
        assert out["e"][t] == pytest.approx(e, rel=1e-12, abs=1e-15)
    rp, rr = dh_forward(q)
    np.testing.assert_allclose(out["real_pos"], rp, atol=1e-15)
    np.testing.assert_allclose(out["real_quat"], R.rotmat_to_quat(rr), atol=1e-15)
    # CVaR: mean of the worst ceil(0.05 * 700) = 35 values
    assert out["error_cvar"] == pytest.approx(np.sort(out["e"])[-35:].mean(), rel=1e-12)
    assert out["mean_error"] == pytest.approx(out["e"].mean(), rel=1e-12)


def test_unscheduled_joints_copied_at_capture():
    # Joints 0..4 stand still (the twin stays at q0 exactly); joints 5, 6 move and are not scheduled.
    # With L = 0, at each refresh slot the display is FK(q(t)) exactly, so e = 0 there; between
    # refreshes the held display lags the moving wrist and e > 0.
    cfg = make_cfg(num_joints=5, render_latency_frames=0)
    T = 400
    q = constant_q(T)
    q[:, 5:] += 0.4 * np.sin(2 * np.pi * 3.0 * np.arange(T)[:, None] / 1000.0 + np.array([0.0, 1.0]))
    zeta, u = draws(T, 5)
    out = R.reference_episode(cfg, q, zeta, u, "hold", "every_slot")
    np.testing.assert_array_equal(out["theta"], np.tile(Q0[:5], (T, 1)))
    ref = out["refresh"]
    assert np.max(out["e"][ref]) <= 1e-12
    assert np.min(out["e"][~ref & (np.arange(T) > 0)]) > 0


# ---------------------------------------------------------------------------------------------------
# Window and whole episode
# ---------------------------------------------------------------------------------------------------


def test_reference_window():
    cfg = make_cfg(w_l_ms=200.0, w_p_ms=100.0)
    T, I = 600, cfg.num_joints
    zeta, u = draws(T, I)
    # A ramp is reconstructed exactly, including the extrapolated last 9 slots.
    q = ramp_q(T, slope=0.002)
    t0 = 400
    w = R.reference_window(cfg, q, zeta, u, "hold", "every_slot", t0)
    assert w.shape == (cfg.w_p, I)
    np.testing.assert_allclose(w, q[t0 - cfg.w_p : t0, :I], atol=1e-12)
    # A sine: exact up to the newest stamp t0 - 10 (delivered in step 1 of t0), then linear.
    q = sine_q(T)
    w = R.reference_window(cfg, q, zeta, u, "hold", "every_slot", t0)
    np.testing.assert_array_equal(w[: cfg.w_p - 9], q[t0 - cfg.w_p : t0 - 9, :I])
    g = q[t0 - 10, :I] - q[t0 - 11, :I]
    np.testing.assert_allclose(w[-9:], q[t0 - 10, :I] + g * np.arange(1, 10)[:, None], atol=1e-14)
    # Early: nothing received before slot 10 -> q(0); at t0 = 30 the negative grid slots hold q(0)
    # (the oldest sample, stamp 0), and stamps 0..20 are exact.
    np.testing.assert_array_equal(R.reference_window(cfg, q, zeta, u, "hold", "every_slot", 9), np.tile(Q0[:I], (cfg.w_p, 1)))
    w = R.reference_window(cfg, q, zeta, u, "hold", "every_slot", 30)
    np.testing.assert_array_equal(w[: cfg.w_p - 30], np.tile(q[0, :I], (cfg.w_p - 30, 1)))
    np.testing.assert_array_equal(w[cfg.w_p - 30 : cfg.w_p - 9], q[:21, :I])
    # Deadband: interpolation between sparse samples.
    q = ramp_q(T, slope=0.001)
    w = R.reference_window(cfg, q, zeta, u, "hold", "deadband", 300, threshold=0.0045)
    np.testing.assert_allclose(w, q[200:300, :I], atol=1e-12)  # linear data -> exact


def test_episode_shapes_and_determinism():
    cfg = make_cfg(episode_ms=300.0, w_l_ms=100.0, w_p_ms=50.0, h_ms=20.0, delay_std_ms=1.5, loss_prob=0.1)
    T, I = cfg.episode_slots, cfg.num_joints
    assert T == 300
    q = sine_q(T)
    zeta, u = draws(T, I, seed=9)
    a = R.reference_episode(cfg, q, zeta, u, "linear", "deadband", horizon=7, threshold=0.002)
    b = R.reference_episode(cfg, q, zeta, u, "linear", "deadband", horizon=7, threshold=0.002)
    shapes = {
        "send": (T, I), "z": (T, I), "theta": (T, I), "omega": (T, I), "u_ctrl": (T, I),
        "target": (T, I), "forecast_value": (T, I), "disp_pos": (T, 3), "disp_quat": (T, 4),
        "real_pos": (T, 3), "real_quat": (T, 4), "e": (T,), "r": (T,), "received": (T, I),
        "delay": (T, I), "lost": (T, I),
    }  # fmt: skip
    for key, shape in shapes.items():
        assert a[key].shape == shape, key
        np.testing.assert_array_equal(a[key], b[key])
        assert np.all(np.isfinite(a[key])), key
    assert a["send"].dtype.kind == "i" and a["lost"].dtype == bool and a["delay"].dtype.kind == "i"
    for key in ("packets", "packet_rate_hz", "mean_error", "error_cvar", "mean_reward", "clipped_delays"):
        assert a[key] == b[key] and np.isfinite(a[key]), key
    assert a["packets"] == a["send"].sum()
    assert a["packet_rate_hz"] == pytest.approx(a["packets"] / 0.3)
    assert a["mean_reward"] == pytest.approx(1 - a["send"].mean())
    assert a["error_cvar"] >= a["mean_error"] > 0
    # T shorter than the config's episode is fine
    c = R.reference_episode(cfg, q[:120], zeta[:120], u[:120], "hold", "every_slot")
    assert c["e"].shape == (120,)


def test_input_validation():
    cfg = make_cfg(episode_ms=300.0, w_l_ms=100.0, w_p_ms=50.0, h_ms=20.0)
    T, I = 100, cfg.num_joints
    zeta, u = draws(T, I)
    q = constant_q(T)
    with pytest.raises(ValueError):
        R.reference_episode(cfg, q, zeta, u, "lstm", "every_slot")
    with pytest.raises(ValueError):
        R.reference_episode(cfg, q, zeta, u, "hold", "random")
    with pytest.raises(ValueError):
        R.reference_episode(cfg, q, zeta, u, "hold", "every_slot", horizon=21)
    with pytest.raises(ValueError):
        R.reference_episode(cfg, q, zeta[:, :3], u, "hold", "every_slot")
