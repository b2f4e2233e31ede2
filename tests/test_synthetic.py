"""The synthetic teleoperation generator: limits, smoothness, determinism, vmap, and its NumPy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.system import model as M
from xsys_jax.config import SyntheticConfig
from xsys_jax.trajectories import synthetic as S

SLOTS = 20_000  # 20 s at 1 kHz
BATCH = 8
CLEAN = SyntheticConfig(tremor_rad=0.0, noise_rad=0.0, quantum_rad=0.0)


@pytest.fixture(scope="module")
def batch():
    return np.asarray(S.generate_batch(jax.random.key(0), BATCH, SLOTS).q, np.float64)


@pytest.fixture(scope="module")
def clean_plans():
    keys = jax.random.split(jax.random.key(1), BATCH)
    return [S.plan(k, SLOTS, CLEAN) for k in keys]


def test_shapes_and_unmoved_joints(batch):
    assert batch.shape == (BATCH, SLOTS, 7)
    # Joints 6 and 7 are not scheduled: they stay exactly at the nominal pose.
    np.testing.assert_array_equal(batch[..., 5:], np.broadcast_to(M.NOMINAL_POSE[5:], batch[..., 5:].shape).astype(np.float32))
    assert np.all(batch[..., :5].std(axis=1) > 0.05)  # the scheduled joints really move


def test_inside_position_limits_with_margin(batch):
    lim = M.limits()
    lo, hi = S.target_box(SyntheticConfig(), 5)
    assert np.all(lo >= lim.q_min + 0.05 - 1e-12) and np.all(hi <= lim.q_max - 0.05 + 1e-12)
    # tremor (<= 5e-4) + noise (6 sigma 1.2e-4) + quantum can stray at most ~1e-3 outside the target box
    assert np.all(batch >= lo - 1e-3) and np.all(batch <= hi + 1e-3)
    assert np.all(batch >= lim.q_min) and np.all(batch <= lim.q_max)


def test_inside_velocity_limits(batch):
    lim = M.limits()
    vel = np.diff(batch, axis=1) * 1000.0  # rad/s, finite differences at 1 kHz
    peak = np.abs(vel).max(axis=(0, 1))
    assert np.all(peak <= lim.qd_max), peak / lim.qd_max
    # the movement itself uses at most 50 %; tremor and noise add a few percent
    assert np.all(peak[:5] <= 0.65 * lim.qd_max[:5])


def test_min_jerk_peaks_by_hand():
    """s(u) = 10u^3 - 15u^4 + 6u^5: s(0)=0, s(1/2)=1/2, s(1)=1; peaks s'=15/8, |s''|=10/sqrt(3), |s'''|=60."""
    u = np.linspace(0.0, 1.0, 200_001)
    s = np.asarray(S.min_jerk(jnp.asarray(u, jnp.float32)), np.float64)
    np.testing.assert_allclose(s[[0, 100_000, -1]], [0.0, 0.5, 1.0], atol=1e-6)
    ds = 30 * u**2 - 60 * u**3 + 30 * u**4
    dds = 60 * u - 180 * u**2 + 120 * u**3
    ddds = 60 - 360 * u + 360 * u**2
    assert np.abs(ds).max() == pytest.approx(S.MJ_PEAK_VEL, rel=1e-9)
    assert np.abs(dds).max() == pytest.approx(S.MJ_PEAK_ACC, rel=1e-6)
    assert np.abs(ddds).max() == pytest.approx(S.MJ_PEAK_JERK, rel=1e-9)


def test_plan_respects_velocity_acceleration_and_jerk_limits(clean_plans):
    """Every movement's analytic peaks stay within velocity_fraction (50 %) of Franka's limits."""
    lim = M.limits()
    f = CLEAN.velocity_fraction
    for p in clean_plans:
        delta = np.abs(np.asarray(p.q_to) - np.asarray(p.q_from))
        dur = np.asarray(p.duration_s)[:, None]
        assert np.all(S.MJ_PEAK_VEL * delta / dur <= f * lim.qd_max * (1 + 1e-5))
        assert np.all(S.MJ_PEAK_ACC * delta / dur**2 <= f * lim.qdd_max * (1 + 1e-5))
        assert np.all(S.MJ_PEAK_JERK * delta / dur**3 <= f * lim.qddd_max * (1 + 1e-5))
        assert np.all(dur >= CLEAN.move_min_s - 1e-6)
        # movements do not overlap: each starts after the previous one has ended (pauses >= 0)
        ends = np.asarray(p.start_s) + np.asarray(p.duration_s)
        assert np.all(np.asarray(p.start_s)[1:] >= ends[:-1] - 1e-4)
        # the plan covers the whole trajectory
        assert ends[-1] >= SLOTS / 1000.0
        # consecutive movements join: each starts where the previous ended
        np.testing.assert_array_equal(np.asarray(p.q_from)[1:], np.asarray(p.q_to)[:-1])


def numpy_evaluate(p, num_slots):
    """Plain-Python reference of the plan's posture: for each slot find its movement by a linear scan."""
    start, dur = np.asarray(p.start_s, np.float64), np.asarray(p.duration_s, np.float64)
    q_from, q_to = np.asarray(p.q_from, np.float64), np.asarray(p.q_to, np.float64)
    out = np.empty((num_slots, 7))
    k = 0
    for n in range(num_slots):
        t = n / 1000.0
        while k + 1 < len(start) and start[k + 1] <= t:
            k += 1
        u = min(max((t - start[k]) / dur[k], 0.0), 1.0)
        out[n] = q_from[k] + (q_to[k] - q_from[k]) * (10 * u**3 - 15 * u**4 + 6 * u**5)
    return out


