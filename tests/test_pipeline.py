"""The pipeline's subsystems against hand-worked values, and the baseline framework's invariants.

The slot-by-slot comparison with the NumPy reference is in tests/test_pipeline_reference.py.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.system import kinematics as K
from xsys_jax.system import kpi, network, pipeline as P, reconstruction as R, scheduling as S, twin
from xsys_jax.config import SystemConfig
from xsys_jax.trajectories import synthetic

SHORT = dict(episode_ms=1500.0, w_l_ms=200.0, w_p_ms=200.0, h_ms=100.0)


@functools.lru_cache(maxsize=None)
def pipeline(cfg, predictor, scheduler, num_slots):
    """One Pipeline per (config, predictor, scheduler, length), so that the episodes of equal pipelines run
    one compiled program (a plug-in built twice is another object, and another program)."""
    return P.Pipeline.build(cfg, predictor, scheduler, num_slots=num_slots)


_episode = jax.jit(P.episode, static_argnums=(0, 5))  # one program per pipeline and trace; the rest traced


def run(cfg, predictor, scheduler, sp, q, key=0, trace=True, system=None):
    """An episode of ``q`` on the pipeline of ``cfg``; ``system``: the config whose physical parameters
    (:class:`~xsys_jax.system.pipeline.SystemParams`: delays, loss, gains, weights) it runs with, traced,
    so that systems differing only in those share the program (default: ``cfg``'s own)."""
    pipe = pipeline(cfg, predictor, scheduler, q.shape[0])
    ep = P.EpisodeParams(P.system_params(cfg if system is None else system), sp)
    key = key if isinstance(key, jax.Array) else jax.random.key(key)
    return _episode(pipe, ep, key, q, K.along_trajectory(q), trace)


@pytest.fixture(scope="module")
def arm():
    return synthetic.generate(jax.random.key(11), 1500).q


# --- network ---------------------------------------------------------------------------------------


def test_capacity_and_delay_rounding():
    assert network.capacity(SystemConfig()) == 17  # ceil(10 + 6 * 1) + 1
    assert network.capacity(SystemConfig(delay_std_ms=0.0)) == 11
    assert network.capacity(SystemConfig(queue_capacity=5)) == 5
    zeta = jnp.array([0.0, 0.49, 0.5, -20.0, 20.0])
    d, clipped = network.delays(jnp.float32(10.0), jnp.float32(1.0), zeta, 16)
    # floor(10 + z + 0.5): 10, 10, 11; clip to [1, 16]: 1, 16
    np.testing.assert_array_equal(d, [10, 10, 11, 1, 16])
    np.testing.assert_array_equal(clipped, [False, False, False, False, True])


def test_queue_delivers_out_of_order_and_never_overwrites():
    """Joint 0 sends at slots 0 and 1 with delays 5 and 2: the later packet arrives first."""
    q = network.init(1, 6)
    q, over0 = network.enqueue(q, jnp.int32(0), jnp.array([True]), jnp.array([0.1]), jnp.array([5]), jnp.array([False]))
    q, over1 = network.enqueue(q, jnp.int32(1), jnp.array([True]), jnp.array([0.2]), jnp.array([2]), jnp.array([False]))
    arrivals = {}
    for t in range(2, 8):
        q, got = network.deliver(q, jnp.int32(t))
        arrivals[t] = np.asarray(q.stamp[got]).tolist()
    assert arrivals == {2: [], 3: [1], 4: [], 5: [0], 6: [], 7: []}
    assert int(over0) == 0 and int(over1) == 0 and not bool(q.valid.any())


@pytest.mark.slow  # a pipeline of its own; the queue is checked by hand above
def test_no_overflow_at_every_slot_with_worst_case_delays(arm):
    """Every joint every slot, delays up to d_max: nothing is overwritten, nothing clipped silently."""
    cfg = SystemConfig(**SHORT, delay_std_ms=3.0)  # capacity ceil(10 + 18) + 1 = 29
    s, _ = run(cfg, "hold", "every_slot", S.fixed_params(1), arm, trace=False)
    assert int(s.overwrites) == 0
    assert int(s.packets) == 1500 * 5
    tight = SystemConfig(**SHORT, delay_std_ms=3.0, queue_capacity=12)  # d_max = 11 < many delays
    s2, _ = run(tight, "hold", "every_slot", S.fixed_params(1), arm, trace=False)
    assert int(s2.overwrites) == 0 and int(s2.clipped_delays) > 0  # clipped, counted, never overwritten


# --- reconstruction ------------------------------------------------------------------------------


def test_received_keeps_the_two_newest_by_stamp():
    rec = R.init_received(1)
    rec = R.receive(rec, jnp.array([[7, 3]]), jnp.array([[0.7, 0.3]]), jnp.array([[True, True]]))
    assert (int(rec.s1[0]), int(rec.s2[0])) == (7, 3)
    rec = R.receive(rec, jnp.array([[5, 9]]), jnp.array([[0.5, 0.9]]), jnp.array([[True, False]]))  # 9 masked
    assert (int(rec.s1[0]), int(rec.s2[0]), float(rec.v2[0])) == (7, 5, pytest.approx(0.5))
    assert int(rec.count[0]) == 3
    # extrapolation: slope (0.7 - 0.5) / 2 = 0.1 per slot; at 10: 0.7 + 0.3
    v, g = R.extrapolate(rec, jnp.array([10]), jnp.array([0.0]))
    np.testing.assert_allclose([v[0], g[0]], [1.0, 0.1], atol=1e-6)


def test_received_matches_a_sort_on_random_packets():
    """The two newest by stamp against a plain sort, joints with none, one and many packets arriving."""
    rng = np.random.default_rng(3)
    rec = R.init_received(5)
    every = rng.permutation(1000).astype(np.int32)  # stamps distinct per joint, arriving out of order
    for k in range(20):
        stamps = every[20 * k: 20 * (k + 1)].reshape(5, 4)
        mask = rng.random((5, 4)) < 0.4
        values = rng.normal(size=(5, 4)).astype(np.float32)
        want = []
        for i in range(5):
            pool = [(int(st), float(v)) for st, v, m in zip(stamps[i], values[i], mask[i]) if m]
            pool += [(int(rec.s1[i]), float(rec.v1[i])), (int(rec.s2[i]), float(rec.v2[i]))]
            pool = sorted((p for p in pool if p[0] >= 0), reverse=True)
            want.append(pool + [(-1, None)] * (2 - len(pool)))
        rec = R.receive(rec, jnp.asarray(stamps), jnp.asarray(values), jnp.asarray(mask))
        for i in range(5):
            assert (int(rec.s1[i]), int(rec.s2[i])) == (want[i][0][0], want[i][1][0])
            for s_k, v_k, (ws, wv) in ((rec.s1, rec.v1, want[i][0]), (rec.s2, rec.v2, want[i][1])):
                if ws >= 0:
                    assert float(v_k[i]) == pytest.approx(wv)


def test_window_by_hand():
    """W_l = 10 at t0 = 20 (grid 10..19): anchor at stamp 8 (value 0.8), samples at 12 (1.2), 15 (1.5).
    Grid 10, 11 interpolate 8 -> 12; 12..15 interpolate; 16..19 extrapolate with slope 0.1."""
    hist = R.init_history(1, 10)
    rec = R.init_received(1)
    for t0, stamp, value in [(9, 8, 0.8), (14, 12, 1.2), (17, 15, 1.5)]:
        st, va, m = jnp.array([[stamp]]), jnp.array([[value]]), jnp.array([[True]])
        rec = R.receive(rec, st, va, m)
        hist = R.record(hist, st, va, m, jnp.int32(t0))
    for t0 in range(18, 21):  # the anchor moves as slots pass (record is called every slot)
        hist = R.record(hist, jnp.zeros((1, 1), jnp.int32), jnp.zeros((1, 1)), jnp.zeros((1, 1), bool), jnp.int32(t0))
    assert int(hist.anchor_stamp[0]) == 8
    win = R.window(hist, rec, jnp.int32(20), 10, jnp.array([0.0]))
    want = 0.1 * np.arange(10, 20)  # every sample lies on the line 0.1 * stamp
    np.testing.assert_allclose(np.asarray(win[:, 0]), want, atol=1e-6)
    none = R.window(R.init_history(1, 10), R.init_received(1), jnp.int32(20), 4, jnp.array([0.42]))
    np.testing.assert_allclose(np.asarray(none), 0.42)
    # the same window's block means of 5 slots and its values at the last and third-last slot
    means, values = R.window_means(hist, rec, jnp.int32(20), 10, jnp.array([0.0]), 5, (-1, -3))
    np.testing.assert_allclose(np.asarray(means[:, 0]), [1.2, 1.7], atol=1e-6)
    np.testing.assert_allclose(np.asarray(values[:, 0]), [1.9, 1.7], atol=1e-6)
    means, values = R.window_means(R.init_history(1, 10), R.init_received(1), jnp.int32(20), 4, jnp.array([0.42]),
                                   2, (-1,))
    np.testing.assert_allclose(np.asarray(means), 0.42)
    np.testing.assert_allclose(np.asarray(values), 0.42)


def test_record_returns_its_ring_through_a_barrier():
    """record's four outputs leave through one optimisation barrier, so that a later slot's scatter can
    write the ring in place on a GPU (results/bench/ring-copies/: without it XLA copied the ring twice a
    slot in the attention rollout)."""
    hist = R.init_history(5, 20)
    jaxpr = jax.make_jaxpr(R.record)(hist, jnp.zeros((5, 3), jnp.int32), jnp.zeros((5, 3)), jnp.zeros((5, 3), bool),
                                     jnp.int32(7)).jaxpr
    last = jaxpr.eqns[-1]
    assert last.primitive.name == "optimization_barrier"
    assert list(last.outvars) == list(jaxpr.outvars)


def _random_rings(rng, n: int, joints: int, w_l: int, t0: int):
    """Rings with a packet rate from none to every slot per joint, stale entries (older stamps, not
    samples), an anchor or none, and the two newest samples to match."""
    size, grid = w_l + 1, np.arange(t0 - w_l, t0)
    got = rng.random((n, joints, w_l)) < rng.choice([0.0, 0.005, 0.05, 0.5, 1.0], (n, joints))[..., None]
    sig = (np.sin(grid / 30.0 + 6 * rng.random((n, joints, 1))) + 0.01 * rng.normal(size=(n, joints, w_l)))
    stamp, value = np.full((n, joints, size), -1, np.int32), np.zeros((n, joints, size), np.float32)
    stale = ~got & (rng.random((n, joints, w_l)) < 0.1)
    stamp[:, :, grid % size] = np.where(got, grid, np.where(stale, grid - size, -1))
    value[:, :, grid % size] = np.where(got, sig, 0.0)
    anchor = np.where(rng.random((n, joints)) < 0.6, t0 - w_l - 1 - rng.integers(0, 50, (n, joints)), -1)
    a_val = rng.normal(size=(n, joints))
    st = np.where(got, grid, -1)
    s1 = st.max(-1)
    s2 = np.where(st == s1[..., None], -1, st).max(-1)
    at = lambda s: np.where(s >= 0, np.take_along_axis(sig, np.maximum(s - grid[0], 0)[..., None], -1)[..., 0], 0.0)  # noqa: E731
    f32, i32 = (lambda a: jnp.asarray(a, jnp.float32)), (lambda a: jnp.asarray(a, jnp.int32))  # noqa: E731
    rec = R.Received(i32(np.where(s1 < 0, anchor, s1)), f32(np.where(s1 < 0, a_val, at(s1))), i32(s2), f32(at(s2)),
                     i32(np.zeros((n, joints))))
    return R.History(i32(stamp), f32(value), i32(anchor), f32(a_val)), rec, f32(rng.normal(size=(n, joints)))


@pytest.mark.parametrize("length", [200, 120])
def test_window_means_are_the_windows_block_means_and_values(length):
    """window_means against window's block means and values on random rings: every packet rate, stale
    entries, an anchor or none, a window shorter than the ring."""
    w_l, t0, block, points = 200, 500, 20, (-1, -2, -21, -41, -length)
    hist, rec, init = _random_rings(np.random.default_rng(length), 64, 5, w_l, t0)
    win = jax.vmap(lambda h, r, q: R.window(h, r, jnp.int32(t0), length, q))(hist, rec, init)
    means, values = jax.vmap(lambda h, r, q: R.window_means(h, r, jnp.int32(t0), length, q, block, points))(
        hist, rec, init)
    win = np.asarray(win, np.float64)
    want = win.reshape(64, length // block, block, 5).mean(axis=2)
    np.testing.assert_allclose(np.asarray(means), want, atol=2e-6)
    np.testing.assert_allclose(np.asarray(values), win[:, [length + p for p in points]], atol=1e-6)


# --- twin ------------------------------------------------------------------------------------------


def test_refresh_schedule_is_exact():
    mask = twin.refresh_mask(SystemConfig(), 1000)
    assert np.nonzero(mask)[0][:7].tolist() == [0, 17, 34, 50, 67, 84, 100]
    assert mask.sum() == 60  # k = 0..59 give ceil(50 k / 3) <= 984 < 1000, k = 60 gives 1000
    gaps = np.diff(np.nonzero(twin.refresh_mask(SystemConfig(), 50_000))[0])
    assert set(gaps.tolist()) == {16, 17}


def test_twin_step_response_matches_the_closed_loop_matrix():
    """A step of 0.1 rad held as the target: at control slots the twin follows x_{k+1} = A x_k."""
    kp, kd, n_c, dt = 1e4, 200.0, 2, 1e-3
    tw = twin.init(jnp.zeros((1,)))
    target = jnp.array([0.1])
    states = []
    for t in range(200):
        if t % n_c == 0:
            states.append((float(tw.theta[0]), float(tw.omega[0])))
            tw = twin.control(tw, target, jnp.zeros((1,)), kp, kd)
        tw = twin.advance(tw, dt)
    a = twin.closed_loop(kp, kd, n_c * dt)
    x = np.array([-0.1, 0.0])
    for k, (theta, omega) in enumerate(states):
        np.testing.assert_allclose([theta - 0.1, omega], x, atol=1e-5)  # float32 twin, float64 A
        x = a @ x
    assert np.max(np.abs(np.linalg.eigvals(a))) == pytest.approx(0.8540, abs=1e-4)
    settled = np.nonzero(np.abs(np.array(states)[:, 0] - 0.1) > 0.002)[0].max() * n_c
    assert 30 <= settled <= 60  # within 2 % after about 50 ms, as docs/pipeline.md says


def test_unstable_gains_are_rejected():
    from xsys_jax.config import ConfigError

    with pytest.raises(ConfigError, match="unstable"):
        SystemConfig(kp=1e6)


# --- KPI ---------------------------------------------------------------------------------------------


def test_pose_error_by_hand_and_quaternion_sign():
    p = jnp.array([0.0, 0.0, 0.0])
    q = jnp.array([1.0, 0.0, 0.0, 0.0])
    # 3-4-5 triangle: position error 0.05 m; quaternion distance to -q is 0
    e = kpi.pose_error(p, q, jnp.array([0.03, 0.04, 0.0]), -q, 0.5, 0.5)
    assert float(e) == pytest.approx(0.025)
    half = jnp.array([np.cos(0.05), np.sin(0.05), 0.0, 0.0])  # 0.1 rad about x
    e2 = kpi.pose_error(p, q, p, half, 0.5, 0.5)
    assert float(e2) == pytest.approx(0.5 * np.sqrt((1 - np.cos(0.05)) ** 2 + np.sin(0.05) ** 2), rel=1e-5)
    assert float(kpi.cvar(jnp.arange(100.0), 0.95)) == pytest.approx(97.0)  # mean of 95..99
    np.testing.assert_allclose(kpi.reward(jnp.array([True, False, False, False, True])), 0.6)


# --- the baseline framework --------------------------------------------------------------------------


def test_baseline_framework_sends_5000_per_second_and_lags_by_the_delay(arm):
    """Every joint every slot, no prediction: exactly I * 1000 packets/s; with a constant 10-slot delay
    the twin's target at t is exactly the real angle at t - 10, and the error grows with the delay."""
    # a ring of 31 slots holds the 30-slot delay below too (no delay is clipped): the mean delay is a traced
    # SystemParams leaf, so the three delays run one program
    cfg = SystemConfig(**SHORT, delay_std_ms=0.0, n_c_ms=1.0, render_hz=1000.0, queue_capacity=31)
    s, tr = run(cfg, "hold", "every_slot", S.fixed_params(1), arm)
    assert int(s.packets) == 5 * 1500 and float(s.packet_rate_hz) == 5000.0
    assert float(s.mean_reward) == 0.0
    np.testing.assert_array_equal(np.asarray(tr.target[10:]), np.asarray(arm[:-10, :5]))
    np.testing.assert_array_equal(np.asarray(tr.received[:, 0]), np.clip(np.arange(1500) - 9, 0, None))
    s1, _ = run(cfg, "hold", "every_slot", S.fixed_params(1), arm, system=cfg.replace(delay_mean_ms=1.0))
    s30, _ = run(cfg, "hold", "every_slot", S.fixed_params(1), arm, system=cfg.replace(delay_mean_ms=30.0))
    assert int(s1.clipped_delays) == int(s30.clipped_delays) == 0
    assert float(s1.mean_error) < float(s.mean_error) < float(s30.mean_error)
    # the default system (Gaussian delay, 60 Hz): the same 5000/s (the loss test's program below)
    d, _ = run(SystemConfig(**SHORT), "hold", "every_slot", S.fixed_params(1), arm)
    assert float(d.packet_rate_hz) == 5000.0


def test_the_displayed_pose_is_the_kinematics_of_each_slots_configuration(arm):
    """observe runs the kinematics only at the first slot and the refresh slots (61 of the 1,000 slots of
    a chunk at 60 Hz and 1 kHz: ceil(1000 / 16.67) refreshes and the first slot); every slot's displayed
    pose and pose error are still those of the configuration it shows (the baseline test's program)."""
    cfg = SystemConfig(**SHORT)
    assert P._shown_slots(pipeline(cfg, "hold", "every_slot", 1500), 1000) == 61
    assert P._shown_slots(pipeline(cfg.replace(render_hz=1000.0), "hold", "every_slot", 1500), 1000) == 1000
    _, tr = run(cfg, "hold", "every_slot", S.fixed_params(1), arm)
    shown = np.asarray(tr.shown)
    assert 80 <= len(np.unique(shown[:, 0])) <= 91  # it moves: a new configuration at most every refresh
    full = jax.jit(K.ee_pose)(tr.shown)  # every slot's own kinematics
    np.testing.assert_allclose(np.asarray(tr.disp_pos), np.asarray(full.pos), atol=1e-6)
    np.testing.assert_allclose(np.asarray(tr.disp_quat), np.asarray(full.quat), atol=1e-6)
    real = K.along_trajectory(arm)
    sp = P.system_params(cfg)
    e = kpi.pose_error(real.pos, real.quat, full.pos, full.quat, sp.omega_pos, sp.omega_rot)
    np.testing.assert_allclose(np.asarray(tr.e), np.asarray(e), atol=1e-6)


def test_a_still_arm_has_zero_error():
    q = jnp.broadcast_to(jnp.asarray(synthetic.panda.NOMINAL_POSE, jnp.float32), (1500, 7))
    s, tr = run(SystemConfig(**SHORT), "linear", "every_slot", S.fixed_params(5), q)
    assert float(jnp.max(tr.e)) < 1e-6


def test_schedulers_send_what_they_promise(arm):
    cfg = SystemConfig(**SHORT)
    _, tr = run(cfg, "hold", "periodic", S.fixed_params(1, 20), arm)
    sends = np.asarray(tr.send)
    assert np.array_equal(np.nonzero(sends[:, 0])[0], np.arange(0, 1500, 20)) and np.all(sends.all(1) == sends.any(1))
    _, tr = run(cfg, "linear", "deadband", S.deadband_params(0.02, 10), arm)
    sends = np.asarray(tr.send)
    q = np.asarray(arm[:, :5], np.float64)
    last = q[0].copy()
    for t in range(1500):  # the deadband rule, replayed in NumPy
        want = np.abs(q[t] - last) >= np.float32(0.02)
        assert np.array_equal(sends[t], want), t
        last = np.where(want, q[t], last)
    assert np.all(np.asarray(tr.horizon) == 10)


def test_decide_every_sends_only_at_decision_slots(arm):
    cfg = SystemConfig(**SHORT, decide_every=4)
    s, tr = run(cfg, "hold", "every_slot", S.fixed_params(1), arm)
    assert np.array_equal(np.nonzero(np.asarray(tr.send)[:, 0])[0], np.arange(0, 1500, 4))
    assert float(s.packet_rate_hz) == 1250.0


def test_loss_drops_the_drawn_packets(arm):
    cfg = SystemConfig(**SHORT)  # the loss probability is a traced SystemParams leaf: the default system's program
    s, tr = run(cfg, "hold", "every_slot", S.fixed_params(1), arm, key=3, system=cfg.replace(loss_prob=0.3))
    draws = jax.vmap(lambda t: network.noise(jax.random.key(3), t, 5).u)(jnp.arange(1500))
    expected_received = int(np.sum(np.asarray(draws) >= 0.3))
    # packets still in flight at the end are not received yet: at most d_max per joint
    got = int(np.asarray(tr.received)[-1].sum())
    assert expected_received - 5 * 16 <= got <= expected_received
    assert int(s.packets) == 7500  # sent, lost or not


def test_vmap_over_episodes_and_parameters(arm):
    """A batch of episodes and a sweep of the deadband threshold in one program equal the single runs (those
    of the schedulers test's program: the threshold and the key are traced)."""
    cfg = SystemConfig(**SHORT)
    pipe = pipeline(cfg, "linear", "deadband", 1500)
    kin = K.along_trajectory(arm)
    thresholds = jnp.array([0.005, 0.01, 0.05])
    keys = jax.random.split(jax.random.key(0), 3)

    def one(th, key):
        ep = P.EpisodeParams(P.system_params(cfg), S.DeadbandParams(jnp.int32(10), th))
        return P.episode(pipe, ep, key, arm, kin)[0]

    batched = jax.jit(jax.vmap(one))(thresholds, keys)
    for i, th in enumerate([0.005, 0.01, 0.05]):
        single, _ = run(cfg, "linear", "deadband", S.deadband_params(th, 10), arm, key=keys[i])
        assert int(batched.packets[i]) == int(single.packets)
        np.testing.assert_allclose(batched.mean_error[i], single.mean_error, rtol=1e-5)
    assert int(batched.packets[0]) > int(batched.packets[1]) > int(batched.packets[2])


def test_predictive_deadband_by_hand():
    """A ramp of 0.001 rad/slot on joint 1, delta 0.0045. Nothing sent yet: the guess is q0 = 0, first
    exceeded at t = 5 (0.005). Then the guess holds 0.005 until t = 10 (0.010 - 0.005 >= 0.0045).
    From then on the line through (5, 0.005) and (10, 0.010) is the ramp itself: no more sends."""
    sched = S.deadband_linear(1)
    params = S.deadband_params(0.0045)
    q0 = jnp.zeros(7)
    state = sched.init(params, q0)
    sent = []
    for t in range(40):
        obs = S.Observation(jnp.int32(t), q0.at[0].set(0.001 * t), jnp.zeros((6, 7)))
        action, state = sched.act(params, state, obs, None)
        if bool(action.send[0]):
            sent.append(t)
    assert sent == [5, 10]


@pytest.mark.slow  # MJX compiles slowly on a CPU; the plug-in choice is tested in tests/test_twin_plug.py
def test_rigid_body_twin_tracks_like_the_double_integrator():
    """The MJX twin under computed-torque PD: a 0.1 rad step on joint 1 follows the double integrator
    within 2 % of the step, converges to it, and gravity is compensated (the wrist does not sag)."""
    q0 = jnp.asarray(synthetic.panda.NOMINAL_POSE, jnp.float32)
    rigid, di = twin.rigid_init(q0, 5), twin.init(q0[:5])
    target = q0[:5].at[0].add(0.1)
    ctrl = jax.jit(lambda tw: twin.rigid_control(tw, target, jnp.zeros(5), q0, 1e4, 200.0, 1e-3))
    adv = jax.jit(lambda tw: twin.rigid_advance(tw, 1e-3))
    worst = 0.0
    for k in range(120):
        if k % 2 == 0:
            rigid, di = ctrl(rigid), twin.control(di, target, jnp.zeros(5), 1e4, 200.0)
        rigid, di = adv(rigid), twin.advance(di, 1e-3)
        worst = max(worst, float(jnp.max(jnp.abs(rigid.qpos[:5] - di.theta))))
    assert worst < 0.002
    np.testing.assert_allclose(rigid.qpos[:5], target, atol=2e-3)
    np.testing.assert_allclose(rigid.qpos[5:], q0[5:], atol=1e-5)


@pytest.mark.slow
def test_pipeline_with_rigid_body_twin(arm):
    cfg = SystemConfig(**SHORT)
    s_di, _ = run(cfg, "linear", "every_slot", S.fixed_params(10), arm, trace=False)
    s_mjx, _ = run(cfg.replace(twin_model="mjx"), "linear", "every_slot", S.fixed_params(10), arm, trace=False)
    assert float(s_mjx.packet_rate_hz) == 5000.0
    assert abs(float(s_mjx.mean_error) - float(s_di.mean_error)) < 0.2 * float(s_di.mean_error)


def test_rollout_in_segments_equals_the_whole_episode(arm):
    """RL rolls the pipeline out in segments; three segments carried over give the whole episode."""
    cfg = SystemConfig(**SHORT)
    pipe = P.Pipeline.build(cfg, "linear", "deadband_linear", num_slots=1500)
    ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.003, 10))
    kin = K.along_trajectory(arm, with_jacobian=False)
    key = jax.random.key(4)
    whole, tr = jax.jit(lambda: P.episode(pipe, ep, key, arm, kin, trace=True))()
    carry, errors = _in_three_segments(pipe, ep, key, arm, kin)
    np.testing.assert_allclose(errors, np.asarray(tr.e), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(carry.packets), np.asarray(whole.packets_per_joint))


