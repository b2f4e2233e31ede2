"""The line a learned scheduler is judged against (docs/design.md section 4, the front): the non-learning schedulers
swept over their rate parameter on given episodes, and the packet rate each needs at a given value of the
constraint statistic (the CVaR of the long-term cost Q_c).

* :data:`FAMILIES` -- each a scheduler, the server's predictor, the horizons z tried and the parameter
  grid. ``baseline_framework`` is the paper's (every joint every slot, held at the server); the hold and
  linear variants of periodic sampling and of send-on-delta (``deadband_*``: a joint is sent when it moved
  delta since its last packet) follow; ``random`` is the state-blind sender (each joint with probability p
  per slot);
  ``predictive_deadband`` sends a joint when the server's linear extrapolation is off by delta;
  ``per_joint_deadband`` the same with one delta per joint (a small search: delta times each of
  :func:`joint_weights`); ``task_trigger`` thresholds each joint's first-order share of the pose error
  (:func:`xsys_jax.system.scheduling.task_trigger`); ``pose_trigger`` the first-order pose error of all
  joints' deviations together (:func:`xsys_jax.system.scheduling.pose_trigger`).
* :func:`sweep` runs one family on episodes ``q [S, E, T, 7]`` (``S`` sets of ``E``, e.g. one set per
  seed, each the episodes that seed's policy is evaluated on) in one jitted program, and returns per set,
  parameter and horizon the packet rate, the mean error and the statistic over the set's pooled cost
  returns, computed as the learner's evaluation computes it.
* :func:`curve` keeps, per parameter, the horizon of lowest statistic; :func:`rate_at` reads a curve's
  rate at a statistic (log-log interpolation on the curve's :func:`hull`; NaN outside the swept range), :func:`joint_rates_at` each
  joint's rate there, and :func:`front_rate` the lowest over the :data:`FRONT` families.
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.config import Config
from xsys_jax.learn import rl
from xsys_jax.learn.cppo import cost_returns
from xsys_jax.system import kinematics, pipeline as P, scheduling as S

__all__ = ["Family", "FAMILIES", "FRONT", "joint_weights", "Points", "sweep", "curve", "hull", "rate_at", "front_rate",
           "joint_rates_at", "eval_drop"]


class Family(NamedTuple):
    """A non-learning scheduler swept. Attributes: scheduler, predictor (names); param (what ``values``
    are: "prob", "delta" (rad), "threshold" (units of e(t)) or "k" (slots)); values ``[V]`` or ``[V, I]``
    (one per joint); horizons (the z tried, slots)."""

    scheduler: str
    predictor: str
    param: str
    values: tuple
    horizons: tuple


_DELTAS = (1e-3, 2e-3, 4e-3, 7e-3, 1e-2, 1.4e-2, 2e-2, 2.8e-2, 4e-2, 5.6e-2, 8e-2, 0.12)


def joint_weights(num_joints: int) -> list[tuple[float, ...]]:
    """The per-joint deadband's search: delta_i = delta w_i for each of these ``w`` (all ones, then each
    joint's delta halved or doubled alone, then the first and last joints against the middle ones)."""
    ws = [(1.0,) * num_joints]
    for i, f in itertools.product(range(num_joints), (0.5, 2.0)):
        ws.append(tuple(f if j == i else 1.0 for j in range(num_joints)))
    mid = tuple(1.0 if 0 < j < num_joints - 1 else 2.0 for j in range(num_joints))
    ws += [mid, tuple(1.0 / w for w in mid)]
    return ws


def _families(num_joints: int) -> dict[str, Family]:
    z = (5, 10, 20)
    deltas = (2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2)
    periods = (2, 5, 10, 20, 50, 100, 200, 500)
    per_joint = tuple(tuple(d * w for w in ws) for ws in joint_weights(num_joints) for d in _DELTAS[2:10])
    # up to 0.048, where the mean of Q_c (WCVaR, WDK) passes its default budget
    thresholds = (2e-4, 4e-4, 7e-4, 1e-3, 1.4e-3, 2e-3, 2.8e-3, 4e-3, 5.6e-3, 8e-3, 1.1e-2, 1.6e-2, 2.4e-2, 3.4e-2, 4.8e-2)
    return {
        "random": Family("random", "linear", "prob", (3e-4, 6e-4, 1e-3, 2e-3, 4e-3, 7e-3, 1e-2, 2e-2, 4e-2, 0.1, 0.3),
                         z),
        "baseline_framework": Family("every_slot", "hold", "k", (1,), (1,)),
        "every_slot_linear": Family("every_slot", "linear", "k", (1,), z),
        "periodic_hold": Family("periodic", "hold", "k", periods, (1,)),
        "periodic_linear": Family("periodic", "linear", "k", periods, z),
        "deadband_hold": Family("deadband", "hold", "delta", deltas, (1,)),
        "deadband_linear": Family("deadband", "linear", "delta", deltas, z),
        "predictive_deadband": Family("deadband_linear", "linear", "delta", _DELTAS, z),
        "per_joint_deadband": Family("deadband_linear", "linear", "delta", per_joint, (10,)),
        "task_trigger": Family("task_trigger", "linear", "threshold", thresholds, z),
        "pose_trigger": Family("pose_trigger", "linear", "threshold", thresholds, z),
    }