def test_evaluate_matches_numpy_reference(clean_plans):
    p = clean_plans[0]
    np.testing.assert_allclose(np.asarray(S.evaluate(p, 5000)), numpy_evaluate(p, 5000), atol=2e-5)


def test_clean_trajectory_is_smooth(clean_plans):
    """Without tremor and noise the path is C2: its finite-difference acceleration never exceeds the
    planned bound (50 % of the limit), up to float32 rounding (eps * 2 rad / dt^2 ~ 0.5 rad/s^2)."""
    lim = M.limits()
    q = np.asarray(S.evaluate(clean_plans[0], SLOTS), np.float64)
    acc = np.diff(q, n=2, axis=0) * 1e6
    assert np.all(np.abs(acc).max(axis=0) <= CLEAN.velocity_fraction * lim.qdd_max + 1.0)
    # nearly all of the motion's power is below 5 Hz (tremor lives at 8-12 Hz); Hann window against leakage
    x = (q[:, :5] - q[:, :5].mean(0)) * np.hanning(SLOTS)[:, None]
    spec = np.abs(np.fft.rfft(x, axis=0)) ** 2
    freqs = np.fft.rfftfreq(SLOTS, d=1e-3)
    assert spec[freqs > 5.0].sum() / spec.sum() < 1e-4


def test_tremor_band_and_noise_statistics():
    """The tremor puts power in 8-12 Hz; the encoder noise and quantum are as configured."""
    cfg = SyntheticConfig(noise_rad=0.0, quantum_rad=0.0)
    key = jax.random.key(3)
    q = np.asarray(S.generate(key, SLOTS, cfg).q, np.float64)
    clean = np.asarray(S.evaluate(S.plan(jax.random.split(key)[0], SLOTS, cfg), SLOTS), np.float64)
    tremor = q - clean
    assert np.abs(tremor).max() <= cfg.tremor_rad + 1e-6
    spec = np.abs(np.fft.rfft(tremor[:, :5], axis=0)) ** 2
    freqs = np.fft.rfftfreq(SLOTS, d=1e-3)
    band = (freqs >= 7.5) & (freqs <= 12.5)
    assert spec[band].sum() / spec.sum() > 0.95

    noisy_cfg = SyntheticConfig(tremor_rad=0.0, quantum_rad=0.0, noise_rad=1e-4)
    noisy = np.asarray(S.generate(key, SLOTS, noisy_cfg).q, np.float64)
    assert np.std(noisy[:, :5] - clean[:, :5]) == pytest.approx(1e-4, rel=0.05)

    quant_cfg = SyntheticConfig(tremor_rad=0.0, noise_rad=0.0, quantum_rad=1e-3)
    quant = np.asarray(S.generate(key, SLOTS, quant_cfg).q, np.float64)
    steps = quant[:, :5] / 1e-3
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-3)


def test_deterministic_fresh_and_vmappable():
    a = S.generate(jax.random.key(5), 3000).q
    b = S.generate(jax.random.key(5), 3000).q
    c = S.generate(jax.random.key(6), 3000).q
    np.testing.assert_array_equal(a, b)
    assert np.abs(np.asarray(a) - np.asarray(c)).max() > 0.01
    keys = jax.random.split(jax.random.key(7), 3)
    batched = S.generate_batch(jax.random.key(7), 3, 3000).q
    # vmapped and single programs may round differently at a quantisation boundary: one step at most
    np.testing.assert_allclose(batched[1], S.generate(keys[1], 3000).q, atol=1.01 * SyntheticConfig().quantum_rad)


def test_all_joints_can_move():
    q = np.asarray(S.generate(jax.random.key(8), 10_000, num_moving=7).q)
    assert np.all(q.std(axis=0) > 0.01)
    lim = M.limits()
    assert np.all(q >= lim.q_min) and np.all(q <= lim.q_max)
