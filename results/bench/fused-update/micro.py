"""An update's minibatch steps in one kernel's loop, against XLA's scan of them.

    python results/bench/fused-update/micro.py [SEEDS STEPS BATCH]     # default 10 32 256

The question it answers: how long an update's 32 minibatch steps (2 epochs x 16 minibatches of 256 at
the paper layout) would take as one kernel per seed instead of XLA's chain of about 85 kernels a step.
Each step is a stand-in of the same shape as the policy's: a three-layer tanh network of width 64
whose 16 outputs feed a log-sum-exp, a masked pick of each sample's action and a clipped ratio of
probabilities (PPO's surrogate), its gradient by ``jax.value_and_grad``, clipping by the global norm and
an Adam step. Two ways, side by side in one process, each timed twice in alternation:

- ``xla``: ``lax.scan`` over the steps of the step function, vmapped over seeds;
- ``kernel``: one Pallas (Triton) kernel per seed whose ``fori_loop`` runs the same step function,
  gradient included (``jax.value_and_grad`` traced inside the kernel), at 4 warps and at 8.

Prints microseconds per step and the largest difference of the final parameters; writes
``$OUT/fused-update-micro.json`` where ``OUT`` is set. Off a GPU the kernel runs in Pallas's interpreter,
so only the difference means anything there.
"""

import os
import statistics
import sys

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from micro_common import save, timed_calls  # noqa: E402

INTERPRET = jax.default_backend() != "gpu"
HI = jax.lax.Precision.HIGHEST
D, H, O = 64, 64, 16
LR, B1, B2, EPS, MAX_NORM = 3e-4, 0.9, 0.999, 1e-8, 0.5


def init(key):
    k = jax.random.split(key, 3)
    return [jax.random.normal(k[0], (D, H)) / 8.0, jnp.zeros((H,)), jax.random.normal(k[1], (H, H)) / 8.0,
            jnp.zeros((H,)), jax.random.normal(k[2], (H, O)) / 8.0, jnp.zeros((O,))]


def loss(params, x, adv, old, mask):
    w1, b1, w2, b2, w3, b3 = params
    h = jnp.tanh(jnp.dot(x, w1, precision=HI) + b1[None, :])
    h = jnp.tanh(jnp.dot(h, w2, precision=HI) + b2[None, :])
    logits = jnp.dot(h, w3, precision=HI) + b3[None, :]
    m = jnp.max(logits, axis=1, keepdims=True)
    lse = jnp.log(jnp.sum(jnp.exp(logits - m), axis=1)) + jnp.max(logits, axis=1)
    logp = jnp.sum(jnp.where(mask, logits, 0.0), axis=1) - lse
    ratio = jnp.exp(logp - old)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 0.8, 1.2) * adv)
    return jnp.mean(surrogate) * -1.0  # not -x: Triton's lowering refuses the neg of a literal autodiff leaves


def step(params, m, v, t, x, adv, old, mask):
    """One minibatch step: the gradient, clipped to MAX_NORM by the global norm, and Adam."""
    value, grads = jax.value_and_grad(loss)(params, x, adv, old, mask)
    norm = jnp.sqrt(sum(jnp.sum(g * g) for g in grads))
    scale = jnp.minimum(1.0, MAX_NORM / (norm + 1e-6))
    t = t + 1.0
    m = [B1 * a + (1.0 - B1) * g * scale for a, g in zip(m, grads)]
    v = [B2 * a + (1.0 - B2) * (g * scale) * (g * scale) for a, g in zip(v, grads)]
    c1, c2 = 1.0 - B1 ** t, 1.0 - B2 ** t
    params = [p - LR * (a / c1) / (jnp.sqrt(b / c2) + EPS) for p, a, b in zip(params, m, v)]
    return params, m, v, t, value


def xla_way(steps):
    def one(params, xs, adv, old, mask):
        zeros = [jnp.zeros_like(p) for p in params]

        def body(c, inp):
            p, m, v, t = c
            p, m, v, t, value = step(p, m, v, t, *inp)
            return (p, m, v, t), value

        (p, _, _, _), values = jax.lax.scan(body, (params, zeros, zeros, jnp.zeros(())), (xs, adv, old, mask))
        return p, values
    return jax.jit(jax.vmap(one))


def kernel_way(steps, warps=4):
    def kernel(*refs):
        p_refs, (x_ref, adv_ref, old_ref, mask_ref), outs = refs[:6], refs[6:10], refs[10:]
        params = [r[...] for r in p_refs]
        zeros = [jnp.zeros_like(p) for p in params]
        at = lambda r, k: jnp.sum(r[pl.ds(k, 1)], axis=0)  # noqa: E731  step k's minibatch

        def body(k, c):
            p, m, v, t = c
            p, m, v, t, value = step(p, m, v, t, at(x_ref, k), at(adv_ref, k), at(old_ref, k), at(mask_ref, k) > 0)
            outs[6][pl.ds(k, 1), :] = jnp.full((1, 16), value)
            return p, m, v, t

        p, _, _, _ = jax.lax.fori_loop(0, steps, body, (params, zeros, zeros, jnp.zeros((), jnp.float32)))
        for o, a in zip(outs[:6], p):
            o[...] = a

    def one(params, xs, adv, old, mask):
        shapes = [jax.ShapeDtypeStruct(p.shape, jnp.float32) for p in params] + [jax.ShapeDtypeStruct((steps, 16), jnp.float32)]
        res = pl.pallas_call(kernel, out_shape=shapes, interpret=INTERPRET,
                             compiler_params=pl_triton.CompilerParams(num_warps=warps))(*params, xs, adv, old, mask.astype(jnp.int32))
        return res[:6], res[6][:, 0]
    return jax.jit(jax.vmap(one))


def main(argv) -> int:
    seeds, steps, batch = (int(a) for a in (argv[:3] if len(argv) >= 3 else (10, 32, 256)))
    params = jax.vmap(init)(jax.random.split(jax.random.key(0), seeds))
    k = jax.random.split(jax.random.key(1), 4)
    xs = jax.random.uniform(k[0], (seeds, steps, batch, D))
    adv = jax.random.normal(k[1], (seeds, steps, batch))
    old = -jnp.log(float(O)) + 0.1 * jax.random.normal(k[2], (seeds, steps, batch))
    mask = jnp.arange(O)[None, None, None, :] == jax.random.randint(k[3], (seeds, steps, batch, 1), 0, O)
    ways = {"xla": xla_way(steps), "kernel": kernel_way(steps), "kernel-8warps": kernel_way(steps, 8)}
    finals = {name: f(params, xs, adv, old, mask) for name, f in ways.items()}
    diff = max(float(jnp.max(jnp.abs(a - b))) for w in ways if w != "xla" for a, b in zip(finals[w][0], finals["xla"][0]))
    moved = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(finals["xla"][0], params))
    print(f"max |difference| of the final parameters: {diff:.3g} (they moved by up to {moved:.3g})", flush=True)
    rows = []
    for name in [*ways, *ways]:
        times = timed_calls(lambda: ways[name](params, xs, adv, old, mask), 5)
        us = statistics.median(times) / steps * 1e6
        rows.append(dict(way=name, us_per_step=us, times_s=times))
        print(f"{name:13s} {seeds} x {steps} steps x {batch}: {us:9.2f} us a step", flush=True)
    save("results/bench/fused-update/micro.py", argv, "fused-update-micro.json", seeds=seeds, steps=steps,
         batch=batch, max_abs_difference=diff, moved=moved, rows=rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