FAMILIES = _families(5)
"""The families for the default five scheduled joints (:func:`families` for others)."""
FRONT = ("predictive_deadband", "per_joint_deadband", "task_trigger", "pose_trigger")
"""The hand-made triggers whose best rate at each statistic is the front."""


def families(num_joints: int) -> dict[str, Family]:
    return FAMILIES if num_joints == 5 else _families(num_joints)


class Points(NamedTuple):
    """A family swept over sets of episodes; every array ``[S, V, Z]`` (set, parameter, horizon).
    Attributes: family (name); values, horizons (the grids); packet_rate_hz, mean_error, error_cvar (means
    over the set's episodes); statistic (the constraint statistic of the set's cost returns, pooled);
    joint_rate_hz ``[S, V, Z, I]`` (each joint's packet rate)."""

    family: str
    values: np.ndarray
    horizons: np.ndarray
    packet_rate_hz: np.ndarray
    mean_error: np.ndarray
    error_cvar: np.ndarray
    statistic: np.ndarray
    joint_rate_hz: np.ndarray


def eval_drop(cfg: Config, num_slots: int) -> int:
    """Decisions left out at an episode's end, as :func:`xsys_jax.learn.cppo.eval_round` leaves them."""
    tail = int(5.0 / (1.0 - cfg.learn.gamma))
    return tail if num_slots // cfg.system.decide_every > 4 * tail else 0


def _params(fam: Family, value, z, sysp: P.SystemParams):
    if fam.param == "prob":
        return S.RandomParams(z, value)
    if fam.param == "delta":
        return S.DeadbandParams(z, value)
    if fam.param == "threshold":
        return S.TriggerParams(z, value, sysp.omega_pos, sysp.omega_rot)
    return S.FixedParams(z, value.astype(jnp.int32))


@functools.lru_cache(maxsize=16)
def _program(cfg: Config, name: str, backend: str):
    fam = families(cfg.system.num_joints)[name]
    pipe = P.Pipeline.build(cfg.system, fam.predictor, fam.scheduler, backend=backend)
    sysp = P.system_params(cfg.system)
    lcfg = cfg.learn
    with_jac = fam.scheduler in ("task_trigger", "pose_trigger")

    def episode(value, z, key, q):
        kin = kinematics.along_trajectory(q, backend=backend, with_jacobian=with_jac)
        eparams = P.EpisodeParams(sysp, _params(fam, value, z, sysp), ())
        carry = P.init_carry(pipe, eparams, q[0])
        inputs = P.slot_inputs(pipe, q, kin, key)

        body = lambda c, x, p: P.step(pipe, eparams, q[0], c, x, p)  # noqa: E731
        carry, e = P.scan_observed(pipe, eparams, body, carry, inputs, True, lambda out: out.e)
        seconds = pipe.num_slots * pipe.slot_s
        per_joint = carry.packets.astype(jnp.float32) / seconds
        return jnp.sum(per_joint), jnp.mean(e), rl.cvar_sorted(e, 1.0 - lcfg.cvar_level), e, per_joint

    drop = eval_drop(cfg, pipe.num_slots)

    def one_set(value, z, keys, q):
        rate, mean_e, cvar_e, e, per_joint = jax.vmap(episode, in_axes=(None, None, 0, 0))(value, z, keys, q)
        q_c = cost_returns(e, lcfg.gamma, cfg.system.decide_every, drop)
        stat = rl.cvar_sorted(q_c, lcfg.cvar_tail) if lcfg.constraint == "cvar" else jnp.mean(q_c)
        return jnp.mean(rate), jnp.mean(mean_e), jnp.mean(cvar_e), stat, jnp.mean(per_joint, axis=0)

    over_z = jax.vmap(one_set, in_axes=(None, 0, None, None))
    over_sets = jax.vmap(over_z, in_axes=(None, None, 0, 0))
    return jax.jit(jax.vmap(over_sets, in_axes=(0, None, None, None)))  # values, then sets, then horizons


