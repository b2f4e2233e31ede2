"""The batch axes over all visible devices, with JAX's own sharding.

Training runs (seeds, sweep points) are independent, so their leading axis is split over a 1-D
:class:`jax.sharding.Mesh` named ``"runs"``; everything shared by the runs (the system's parameters,
the predictor) is replicated. ``jit`` then partitions the vmapped program itself: no collective is
needed, and the result is the one the unsharded program gives. On one device every helper here is the
identity.

    mesh = run_mesh(n_runs)                  # the devices that divide n_runs
    states = shard_runs(states, mesh)        # leading axis over "runs"
    shared = replicate(shared, mesh)
"""

from __future__ import annotations

from typing import Any

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["AXIS", "run_mesh", "shard_runs", "replicate", "describe"]

AXIS = "runs"


def run_mesh(n_runs: int, devices: int | None = None) -> Mesh:
    """A 1-D mesh over the largest number of the visible devices (at most ``devices``; ``None`` or 0:
    all) that divides ``n_runs``, so that every device holds the same number of runs."""
    avail = jax.devices()
    want = len(avail) if not devices else min(int(devices), len(avail))
    if n_runs < 1:
        raise ValueError(f"run_mesh: n_runs must be at least 1, got {n_runs}")
    d = max(k for k in range(1, want + 1) if n_runs % k == 0)
    return Mesh(avail[:d], (AXIS,))


def shard_runs(tree: Any, mesh: Mesh) -> Any:
    """Every array leaf of ``tree`` placed with its leading (run) axis split over the mesh."""
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, sharding), tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Every array leaf of ``tree`` copied to all devices of the mesh."""
    sharding = NamedSharding(mesh, PartitionSpec())
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, sharding), tree)


def describe(mesh: Mesh) -> str:
    devs = mesh.devices.reshape(-1)
    kinds = sorted({d.device_kind for d in devs})
    return f"{len(devs)} x {'/'.join(kinds)}"
