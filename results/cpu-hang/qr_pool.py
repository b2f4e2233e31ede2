"""XLA:CPU's batched QR kernels and its intra-op pool: K orthogonal initialisers (``xsys_jax.nn.orthogonal``'s
steps) vmapped over S seeds in one program, run in a process pinned to two CPUs (the pool then has two
threads). Prints "finished" and the seconds five calls took, or never returns.

    taskset -c 0,1 python results/cpu-hang/qr_pool.py K S [--one-at-a-time]

The shapes cycle through a policy's (35, 64), (64, 64) and (64, 3). Without the flag each initialiser
decomposes with ``jnp.linalg.qr`` (one batched LAPACK kernel of S matrices); with ``--one-at-a-time``
with ``xsys_jax.nn.qr`` (a loop of single decompositions under vmap), as the package does.
"""

import sys
import time

import jax
import jax.numpy as jnp

from xsys_jax import nn

k, seeds = int(sys.argv[1]), int(sys.argv[2])
qr = nn.qr if "--one-at-a-time" in sys.argv else jnp.linalg.qr
shapes = [(35, 64), (64, 64), (64, 3)]


def init(key, shape):  # nn.orthogonal's steps, with the QR chosen above
    rows, cols = shape
    tall = (rows, cols) if rows >= cols else (cols, rows)
    q, r = qr(jax.random.normal(key, tall, jnp.float32))
    q = q * jnp.sign(jnp.diag(r))[None, :]
    return (q if rows >= cols else q.T).reshape(shape)


@jax.jit
def f(keys):
    return [jax.vmap(lambda key: init(jax.random.fold_in(key, i), shapes[i % 3]))(keys) for i in range(k)]


keys = jax.random.split(jax.random.key(0), seeds)
f.lower(keys).compile()
t = time.perf_counter()
for _ in range(5):
    jax.block_until_ready(f(keys))
print("finished", f"{time.perf_counter() - t:.3f}", flush=True)
