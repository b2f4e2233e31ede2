"""The learned policy as a scheduler (paper section III-B; docs/design.md section 4).

The policy is one more :class:`xsys_jax.system.scheduling.Scheduler`: at every decision slot it reads
the state of the scheduled joints, samples each joint's send bit and horizon bin from
:func:`xsys_jax.learn.rl.policy_apply` and hands the pipeline an :class:`~xsys_jax.system.scheduling.Action`.

The state is the paper's ``s_t = {tau(t), J(tau(t))}`` (the angles of joints 1..I and the Jacobian's
columns of those joints), min-max normalised to (0, 1) with bounds fitted on training trajectories and
stored with the policy; with ``send_state`` each joint's send state follows: the slots since its last
packet over H; its deviation d_i from the line through its last two sent values (what a linearly
extrapolating server shows), as ``log10(|d_i| / deviation_scale_rad)``; and ``u_i = log10(min(e, w_i(q)
|d_i| / POSE_TRIGGER_SHARE) / init_threshold)``, with ``w_i`` the
:func:`~xsys_jax.system.scheduling.pose_weights` of the Jacobian and ``e`` the first-order pose error of
all joints' deviations together (:func:`~xsys_jax.system.scheduling.pose_error_estimate`), both at the
nominal pose without the Jacobian: ``u_i >= 0`` is the pose trigger's rule at ``init_threshold``.

With ``send_head = "trigger"`` joint i sends with probability ``sigmoid(kappa (u_i - theta_i(s)))``: the
send branch outputs a state-dependent threshold theta_i(s), in decades of the pose error, and a zero
output is the pose trigger at ``init_threshold``; ``"logit"`` is the paper's head, whose output is the
logit.

A joint's horizon z travels with its packet: a joint that does not send keeps the z it last sent.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.config import Config, LearnProgram, SystemConfig, to_dict
from xsys_jax.errors import UserError
from xsys_jax.fileio import open_npz, tree_arrays, tree_from_arrays, write_npz_atomic
from xsys_jax.learn import policy_kernel, rl
from xsys_jax.system import kinematics, scheduling
from xsys_jax.system.model import NOMINAL_POSE

__all__ = [
    "PolicyParams",
    "Acting",
    "acting_stacked",
    "SchedState",
    "PolicyError",
    "state_dim",
    "policy_config",
    "raw_state",
    "pose_weights",
    "state_features",
    "sent_extrapolation",
    "advance",
    "policy_scheduler",
    "init_policy",
    "initial_horizon_bin",
    "shift_threshold",
    "fit_bounds",
    "save_policy",
    "load_policy",
    "policy_meta",
]


class PolicyParams(NamedTuple):
    """The scheduler's parameters. Attributes: net (:func:`rl.policy_init` pytree); bounds
    (:class:`rl.MinMax` of the base state, ``[I]`` angles then ``[6 I]`` Jacobian entries if used)."""

    net: Any
    bounds: rl.MinMax


class Acting(NamedTuple):
    """The policy scheduler's params (the pipeline's ``EpisodeParams.scheduler``). Attributes: policy
    (:class:`PolicyParams`); greedy ``[]`` bool: send where ``p > 0.5`` and take the most likely horizon
    bin instead of sampling. A traced flag, so that sampled and greedy runs share one compiled program.
    which: None, or an int ``[]`` (per episode under ``vmap``): then ``policy`` and ``greedy`` are
    stacked ``[P, ...]`` and the episode runs policy ``which`` of them (:func:`acting_stacked`)."""

    policy: PolicyParams
    greedy: jax.Array
    which: Any = None


def acting(policy: PolicyParams, greedy: bool | jax.Array = False) -> Acting:
    """The scheduler params that run ``policy``, greedily or not."""
    return Acting(policy, jnp.asarray(greedy, bool))


def acting_stacked(policies: Sequence[PolicyParams], greedy: Sequence[bool | jax.Array]) -> Acting:
    """The scheduler params of several policies stacked, for episodes that each run one of them in one
    batch: set ``which`` per episode. Every policy is applied to every episode's state (one matrix product
    per layer for all of them) and each episode keeps its own policy's outputs."""
    stack = lambda *a: jnp.stack(a)  # noqa: E731
    return Acting(jax.tree_util.tree_map(stack, *policies), jnp.stack([jnp.asarray(g, bool) for g in greedy]))


