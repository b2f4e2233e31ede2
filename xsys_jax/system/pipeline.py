"""The cross-system pipeline (docs/design.md section 3), one episode as one ``lax.scan`` over slots.

The exact slot-by-slot definition is ``docs/pipeline.md``; each step is a call into the module named after
its subsystem: :mod:`network` (delay queue), :mod:`reconstruction` (eq. 1), :mod:`prediction` (eq. 2),
:mod:`scheduling`, :mod:`twin` (eq. 4 control, eq. 5 rendering) and :mod:`kpi` (eq. 6).

Static vs dynamic: :class:`Pipeline` (frozen, hashable) fixes everything that shapes arrays (the system
config, the predictor, scheduler and twin plug-ins, the kinematics backend, the queue capacity, the
episode length); :class:`EpisodeParams` holds the array leaves that may be swept with ``vmap`` without
recompiling (delay law, loss, PD gains, error weights, the scheduler's and predictor's parameters).

Entry points, all pure and un-jitted (jit and vmap them at the top)::

    pipe = Pipeline.build(cfg.system, predictor="linear", scheduler="deadband", num_slots=T)  # twin: from cfg
    summary, trace = episode(pipe, eparams, key, q, kin)               # one episode
    jax.jit(jax.vmap(lambda k, q, kin: episode(pipe, eparams, k, q, kin)))(keys, qs, kins)
    carry, out = rollout(pipe, eparams, q0, carry, slot_inputs(pipe, q, kin, key, start))  # RL: a segment

The slot scan carries what the screen shows as a joint configuration; the displayed pose and the pose
error ``e(t)`` (steps 6 and 7's kinematics) depend on nothing later in the slot, so :func:`observe`
computes them after the scan, for all its slots at once, instead of one slot at a time inside it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.system import kinematics, kpi, network, prediction, reconstruction, scheduling, twin
from xsys_jax.config import SystemConfig

__all__ = [
    "GPU_UNROLL",
    "Pipeline",
    "SystemParams",
    "EpisodeParams",
    "Carry",
    "SlotInput",
    "SlotOutput",
    "Summary",
    "system_params",
    "init_carry",
    "slot_inputs",
    "step",
    "observe",
    "scan_observed",
    "rollout",
    "episode",
    "summarise",
]

GPU_UNROLL = 4  # slots per iteration of the slot scan on a GPU (results/bench/NOTES.md, the unroll line)


class SystemParams(NamedTuple):
    """The sweepable physical parameters (float32 scalars).

    Attributes:
      delay_mean, delay_std: packet delay law N(mean, std), in slots.
      loss_prob: packet loss probability.
      kp, kd: PD gains of the twin (1/s^2, 1/s).
      omega_pos, omega_rot: error weights.
    """

    delay_mean: jax.Array
    delay_std: jax.Array
    loss_prob: jax.Array
    kp: jax.Array
    kd: jax.Array
    omega_pos: jax.Array
    omega_rot: jax.Array


class EpisodeParams(NamedTuple):
    """Everything dynamic an episode needs: ``system`` (:class:`SystemParams`), ``scheduler`` and
    ``predictor`` (their own parameter pytrees; ``()`` when they have none)."""

    system: SystemParams
    scheduler: Any = ()
    predictor: Any = ()


def system_params(cfg: SystemConfig) -> SystemParams:
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return SystemParams(
        f(cfg.delay_mean_ms / cfg.slot_ms), f(cfg.delay_std_ms / cfg.slot_ms), f(cfg.loss_prob),
        f(cfg.kp), f(cfg.kd), f(cfg.omega_pos), f(cfg.omega_rot),
    )


@dataclasses.dataclass(frozen=True)
class Pipeline:
    """The static part of the system: hashable, closed over by the compiled program.

    Attributes:
      cfg: the system config.
      predictor: a :class:`prediction.Predictor`.
      scheduler: a :class:`scheduling.Scheduler`.
      twin: a :class:`twin.Twin`, the twin model (by default the config's ``twin_model``).
      backend: kinematics backend of the twin's rendering ("mjx", "brax" or "chain").
      capacity: in-flight ring entries per joint (slots).
      num_slots: the episode length T (slots).
      unroll: the slot scan's unroll factor. Default: by platform, :data:`GPU_UNROLL` on a GPU, where each
        loop iteration costs its own bookkeeping and the unrolled slots share it; 1 on the CPU, where the
        cost is the slots' arithmetic and a longer body only compiles longer.
      branchless: compute the periodic steps (prediction, decision, control, rendering) every slot and
        select, instead of ``lax.cond``. Faster on a GPU, where a conditional costs a host round trip;
        on the CPU a skipped branch saves its work. Default: by platform. Decisions are identical;
        floats differ only by rounding.
      block_scan: with ``predict_every > 1``, scan blocks of ``predict_every`` slots whose first slot alone
        runs the predictor (:func:`scan_slots`); False: one scan over slots, the predictor's slots picked
        by ``branchless``'s rule.
    """

    cfg: SystemConfig
    predictor: prediction.Predictor
    scheduler: scheduling.Scheduler
    twin: twin.Twin
    backend: str
    capacity: int
    num_slots: int
    unroll: int = 1
    branchless: bool = False
    block_scan: bool = True

    @staticmethod
    def build(cfg: SystemConfig, predictor: str | prediction.Predictor = "hold",
              scheduler: str | scheduling.Scheduler = "every_slot", num_slots: int | None = None,
              backend: str | None = None, unroll: int | None = None, branchless: bool | None = None,
              block_scan: bool = True, twin: str | twin.Twin | None = None) -> "Pipeline":
        """Predictor, scheduler and twin by name or as plug-ins; ``twin=None``: the config's ``twin_model``."""
        pred = prediction.get(predictor) if isinstance(predictor, str) else predictor
        sched = scheduling.get(scheduler, cfg.num_joints) if isinstance(scheduler, str) else scheduler
        model = _twin_model(cfg.twin_model if twin is None else twin)
        be = kinematics.DEFAULT_BACKEND if backend is None else backend
        n = cfg.episode_slots if num_slots is None else int(num_slots)
        if n <= cfg.w_l:
            raise ValueError(f"an episode of {n} slots must be longer than the reconstruction window W_l = {cfg.w_l}")
        on_gpu = jax.default_backend() in ("gpu", "cuda", "rocm")
        if branchless is None:
            branchless = on_gpu
        if unroll is None:
            unroll = GPU_UNROLL if on_gpu else 1
        return Pipeline(cfg, pred, sched, model, be, network.capacity(cfg), n, unroll, bool(branchless),
                        bool(block_scan))

    @property
    def num_joints(self) -> int:
        return self.cfg.num_joints

    @property
    def slot_s(self) -> float:
        return self.cfg.slot_ms / 1000.0


def _twin_model(choice: str | twin.Twin) -> twin.Twin:
    return twin.get(choice) if isinstance(choice, str) else choice


class Carry(NamedTuple):
    """The state of one episode between slots (docs/pipeline.md "State").

    Attributes:
      queue: :class:`network.Queue`, packets in flight.
      received: :class:`reconstruction.Received`, the two newest samples per joint.
      history: :class:`reconstruction.History` for window predictors, else ``()``.
      forecast: the predictor's newest forecast; t1 its slot (int32).
      twin: the twin model's state (its ``theta [I]``: the scheduled joints); target ``[I]`` the control's
        held target theta*.
      display: :class:`twin.Display`.
      horizon: ``[I]`` int32, z in force.
      sched: the scheduler's state.
      packets: ``[I]`` int32, packets sent so far per joint; clipped, overwrites: int32 counters.
    """

    queue: network.Queue
    received: reconstruction.Received
    history: Any
    forecast: Any
    t1: jax.Array
    twin: Any
    target: jax.Array
    display: twin.Display
    horizon: jax.Array
    sched: Any
    packets: jax.Array
    clipped: jax.Array
    overwrites: jax.Array


class SlotInput(NamedTuple):
    """The per-slot inputs, scanned over. Attributes: t (slot); refresh (bool, a display refresh);
    q ``[7]`` (rad); pos ``[3]`` (m), quat ``[4]``: the real flange pose; jac ``[6, 7]`` or ``()``;
    noise: the slot's draws (:func:`network.noise` of the episode's key and ``t``), drawn for all the
    slots before the scan rather than one slot at a time inside it."""

    t: jax.Array
    refresh: jax.Array
    q: jax.Array
    pos: jax.Array
    quat: jax.Array
    jac: Any
    noise: network.SlotNoise


class SlotOutput(NamedTuple):
    """Per-slot trace (on request). Attributes: e (pose error), r (reward), send ``[I]``, horizon
    ``[I]``, theta ``[I]`` (twin at the start of the slot), target ``[I]`` (held theta*), forecast
    ``[I]`` (tau_hat(t1 + z)), disp_pos ``[3]``, disp_quat ``[4]``, received ``[I]`` (count so far),
    shown ``[7]`` (the configuration on screen). :func:`step` leaves e, disp_pos and disp_quat None;
    :func:`observe` fills them from shown."""

    e: Any
    r: jax.Array
    send: jax.Array
    horizon: jax.Array
    theta: jax.Array
    target: jax.Array
    forecast: jax.Array
    disp_pos: Any
    disp_quat: Any
    received: jax.Array
    shown: jax.Array


class Summary(NamedTuple):
    """One episode's results. Attributes: packets (total), packets_per_joint ``[I]``, packet_rate_hz,
    mean_error, error_cvar (CVaR_0.95 of e(t) over slots), mean_reward, clipped_delays, overwrites (0)."""

    packets: jax.Array
    packets_per_joint: jax.Array
    packet_rate_hz: jax.Array
    mean_error: jax.Array
    error_cvar: jax.Array
    mean_reward: jax.Array
    clipped_delays: jax.Array
    overwrites: jax.Array


def init_carry(pipe: Pipeline, eparams: EpisodeParams, q0: jax.Array) -> Carry:
    """The state before slot 0: twin at ``q0``, nothing received, the initial configuration on screen."""
    n_j = pipe.num_joints
    q0 = q0.astype(jnp.float32)
    hist = reconstruction.init_history(n_j, pipe.cfg.w_l) if pipe.predictor.needs_window else ()
    return Carry(
        queue=network.init(n_j, pipe.capacity),
        received=reconstruction.init_received(n_j),
        history=hist,
        forecast=pipe.predictor.init_forecast(q0[:n_j]),
        t1=jnp.zeros((), jnp.int32),
        twin=pipe.twin.init(q0, n_j),
        target=q0[:n_j],
        display=twin.init_display(q0, pipe.cfg.render_latency_frames),
        horizon=jnp.ones((n_j,), jnp.int32),
        sched=pipe.scheduler.init(eparams.scheduler, q0),
        packets=jnp.zeros((n_j,), jnp.int32),
        clipped=jnp.zeros((), jnp.int32),
        overwrites=jnp.zeros((), jnp.int32),
    )


def _every(t, n: int):
    return (t % n) == 0


def _maybe(pipe: "Pipeline", always: bool, pred, true_fn, false_fn):
    """``true_fn()`` if ``pred`` else ``false_fn()``; ``always``: statically true."""
    if always:
        return true_fn()
    if pipe.branchless:
        return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), true_fn(), false_fn())
    return jax.lax.cond(pred, true_fn, false_fn)


