"""The step-wise NumPy reference (reference.Stepper) and the peers benchmark's env (experiments/peers.py).

Replaying, through the stepper, the decisions a built-in scheduler took in reference_episode must give the
same episode bit for bit; a malformed decision is refused and leaves the episode where it was. The env's
observation is held to the learner's state (policy.state_features); the env itself, when gymnasium is
installed, to reference_episode.
"""

import importlib.util

import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.config import Config, SystemConfig
from xsys_jax.learn import policy, rl
from xsys_jax.system import reference as R
from xsys_jax.system.model import NOMINAL_POSE, dh_jacobian

from conftest import load_experiment

T = 400
BASE = dict(episode_ms=float(T), w_l_ms=200.0, w_p_ms=100.0, h_ms=50.0)


def arm(T=T, amp=0.2, hz=0.9):
    t = np.arange(T)[:, None] / 1000.0
    phase = np.arange(7)
    return NOMINAL_POSE + amp * (np.sin(2 * np.pi * hz * t + phase) - np.sin(phase))


def draws(cfg, seed=0):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((T, cfg.num_joints)), rng.uniform(size=(T, cfg.num_joints))


def replay(cfg, q, zeta, u, predictor, sends, horizons):
    """The stepper driven by the per-slot ``sends``/``horizons`` of an episode: (result, reports)."""
    stepper = R.Stepper(cfg, q, zeta, u, predictor)
    reports = []
    while not stepper.done:
        obs = stepper.observation
        np.testing.assert_array_equal(obs.q, q[obs.t])
        reports.append(stepper.step(sends[obs.t].astype(bool), horizons[obs.t]))
    return stepper.result, reports


@pytest.mark.parametrize("overrides", [dict(loss_prob=0.1, delay_std_ms=2.0), dict(decide_every=3, predict_every=2)],
                         ids=["loss and jitter", "decide every 3"])
def test_replayed_decisions_give_the_same_episode(overrides):
    cfg = SystemConfig(**BASE, **overrides)
    q = arm()
    zeta, u = draws(cfg)
    ref = R.reference_episode(cfg, q, zeta, u, "linear", "deadband_linear", horizon=7, threshold=0.002)
    assert 0 < ref["packets"] < T * cfg.num_joints  # the trigger both sends and holds back
    got, reports = replay(cfg, q, zeta, u, "linear", ref["send"], ref["z"])
    assert got.keys() == ref.keys()
    for key in ref:
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    assert [r.first for r in reports] == list(range(0, T, cfg.decide_every))
    np.testing.assert_array_equal(np.concatenate([r.e for r in reports]), ref["e"])
    assert sum(r.packets for r in reports) == ref["packets"]


def test_a_malformed_action_is_refused_and_the_episode_goes_on():
    cfg = SystemConfig(**BASE)
    zeta, u = draws(cfg)
    stepper = R.Stepper(cfg, arm(), zeta, u, "hold")
    ones, z = np.ones(5, bool), np.full(5, 3)
    with pytest.raises(ValueError, match=r"slot 0: send must be \[I\] = \[5\].*got shape \(4,\)"):
        stepper.step(np.ones(4, bool), z)
    with pytest.raises(ValueError, match=r"horizon must be \[I\] = \[5\].*got shape \(5, 1\)"):
        stepper.step(ones, z[:, None])
    with pytest.raises(ValueError, match=r"horizon must be integers in 1..H = 1..50"):
        stepper.step(ones, np.full(5, 51))
    with pytest.raises(ValueError, match=r"horizon must be integers"):
        stepper.step(ones, np.full(5, 3.0))
    with pytest.raises(ValueError, match=r"send must be bools or the integers 0 and 1"):
        stepper.step(np.full(5, 2), z)
    assert stepper.observation.t == 0
    report = stepper.step(ones, z)
    assert (report.first, report.packets, stepper.observation.t) == (0, 5, 1)
    while not stepper.done:
        stepper.step(np.zeros(5, bool), z)
    assert stepper.result["packets"] == 5 and stepper.observation is None
    with pytest.raises(RuntimeError, match="the episode is over"):
        stepper.step(ones, z)


