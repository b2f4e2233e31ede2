"""The task KPI (paper eq. 6), reward and cost, and the CVaR of a sample (docs/pipeline.md step 7)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

__all__ = ["pose_error", "reward", "cvar"]


def pose_error(pos, quat, pos_disp, quat_disp, omega_pos, omega_rot) -> jax.Array:
    """``e = omega_pos ||p - p_disp|| + omega_rot min(||q - q_disp||, ||q + q_disp||)`` over ``[..., 3]`` /
    ``[..., 4]``; the min makes q and -q (the same rotation) equal."""
    dp = jnp.linalg.norm(pos - pos_disp, axis=-1)
    dq = jnp.minimum(jnp.linalg.norm(quat - quat_disp, axis=-1), jnp.linalg.norm(quat + quat_disp, axis=-1))
    return omega_pos * dp + omega_rot * dq


def reward(send: jax.Array) -> jax.Array:
    """``r = 1 - sum_i x_i / I``: the load saved against sending every joint every slot."""
    return 1.0 - jnp.mean(send.astype(jnp.float32), axis=-1)


def cvar(values: jax.Array, level: float = 0.95) -> jax.Array:
    """Mean of the worst ``ceil((1 - level) N)`` of ``values [..., N]`` (the empirical CVaR)."""
    n = values.shape[-1]
    k = max(1, int(math.ceil((1.0 - level) * n - 1e-9)))
    return jnp.mean(jax.lax.top_k(values, k)[0], axis=-1)
