"""The chain backend's pose and Jacobian along a batch of configurations as one Pallas kernel.

:func:`xsys_jax.system.kinematics.along_trajectory` runs the chain (:mod:`xsys_jax.system.kinematics`)
on every sample of the real arm's trajectory, 49 entries a configuration, every one a function of the
whole chain. XLA splits that elementwise work into several kernels, which recompute the shared entries
or pass them through memory. Here one program computes the entries of :data:`BLOCK` configurations in
registers, each once, from the angles laid out ``[8, n]`` (one row a joint, the eighth padding), and
writes them as rows ``[64, n]`` that XLA transposes back; the arithmetic is the chain's own function of
the entries, so the results are XLA's up to the rounding of another compilation.

:data:`ENABLED` is None: the kernel runs on a GPU where one device is visible and XLA's fusions
elsewhere (over several devices ``jit`` would replicate the call); True forces the kernel (through
Pallas's interpreter off a GPU, as the tests run it), False XLA's fusions.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

__all__ = ["ENABLED", "BLOCK", "enabled", "along"]

ENABLED: bool | None = None  # None: on one GPU (enabled); read when the kinematics is traced
BLOCK = 128  # configurations a program
NUM_JOINTS = 7


def enabled() -> bool:
    """Whether :func:`along` replaces XLA's fusions: :data:`ENABLED`, or where it is None, a GPU as the
    default backend with one device visible."""
    if ENABLED is None:
        return jax.default_backend() == "gpu" and jax.device_count() == 1
    return bool(ENABLED)


def along(entries: Callable[[list, bool], list], flat: jax.Array, with_jacobian: bool) -> tuple:
    """``(pos [n, 3], quat [n, 4], jac [n, 6, 7] or None)`` of the configurations ``flat [n, 7]``, where
    ``entries(angles, with_jacobian)`` maps the seven angles' arrays to the 7 pose entries (position, then
    quaternion) and, ``with_jacobian``, the Jacobian's 42 row by row, each an array of the angles' shape."""
    n = flat.shape[0]
    width = 7 + 42 * with_jacobian
    rows = 64 if with_jacobian else 8
    n_pad = max(1, -(-n // BLOCK)) * BLOCK  # one program at least: an empty batch too
    angles = jnp.pad(flat.astype(jnp.float32), ((0, n_pad - n), (0, 8 - NUM_JOINTS))).T  # [8, n_pad]

    def kernel(q_ref, o_ref):
        for r, v in enumerate(entries([q_ref[j, :] for j in range(NUM_JOINTS)], with_jacobian)):
            o_ref[r, :] = v

    out = pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((rows, n_pad), jnp.float32), grid=(n_pad // BLOCK,),
                         in_specs=[pl.BlockSpec((8, BLOCK), lambda i: (0, i))],
                         out_specs=pl.BlockSpec((rows, BLOCK), lambda i: (0, i)),
                         interpret=jax.default_backend() != "gpu")(angles)
    o = out[:width, :n].T  # rows past ``width`` are not written
    return o[:, :3], o[:, 3:7], (o[:, 7:].reshape(n, 6, NUM_JOINTS) if with_jacobian else None)