def sweep(cfg: Config, name: str, q: jax.Array, keys: jax.Array, backend: str | None = None,
          chunk: int | None = None, on_chunk=None) -> Points:
    """Family ``name`` on episodes ``q [S, E, T, 7]`` with their network noise from ``keys [S, E]`` (the
    per-episode keys the learner's evaluation uses, so that both see the same delays and losses), in one
    compiled program per family and shape: ``chunk`` parameter values at a time (default: all; the last
    chunk padded), ``on_chunk(values done)`` after each."""
    fam = families(cfg.system.num_joints)[name]
    backend = kinematics.DEFAULT_BACKEND if backend is None else backend
    program = _program(cfg, name, backend)
    values = np.asarray(fam.values, np.float32)
    n = len(values)
    chunk = n if chunk is None else max(1, min(int(chunk), n))
    zs = jnp.asarray(fam.horizons, jnp.int32)
    outs = []
    for lo in range(0, n, chunk):
        part = values[lo: lo + chunk]
        pad = np.concatenate([part, np.repeat(part[-1:], chunk - len(part), axis=0)])
        got = jax.device_get(program(jnp.asarray(pad), zs, keys, q))
        outs.append([np.asarray(g)[: len(part)] for g in got])
        if on_chunk is not None:
            on_chunk(lo + len(part))
    rate, mean_e, cvar_e, stat, per_joint = (np.swapaxes(np.concatenate([o[k] for o in outs]), 0, 1)
                                             for k in range(5))  # [S, V, Z] (and I)
    return Points(name, values.astype(float), np.asarray(fam.horizons), rate, mean_e, cvar_e, stat, per_joint)


def curve(points: Points, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Set ``s``'s curve: per parameter value, the horizon of lowest statistic. Returns ``(rate [V],
    statistic [V], horizon [V])``."""
    best = np.argmin(points.statistic[s], axis=1)
    idx = np.arange(len(best))
    return points.packet_rate_hz[s, idx, best], points.statistic[s, idx, best], points.horizons[best]


def hull(rate: np.ndarray, statistic: np.ndarray) -> list[int]:
    """The indices of a curve's lower-left hull (the points no other point beats in both rate and
    statistic), statistic increasing and rate strictly decreasing."""
    rate, statistic = np.asarray(rate, float), np.asarray(statistic, float)
    ok = np.flatnonzero(np.isfinite(rate) & np.isfinite(statistic) & (rate > 0) & (statistic > 0))
    out = []
    for i in sorted(ok, key=lambda i: (statistic[i], rate[i])):
        if not out or rate[i] < rate[out[-1]]:
            out.append(int(i))
    return out


def _hull_weights(rate: np.ndarray, statistic: np.ndarray, target: float) -> tuple[int, int, float] | None:
    """Where ``target`` falls on a curve's :func:`hull`: the indices of the two hull points around it and
    the weight of the second in log statistic; None if ``target`` is outside the hull's range."""
    rate, statistic = np.asarray(rate, float), np.asarray(statistic, float)
    hull_ = hull(rate, statistic)
    if not hull_ or not np.isfinite(target) or target <= 0 or not statistic[hull_[0]] <= target <= statistic[hull_[-1]]:
        return None
    k = max(1, min(int(np.searchsorted(statistic[hull_], target)), len(hull_) - 1)) if len(hull_) > 1 else 0
    lo, hi = hull_[max(k - 1, 0)], hull_[k]
    span = np.log(statistic[hi]) - np.log(statistic[lo])
    return lo, hi, float((np.log(target) - np.log(statistic[lo])) / span) if span > 0 else 0.0


def rate_at(rate: np.ndarray, statistic: np.ndarray, target: float) -> float:
    """The lowest packet rate at which a curve's statistic is ``target``: on the curve's lower-left hull,
    interpolated linearly in log-log between the two points around ``target``; NaN if ``target`` is
    outside the hull's range."""
    w = _hull_weights(rate, statistic, target)
    if w is None:
        return float("nan")
    lo, hi, a = w
    rate = np.asarray(rate, float)
    return float(np.exp((1.0 - a) * np.log(rate[lo]) + a * np.log(rate[hi])))


def joint_rates_at(points: Points, s: int, target: float) -> np.ndarray:
    """Each joint's packet rate ``[I]`` where set ``s``'s curve reaches statistic ``target``, with the
    weights :func:`rate_at` interpolates the total with (NaN outside the range)."""
    rate, stat, _ = curve(points, s)
    w = _hull_weights(rate, stat, target)
    best = np.argmin(points.statistic[s], axis=1)
    per_joint = points.joint_rate_hz[s, np.arange(len(best)), best]  # [V, I]
    if w is None:
        return np.full(per_joint.shape[-1], np.nan)
    lo, hi, a = w
    return np.exp((1.0 - a) * np.log(np.maximum(per_joint[lo], 1e-12)) + a * np.log(np.maximum(per_joint[hi], 1e-12)))


def front_rate(points: dict[str, Points], s: int, target: float, names=FRONT) -> tuple[float, str]:
    """The lowest rate at statistic ``target`` among the families ``names`` of ``points``, for set ``s``,
    and which family gives it (NaN and "" if none reaches ``target`` within its range)."""
    best, who = float("nan"), ""
    for name in names:
        if name not in points:
            continue
        r = rate_at(*curve(points[name], s)[:2], target)
        if np.isfinite(r) and not (best <= r):
            best, who = r, name
    return best, who
