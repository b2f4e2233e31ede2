"""Trajectory sources of the real arm (docs/design.md section 6), all producing :class:`Trajectory`."""

from xsys_jax.trajectories.types import RATE_HZ, Trajectory, limit_violations, resample_cubic, resample_linear

__all__ = ["RATE_HZ", "Trajectory", "limit_violations", "resample_cubic", "resample_linear"]
