"""Offline forecaster evaluation: errors by horizon against hand-worked values."""

import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.system import kinematics as K, model as M
from xsys_jax.predictor import evaluate as E


def test_errors_by_horizon_by_hand():
    rng = np.random.default_rng(0)
    y = jnp.asarray(M.NOMINAL_POSE[:5] + 0.1 * rng.normal(size=(6, 50, 5)), jnp.float32)
    pred = y.at[:, :, 0].add(0.1)  # joint 1 off by 0.1 rad everywhere
    out = E.errors_by_horizon(pred, y, horizons_ms=(10, 50))
    np.testing.assert_allclose(out["mse"], [0.01 / 5, 0.01 / 5], rtol=1e-4)
    full = lambda a: jnp.concatenate([a, jnp.broadcast_to(jnp.asarray(M.NOMINAL_POSE[5:], jnp.float32), a.shape[:-1] + (2,))], -1)
    want = np.linalg.norm(np.asarray(K.ee_pose(full(pred[:, 9])).pos - K.ee_pose(full(y[:, 9])).pos), axis=-1).mean()
    assert out["ee_error_m"][0] == pytest.approx(want, rel=1e-5)
    assert np.all(out["ee_error_m"] > 0)
    with pytest.raises(ValueError, match="past the forecast"):
        E.errors_by_horizon(pred, y, horizons_ms=(100,))


def test_classical_forecasters_on_a_ramp():
    """On a ramp, linear and constant acceleration are exact and hold lags by the slope times n + 1."""
    s = jnp.arange(-200, 0, dtype=jnp.float32)
    x = jnp.stack([0.002 * s, -0.001 * s], axis=1)[None]  # [1, 200, 2]
    n = jnp.arange(1, 31, dtype=jnp.float32)
    y = jnp.stack([0.002 * n, -0.001 * n], axis=1)[None]
    for name, fn in E.CLASSICAL(30).items():
        pred = E.forecast_all(fn, x)
        err = float(jnp.max(jnp.abs(pred - y)))
        if name == "hold":
            assert err == pytest.approx(0.002 * 31, rel=1e-4)
        else:
            assert err < 1e-5, name