def step(pipe: Pipeline, eparams: EpisodeParams, q0: jax.Array, carry: Carry, inp: SlotInput,
         predict_now: bool | None = None) -> tuple[Carry, SlotOutput]:
    """One slot of docs/pipeline.md, steps 1-8, but for the kinematics of steps 6 and 7: the display
    captures a configuration, and ``e``, ``disp_pos`` and ``disp_quat`` of the output are None until
    :func:`observe`. ``predict_now``: whether this slot runs the predictor, if known when tracing
    (:func:`scan_slots`); None: decided from ``t`` and ``predict_every``."""
    cfg, sp = pipe.cfg, eparams.system
    n_j = pipe.num_joints
    t = inp.t
    init_q = q0[:n_j].astype(jnp.float32)
    noise = inp.noise

    # 1. Delivery.
    queue, arrived = network.deliver(carry.queue, t)
    received = reconstruction.receive(carry.received, queue.stamp, queue.value, arrived)
    history = carry.history
    if pipe.predictor.needs_window:
        history = reconstruction.record(history, queue.stamp, queue.value, arrived, t)

    # 2. Prediction.
    def predict():
        win = None
        if pipe.predictor.window_means is not None:
            win = reconstruction.window_means(history, received, t, cfg.w_p, init_q, *pipe.predictor.window_means)
        elif pipe.predictor.needs_window:
            win = reconstruction.window(history, received, t, cfg.w_p, init_q)
        return pipe.predictor.predict(eparams.predictor, received, win, t, init_q), t.astype(jnp.int32)

    if predict_now is None:
        forecast, t1 = _maybe(pipe, cfg.predict_every == 1, _every(t, cfg.predict_every), predict,
                              lambda: (carry.forecast, carry.t1))
    else:
        forecast, t1 = predict() if predict_now else (carry.forecast, carry.t1)

    # 3. Decision.
    obs = scheduling.Observation(t, inp.q, inp.jac)

    def decide():
        return pipe.scheduler.act(eparams.scheduler, carry.sched, obs, noise.key)

    def wait():
        return scheduling.Action(jnp.zeros((n_j,), bool), carry.horizon), carry.sched

    action, sched = _maybe(pipe, cfg.decide_every == 1, _every(t, cfg.decide_every), decide, wait)
    send = action.send.astype(bool)
    horizon = jnp.clip(action.horizon.astype(jnp.int32), 1, cfg.h)

    # 4. Network.
    delay, clipped = network.delays(sp.delay_mean, sp.delay_std, noise.zeta, pipe.capacity - 1)
    lost = noise.u < sp.loss_prob
    queue, overwrites = network.enqueue(queue, t, send, inp.q[:n_j].astype(jnp.float32), delay, lost)

    # 5. Control.
    t_target = t1 + horizon
    value = pipe.predictor.value_at(forecast, t_target)

    def control():
        vel = pipe.predictor.velocity_at(forecast, t_target, pipe.slot_s)
        return pipe.twin.control(carry.twin, value, vel, inp.q, sp.kp, sp.kd, pipe.slot_s), value

    tw, target = _maybe(pipe, cfg.n_c == 1, _every(t, cfg.n_c), control, lambda: (carry.twin, carry.target))

    # 6. Rendering (the configuration; its pose in observe).
    def render():
        return twin.capture(carry.display, jnp.concatenate([tw.theta, inp.q[n_j:].astype(jnp.float32)]))

    display = _maybe(pipe, False, inp.refresh, render, lambda: carry.display)

    # 7. KPI (the reward; the pose error in observe).
    r = kpi.reward(send)

    # 8. Twin.
    out = SlotOutput(None, r, send, horizon, tw.theta, target, value, None, None, received.count, display.shown)
    new = Carry(
        queue=queue, received=received, history=history, forecast=forecast, t1=t1,
        twin=pipe.twin.advance(tw, pipe.slot_s),
        target=target, display=display, horizon=horizon, sched=sched,
        packets=carry.packets + send.astype(jnp.int32),
        clipped=carry.clipped + jnp.sum(clipped & send & ~lost).astype(jnp.int32),
        overwrites=carry.overwrites + overwrites.astype(jnp.int32),
    )
    return new, out


