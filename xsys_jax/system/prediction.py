"""Prediction at the server (paper eq. 2): a pluggable predictor turns the receiver's state into a
forecast of the next H slots, and the control reads it at ``t1 + z_i`` (docs/pipeline.md step 2).

A :class:`Predictor` is three pure functions and a flag; the pipeline never looks inside a forecast:

* ``predict(params, received, window, t1, init) -> forecast``: ``window`` is the reconstruction
  ``[W_p, I]`` over ``[t1 - W_p, t1 - 1]`` when ``needs_window`` is set, else None (the hold and linear
  predictors need only the two newest samples, which is far cheaper per slot); for a predictor with
  ``window_means = (s, points)`` it is the pair of that window's block means ``[W_p / s, I]`` and its
  values at ``points`` ``[P, I]`` (offsets from its end), computed without making the window
  (:func:`xsys_jax.system.reconstruction.window_means`);
* ``value_at(forecast, t_abs [I]) -> [I]``: the forecast at absolute slots;
* ``velocity_at(forecast, t_abs [I], slot_s) -> [I]``: its time derivative (rad/s).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from xsys_jax.system.reconstruction import Received, extrapolate

__all__ = ["Predictor", "LineForecast", "ArrayForecast", "hold", "linear", "from_window", "from_window_means",
           "window_hold",
           "window_linear", "window_const_accel", "get"]


class Predictor(NamedTuple):
    name: str
    needs_window: bool
    predict: Callable[..., Any]
    value_at: Callable[..., jax.Array]
    velocity_at: Callable[..., jax.Array]
    init_forecast: Callable[[jax.Array], Any]
    window_means: tuple[int, tuple[int, ...]] | None = None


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


class ArrayForecast(NamedTuple):
    """A forecast as values on the slot grid. Attributes: t1 (the prediction slot, int32); values
    ``[H, I]``: ``tau_hat(t1 + 1 .. t1 + H)`` (rad)."""

    t1: jax.Array
    values: jax.Array


def _array_value(f: ArrayForecast, t_abs: jax.Array) -> jax.Array:
    h = f.values.shape[0]
    idx = jnp.clip(t_abs - f.t1 - 1, 0, h - 1)
    return jnp.take_along_axis(f.values, idx[None, :], axis=0)[0]


def _array_velocity(f: ArrayForecast, t_abs: jax.Array, slot_s: float) -> jax.Array:
    h = f.values.shape[0]
    idx = jnp.clip(t_abs - f.t1 - 1, 1, h - 2)
    lo = jnp.take_along_axis(f.values, (idx - 1)[None, :], axis=0)[0]
    hi = jnp.take_along_axis(f.values, (idx + 1)[None, :], axis=0)[0]
    return (hi - lo) / (2.0 * slot_s)


def from_window(name: str, fn, horizon: int) -> Predictor:
    """A predictor that reads the reconstructed window: ``fn(params, window [W_p, I]) -> [H, I]``."""

    def predict(params, rec, window, t1, init):
        return ArrayForecast(jnp.asarray(t1, jnp.int32), fn(params, window).astype(jnp.float32))

    def init_forecast(init):
        return ArrayForecast(jnp.zeros((), jnp.int32), jnp.broadcast_to(init[None, :], (horizon, init.shape[0])))

    return Predictor(name, True, predict, _array_value, _array_velocity, init_forecast)


def from_window_means(name: str, fn, horizon: int, block: int, points: tuple[int, ...]) -> Predictor:
    """A predictor that reads the reconstructed window's block means of ``block`` slots and its values at
    ``points``: ``fn(params, means [W_p / block, I], values [P, I]) -> [H, I]``."""
    window = from_window(name, lambda params, w: fn(params, *w), horizon)
    return window._replace(window_means=(block, tuple(points)))


# --- classical forecasts of a window (offline evaluation and window predictors) -----------------------


def window_hold(window: jax.Array, horizon: int) -> jax.Array:
    """``[W, I] -> [H, I]``: the last reconstructed value, held."""
    return jnp.broadcast_to(window[-1:, :], (horizon, window.shape[1]))


def window_linear(window: jax.Array, horizon: int) -> jax.Array:
    """Continue the slope of the last two grid slots (past the newest sample the reconstruction is
    already the line through the two newest samples, so this is the pipeline's ``linear``). The window
    ends at ``t1 - 1``, so ``tau_hat(t1 + n)`` lies ``n + 1`` slots past its end."""
    slope = window[-1] - window[-2]
    n = jnp.arange(2, horizon + 2, dtype=window.dtype)[:, None]
    return window[-1][None, :] + slope[None, :] * n


def window_const_accel(window: jax.Array, horizon: int, span: int = 50) -> jax.Array:
    """Constant-acceleration extrapolation: the parabola through three points ``span`` slots apart at the
    window's end (Newton's backward form ``x0 + n d1 / L + n (n + L) d2 / (2 L^2)`` with backward
    differences ``d1 = x0 - x1``, ``d2 = x0 - 2 x1 + x2``), ``n`` slots past the window's end
    (``n = 2 .. H + 1`` for ``t1 + 1 .. t1 + H``). The default span of 50 slots keeps tremor and
    encoder noise from dominating the second difference; the window needs ``2 span + 1`` slots."""
    if window.shape[0] < 2 * span + 1:
        raise ValueError(f"constant acceleration with span {span} needs {2 * span + 1} slots, got {window.shape[0]}")
    x0, x1, x2 = window[-1], window[-1 - span], window[-1 - 2 * span]
    v = (x0 - x1) / span
    a = (x0 - 2 * x1 + x2) / (span * span)
    n = jnp.arange(2, horizon + 2, dtype=window.dtype)[:, None]
    return x0[None, :] + v[None, :] * n + 0.5 * a[None, :] * n * (n + span)


def get(name: str) -> Predictor:
    table = {"hold": hold, "linear": linear}
    if name not in table:
        raise ValueError(f"unknown predictor {name!r}; known: {', '.join(table)}")
    return table[name]()
