"""The window's block means as one Pallas kernel (xsys_jax.system.window_kernel) against
reconstruction.window_means, through Pallas's interpreter on the CPU."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_pipeline import _random_rings

from xsys_jax.config import SystemConfig
from xsys_jax.system import kinematics as K, pipeline as P, prediction, reconstruction as R, scheduling as S
from xsys_jax.system import window_kernel as WK
from xsys_jax.trajectories import synthetic


def _kernel(*args):
    return WK.window_means(*args, interpret=True)


@pytest.mark.parametrize("w_l,t0,length,block,points", [
    pytest.param(200, 500, 200, 20, (-1, -2, -21, -41, -200), marks=pytest.mark.slow),  # the window is the ring
    (200, 500, 120, 20, (-1, -2, -21, -41, -120)),  # a shorter window: samples before its start count
    (200, 150, 200, 20, (-1, -7)),  # early in the episode: the window starts before slot 0
    (2000, 2500, 2000, 50, (-1, -2, -51, -2000)),  # the pipeline's layout: 40 blocks of 50 slots
], ids=["whole", "shorter", "early", "pipeline"])
def test_the_kernel_is_window_means_on_random_rings(w_l, t0, length, block, points):
    """Random rings (every packet rate, stale entries, an anchor or none): the kernel's means and values
    are window_means' to float32 rounding."""
    hist, rec, init = _random_rings(np.random.default_rng(length + t0), 24, 5, w_l, t0)
    got, want = ([np.asarray(a) for a in jax.jit(jax.vmap(lambda h, r, q, fn=fn: fn(
        h, r, jnp.int32(t0), length, q, block, points)))(hist, rec, init)] for fn in (_kernel, R.window_means))
    assert got[0].shape == (24, length // block, 5) and got[1].shape == (24, len(points), 5)
    np.testing.assert_allclose(got[0], want[0], atol=1.5e-6, rtol=1e-6)
    np.testing.assert_allclose(got[1], want[1], atol=1e-6, rtol=1e-6)
    assert np.ptp(want[0], axis=1).max() > 0.5  # the means vary along the window


def test_the_kernel_on_a_hand_worked_ring():
    """Samples on the line 0.1 * stamp at 8, 12 and 15 (8 the anchor by slot 20), extrapolated past 15:
    means of 5 slots 1.2 and 1.7, values 1.9 and 1.7 at the last and third-last slot; with no sample at
    all, the initial pose."""
    hist, rec = R.init_history(1, 10), R.init_received(1)
    for t0, stamp, value in [(9, 8, 0.8), (14, 12, 1.2), (17, 15, 1.5)]:
        st, va, m = jnp.array([[stamp]]), jnp.array([[value]]), jnp.array([[True]])
        rec = R.receive(rec, st, va, m)
        hist = R.record(hist, st, va, m, jnp.int32(t0))
    for t0 in range(18, 21):
        hist = R.record(hist, jnp.zeros((1, 1), jnp.int32), jnp.zeros((1, 1)), jnp.zeros((1, 1), bool), jnp.int32(t0))
    means, values = _kernel(hist, rec, jnp.int32(20), 10, jnp.array([0.0]), 5, (-1, -3))
    np.testing.assert_allclose(np.asarray(means[:, 0]), [1.2, 1.7], atol=1e-6)
    np.testing.assert_allclose(np.asarray(values[:, 0]), [1.9, 1.7], atol=1e-6)
    means, values = _kernel(R.init_history(1, 10), R.init_received(1), jnp.int32(20), 4, jnp.array([0.42]), 2, (-1,))
    np.testing.assert_allclose(np.asarray(means), 0.42)
    np.testing.assert_allclose(np.asarray(values), 0.42)


def test_the_kernel_refuses_what_window_means_refuses():
    hist, rec = R.init_history(2, 10), R.init_received(2)
    with pytest.raises(ValueError, match="multiple of block=3"):
        WK.window_means(hist, rec, jnp.int32(20), 10, jnp.zeros(2), 3, (-1,))
    with pytest.raises(ValueError, match=r"lie in -10..-1"):
        WK.window_means(hist, rec, jnp.int32(20), 10, jnp.zeros(2), 5, (-11,))


def test_the_kernel_lowers_for_a_gpu_as_one_triton_call():
    """Lowered for CUDA (from any machine), a batch of episodes is one Triton call, one program per joint
    and episode."""
    hist, rec, init = _random_rings(np.random.default_rng(0), 7, 5, 2000, 2500)
    fn = jax.jit(jax.vmap(lambda h, r, q: WK.window_means(h, r, jnp.int32(2500), 2000, q, 50, (-1, -2, -51, -2000),
                                                           interpret=False)))
    text = fn.trace(hist, rec, init).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("__gpu$xla.gpu.triton") == 1
    assert "grid_x = 5" in text and "grid_y = 7" in text


def test_the_pipeline_with_the_kernel(monkeypatch):
    """A predictor of the window's block means and values along an episode: the same forecasts with the
    kernel as without; ``Pipeline.build`` takes the kernel from ``window_kernel.ENABLED`` by default."""
    scfg = SystemConfig(episode_ms=600.0, w_l_ms=100.0, w_p_ms=100.0, h_ms=50.0, predict_every=50)
    probe = prediction.from_window_means(
        "probe", lambda p, m, v: jnp.broadcast_to(m[-1] + 0.5 * (v[0] - m[0]) + 0.1 * v[1], (50, m.shape[1])),
        50, 10, (-1, -37))
    q = synthetic.generate(jax.random.key(2), 600).q
    kin = K.along_trajectory(q, with_jacobian=False)
    ep = P.EpisodeParams(P.system_params(scfg), S.fixed_params(20, 3), ())
    forecasts = {}
    for on in (False, True):
        monkeypatch.setattr(WK, "ENABLED", on)
        pipe = P.Pipeline.build(scfg, probe, "periodic", num_slots=600)
        assert pipe.means_kernel == on
        forecasts[on] = np.asarray(jax.jit(lambda pipe=pipe: P.episode(pipe, ep, jax.random.key(3), q, kin,
                                                                       trace=True))()[1].forecast)
    np.testing.assert_allclose(forecasts[True], forecasts[False], atol=2e-6)
    assert np.ptp(forecasts[False][200:], axis=0).max() > 1e-2  # the forecasts move along the episode
