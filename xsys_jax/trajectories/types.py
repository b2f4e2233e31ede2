"""The one trajectory type every source produces, and the resampling shared by the file sources."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from xsys_jax.system import model as panda

__all__ = ["RATE_HZ", "Trajectory", "resample_linear", "resample_cubic", "limit_violations"]

RATE_HZ = 1000.0  # one sample per slot (t_s = 1 ms)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Joint angles of the real arm, sampled every slot.

    A pytree: ``q`` is the only array leaf, so a batch of trajectories (from ``vmap`` of a generator,
    or stacked) is the same type with leading batch axes on ``q``.

    Attributes:
      q: joint angles ``[..., T, 7]`` (rad) at :data:`RATE_HZ` (sample k is at k ms); all seven Panda
        joints, the unscheduled ones included.
      source: "synthetic", "human", "csv", "npy" or "mcap".
      name: where it came from (a seed, a participant and trial, a file path).
    """

    q: jax.Array
    source: str = dataclasses.field(default="", metadata=dict(static=True))
    name: str = dataclasses.field(default="", metadata=dict(static=True))

    @property
    def num_slots(self) -> int:
        return self.q.shape[-2]

    @property
    def duration_s(self) -> float:
        return self.num_slots / RATE_HZ

    def window(self, start: int, length: int) -> "Trajectory":
        """Slots ``[start, start + length)`` (a Python slice; for episodes cut from a long recording)."""
        if start < 0 or start + length > self.num_slots:
            raise ValueError(f"window [{start}, {start + length}) outside the {self.num_slots} slots of {self.name!r}")
        return dataclasses.replace(self, q=self.q[..., start : start + length, :])


def _uniform_grid(t: np.ndarray, rate_hz: float) -> np.ndarray:
    n = int(np.floor((t[-1] - t[0]) * rate_hz + 1e-3)) + 1  # 1e-3 of a sample: epoch stamps in float64
    return t[0] + np.arange(n) / rate_hz


def resample_linear(t: np.ndarray, q: np.ndarray, rate_hz: float = RATE_HZ) -> np.ndarray:
    """Linear interpolation of samples ``q [N, J]`` at strictly increasing times ``t [N]`` (s) onto a
    uniform grid from ``t[0]`` at ``rate_hz``. Returns ``[M, J]``."""
    grid = _uniform_grid(t, rate_hz)
    return np.stack([np.interp(grid, t, q[:, j]) for j in range(q.shape[1])], axis=1)


def resample_cubic(t: np.ndarray, q: np.ndarray, rate_hz: float = RATE_HZ) -> np.ndarray:
    """Cubic Hermite (Catmull-Rom tangents) interpolation onto a uniform grid: C1-continuous, exact at
    the samples, no overshoot beyond what the data's own curvature implies. ``q [N, J]`` -> ``[M, J]``."""
    t = np.asarray(t, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if len(t) < 3:
        return resample_linear(t, q, rate_hz)
    grid = _uniform_grid(t, rate_hz)
    # Tangents: centred differences inside, one-sided at the ends (non-uniform spacing allowed).
    m = np.empty_like(q)
    m[1:-1] = (q[2:] - q[:-2]) / (t[2:] - t[:-2])[:, None]
    m[0] = (q[1] - q[0]) / (t[1] - t[0])
    m[-1] = (q[-1] - q[-2]) / (t[-1] - t[-2])
    k = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 2)
    h = (t[k + 1] - t[k])[:, None]
    s = ((grid - t[k])[:, None]) / h
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * q[k] + h10 * h * m[k] + h01 * q[k + 1] + h11 * h * m[k + 1]


def limit_violations(q: np.ndarray, joints: np.ndarray | None = None, tol: float = 1e-6):
    """Indices ``(rows, joints)`` where ``q [N, J]`` leaves the Panda's position limits.

    ``joints`` gives the Panda joint index (0..6) of each column; default 0..J-1.
    """
    lim = panda.limits()
    joints = np.arange(q.shape[1]) if joints is None else np.asarray(joints)
    lo = lim.q_min[joints] - tol
    hi = lim.q_max[joints] + tol
    bad = (q < lo) | (q > hi)
    return np.nonzero(bad)