def _pick(a: jax.Array, which: jax.Array) -> jax.Array:
    """``a [P, ...]`` -> ``a[which]``, as a select (elementwise, so that it fuses with its neighbours)."""
    out = a[0]
    for k in range(1, a.shape[0]):
        out = jnp.where(which == k, a[k], out)
    return out


class SchedState(NamedTuple):
    """The policy scheduler's state per episode. Attributes: last_slot ``[I]`` int32, the slot of each
    joint's last packet (-1: none yet); last_value ``[I]`` (rad), its value (the initial pose if none);
    horizon ``[I]`` int32, the horizon z sent with each joint's last packet (slots); prev_slot, prev_value
    ``[I]``: the packet before the last (-1 / the initial pose if none)."""

    last_slot: jax.Array
    last_value: jax.Array
    horizon: jax.Array
    prev_slot: jax.Array
    prev_value: jax.Array


class PolicyError(UserError):
    """A file that is not a policy checkpoint, or one that does not fit its own config."""


def base_dim(num_joints: int, use_jacobian: bool) -> int:
    return num_joints * (7 if use_jacobian else 1)


def state_dim(prog: LearnProgram, num_joints: int) -> int:
    return base_dim(num_joints, prog.use_jacobian) + (3 * num_joints if prog.send_state else 0)


def policy_config(prog: LearnProgram, scfg: SystemConfig) -> rl.PolicyConfig:
    h, d = prog.hidden, state_dim(prog, scfg.num_joints)
    trigger = d - scfg.num_joints if prog.send_head == "trigger" else -1  # u is the state's last block
    return rl.PolicyConfig(state_dim=d, num_joints=scfg.num_joints, num_bins=prog.horizon_bins, hidden=(h, h),
                           branch_hidden=h, two_branch=prog.two_branch, trigger_index=trigger,
                           sharpness=prog.trigger_sharpness)


@functools.lru_cache(maxsize=None)
def _nominal_weights(num_joints: int, omega_pos: float, omega_rot: float) -> np.ndarray:
    with jax.ensure_compile_time_eval():
        jac = kinematics.jacobian(jnp.asarray(NOMINAL_POSE, jnp.float32))
        return np.asarray(scheduling.pose_weights(jac, num_joints, omega_pos, omega_rot))


@functools.lru_cache(maxsize=None)
def _nominal_jacobian() -> np.ndarray:
    with jax.ensure_compile_time_eval():
        return np.asarray(kinematics.jacobian(jnp.asarray(NOMINAL_POSE, jnp.float32)))


def _jacobian(prog: LearnProgram, jac: Any) -> jax.Array:
    return jac if prog.use_jacobian else jnp.asarray(_nominal_jacobian())


def pose_weights(prog: LearnProgram, scfg: SystemConfig, jac: Any) -> jax.Array:
    """``[..., I]`` (or ``[I]``): the pose error per radian of each joint's deviation, from the Jacobian
    ``jac [..., 6, 7]`` (``use_jacobian``) or at the nominal pose."""
    if prog.use_jacobian:
        return scheduling.pose_weights(jac, scfg.num_joints, scfg.omega_pos, scfg.omega_rot)
    return jnp.asarray(_nominal_weights(scfg.num_joints, scfg.omega_pos, scfg.omega_rot))


def raw_state(q: jax.Array, jac: Any, num_joints: int, use_jacobian: bool) -> jax.Array:
    """The un-normalised base state ``[..., D_base]``: ``q [..., 7]`` -> joints 1..I, then the Jacobian's
    columns of those joints ``jac [..., 6, 7]`` (row-major ``6 x I``)."""
    parts = [q[..., :num_joints]]
    if use_jacobian:
        parts.append(jac[..., :, :num_joints].reshape(jac.shape[:-2] + (6 * num_joints,)))
    return jnp.concatenate(parts, axis=-1).astype(jnp.float32)


