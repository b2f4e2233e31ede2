"""Evaluation episodes with their per-slot traces, logged to MCAP (docs/design.md section 8)."""

from __future__ import annotations

import functools

import jax
import numpy as np

from xsys_jax.system import kinematics, pipeline as P
from xsys_jax import logs

__all__ = ["run_traced", "log_episode", "trace_table"]


@functools.partial(jax.jit, static_argnums=0)
def _traced_episode(pipe: P.Pipeline, eparams: P.EpisodeParams, key, q, kin: kinematics.ArmKinematics):
    return P.episode(pipe, eparams, key, q, kin, trace=True)


def run_traced(pipe: P.Pipeline, eparams: P.EpisodeParams, key, q, kin: kinematics.ArmKinematics):
    """One episode with its full per-slot trace (host NumPy arrays). One program is compiled per pipeline
    (static, compared by value) and shape of the arguments; further episodes of the same shapes (other
    keys, trajectories, parameters) reuse it."""
    summary, trace = jax.device_get(_traced_episode(pipe, eparams, key, q, kin))
    return summary, trace


def log_episode(log: logs.RunWriter, name: str, pipe: P.Pipeline, summary: P.Summary, trace: P.SlotOutput,
                q: np.ndarray, kin: kinematics.ArmKinematics, every: int = 1) -> None:
    """Write an episode: ``/eval`` (the summary) and, per slot (every ``every`` slots), ``/trace/<name>``
    with the real and displayed pose, joint angles, sends, horizons and e(t); plus Foxglove poses of the
    real and displayed flange at the display refreshes (``/trace/<name>/real_pose``, ``.../displayed_pose``)."""
    seconds = pipe.num_slots * pipe.slot_s
    log.write("/eval", dict(
        name=name, scheduler=pipe.scheduler.name, predictor=pipe.predictor.name,
        packet_rate_hz=float(summary.packet_rate_hz), mean_error=float(summary.mean_error), error_cvar=float(summary.error_cvar),
        per_joint_rate_hz=(np.asarray(summary.packets_per_joint) / seconds).tolist(),
        mean_horizon=np.asarray(trace.horizon).mean(axis=0).tolist(),
        clipped_delays=int(summary.clipped_delays),
    ))
    pos, quat = np.asarray(kin.pos), np.asarray(kin.quat)
    q = np.asarray(q)
    from xsys_jax.system.twin import refresh_mask

    refresh = refresh_mask(pipe.cfg, pipe.num_slots)
    n_j = pipe.num_joints
    for t in range(0, pipe.num_slots, every):
        ns = int(round(t * pipe.slot_s * 1e9))
        log.write(f"/trace/{name}", dict(
            slot=t, e=float(trace.e[t]), send=trace.send[t].astype(int).tolist(), horizon=trace.horizon[t].tolist(),
            q=q[t, :n_j].tolist(), theta=trace.theta[t].tolist(), real_pos=pos[t].tolist(),
            disp_pos=trace.disp_pos[t].tolist(),
        ), log_time_ns=ns)
        if refresh[t]:
            log.write_pose(f"/trace/{name}/real_pose", t * pipe.slot_s, pos[t], quat[t])
            log.write_pose(f"/trace/{name}/displayed_pose", t * pipe.slot_s, trace.disp_pos[t], trace.disp_quat[t])
    log.flush()


def trace_table(run: logs.Run, name: str) -> dict[str, np.ndarray]:
    """A logged trace back as arrays: slot [T], e [T], send [T, I], horizon [T, I], q, theta [T, I],
    real_pos, disp_pos [T, 3]."""
    t = run.table(f"/trace/{name}")
    out = {}
    for k, v in t.items():
        out[k] = np.stack(v.tolist()) if v.dtype == object else v
    return out