@functools.lru_cache(maxsize=256)
def _shown_slots(pipe: Pipeline, length: int) -> int:
    """The most slots, among ``length`` consecutive scanned slots, at which the configuration on screen
    may differ from the slot before's (the first slot counted): one plus the most refreshes in any such
    run of the pipeline's refresh schedule, read past the episode's end as :func:`slot_inputs` reads it."""
    mask = twin.refresh_mask(pipe.cfg, pipe.num_slots)
    ext = np.concatenate([mask, np.full(length, mask[-1])]).astype(np.int64)
    runs = np.concatenate([[0], np.cumsum(ext)])
    return min(length, int(np.max(runs[length:] - runs[:-length])) + 1)


def observe(pipe: Pipeline, eparams: EpisodeParams, inputs: SlotInput, out: SlotOutput) -> SlotOutput:
    """Steps 6 and 7's kinematics for outputs of :func:`step`, with the slots on the leading axis (or one
    slot) and any axes after it (episodes), the ``inputs`` they came from alike: the displayed pose, the
    forward kinematics of the configuration shown, and the pose error against the real flange's.

    The configuration shown changes only at refresh slots, so the forward kinematics runs only on the
    configurations of the first slot and of each refresh slot, and every slot takes the pose of the last
    of them at or before it: the same poses for the 6 % of the slots' kinematics at 60 Hz and 1 kHz."""
    sp = eparams.system
    refresh = jnp.asarray(inputs.refresh)
    length = refresh.shape[0] if refresh.ndim else 0
    marks = _shown_slots(pipe, length) if length else 0
    if marks and marks < length:
        shown = out.shown.reshape((length, -1, out.shown.shape[-1]))  # [L, B, 7]
        mark = refresh.reshape((length, -1)) | (jnp.arange(length) == 0)[:, None]  # [L, B]
        rank = jnp.cumsum(mark.astype(jnp.int32), axis=0) - 1  # the last mark at or before each slot
        # the k-th mark's slot: the count of slots before it, those of rank below k
        k = jnp.arange(marks, dtype=jnp.int32)[:, None, None]
        where = jnp.minimum(jnp.sum((rank[None] < k).astype(jnp.int32), axis=1), length - 1)  # [K, B]
        few = kinematics.ee_pose(jnp.take_along_axis(shown, where[..., None], axis=0), backend=pipe.backend)
        back = lambda a: jnp.take_along_axis(a, rank[..., None], axis=0).reshape(refresh.shape + a.shape[-1:])  # noqa: E731
        pose = kinematics.Pose(back(few.pos), back(few.quat))
    else:
        pose = kinematics.ee_pose(out.shown, backend=pipe.backend)
    e = kpi.pose_error(inputs.pos, inputs.quat, pose.pos, pose.quat, sp.omega_pos, sp.omega_rot)
    return out._replace(e=e, disp_pos=pose.pos, disp_quat=pose.quat)


