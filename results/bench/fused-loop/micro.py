"""Dependent policy forward passes in one kernel's loop, against one kernel launch per step.

    python results/bench/fused-loop/micro.py [SEEDS EPISODES STEPS [trunk]]     # default 10 80 400

``trunk``: every way leaves out the horizon head (the segment kernel computes it only in slots where a
joint sends), so the block way's weights fit a GPU's shared memory.

The question it answers: how long a slot step would take if a segment's slots ran inside one kernel
instead of as a chain of kernels in a device loop. Each step is one forward pass of the held preset's
policy per episode (the slot step's largest part), the next state a function of the logits, and the
step's send logits stored, as a rollout stores its outputs. Three ways, side by side in one process:

- ``xla``: ``lax.scan`` of :func:`xsys_jax.learn.rl.policy_apply` (unrolled 4, as the slot scan);
- ``kernel``: the same scan of :func:`xsys_jax.learn.policy_kernel.fused_logits` (one launch a step);
- ``loop``: one Pallas (Triton) kernel per episode that runs all ``STEPS`` steps in a ``fori_loop``.

Prints microseconds per step for each, twice, in alternation, and the largest difference of the final
states; writes ``$OUT/fused-loop-micro.json`` where ``OUT`` is set. Off a GPU the kernels run in
Pallas's interpreter, so only the differences mean anything there.
"""

import os
import statistics
import sys

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from xsys_jax.learn import rl
from xsys_jax.learn.policy_kernel import _pad, _pow2, fused_logits, padded_weights

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from micro_common import save, timed_calls  # noqa: E402

INTERPRET = jax.default_backend() != "gpu"
HORIZON = True  # False with the ``trunk`` argument


def _next(x, s, h):
    """The next state from the logits (shared by every way)."""
    first = jnp.sum(jnp.where(jnp.arange(s.shape[0]) == 0, s, 0.0))  # s[0], without a slice (Triton lowers none)
    return jnp.clip(x + 1e-3 * jnp.tanh(jnp.sum(h)) + 1e-3 * first, 0.0, 1.0)


def loop_kernel(cfg: rl.PolicyConfig, steps: int, warps: int = 4, transposed: bool = False):
    """One program per episode; ``transposed``: each layer's weights laid out ``[out, in]`` and summed
    along the last axis instead of the first."""
    d, n_send = _pow2(cfg.state_dim), _pow2(cfg.num_joints)

    def kernel(x_ref, w1, b1, w2, b2, ws1, bs1, wh1, bh1, ws2, bs2, wh2, bh2, x_out, send_out):
        def dense(x, w, b):
            if transposed:
                return jnp.sum(w[...] * x[None, :], axis=1) + b[...]
            return jnp.sum(x[:, None] * w[...], axis=0) + b[...]

        def body(i, x):
            f = jnp.tanh(dense(x, w1, b1))
            f = jnp.tanh(dense(f, w2, b2))
            s = dense(jnp.tanh(dense(f, ws1, bs1)), ws2, bs2)
            h = dense(jnp.tanh(dense(f, wh1, bh1)), wh2, bh2) if HORIZON else jnp.zeros((1,), jnp.float32)
            send_out[pl.ds(i, 1), :] = s[None, :]
            return jnp.where(jnp.arange(d) < cfg.state_dim, _next(x, s, h), 0.0)

        x_out[...] = jax.lax.fori_loop(0, steps, body, x_ref[...])

    def run(params, state):
        weights = padded_weights(params, cfg)
        if transposed:
            weights = [w.T if w.ndim == 2 else w for w in weights]
        args = [_pad(state.astype(jnp.float32), (d,))] + weights
        out_shape = (jax.ShapeDtypeStruct((d,), jnp.float32), jax.ShapeDtypeStruct((steps, n_send), jnp.float32))
        x, sends = pl.pallas_call(kernel, out_shape=out_shape, interpret=INTERPRET,
                                  compiler_params=pl_triton.CompilerParams(num_warps=warps))(*args)
        return x[: cfg.state_dim], sends[:, : cfg.num_joints]

    return run


