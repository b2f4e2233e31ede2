"""Offline evaluation of forecasters on (window -> future) pairs: MSE and mean end-effector position error
against the horizon (docs/design.md section 7).

A forecaster is ``fn(window [W_p, I]) -> [H, I]`` (rad); :data:`CLASSICAL` holds the obvious ones
(hold, linear extrapolation, constant acceleration). The end-effector error puts the forecast joints
into the Panda with the unscheduled joints at the nominal pose (where every shipped source keeps them)
and compares flange positions with those of the true future.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.system import kinematics, model as panda, prediction

__all__ = ["CLASSICAL", "HORIZONS_MS", "forecast_all", "errors_by_horizon"]

HORIZONS_MS = (10, 20, 50, 100, 200, 300, 400, 500)


def _classical(h: int) -> dict[str, Callable[[jax.Array], jax.Array]]:
    return {
        "hold": lambda w: prediction.window_hold(w, h),
        "linear": lambda w: prediction.window_linear(w, h),
        "const_accel": lambda w: prediction.window_const_accel(w, h),
    }


CLASSICAL = _classical


def forecast_all(fn: Callable[[jax.Array], jax.Array], x: jax.Array, batch: int = 256) -> jax.Array:
    """``fn`` over windows ``x [N, W_p, I]`` in batches (bounded memory): ``[N, H, I]``."""
    run = jax.jit(jax.vmap(fn))
    outs = [run(x[i : i + batch]) for i in range(0, x.shape[0], batch)]
    return jnp.concatenate(outs, axis=0)


def errors_by_horizon(pred: jax.Array, y: jax.Array, horizons_ms=HORIZONS_MS, slot_ms: float = 1.0,
                      backend: str | None = None) -> dict[str, np.ndarray]:
    """MSE (rad^2, over joints and samples) and mean flange position error (m) at each horizon.

    ``pred``, ``y``: ``[N, H, I]``; horizon ``h`` ms is forecast index ``h / slot_ms - 1``."""
    idx = np.array([int(round(h / slot_ms)) - 1 for h in horizons_ms])
    if idx.max() >= y.shape[1]:
        raise ValueError(f"horizon {max(horizons_ms)} ms is past the forecast's {y.shape[1]} slots")
    p, t = pred[:, idx, :], y[:, idx, :]
    mse = np.asarray(jnp.mean((p - t) ** 2, axis=(0, 2)))
    n_j = y.shape[2]
    rest = jnp.asarray(panda.NOMINAL_POSE[n_j:], jnp.float32)

    def full(a):
        return jnp.concatenate([a, jnp.broadcast_to(rest, a.shape[:-1] + rest.shape)], axis=-1)

    pos_p = kinematics.ee_pose(full(p), backend=backend).pos
    pos_t = kinematics.ee_pose(full(t), backend=backend).pos
    ee = np.asarray(jnp.mean(jnp.linalg.norm(pos_p - pos_t, axis=-1), axis=0))
    return {"horizon_ms": np.asarray(horizons_ms), "mse": mse, "ee_error_m": ee}