def _chunk(length: int, multiple: int, most: int) -> int:
    """The largest divisor of ``length`` that is a multiple of ``multiple`` and at most ``most``; else
    ``length``."""
    for c in range(min(length, most), 0, -1):
        if length % c == 0 and c % multiple == 0:
            return c
    return length


def scan_observed(pipe: Pipeline, eparams: EpisodeParams, body, carry, inputs: SlotInput, aligned: bool,
                  keep=lambda out: out, chunk: int = 1000):
    """:func:`scan_slots` of ``body(carry, slot_input, predict_now) -> (carry, SlotOutput)`` (a
    :func:`step`) over the slots of ``inputs``, in chunks of at most ``chunk`` slots (a divisor of their
    count, whole blocks of ``predict_every`` when ``aligned``): each chunk's outputs are observed
    (:func:`observe`) once its slots have run, and only ``keep(outputs)`` is kept, so that memory grows
    with what is kept, not with the configurations shown."""
    length = jax.tree_util.tree_leaves(inputs)[0].shape[0]
    c = _chunk(length, pipe.cfg.predict_every if aligned else 1, chunk)

    def part(cr, xs):
        cr, out = scan_slots(pipe, body, cr, xs, aligned)
        return cr, keep(observe(pipe, eparams, xs, out))

    if c == length:
        return part(carry, inputs)
    tree = jax.tree_util.tree_map
    carry, ys = jax.lax.scan(part, carry, tree(lambda a: a.reshape((length // c, c) + a.shape[1:]), inputs))
    return carry, tree(lambda a: a.reshape((length,) + a.shape[2:]), ys)


def slot_inputs(pipe: Pipeline, q: jax.Array, kin: kinematics.ArmKinematics, key: jax.Array,
                start: int | jax.Array = 0) -> SlotInput:
    """The scanned inputs of the slots of ``q [L, 7]`` and the real arm's kinematics along it, the first of
    them slot ``start`` of the episode (an int, or traced: a segment's place is not known when tracing),
    with the draws of the episode's PRNG ``key`` at those slots; the refresh schedule is a constant of
    the pipeline."""
    t = start + jnp.arange(q.shape[0], dtype=jnp.int32)
    mask = jnp.asarray(twin.refresh_mask(pipe.cfg, pipe.num_slots))[jnp.minimum(t, pipe.num_slots - 1)]
    noise = jax.vmap(lambda s: network.noise(key, s, pipe.num_joints))(t)
    return SlotInput(t, mask, q, kin.pos, kin.quat, kin.jac if kin.jac is not None else (), noise)


def scan_slots(pipe: Pipeline, body, carry, inputs, aligned: bool):
    """``lax.scan`` of ``body(carry, slot_input, predict_now) -> (carry, y)`` over the slots of ``inputs`` (a
    :class:`SlotInput`, or any pytree whose leaves lead with the slot axis, e.g. several batches' inputs).

    With ``predict_every = n > 1``, and the slots in whole blocks of ``n`` whose first slot is a multiple of
    ``n`` (``aligned``, the caller's promise), it scans over blocks instead: each block's first slot runs
    the predictor and the other ``n - 1`` do not, both known when tracing. No slot then computes a
    prediction only to discard it, as the branchless select does (the GPU default), and no slot pays for
    a conditional. The results are those of the per-slot scan with ``lax.cond``."""
    n = pipe.cfg.predict_every
    length = jax.tree_util.tree_leaves(inputs)[0].shape[0]
    if n == 1 or not aligned or length % n or not pipe.block_scan:
        return jax.lax.scan(lambda c, x: body(c, x, None), carry, inputs, unroll=pipe.unroll)
    tree = jax.tree_util.tree_map
    blocks = tree(lambda a: a.reshape((length // n, n) + a.shape[1:]), inputs)

    def block(c, xb):
        c, y0 = body(c, tree(lambda a: a[0], xb), True)
        c, ys = jax.lax.scan(lambda c, x: body(c, x, False), c, tree(lambda a: a[1:], xb), unroll=pipe.unroll)
        return c, tree(lambda a, b: jnp.concatenate([a[None], b]), y0, ys)

    carry, ys = jax.lax.scan(block, carry, blocks)
    return carry, tree(lambda a: a.reshape((length,) + a.shape[2:]), ys)


def rollout(pipe: Pipeline, eparams: EpisodeParams, q0: jax.Array, carry: Carry, inputs: SlotInput,
            aligned: bool = False) -> tuple[Carry, SlotOutput]:
    """Run the slots of ``inputs`` from ``carry`` (a segment, for RL), observed (:func:`observe`).
    ``aligned``: the segment's first slot is a multiple of ``predict_every`` (see :func:`scan_slots`)."""
    body = lambda c, x, p: step(pipe, eparams, q0, c, x, p)  # noqa: E731
    carry, out = scan_slots(pipe, body, carry, inputs, aligned)
    return carry, observe(pipe, eparams, inputs, out)


def summarise(pipe: Pipeline, carry: Carry, errors: jax.Array, rewards: jax.Array) -> Summary:
    seconds = pipe.num_slots * pipe.slot_s
    packets = jnp.sum(carry.packets)
    return Summary(
        packets=packets,
        packets_per_joint=carry.packets,
        packet_rate_hz=packets.astype(jnp.float32) / seconds,
        mean_error=jnp.mean(errors),
        error_cvar=kpi.cvar(errors, 0.95),
        mean_reward=jnp.mean(rewards),
        clipped_delays=carry.clipped,
        overwrites=carry.overwrites,
    )


def episode(pipe: Pipeline, eparams: EpisodeParams, key: jax.Array, q: jax.Array,
            kin: kinematics.ArmKinematics, trace: bool = False) -> tuple[Summary, SlotOutput | None]:
    """One whole episode: ``q [T, 7]`` and the real arm's kinematics along it -> (Summary, trace).

    With ``trace=False`` only e(t) and r(t) are kept between slots (for the CVaR), not the full trace."""
    q = q.astype(jnp.float32)
    carry = init_carry(pipe, eparams, q[0])
    inputs = slot_inputs(pipe, q, kin, key)

    body = lambda c, x, p: step(pipe, eparams, q[0], c, x, p)  # noqa: E731
    keep = (lambda out: out) if trace else (lambda out: (out.e, out.r))
    carry, ys = scan_observed(pipe, eparams, body, carry, inputs, True, keep)
    errors, rewards = (ys.e, ys.r) if trace else ys
    return summarise(pipe, carry, errors, rewards), (ys if trace else None)