def block_kernel(cfg: rl.PolicyConfig, steps: int, block: int, precision):
    """As :func:`loop_kernel`, one program per ``block`` episodes of a seed: each layer one matrix product
    of the block's states (Triton's ``dot`` at ``precision``)."""
    d = _pow2(cfg.state_dim)
    n_out = max(_pow2(cfg.num_joints), 16)  # Triton's products need 16 columns or more

    def kernel(x_ref, w1, b1, w2, b2, ws1, bs1, wh1, bh1, ws2, bs2, wh2, bh2, x_out, send_out):
        def dense(x, w, b):
            return jnp.dot(x, w[...], precision=precision) + b[...][None, :]

        def body(i, x):
            f = jnp.tanh(dense(x, w1, b1))
            f = jnp.tanh(dense(f, w2, b2))
            s = dense(jnp.tanh(dense(f, ws1, bs1)), ws2, bs2)
            h = dense(jnp.tanh(dense(f, wh1, bh1)), wh2, bh2) if HORIZON else jnp.zeros((x.shape[0], 1), jnp.float32)
            send_out[pl.ds(i, 1), :, :] = s[None]
            first = jnp.sum(jnp.where(jnp.arange(s.shape[1])[None, :] == 0, s, 0.0), axis=1)
            nxt = jnp.clip(x + 1e-3 * jnp.tanh(jnp.sum(h, axis=1))[:, None] + 1e-3 * first[:, None], 0.0, 1.0)
            return jnp.where(jnp.arange(d)[None, :] < cfg.state_dim, nxt, 0.0)

        x_out[...] = jax.lax.fori_loop(0, steps, body, x_ref[...])

    def run(params, states):
        n_ep = states.shape[0]
        weights = padded_weights(params, cfg)
        weights[8] = _pad(weights[8], (weights[8].shape[0], n_out))
        weights[9] = _pad(weights[9], (n_out,))
        args = [_pad(states.astype(jnp.float32), (n_ep, d))] + weights
        full = [pl.BlockSpec(w.shape, lambda e, n=w.ndim: (0,) * n) for w in weights]
        out_shape = (jax.ShapeDtypeStruct((n_ep, d), jnp.float32), jax.ShapeDtypeStruct((steps, n_ep, n_out), jnp.float32))
        x, sends = pl.pallas_call(
            kernel, out_shape=out_shape, grid=(n_ep // block,), interpret=INTERPRET,
            in_specs=[pl.BlockSpec((block, d), lambda e: (e, 0))] + full,
            out_specs=[pl.BlockSpec((block, d), lambda e: (e, 0)), pl.BlockSpec((steps, block, n_out), lambda e: (0, e, 0))],
            compiler_params=pl_triton.CompilerParams(num_warps=4))(*args)
        return x[:, : cfg.state_dim], jnp.swapaxes(sends[:, :, : cfg.num_joints], 0, 1)

    return run


def main(argv) -> int:
    global HORIZON
    HORIZON = "trunk" not in argv[3:]
    seeds, episodes, steps = (int(a) for a in (argv[:3] if len(argv) >= 3 else (10, 80, 400)))
    cfg = rl.PolicyConfig(state_dim=50, num_joints=5, num_bins=50, trigger_index=-1)  # the held preset's widths
    nets = jax.vmap(lambda k: rl.policy_init(k, cfg))(jax.random.split(jax.random.key(0), seeds))
    nets = jax.tree.map(lambda a: a + 0.05 * jax.random.normal(jax.random.key(1), a.shape), nets)
    x0 = jax.random.uniform(jax.random.key(2), (seeds, episodes, cfg.state_dim))
    per_episode = lambda f: jax.vmap(jax.vmap(f, (None, 0)), (0, 0))  # noqa: E731

    def scanned(forward):
        def one(net, x):
            def body(x, _):
                s, h = forward(net, x)
                return _next(x, s, h if HORIZON else 0.0 * h), s
            return jax.lax.scan(body, x, None, length=steps, unroll=4)
        return jax.jit(per_episode(one))

    ways = {"xla": scanned(lambda n, x: rl.policy_apply(n, cfg, x)),
            "kernel": scanned(lambda n, x: fused_logits(n, cfg, x, interpret=INTERPRET)),
            "loop": jax.jit(per_episode(loop_kernel(cfg, steps))),
            "loop-1warp": jax.jit(per_episode(loop_kernel(cfg, steps, warps=1))),
            "loop-t-1warp": jax.jit(per_episode(loop_kernel(cfg, steps, warps=1, transposed=True)))}
    if episodes % 16 == 0:  # one program per 16 episodes, the products in float32 and in three TF32 passes
        x3 = jax.lax.Precision.HIGHEST if INTERPRET else jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3  # the CPU has no TF32
        for name, prec in (("block", jax.lax.Precision.HIGHEST), ("block-tf32x3", x3)):
            ways[name] = jax.jit(jax.vmap(block_kernel(cfg, steps, 16, prec)))
    finals = {k: f(nets, x0) for k, f in ways.items()}
    diff = {k: float(jnp.max(jnp.abs(finals[k][0] - finals["xla"][0]))) for k in ways if k != "xla"}
    diff_send = {k: float(jnp.max(jnp.abs(finals[k][1] - finals["xla"][1]))) for k in ways if k != "xla"}
    print(f"max |difference| from xla: final states {diff}, send logits {diff_send}", flush=True)

    rows = []
    for name in [*ways, *ways]:
        f = ways[name]
        times = timed_calls(lambda: f(nets, x0), 5)
        us = statistics.median(times) / steps * 1e6
        rows.append(dict(way=name, us_per_step=us, times_s=times))
        print(f"{name:7s} {seeds} x {episodes} x {steps}: {us:8.2f} us a step", flush=True)
    save("results/bench/fused-loop/micro.py", argv, "fused-loop-micro.json", seeds=seeds, episodes=episodes,
         steps=steps, horizon_head=HORIZON, max_abs_difference=dict(final_state=diff, send_logits=diff_send), rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
