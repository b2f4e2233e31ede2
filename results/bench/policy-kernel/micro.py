"""The policy's forward pass in a latency-bound loop, XLA's products against the fused kernel
(``xsys_jax.learn.policy_kernel``), side by side in one process.

    python results/bench/policy-kernel/micro.py [SEEDS EPISODES STEPS]     # default 10 80 4000

A ``lax.scan`` of ``STEPS`` dependent steps (unrolled 4, as the slot scan on a GPU), each one forward
pass of ``SEEDS`` policies over ``EPISODES`` states, vmapped as the rollout vmaps it, the next states a
function of the logits. Prints microseconds per step for each, twice, in alternation, and the largest
difference of the logits; writes ``$OUT/policy-kernel-micro.json`` where ``OUT`` is set. Off a GPU the
kernel runs in Pallas's interpreter, so only the difference means anything there.
"""

import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp

from xsys_jax.learn import rl
from xsys_jax.learn.policy_kernel import fused_logits

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from micro_common import save, timed_calls  # noqa: E402

INTERPRET = jax.default_backend() != "gpu"


def main(argv) -> int:
    seeds, episodes, steps = (int(a) for a in (argv[:3] if len(argv) >= 3 else (10, 80, 4000)))
    cfg = rl.PolicyConfig(state_dim=50, num_joints=5, num_bins=50, trigger_index=45, sharpness=100.0)  # the held preset's
    nets = jax.vmap(lambda k: rl.policy_init(k, cfg))(jax.random.split(jax.random.key(0), seeds))
    nets = jax.tree.map(lambda a: a + 0.05 * jax.random.normal(jax.random.key(1), a.shape), nets)
    x0 = jax.random.uniform(jax.random.key(2), (seeds, episodes, cfg.state_dim))
    per_episode = lambda f: jax.vmap(jax.vmap(f, (None, 0)), (0, 0))  # noqa: E731
    forwards = {"xla": per_episode(lambda n, s: rl.policy_apply(n, cfg, s)),
                "kernel": per_episode(lambda n, s: fused_logits(n, cfg, s, interpret=INTERPRET))}
    a, b = (jax.jit(forwards[k])(nets, x0) for k in ("xla", "kernel"))
    diff = [float(jnp.max(jnp.abs(u - v))) for u, v in zip(a, b)]
    print(f"max |difference|: send {diff[0]:.3g} (sharpness {cfg.sharpness:g}), horizon {diff[1]:.3g}", flush=True)

    def loop(apply):
        def body(x, _):
            s, h = apply(nets, x)
            return jnp.clip(x + 1e-3 * jnp.tanh(jnp.sum(h, axis=(-1, -2)))[..., None] + 1e-3 * s[..., :1], 0, 1), None
        return jax.jit(lambda x: jax.lax.scan(body, x, None, length=steps, unroll=4)[0])

    rows = []
    for name in ("xla", "kernel", "xla", "kernel"):
        f = loop(forwards[name])
        t0 = time.perf_counter()
        jax.block_until_ready(f(x0))
        first = time.perf_counter() - t0
        times = timed_calls(lambda: f(x0), 3)
        us = statistics.median(times) / steps * 1e6
        rows.append(dict(forward=name, us_per_step=us, times_s=times, first_call_s=first))
        print(f"{name:7s} {seeds} x {episodes}: {us:8.2f} us a step, first call {first:.1f} s", flush=True)
    save("results/bench/policy-kernel/micro.py", argv, "policy-kernel-micro.json", seeds=seeds, episodes=episodes,
         steps=steps, max_abs_difference=dict(send=diff[0], horizon=diff[1]), rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
