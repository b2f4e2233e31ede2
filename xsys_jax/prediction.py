"""Prediction at the server (paper eq. 2): a pluggable predictor turns the receiver's state into a
forecast of the next H slots, and the control reads it at ``t1 + z_i`` (docs/pipeline.md step 2).

A :class:`Predictor` is three pure functions and a flag; the pipeline never looks inside a forecast:

* ``predict(params, received, window, t1, init) -> forecast``: ``window`` is the reconstruction
  ``[W_p, I]`` over ``[t1 - W_p, t1 - 1]`` when ``needs_window`` is set, else None (the hold and linear
  predictors need only the two newest samples, which is far cheaper per slot);
* ``value_at(forecast, t_abs [I]) -> [I]``: the forecast at absolute slots;
* ``velocity_at(forecast, t_abs [I], slot_s) -> [I]``: its time derivative (rad/s).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from xsys_jax.reconstruction import Received, extrapolate

__all__ = ["Predictor", "LineForecast", "hold", "linear", "get"]


class Predictor(NamedTuple):
    name: str
    needs_window: bool
    predict: Callable[..., Any]
    value_at: Callable[..., jax.Array]
    velocity_at: Callable[..., jax.Array]
    init_forecast: Callable[[jax.Array], Any]


class LineForecast(NamedTuple):
    """``tau_hat(t) = base + slope * (t - origin)`` per joint. Attributes: base ``[I]`` (rad), origin
    ``[I]`` (slot, float), slope ``[I]`` (rad per slot)."""

    base: jax.Array
    origin: jax.Array
    slope: jax.Array


def _line_value(f: LineForecast, t_abs: jax.Array) -> jax.Array:
    return f.base + f.slope * (t_abs.astype(f.base.dtype) - f.origin)


def _line_velocity(f: LineForecast, t_abs: jax.Array, slot_s: float) -> jax.Array:
    return f.slope / slot_s


def _line_init(init: jax.Array) -> LineForecast:
    z = jnp.zeros_like(init)
    return LineForecast(init, z, z)


def _hold_predict(params, rec: Received, window, t1, init) -> LineForecast:
    value = jnp.where(rec.s1 >= 0, rec.v1, init)
    return LineForecast(value, jnp.zeros_like(value), jnp.zeros_like(value))


def _linear_predict(params, rec: Received, window, t1, init) -> LineForecast:
    value, slope = extrapolate(rec, jnp.maximum(rec.s1, 0), init)
    return LineForecast(value, jnp.maximum(rec.s1, 0).astype(value.dtype), slope)


def hold() -> Predictor:
    """The newest received sample, held (the paper's baseline framework: no prediction)."""
    return Predictor("hold", False, _hold_predict, _line_value, lambda f, t, dt: jnp.zeros_like(f.base), _line_init)


def linear() -> Predictor:
    """Linear extrapolation through the two newest received samples."""
    return Predictor("linear", False, _linear_predict, _line_value, _line_velocity, _line_init)


def get(name: str) -> Predictor:
    table = {"hold": hold, "linear": linear}
    if name not in table:
        raise ValueError(f"unknown predictor {name!r}; known: {', '.join(table)}")
    return table[name]()