def _in_three_segments(pipe, ep, key, arm, kin, aligned=False):
    """Roll ``arm`` out in three segments of 500 slots, carried over: (final carry, e(t) [T]). Equal
    lengths, so that one compiled segment serves all three (the segment's start is traced)."""
    @jax.jit
    def seg(c, start):  # the segment's inputs made in the same program
        window = jax.tree_util.tree_map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, 500), (arm, kin))
        return P.rollout(pipe, ep, arm[0], c, P.slot_inputs(pipe, *window, key, start), aligned)

    carry = P.init_carry(pipe, ep, arm[0])
    errors = []
    for start in (0, 500, 1000):
        carry, out = seg(carry, jnp.asarray(start, jnp.int32))
        errors.append(np.asarray(out.e))
    return carry, np.concatenate(errors)


def test_the_slot_scan_is_unrolled_on_a_gpu_alone():
    """By default the slot scan runs ``GPU_UNROLL`` slots per loop iteration on a GPU and one on the CPU;
    an unroll asked for is kept."""
    on_gpu = jax.default_backend() in ("gpu", "cuda", "rocm")
    cfg = SystemConfig(**SHORT)
    assert P.GPU_UNROLL > 1
    assert P.Pipeline.build(cfg, "linear", "deadband_linear").unroll == (P.GPU_UNROLL if on_gpu else 1)
    assert P.Pipeline.build(cfg, "linear", "deadband_linear", unroll=3).unroll == 3