_DEVIATION_FLOOR = 1e-6  # rad: below the encoders' resolution
_SHARE_FLOOR = 1e-7  # units of e(t)


def state_features(prog: LearnProgram, scfg: SystemConfig, bounds: rl.MinMax, q: jax.Array, jac: Any,
                   t: jax.Array, st: SchedState) -> jax.Array:
    """The policy's input ``[..., D]``: the min-max normalised base state (in (0, 1)), then (``send_state``)
    the slots since each joint's last packet over ``H`` (1 when none, clipped), ``log10(|d| /
    deviation_scale_rad)`` and ``u = log10(min(e, w |d| / POSE_TRIGGER_SHARE) / init_threshold)``, ``d``
    each joint's deviation from :func:`sent_extrapolation`, ``w`` its :func:`pose_weights` and ``e`` the
    pose error of all of them together (``u`` last: the trigger head reads it)."""
    n_j = st.last_slot.shape[-1]
    parts = [rl.minmax_apply(bounds, raw_state(q, jac, n_j, prog.use_jacobian))]
    if prog.send_state:
        age = (t[..., None] - st.last_slot).astype(jnp.float32) / float(scfg.h)
        parts.append(jnp.where(st.last_slot < 0, 1.0, jnp.clip(age, 0.0, 1.0)))
        d = q[..., :n_j] - sent_extrapolation(st, t)
        dev = jnp.abs(d)
        parts.append(jnp.log10((dev + _DEVIATION_FLOOR) / prog.deviation_scale_rad))
        share = jnp.broadcast_to(pose_weights(prog, scfg, jac), dev.shape) * dev  # [I] at the nominal pose
        pose = scheduling.pose_error_estimate(_jacobian(prog, jac), d, scfg.omega_pos, scfg.omega_rot)
        u = jnp.minimum(pose[..., None], share / scheduling.POSE_TRIGGER_SHARE)
        parts.append(jnp.log10((u + _SHARE_FLOOR) / prog.init_threshold))
    return jnp.concatenate(parts, axis=-1)


def sent_extrapolation(st: SchedState, t: jax.Array) -> jax.Array:
    """``[..., I]``: the line through each joint's last two sent samples at slot ``t`` (the last sample
    if only one, the initial pose if none), what a server extrapolating linearly would show."""
    has2 = st.prev_slot >= 0
    gap = jnp.maximum(st.last_slot - st.prev_slot, 1).astype(jnp.float32)
    slope = jnp.where(has2, (st.last_value - st.prev_value) / gap, 0.0)
    age = (t[..., None] - jnp.maximum(st.last_slot, 0)).astype(jnp.float32)
    return st.last_value + slope * age


def advance(st: SchedState, send: jax.Array, t: jax.Array, q: jax.Array, horizon: jax.Array) -> SchedState:
    """The state after a decision: ``horizon [I]`` is the one in force after it (new where sent)."""
    n_j = st.last_slot.shape[-1]
    tt = jnp.broadcast_to(t.astype(jnp.int32)[..., None], send.shape)
    return SchedState(jnp.where(send, tt, st.last_slot), jnp.where(send, q[..., :n_j].astype(jnp.float32), st.last_value),
                      horizon.astype(jnp.int32), jnp.where(send, st.last_slot, st.prev_slot),
                      jnp.where(send, st.last_value, st.prev_value))


