"""Figures (PNG). Every figure is drawn from data read back from an MCAP log, never from live state."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["trajectory_figure", "episodes_figure", "seed_curves", "training_curves", "ccdf", "local_rate",
           "ccdf_figure", "shaded_joints_figure"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    return _save(plt, fig, path)


def episodes_figure(traces: Mapping[str, Mapping[str, np.ndarray]], summaries: Mapping[str, Mapping], path,
                    window_s: tuple[float, float] = (10.0, 16.0), slot_s: float = 1e-3) -> Path:
    """Real against displayed end-effector trajectory and e(t), for several episodes side by side.

    Args:
      traces: name -> arrays read back from the log (slot, e, real_pos, disp_pos, send).
      summaries: name -> the /eval message (packet_rate_hz, mean_error, error_cvar).
      window_s: the time window of the trajectory panels (s).
    """
    plt = _pyplot()
    names = list(traces)
    fig, axes = plt.subplots(3, len(names), figsize=(6.5 * len(names), 10), constrained_layout=True, squeeze=False)
    for col, name in enumerate(names):
        tr, sm = traces[name], summaries[name]
        t = tr["slot"] * slot_s
        sel = (t >= window_s[0]) & (t < window_s[1])
        ax = axes[0, col]
        for k, axis in enumerate("xyz"):
            ax.plot(t[sel], tr["real_pos"][sel, k], color=f"C{k}", lw=1.6, label=f"real {axis}")
            ax.plot(t[sel], tr["disp_pos"][sel, k], color=f"C{k}", lw=1.0, ls="--", label=f"displayed {axis}")
        ax.set(title=f"{name}\n{sm['packet_rate_hz']:.1f} packets/s, mean e {sm['mean_error']:.4f}, "
                     f"CVaR of e(t) {sm['error_cvar']:.4f}", xlabel="time (s)", ylabel="end-effector position (m)")
        ax.legend(fontsize=7, ncol=3)
        ax.grid(alpha=0.3)
        ax = axes[1, col]
        gap = np.linalg.norm(tr["real_pos"] - tr["disp_pos"], axis=1) * 1000.0
        ax.plot(t[sel], gap[sel], color="C3", lw=1.0)
        win = max(1, int(round(0.1 / slot_s)))  # packets per second over a sliding 100 ms
        rate = np.convolve(tr["send"].sum(axis=1).astype(float), np.ones(win) / (win * slot_s), mode="same")
        ax2 = ax.twinx()
        ax2.plot(t[sel], rate[sel], color="0.45", lw=1.0)
        ax2.set_ylabel("packet rate, 100 ms window (1/s)", color="0.4")
        ax2.set_ylim(bottom=0)
        ax.set(xlabel="time (s)", ylabel="position gap real - displayed (mm)",
               title="position gap (red) and packet rate (grey)")
        ax.grid(alpha=0.3)
        ax = axes[2, col]
        ax.plot(t, tr["e"], lw=0.5, color="C0")
        ax.axhline(sm["error_cvar"], color="C3", ls="--", lw=1, label="CVaR$_{0.95}$")
        ax.axhline(sm["mean_error"], color="k", ls=":", lw=1, label="mean")
        ax.set(xlabel="time (s)", ylabel="e(t)", title="modelling error over the episode", yscale="log")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    ymax = max(ax.get_ylim()[1] for ax in axes[2])
    ymin = min(ax.get_ylim()[0] for ax in axes[2])
    for ax in axes[2]:
        ax.set_ylim(max(ymin, 1e-5), ymax)
    return _save(plt, fig, path)


def seed_curves(runs: Mapping[str, "object"], field: str, topic: str = "/train/episodes"):
    """``(episodes [N], values [S, N])`` of one field over the seeds' runs (truncated to the shortest)."""
    tables = [r.table(topic) for r in runs.values() if topic in r.messages]
    if not tables:
        raise ValueError(f"no run has messages on {topic}")
    n = min(len(t["episode"]) for t in tables)
    return np.asarray(tables[0]["episode"][:n], float), np.stack([np.asarray(t[field][:n], float) for t in tables])


