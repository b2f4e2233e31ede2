"""The CVaR threshold's subgradient steps as one Pallas kernel, for the update on a GPU.

Every update runs :func:`xsys_jax.learn.rl.cvar_threshold_update`'s ``K`` steps (the paper's 500) one
after another, and each step is a reduction over all the cost-return samples. XLA launches each step as
kernels of its own, so on a GPU the loop costs its steps' launch latency, not their arithmetic
(``results/bench/NOTES.md``). :func:`threshold_update` runs every step in one kernel: the samples stay on
the chip, and each step counts the samples above ``v`` in int32 (exact) and takes the step from that count
with the same float32 operations as the loop. Samples are padded to a power of two (Triton's block
shapes) with ``-inf``, which is above no threshold.

Under ``vmap`` (seeds) Pallas turns the batch axis into the kernel's grid: one program per threshold.

:data:`ENABLED` is False: the update keeps XLA's loop, since the kernel, faster alone, has not yet shown
its gain in a round (``results/bench/cvar-kernel/README.md``); None would run it on a GPU and the loop elsewhere
(:func:`enabled`). On the CPU it runs only through Pallas's interpreter (``interpret=True``), which the
tests use to check it. Nothing is differentiated through the threshold.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

__all__ = ["ENABLED", "MAX_SAMPLES", "enabled", "fits", "threshold_update"]

ENABLED: bool | None = False  # None: by platform, the kernel on a GPU; read when the update is traced
MAX_SAMPLES = 1 << 16  # one program holds its samples in registers: 64 a thread at 32 warps


def enabled() -> bool:
    """Whether :func:`rl.cvar_threshold_update` runs the kernel: :data:`ENABLED`, or where it is None, on
    a GPU."""
    return jax.default_backend() == "gpu" if ENABLED is None else bool(ENABLED)


def fits(samples: jax.Array) -> bool:
    """Whether the kernel takes these samples: one float32 row ``[N]`` of at most :data:`MAX_SAMPLES`."""
    return samples.ndim == 1 and samples.dtype == jnp.float32 and 0 < samples.shape[0] <= MAX_SAMPLES


def _warps(padded: int) -> int:
    return max(4, min(32, padded // 2048))  # about 64 samples a thread


def threshold_update(v: jax.Array, samples: jax.Array, alpha: float | jax.Array, beta: float | jax.Array,
                     steps: int, interpret: bool = False) -> jax.Array:
    """:func:`rl.cvar_threshold_update` in one kernel: ``steps`` (static) steps
    ``v <- v - beta * (1 - mean(samples > v) / alpha)`` from ``v`` ``[]``; ``samples [N]`` float32 with
    ``N <= MAX_SAMPLES``. Returns the new threshold ``[]``, the loop's value to float32 rounding (its
    exact value where division rounds as XLA's does, as in the interpreter). ``vmap`` it for a batch."""
    if not fits(samples):
        raise ValueError(f"cvar_kernel: needs one float32 row of at most {MAX_SAMPLES} samples, "
                         f"got {samples.dtype}{list(samples.shape)}")
    n = samples.shape[0]
    padded = 1 << (n - 1).bit_length()
    x = jnp.pad(samples, (0, padded - n), constant_values=-jnp.inf)
    f32 = lambda a: jnp.reshape(jnp.asarray(a, jnp.float32), (1,))  # noqa: E731

    def kernel(v_ref, alpha_ref, beta_ref, x_ref, out_ref):
        xs, a, b = x_ref[...], alpha_ref[...], beta_ref[...]

        def step(_, v_k):
            above = jnp.sum((xs > v_k[0]).astype(jnp.int32))
            tail = above.astype(jnp.float32) / jnp.float32(n)
            return v_k - b * (1.0 - tail / a)

        out_ref[...] = lax.fori_loop(0, int(steps), step, v_ref[...])

    out = pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((1,), jnp.float32), interpret=interpret,
                         compiler_params=pl_triton.CompilerParams(num_warps=_warps(padded)))(
        f32(v), f32(alpha), f32(beta), x)
    return out[0]