@functools.lru_cache(maxsize=None)
def policy_scheduler(prog: LearnProgram, scfg: SystemConfig) -> scheduling.Scheduler:
    """The policy as a :class:`~xsys_jax.system.scheduling.Scheduler` (params: :class:`Acting`). Sampled, it
    draws each joint's send and horizon bin from the policy; greedy, it sends where ``p > 0.5`` and takes
    the most likely bin (the draws are made and discarded, so the two consume the same random numbers).
    Cached, so that equal configs give the same (hashable) pipeline and the compiled program is reused."""
    pcfg = policy_config(prog, scfg)
    n_j, h = scfg.num_joints, scfg.h
    b0 = initial_horizon_bin(prog, scfg)
    z0 = 1 if b0 is None else int(rl.bin_to_horizon(jnp.asarray(b0), pcfg.num_bins, h))

    def init(params: Acting, q0):
        none = jnp.full((n_j,), -1, jnp.int32)
        q0 = q0[:n_j].astype(jnp.float32)
        return SchedState(none, q0, jnp.full((n_j,), z0, jnp.int32), none, q0)

    def act(params: Acting, st: SchedState, obs: scheduling.Observation, key):
        greedy, bounds = params.greedy, params.policy.bounds
        if params.which is not None:
            greedy = _pick(greedy, params.which)
            bounds = jax.tree_util.tree_map(lambda a: _pick(a, params.which), bounds)
        s = state_features(prog, scfg, bounds, obs.q, obs.jac, obs.t, st)
        if params.which is None:
            send_logits, horizon_logits = policy_kernel.policy_logits(params.policy.net, pcfg, s)
        else:
            every = jax.vmap(lambda net: policy_kernel.policy_logits(net, pcfg, s))(params.policy.net)
            send_logits, horizon_logits = (_pick(a, params.which) for a in every)
        send, b = rl.sample_action(key, send_logits, horizon_logits)
        send = jnp.where(greedy, send_logits > 0, send)
        b = jnp.where(greedy, jnp.argmax(horizon_logits, axis=-1).astype(b.dtype), b)
        z = jnp.where(send, rl.bin_to_horizon(b, pcfg.num_bins, h), st.horizon)
        return scheduling.Action(send, z), advance(st, send, obs.t, obs.q, z)

    return scheduling.Scheduler("cppo", init, act)


def init_policy(key: jax.Array, pcfg: rl.PolicyConfig, bounds: rl.MinMax, send_prob: float,
                horizon_bin: int | None = None, horizon_logit: float = 0.0) -> PolicyParams:
    """Fresh policy params. The output kernels are near zero, so the biases set the untrained policy: the
    logit head sends with probability ``send_prob`` (the trigger head's thresholds start at zero, its
    ``init_threshold``); the horizon branch favours ``horizon_bin`` (None: uniform) by ``horizon_logit``."""
    net = rl.policy_init(key, pcfg)
    n_j, n_b = pcfg.num_joints, pcfg.num_bins
    send_b = jnp.full((n_j,), 0.0 if pcfg.trigger_index >= 0 else math.log(send_prob / (1.0 - send_prob)),
                      jnp.float32)
    hor_b = jnp.zeros((n_j, n_b), jnp.float32)
    if horizon_bin is not None:
        hor_b = hor_b.at[:, horizon_bin].set(horizon_logit)
    if pcfg.two_branch:
        net["send"][-1]["b"] = send_b
        net["horizon"][-1]["b"] = hor_b.reshape(-1)
    else:
        net["mlp"][-1]["b"] = jnp.concatenate([send_b, hor_b.reshape(-1)])
    return PolicyParams(net, bounds)


def shift_threshold(policy: PolicyParams, offset: Any, num_joints: int) -> PolicyParams:
    """The trigger head's policy with every joint's threshold raised by ``offset`` decades of u_i (a scalar,
    or ``[S]`` for policies with a leading run axis): the send branch's output bias plus ``offset``, so
    that it sends with probability ``sigmoid(kappa (u_i - theta_i(s) - offset))``."""
    net = dict(policy.net)
    name = "send" if "send" in net else "mlp"
    layers = list(net[name])
    last = dict(layers[-1])
    b = jnp.asarray(last["b"])
    off = jnp.asarray(offset, b.dtype)[..., None]
    last["b"] = b.at[..., :num_joints].add(jnp.broadcast_to(off, b.shape[:-1] + (num_joints,)))
    layers[-1] = last
    net[name] = layers
    return policy._replace(net=net)