def training_curves(groups: Mapping[str, Mapping[str, "object"]], path: str | Path, title: str = "") -> Path:
    """Packet rate, mean error and CVaR of the cost returns against episodes of experience, the mean over
    seeds with the min-max spread shaded, one line per group (e.g. per variant), the constraint dashed.

    Args:
      groups: name -> {run name -> :class:`xsys_jax.logs.Run`} (one run per seed), each with
        ``/train/episodes`` messages (``episode``, ``packet_rate_hz``, ``mean_error``, ``statistic``,
        ``budget``).
    """
    plt = _pyplot()
    fields = [("packet_rate_hz", "packet rate (packets/s)"), ("mean_error", "mean modelling error"),
              ("statistic", "constraint statistic of the cost returns")]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), constrained_layout=True)
    threshold = None
    for name, runs in groups.items():
        for ax, (field, label) in zip(axes, fields):
            x, y = seed_curves(runs, field)
            mean = y.mean(axis=0)
            line, = ax.plot(x, mean, label=f"{name} ({y.shape[0]} seeds)")
            if y.shape[0] > 1:
                ax.fill_between(x, y.min(axis=0), y.max(axis=0), color=line.get_color(), alpha=0.2)
            ax.set_xlabel("episodes of experience")
            ax.set_ylabel(label)
        _, thr = seed_curves(runs, "budget")
        threshold = float(thr[0, -1])
    if threshold is not None:
        axes[2].axhline(threshold, color="k", ls="--", lw=1, label="constraint $\\Gamma_c/(1-\\gamma)$")
    for ax in axes:  # an unconstrained learner's error is 100x the others': log scales keep both legible
        ax.set_yscale("log")
    axes[2].legend(fontsize=8)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return _save(plt, fig, path)


def ccdf(values) -> tuple[np.ndarray, np.ndarray]:
    """The empirical complementary CDF: sorted values ``x [N]`` and ``P(X > x_k) = 1 - (k + 1) / N``."""
    x = np.sort(np.asarray(values, float).ravel())
    n = x.size
    return x, 1.0 - np.arange(1, n + 1) / n


def local_rate(send: np.ndarray, window: int, slot_s: float = 1e-3) -> np.ndarray:
    """Packets per second of each column of ``send [T, I]`` over a centred window of ``window`` slots."""
    s = np.asarray(send, float)
    kernel = np.ones(window) / (window * slot_s)
    return np.stack([np.convolve(s[:, i], kernel, mode="same") for i in range(s.shape[1])], axis=1)


def ccdf_figure(samples: Mapping[str, np.ndarray], path: str | Path, xlabel: str, threshold: float | None = None,
                title: str = "") -> Path:
    """CCDFs of several samples on log axes (the paper's Figs. 9 and 11), with an optional threshold and,
    per sample, P(X <= threshold) in the legend."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.8), constrained_layout=True)
    for name, v in samples.items():
        x, p = ccdf(v)
        label = name
        if threshold is not None:
            label += f"  (P(X <= {threshold:.3g}) = {np.mean(np.asarray(v) <= threshold) * 100:.1f} %)"
        ax.plot(x[:-1], p[:-1], lw=1.4, label=label)
    if threshold is not None:
        ax.axvline(threshold, color="k", ls="--", lw=1, label="threshold")
    ax.set(xscale="log", yscale="log", xlabel=xlabel, ylabel="P(X > x)", title=title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _save(plt, fig, path)


def shaded_joints_figure(trace: Mapping[str, np.ndarray], path: str | Path, joints=(0, 1), window: int = 200,
                         slot_s: float = 1e-3, title: str = "") -> Path:
    """The paper's Fig. 8: two joints' trajectories coloured by their packet rate (top, over a centred
    ``window``) and by the horizon z in force (bottom). ``trace``: slot, q, send, horizon ``[T, I]``."""
    from matplotlib.collections import LineCollection

    plt = _pyplot()
    t = np.asarray(trace["slot"]) * slot_s
    q = np.asarray(trace["q"])
    rate = local_rate(trace["send"], window, slot_s)
    horizon = np.asarray(trace["horizon"], float) * slot_s * 1000.0
    fig, axes = plt.subplots(2, len(joints), figsize=(6.5 * len(joints), 7), constrained_layout=True, squeeze=False)
    for row, (values, label, cmap) in enumerate(((rate, "packet rate (1/s)", "viridis"), (horizon, "horizon z (ms)", "plasma"))):
        for col, j in enumerate(joints):
            ax = axes[row, col]
            pts = np.stack([t, q[:, j]], axis=1)
            segs = np.stack([pts[:-1], pts[1:]], axis=1)
            lc = LineCollection(segs, cmap=cmap, linewidths=2.0)
            lc.set_array(values[:-1, j])
            ax.add_collection(lc)
            ax.set_xlim(t[0], t[-1])
            pad = 0.05 * max(np.ptp(q[:, j]), 1e-3)
            ax.set_ylim(q[:, j].min() - pad, q[:, j].max() + pad)
            fig.colorbar(lc, ax=ax, label=label)
            ax.set(xlabel="time (s)", ylabel=f"joint {j + 1} angle (rad)",
                   title=f"joint {j + 1}: {label.split(' (')[0]} along the trajectory")
            ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(plt, fig, path)
