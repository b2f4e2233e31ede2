"""Predictor training data: the windows the server would reconstruct, against the NumPy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.system import network, reference, scheduling as S
from xsys_jax.predictor import data as D
from xsys_jax.config import SystemConfig
from xsys_jax.trajectories import synthetic

CFG = SystemConfig(episode_ms=700.0, w_l_ms=120.0, w_p_ms=100.0, h_ms=50.0)


@pytest.fixture(scope="module")
def arm():
    return synthetic.generate(jax.random.key(3), 700).q


@pytest.mark.parametrize("name, params, kw", [
    ("periodic", S.fixed_params(1, 7), dict(period=7)),
    ("deadband_linear", S.deadband_params(0.003), dict(threshold=0.003)),
])
def test_windows_match_the_reference_reconstruction(arm, name, params, kw):
    slots = D.sample_slots(CFG, 700, 97)
    key = jax.random.key(8)
    win, packets = jax.jit(lambda: D.collect(CFG, S.get(name, 5), params, key, arm, slots))()
    d = jax.vmap(lambda t: network.noise(key, t, 5))(jnp.arange(700))
    zeta, u = np.asarray(d.zeta, np.float64), np.asarray(d.u, np.float64)
    q = np.asarray(arm, np.float64)
    for k, t0 in enumerate(slots):
        want = reference.reference_window(CFG, q, zeta, u, "hold", name, int(t0), **kw)
        np.testing.assert_allclose(np.asarray(win[k]), want, atol=1e-5, err_msg=f"t0={t0}")
    ref = reference.reference_episode(CFG, q[: int(slots.max()) + 1], zeta[: int(slots.max()) + 1],
                                      u[: int(slots.max()) + 1], "hold", name, **kw)
    np.testing.assert_array_equal(np.asarray(packets), ref["send"].sum(axis=0))


def test_futures_and_dataset_shapes(arm):
    slots = D.sample_slots(CFG, 700, 100)
    assert slots.tolist() == [120, 220, 320, 420, 520, 620]
    y = D.futures(CFG, arm, slots)
    np.testing.assert_array_equal(np.asarray(y[2, 0]), np.asarray(arm[321, :5]))
    np.testing.assert_array_equal(np.asarray(y[2, -1]), np.asarray(arm[370, :5]))
    q = jnp.stack([arm, arm[::-1]])
    data = D.build_dataset(CFG, jax.random.key(0), q, stride=100, schedules=D.SCHEDULES[:3])
    assert data.x.shape == (2 * 3 * 6, 100, 5) and data.y.shape == (2 * 3 * 6, 50, 5)
    # every slot: 5000 packets/s; periodic 5: 1000/s (over the slots simulated, 0..620)
    np.testing.assert_allclose(np.asarray(data.rate_hz[:12]), 5000.0)
    np.testing.assert_allclose(np.asarray(data.rate_hz[12:24]), 5 * np.ceil(621 / 5) / 0.621, rtol=1e-6)