def initial_horizon_bin(prog: LearnProgram, scfg: SystemConfig) -> int | None:
    """The horizon bin nearest ``init_horizon_ms`` (None for a uniform start)."""
    if prog.init_horizon_ms <= 0:
        return None
    z = scfg.slots(prog.init_horizon_ms)
    with jax.ensure_compile_time_eval():  # a number of the config, also while init is traced
        grid = np.asarray(rl.bin_to_horizon(jnp.arange(prog.horizon_bins), prog.horizon_bins, scfg.h))
    return int(np.argmin(np.abs(grid - z)))


def fit_bounds(prog: LearnProgram, scfg: SystemConfig, backend: str, q: jax.Array) -> rl.MinMax:
    """Min-max bounds of the base state over trajectories ``q [..., T, 7]`` (every 10th slot)."""
    sub = q[..., ::10, :]
    kin = kinematics.along_trajectory(sub, backend=backend, with_jacobian=prog.use_jacobian)
    return rl.minmax_fit(raw_state(sub, kin.jac, scfg.num_joints, prog.use_jacobian))


_FORMAT = "xsys_jax.policy/2"


def _template(cfg: Config) -> PolicyParams:
    prog, n_j = cfg.learn.program(), cfg.system.num_joints
    d = base_dim(n_j, prog.use_jacobian)
    return jax.eval_shape(lambda k: PolicyParams(rl.policy_init(k, policy_config(prog, cfg.system)),
                                                 rl.MinMax(jnp.zeros(d), jnp.ones(d))), jax.random.key(0))


def check_policy(path: str | Path, trained: Config, cfg: Config) -> None:
    """Refuse (:class:`PolicyError`) to run a policy trained under ``trained`` with config ``cfg`` when they
    differ in what shapes or reads the policy: the learner's ``program`` fields and the scheduled joints."""
    keys = [("system", "num_joints")] + [("learn", f) for f in LearnProgram.__dataclass_fields__]
    diffs = [f"{sec}.{f} = {getattr(getattr(trained, sec), f)!r} (given {getattr(getattr(cfg, sec), f)!r})"
             for sec, f in keys if getattr(getattr(trained, sec), f) != getattr(getattr(cfg, sec), f)]
    if diffs:
        raise PolicyError(f"{path}: the policy was trained with " + ", ".join(diffs) + "; drop those overrides")


def save_policy(path: str | Path, policy: PolicyParams, cfg: Config, meta: dict | None = None) -> Path:
    """One ``.npz``: the policy's leaves with their key paths, the full config and ``meta`` as JSON;
    written to a temporary file and renamed."""
    arrays = tree_arrays(policy, "leaf")
    arrays["format"] = np.array(_FORMAT)
    arrays["config"] = np.array(json.dumps(to_dict(cfg), sort_keys=True))
    arrays["meta"] = np.array(json.dumps(meta or {}, sort_keys=True))
    return write_npz_atomic(Path(path), arrays)


def load_policy(path: str | Path) -> tuple[PolicyParams, Config]:
    """Read a :func:`save_policy` file back: ``(PolicyParams, Config)``. Raises FileNotFoundError or
    :class:`PolicyError` naming the file."""
    path = Path(path)
    with open_npz(path, "policy checkpoint", PolicyError) as data:
        if "format" not in data.files or str(data["format"]) != _FORMAT:
            raise PolicyError(f"{path} is not a policy checkpoint of this version (format {_FORMAT})")
        arrays = {k: data[k] for k in data.files}
    try:
        cfg = Config().replace(**json.loads(str(arrays["config"])))
    except (ValueError, TypeError) as e:
        raise PolicyError(f"{path}: its config is not one this version reads ({e})") from None
    return tree_from_arrays(arrays, _template(cfg), "leaf", str(path), PolicyError), cfg


def policy_meta(path: str | Path) -> dict:
    """The ``meta`` a :func:`save_policy` file was written with (``{}`` if none); raises as :func:`load_policy`."""
    path = Path(path)
    with open_npz(path, "policy checkpoint", PolicyError) as data:
        if "meta" not in data.files:
            return {}
        try:
            return json.loads(str(data["meta"]))
        except ValueError:
            raise PolicyError(f"{path}: its meta is not JSON") from None
