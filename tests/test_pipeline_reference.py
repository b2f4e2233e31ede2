"""The scanned JAX pipeline against the plain NumPy reference (xsys_jax.system.reference), slot by slot, on the
same random draws, for several configs.

Tolerances (float32 JAX vs float64 NumPy): integer traces (sends, horizons, received counts, packets)
exactly; twin angles and targets 2e-5 rad; displayed position 2e-5 m; e(t) 2e-5; summaries 1e-4
relative. Measured when written: at most ~3e-6 on every float trace.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.system import kinematics as K
from xsys_jax.system import network, pipeline as P, reconstruction as R, reference, scheduling as S
from xsys_jax.config import SystemConfig
from xsys_jax.trajectories import synthetic

T = 1200
BASE = dict(episode_ms=float(T), w_l_ms=200.0, w_p_ms=200.0, h_ms=100.0)


@pytest.fixture(scope="module")
def arm():
    return synthetic.generate(jax.random.key(21), T).q


def draws(key, n_j):
    d = jax.vmap(lambda t: network.noise(key, t, n_j))(jnp.arange(T))
    return np.asarray(d.zeta, np.float64), np.asarray(d.u, np.float64)


CASES = [
    # name, system overrides, predictor, scheduler, scheduler kwargs
    ("baseline framework", {}, "hold", "every_slot", dict(horizon=1)),
    ("no jitter, N_c 1, 1 kHz render", dict(delay_std_ms=0.0, n_c_ms=1.0, render_hz=1000.0), "hold", "every_slot", dict(horizon=1)),
    ("loss, linear, periodic", dict(loss_prob=0.2), "linear", "periodic", dict(horizon=12, period=7)),
    ("deadband, N_c 4, latency 1", dict(n_c_ms=4.0, render_latency_frames=1), "linear", "deadband", dict(horizon=8, threshold=0.004)),
    ("predictive deadband, big jitter", dict(delay_std_ms=3.0, delay_mean_ms=6.0), "linear", "deadband_linear", dict(horizon=10, threshold=0.002)),
    ("7 joints, decide/predict every 3", dict(num_joints=7, decide_every=3, predict_every=3), "linear", "every_slot", dict(horizon=20)),
]


def sched_params(name, kw):
    if name.startswith("deadband"):
        return S.deadband_params(kw["threshold"], kw["horizon"])
    return S.fixed_params(kw["horizon"], kw.get("period", 1))


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_jax_pipeline_matches_numpy_reference(case, arm):
    _, overrides, predictor, scheduler, kw = case
    cfg = SystemConfig(**BASE, **overrides)
    q = arm
    if cfg.num_joints == 7:
        q = synthetic.generate(jax.random.key(22), T, num_moving=7).q
    key = jax.random.key(5)
    pipe = P.Pipeline.build(cfg, predictor, scheduler, num_slots=T)
    ep = P.EpisodeParams(P.system_params(cfg), sched_params(scheduler, kw))
    kin = K.along_trajectory(q)
    summary, tr = jax.jit(lambda k: P.episode(pipe, ep, k, q, kin, trace=True))(key)
    zeta, u = draws(key, cfg.num_joints)
    ref = reference.reference_episode(cfg, np.asarray(q, np.float64), zeta, u, predictor, scheduler, **kw)

    np.testing.assert_array_equal(np.asarray(tr.send).astype(int), ref["send"])
    np.testing.assert_array_equal(np.asarray(tr.horizon), ref["z"])
    np.testing.assert_array_equal(np.asarray(tr.received), ref["received"])
    np.testing.assert_allclose(np.asarray(tr.theta), ref["theta"], atol=2e-5)
    np.testing.assert_allclose(np.asarray(tr.target), ref["target"], atol=2e-5)
    np.testing.assert_allclose(np.asarray(tr.forecast), ref["forecast_value"], atol=2e-5)
    np.testing.assert_allclose(np.asarray(tr.disp_pos), ref["disp_pos"], atol=2e-5)
    sign = np.sign(np.sum(np.asarray(tr.disp_quat) * ref["disp_quat"], axis=1, keepdims=True))
    np.testing.assert_allclose(np.asarray(tr.disp_quat) * sign, ref["disp_quat"], atol=2e-5)
    np.testing.assert_allclose(np.asarray(tr.e), ref["e"], atol=2e-5)
    assert int(summary.packets) == ref["packets"]
    assert float(summary.packet_rate_hz) == pytest.approx(ref["packet_rate_hz"])
    assert float(summary.mean_error) == pytest.approx(ref["mean_error"], rel=1e-4)
    assert float(summary.error_cvar) == pytest.approx(ref["error_cvar"], rel=1e-4)
    assert int(summary.clipped_delays) == ref["clipped_delays"]
    assert int(summary.overwrites) == 0


def test_window_reconstruction_matches_reference():
    """Random sends with random delays into the History ring, then the JAX window (and window_means of its
    last 40 slots) against reference.reconstruct at many slots (out-of-order arrivals, gaps, the anchor,
    extrapolation)."""
    rng = np.random.default_rng(0)
    w_l, n_j, slots = 60, 3, 400
    hist, rec = R.init_history(n_j, w_l), R.init_received(n_j)
    init = jnp.array([0.3, -0.2, 0.1])
    in_flight = []  # (arrival, joint, stamp, value)
    received = {j: [] for j in range(n_j)}
    record = jax.jit(R.record)
    receive = jax.jit(R.receive)
    window = jax.jit(R.window, static_argnums=3)
    means_of = jax.jit(lambda h, r, t, q: R.window_means(h, r, t, 40, q, 10, (-1, -2, -11, -40)))
    rate = np.array([0.5, 0.05, 0.01])  # dense, sparse, very sparse (gaps longer than the window)
    for t in range(slots):
        arriving = [p for p in in_flight if p[0] == t]
        in_flight = [p for p in in_flight if p[0] != t]
        st = np.full((n_j, 4), -1, np.int32)
        va = np.zeros((n_j, 4), np.float32)
        mask = np.zeros((n_j, 4), bool)
        counts = [0] * n_j
        for _, j, s, v in arriving:
            st[j, counts[j]], va[j, counts[j]], mask[j, counts[j]] = s, v, True
            counts[j] += 1
            received[j].append((s, float(np.float32(v))))
        rec = receive(rec, jnp.asarray(st), jnp.asarray(va), jnp.asarray(mask))
        hist = record(hist, jnp.asarray(st), jnp.asarray(va), jnp.asarray(mask), jnp.int32(t))
        if t % 7 == 3:
            got = np.asarray(window(hist, rec, jnp.int32(t), w_l, init))
            means, values = (np.asarray(a) for a in means_of(hist, rec, jnp.int32(t), init))
            for j in range(n_j):
                want = reference.reconstruct(received[j], t, w_l, float(init[j]))
                np.testing.assert_allclose(got[:, j], want, atol=1e-5, err_msg=f"t={t} joint={j}")
                np.testing.assert_allclose(means[:, j], want[w_l - 40:].reshape(4, 10).mean(axis=1), atol=1e-5)
                np.testing.assert_allclose(values[:, j], want[[-1, -2, -11, -40]], atol=1e-5)
        for j in range(n_j):
            if rng.random() < rate[j]:
                value = np.sin(0.05 * t + j) + 0.01 * rng.normal()
                in_flight.append((t + int(rng.integers(1, 4)), j, t, value))


def test_branchless_equals_conditional(arm):
    """Selecting instead of branching (the GPU default) changes no decision, and floats only by rounding
    (XLA fuses the two programs differently)."""
    cfg = SystemConfig(**BASE, n_c_ms=4.0, decide_every=3, predict_every=2, render_latency_frames=1)
    ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.003, 7))
    kin = K.along_trajectory(arm)
    out = []
    for branchless in (False, True):
        pipe = P.Pipeline.build(cfg, "linear", "deadband_linear", num_slots=T, branchless=branchless)
        out.append(jax.jit(lambda k: P.episode(pipe, ep, k, arm, kin, trace=True))(jax.random.key(2)))
    for a, b in zip(jax.tree_util.tree_leaves(out[0]), jax.tree_util.tree_leaves(out[1])):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, atol=1e-6)
        else:
            np.testing.assert_array_equal(a, b)


def test_window_predictor_in_the_pipeline_equals_the_linear_predictor(arm):
    """A window-reading predictor that continues the window's last slope must reproduce the pipeline's
    linear predictor (the reconstruction past the newest sample is that very line): the whole window
    path (History ring, anchor, reconstruction, ArrayForecast) against the two-sample path."""
    from xsys_jax.system import prediction

    cfg = SystemConfig(**BASE, loss_prob=0.1)
    ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.003, 12))
    kin = K.along_trajectory(arm, with_jacobian=False)
    win = prediction.from_window("window_linear", lambda p, w: prediction.window_linear(w, cfg.h), cfg.h)
    outs = []
    for pred in (prediction.linear(), win):
        pipe = P.Pipeline.build(cfg, pred, "deadband_linear", num_slots=T)
        outs.append(jax.jit(lambda k: P.episode(pipe, ep, k, arm, kin, trace=True))(jax.random.key(9))[1])
    np.testing.assert_allclose(np.asarray(outs[1].forecast), np.asarray(outs[0].forecast), atol=1e-4)
    np.testing.assert_allclose(np.asarray(outs[1].e), np.asarray(outs[0].e), atol=1e-4)