@pytest.mark.slow  # two compiles of its own; the unrolled scan is the GPU's (make test-all runs it there)
def test_the_unrolled_slot_scan_equals_the_plain_one(arm):
    """Unrolled (``GPU_UNROLL`` slots per loop iteration), an episode sends the same packets with the same
    errors as with one slot per iteration."""
    cfg = SystemConfig(**SHORT)
    ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.003, 10))
    kin = K.along_trajectory(arm, with_jacobian=False)
    key = jax.random.key(4)
    out = []
    for unroll in (1, P.GPU_UNROLL):
        pipe = P.Pipeline.build(cfg, "linear", "deadband_linear", num_slots=601, unroll=unroll)
        q, k = arm[:601], jax.tree_util.tree_map(lambda a: a[:601], kin)  # not a multiple of the unroll
        out.append(jax.jit(lambda: P.episode(pipe, ep, key, q, k, trace=True))())
    (s1, t1), (s4, t4) = out
    np.testing.assert_array_equal(np.asarray(t4.send), np.asarray(t1.send))
    np.testing.assert_allclose(np.asarray(t4.e), np.asarray(t1.e), atol=1e-7)
    assert int(s1.packets) > 10


@pytest.mark.slow  # the NumPy reference's "predict every 3" case runs the block scan (tests/test_pipeline_reference.py)
def test_block_scan_over_prediction_slots_equals_the_per_slot_scan(arm, branchless=False):
    """predict_every = 10: the episode scans blocks of 10 slots, predicting at each block's first slot
    (static); the per-slot scan decides each slot with lax.cond (the select path equals the cond path:
    tests/test_pipeline_reference.py). Same sends, same errors; segments rolled out aligned give the
    same again."""
    cfg = SystemConfig(**SHORT, predict_every=10)
    pipe = P.Pipeline.build(cfg, "linear", "deadband_linear", num_slots=1500, branchless=branchless)
    ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.003, 10))
    kin = K.along_trajectory(arm, with_jacobian=False)
    key = jax.random.key(4)
    blocks, tr = jax.jit(lambda: P.episode(pipe, ep, key, arm, kin, trace=True))()

    def per_slot():
        carry = P.init_carry(pipe, ep, arm[0])
        body = lambda c, x, p: P.step(pipe, ep, arm[0], c, x, p)  # noqa: E731
        inputs = P.slot_inputs(pipe, arm, kin, key)
        carry, out = P.scan_slots(pipe, body, carry, inputs, aligned=False)
        return carry, P.observe(pipe, ep, inputs, out)

    carry, ref = jax.jit(per_slot)()
    np.testing.assert_array_equal(np.asarray(tr.send), np.asarray(ref.send))
    # the select computes the same floats in another fusion: rounding apart
    np.testing.assert_allclose(np.asarray(tr.e), np.asarray(ref.e), atol=1e-6 if branchless else 1e-7)
    np.testing.assert_array_equal(np.asarray(blocks.packets_per_joint), np.asarray(carry.packets))
    assert int(blocks.packets) > 10  # the deadband sent, so the forecasts mattered

    _, errors = _in_three_segments(pipe, ep, key, arm, kin, aligned=True)
    np.testing.assert_allclose(errors, np.asarray(tr.e), atol=1e-7)


def test_window_forecasts_by_hand():
    """Window [t1 - W, t1 - 1]; tau_hat(t1 + n) lies n + 1 slots past its end. A quadratic
    x(s) = 0.5 + 0.01 s + 0.001 s^2 is continued exactly by constant acceleration, a line by linear."""
    from xsys_jax.system import prediction

    s = jnp.arange(-50, 0, dtype=jnp.float32)  # window slots relative to t1: -50 .. -1
    quad = (0.5 + 0.01 * s + 0.001 * s * s)[:, None]
    n = jnp.arange(1, 21, dtype=jnp.float32)
    want = (0.5 + 0.01 * n + 0.001 * n * n)[:, None]
    np.testing.assert_allclose(prediction.window_const_accel(quad, 20, span=10), want, atol=1e-5)
    line = (0.2 - 0.003 * s)[:, None]
    np.testing.assert_allclose(prediction.window_linear(line, 20), (0.2 - 0.003 * n)[:, None], atol=1e-6)
    np.testing.assert_allclose(prediction.window_hold(line, 20), np.full((20, 1), 0.2 + 0.003), atol=1e-6)
