"""Figures (PNG). Every figure is drawn from data read back from an MCAP log, never from live state."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["trajectory_figure"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def trajectory_figure(
    joints: Mapping[str, np.ndarray],
    ee_pos: Mapping[str, np.ndarray],
    path: str | Path,
    num_joints: int = 5,
    seconds: float = 20.0,
) -> Path:
    """Joint angles and end-effector motion of several trajectories.

    Args:
      joints: name -> joint angles ``[T, 7]`` (rad) at 1 kHz.
      ee_pos: name -> flange position ``[T, 3]`` (m), same names.
      path: the PNG to write.
      num_joints: how many (scheduled) joints to draw.
      seconds: how much of each trajectory the time plots show.
    """
    plt = _pyplot()
    names = list(joints)
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5), constrained_layout=True)
    picks = [names[0], next((n for n in names if n.startswith("human")), names[-1])]
    for ax, name in zip(axes[0], picks):
        q = joints[name]
        n = min(len(q), int(seconds * 1000))
        t = np.arange(n) / 1000.0
        for j in range(num_joints):
            ax.plot(t, q[:n, j], lw=1.2, label=f"joint {j + 1}")
        ax.set(title=f"{name}: joint angles", xlabel="time (s)", ylabel="angle (rad)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=num_joints, loc="upper right")
    p = ee_pos[names[0]]
    n = min(len(p), int(seconds * 1000))
    t = np.arange(n) / 1000.0
    for k, axis in enumerate("xyz"):
        axes[1, 0].plot(t, p[:n, k], lw=1.2, label=axis)
    speed = np.linalg.norm(np.diff(p[:n], axis=0), axis=1) * 1000.0
    speed = np.convolve(speed, np.ones(20) / 20.0, mode="same")  # 20 ms moving average
    twin = axes[1, 0].twinx()
    twin.plot(t[1:], speed, color="0.55", lw=0.8)
    twin.set_ylabel("end-effector speed, 20 ms mean (m/s)", color="0.4")
    axes[1, 0].set(title=f"{names[0]}: end-effector position", xlabel="time (s)", ylabel="position (m)")
    axes[1, 0].grid(alpha=0.3)
    axes[1, 0].legend(fontsize=8, loc="upper left")
    for name in names:
        pos = ee_pos[name]
        axes[1, 1].plot(pos[:, 0], pos[:, 1], lw=0.7, alpha=0.85, label=name)
    axes[1, 1].set(title="end-effector path, top view (whole trajectories)", xlabel="x (m)", ylabel="y (m)")
    axes[1, 1].set_aspect("equal", adjustable="datalim")
    axes[1, 1].grid(alpha=0.3)
    axes[1, 1].legend(fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
