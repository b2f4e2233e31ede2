"""Training data for the predictor (docs/design.md section 7): (reconstructed window -> true future) pairs made
by this project's own scheduling, channel and reconstruction.

For an episode ``q [T, 7]`` and a scheduler, :func:`collect` runs the sender, the network and the
server's reception exactly as the pipeline does (docs/pipeline.md steps 1, 3, 4) and, at the sample slots
``t1``, reconstructs the window ``[t1 - W_p, t1 - 1]`` (eq. 1) — the predictor's input — beside the true
future ``q(t1 + 1 .. t1 + H)`` of the scheduled joints — its target (eq. 3). The twin, rendering and KPI
are not needed here and are not run.

:func:`build_dataset` spreads the data over packet rates (every slot, periodic, predictive deadband,
random sampling) and trajectory sources.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.system import network, reconstruction as R, scheduling as S
from xsys_jax.config import SystemConfig

__all__ = ["Windows", "sample_slots", "collect", "SCHEDULES", "build_dataset"]


class Windows(NamedTuple):
    """Attributes: x ``[N, W_p, I]`` reconstructed windows (rad); y ``[N, H, I]`` true futures (rad);
    rate_hz ``[N]`` the packet rate (all scheduled joints) of the episode each window comes from."""

    x: jax.Array
    y: jax.Array
    rate_hz: jax.Array


def sample_slots(cfg: SystemConfig, num_slots: int, stride: int) -> np.ndarray:
    """Prediction slots t1 with a full window behind and a full horizon ahead: W_l, W_l + stride, ..."""
    return np.arange(cfg.w_l, num_slots - cfg.h, stride, dtype=np.int32)


class _Carry(NamedTuple):
    queue: network.Queue
    received: R.Received
    history: R.History
    sched: object
    packets: jax.Array
    out: jax.Array
    k: jax.Array


def collect(cfg: SystemConfig, scheduler: S.Scheduler, sched_params, key: jax.Array, q: jax.Array,
            slots: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """Windows ``[K, W_p, I]`` at the (static) ``slots`` and the episode's packet count per joint ``[I]``."""
    n_j, w_p = cfg.num_joints, cfg.w_p
    cap = network.capacity(cfg)
    q = q.astype(jnp.float32)
    init_q = q[0, :n_j]
    mean = jnp.float32(cfg.delay_mean_ms / cfg.slot_ms)
    std = jnp.float32(cfg.delay_std_ms / cfg.slot_ms)
    num_slots = int(slots.max()) + 1 if len(slots) else 1
    is_sample = np.zeros(num_slots, bool)
    is_sample[slots] = True

    def step(c: _Carry, xs):
        t, sample, q_t = xs
        noise = network.noise(key, t, n_j)
        queue, arrived = network.deliver(c.queue, t)
        received = R.receive(c.received, queue.stamp, queue.value, arrived)
        history = R.record(c.history, queue.stamp, queue.value, arrived, t)

        def take(out):
            win = R.window(history, received, t, w_p, init_q)
            return jax.lax.dynamic_update_index_in_dim(out, win, c.k, axis=0)

        out = jax.lax.cond(sample, take, lambda o: o, c.out)
        action, sched = scheduler.act(sched_params, c.sched, S.Observation(t, q_t, ()), noise.key)
        send = action.send.astype(bool)
        delay, _ = network.delays(mean, std, noise.zeta, cap - 1)
        lost = noise.u < cfg.loss_prob
        queue, _ = network.enqueue(queue, t, send, q_t[:n_j], delay, lost)
        return _Carry(queue, received, history, sched, c.packets + send.astype(jnp.int32), out,
                      c.k + sample.astype(jnp.int32)), None

    carry = _Carry(
        network.init(n_j, cap), R.init_received(n_j), R.init_history(n_j, cfg.w_l),
        scheduler.init(sched_params, q[0]), jnp.zeros((n_j,), jnp.int32),
        jnp.zeros((len(slots), w_p, n_j), jnp.float32), jnp.zeros((), jnp.int32),
    )
    xs = (jnp.arange(num_slots, dtype=jnp.int32), jnp.asarray(is_sample), q[:num_slots])
    carry, _ = jax.lax.scan(step, carry, xs)
    return carry.out, carry.packets


def futures(cfg: SystemConfig, q: jax.Array, slots: np.ndarray) -> jax.Array:
    """True futures ``[K, H, I]``: ``q(t1 + 1 .. t1 + H)`` of the scheduled joints."""
    idx = jnp.asarray(slots)[:, None] + 1 + jnp.arange(cfg.h)[None, :]
    return q[idx][..., : cfg.num_joints].astype(jnp.float32)


# The spread of packet rates the predictor is trained under: (scheduler, parameters).
SCHEDULES = (
    ("every_slot", S.fixed_params(1)),
    ("periodic", S.fixed_params(1, 5)),
    ("periodic", S.fixed_params(1, 20)),
    ("periodic", S.fixed_params(1, 100)),
    ("deadband_linear", S.deadband_params(0.002)),
    ("deadband_linear", S.deadband_params(0.01)),
    ("random", S.random_params(0.05)),
    ("random", S.random_params(0.005)),
)


@functools.lru_cache(maxsize=64)
def _collector(cfg: SystemConfig, name: str, slots: tuple[int, ...]):
    """One compiled program per (system, scheduler kind, sample slots): the scheduler's parameters are
    arguments, so periodic 5 / 20 / 100 share it."""
    sched = S.get(name, cfg.num_joints)
    slots_np = np.asarray(slots, np.int32)
    return jax.jit(jax.vmap(lambda params, k, q: collect(cfg, sched, params, k, q, slots_np), in_axes=(None, 0, 0)))


def build_dataset(cfg: SystemConfig, key: jax.Array, q: jax.Array, stride: int = 250,
                  schedules=SCHEDULES) -> Windows:
    """Windows of every episode in ``q [B, T, 7]`` under every schedule: ``x [B * S * K, W_p, I]``."""
    num_slots = q.shape[1]
    slots = sample_slots(cfg, num_slots, stride)
    y = jax.vmap(lambda qq: futures(cfg, qq, slots))(q)  # [B, K, H, I]
    xs, ys, rates = [], [], []
    for k, (name, params) in enumerate(schedules):
        keys = jax.random.split(jax.random.fold_in(key, k), q.shape[0])
        win, packets = _collector(cfg, name, tuple(int(v) for v in slots))(params, keys, q)
        xs.append(win.reshape((-1,) + win.shape[2:]))
        ys.append(y.reshape((-1,) + y.shape[2:]))
        seconds = (int(slots.max()) + 1) * cfg.slot_ms / 1000.0
        rates.append(jnp.repeat(packets.sum(axis=1) / seconds, len(slots)))
    return Windows(jnp.concatenate(xs), jnp.concatenate(ys), jnp.concatenate(rates))