@pytest.fixture(scope="module")
def peers():
    return load_experiment("peers")


def test_env_observation_is_the_learners_state(peers):
    cfg, prog = SystemConfig(**BASE), Config().learn.program()
    q = arm(amp=0.4)
    jac = dh_jacobian(q)
    lo, hi = peers.fit_minmax(peers.raw_base(q, jac, 5))
    bounds = rl.MinMax(jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32))
    mem = peers.new_memory(q[0], 5)
    mem = peers.remember(mem, np.array([1, 1, 0, 1, 0], bool), 40, q[40], np.full(5, 9))
    mem = peers.remember(mem, np.array([1, 0, 0, 1, 1], bool), 95, q[95], np.full(5, 9))
    st = policy.SchedState(*(jnp.asarray(mem[k], jnp.int32 if k.endswith("slot") else jnp.float32)
                             for k in ("last_slot", "last_value", "horizon", "prev_slot", "prev_value")))
    for t in (95, 130, 300):
        base = peers.apply_minmax(lo, hi, peers.raw_base(q[t], jac[t], 5))
        got = peers.observation(base, jac[t], q[t], t, mem, cfg.h, prog.deviation_scale_rad, prog.init_threshold,
                                cfg.omega_pos, cfg.omega_rot)
        want = np.asarray(policy.state_features(prog, cfg, bounds, jnp.asarray(q[t], jnp.float32),
                                                jnp.asarray(jac[t], jnp.float32), jnp.int32(t), st))
        assert got.dtype == np.float32 and got.shape == want.shape == (50,)
        np.testing.assert_allclose(got[:40], want[:40], atol=1e-5, err_msg=f"t={t}")  # base and age
        np.testing.assert_allclose(got[40:], want[40:], atol=1e-4, err_msg=f"t={t}")  # the logs: float32 there


def test_decode_action_keeps_the_horizon_of_joints_that_do_not_send(peers):
    grid = np.asarray(rl.bin_to_horizon(jnp.arange(10), 10, 50))
    send, z = peers.decode_action(np.array([1, 0, 1, 0, 0, 9, 9, 0, 3, 3]), grid, np.array([7, 8, 9, 10, 11]))
    np.testing.assert_array_equal(send, [True, False, True, False, False])
    np.testing.assert_array_equal(z, [50, 8, 5, 10, 11])
    assert peers.reward(3, np.array([0.01, 0.02]), 100.0) == pytest.approx(-6.0)


def test_missing_extra_is_one_line_and_exit_code_2(peers, monkeypatch, capsys):
    monkeypatch.setattr(peers, "missing_extra", lambda: ["gymnasium", "stable_baselines3"])
    assert peers.main(["--out", "/nonexistent/never-written"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install '.[peers]'" in err and "gymnasium" in err


@pytest.mark.skipif(importlib.util.find_spec("gymnasium") is None, reason="needs the peers extra (gymnasium)")
def test_env_episode_is_reference_episode(peers):
    cfg, lam, nb = SystemConfig(**BASE, loss_prob=0.1), 50.0, 10
    q = arm()
    env = peers.ReferenceEnv(cfg, q[None], lam, nb, 0.01, 5e-3)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs) and obs.shape == (50,)
    action = np.array([1] * 5 + [4] * 5)  # every joint, bin 4 = horizon 25 slots
    total, steps, done = 0.0, 0, False
    while not done:
        obs, r, done, truncated, _ = env.step(action)
        total, steps = total + r, steps + 1
        assert not truncated
    assert steps == T and not obs.any()
    ref = env.stepper.result
    rng = np.random.default_rng(3)  # the env's draws: reset(seed=3) seeds np_random, one trajectory to pick
    rng.integers(1)
    zeta, u = rng.standard_normal((T, 5)), rng.uniform(size=(T, 5))
    want = R.reference_episode(cfg, q, zeta, u, "linear", "every_slot", horizon=25)
    np.testing.assert_array_equal(ref["e"], want["e"])
    assert total == pytest.approx(-want["packets"] - lam * want["e"].sum())
