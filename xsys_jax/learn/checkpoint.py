"""A training run's checkpoint: everything :func:`xsys_jax.learn.train.train` needs to go on after a kill.

Written at the end of every round (``OUT/<variant>/checkpoint.npz``, to a temporary name, then renamed):
the rounds done, the runs' :class:`~xsys_jax.learn.cppo.TrainState` (PRNG keys as their raw data), the
output rule's state (:class:`~xsys_jax.learn.selection.Selection`: the best policies so far, or every
qualifying snapshot), the training seconds so far, and a fingerprint of what the run was started with
(config, variant, run names and seeds, hyperparameters), so that a resume with anything else is refused.
Every later random number derives from the seed keys and the round index, so a resumed run ends with
the same policies and metrics, bit for bit, as one never interrupted.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np

from xsys_jax.errors import UserError
from xsys_jax.fileio import open_npz, tree_arrays, tree_from_arrays, write_npz_atomic

__all__ = ["CheckpointMismatch", "fingerprint", "save", "load"]

_FORMAT = "xsys_jax.train-checkpoint.v1"


class CheckpointMismatch(UserError):
    """A checkpoint that cannot continue this run (another config, or not a checkpoint at all)."""


def fingerprint(cfg_dict: dict, variant: str, names: list[str], seeds: list[int], hyper: dict) -> str:
    """What a run was started with, as canonical JSON."""
    return json.dumps(dict(config=cfg_dict, variant=variant, runs=names, seeds=seeds, hyper=hyper), sort_keys=True)


def _host_state(states):
    return states._replace(key=jax.random.key_data(states.key))


def save(path: Path, rounds_done: int, states, select, train_s: float, print_: str) -> Path:
    """Write the checkpoint after ``rounds_done`` rounds (``select`` may be None)."""
    arrays = tree_arrays(jax.device_get(_host_state(states)), "state")
    meta: dict[str, Any] = dict(format=_FORMAT, rounds_done=int(rounds_done), train_s=float(train_s),
                                fingerprint=print_, select=select is not None)
    if select is not None:
        arrays.update(tree_arrays(jax.device_get(select.policy), "best"))
        arrays["best_rate"], arrays["best_episode"] = np.asarray(select.rate), np.asarray(select.episode)
        meta["snapshots"] = [int(ep) for ep, _, _, _ in select.snapshots]
        for k, (_, policy, ok, rate) in enumerate(select.snapshots):
            arrays.update(tree_arrays(jax.device_get(policy), f"snap{k}"))
            arrays[f"snap{k}_ok"], arrays[f"snap{k}_rate"] = np.asarray(ok), np.asarray(rate)
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    return write_npz_atomic(Path(path), arrays)


def load(path: Path, states, select, print_: str) -> tuple[int, Any, float]:
    """Restore a :func:`save` file into ``states`` (a template of the same structure, returned filled) and
    ``select`` (filled in place). Returns ``(rounds_done, states, train_s)``. Raises
    :class:`CheckpointMismatch` if it was written by another run."""
    with open_npz(path, "training checkpoint", CheckpointMismatch) as data:
        arrays = {k: data[k] for k in data.files}
    try:
        meta = json.loads(str(arrays["meta"]))
    except (KeyError, ValueError):
        raise CheckpointMismatch(f"{path} is not a training checkpoint of this version") from None
    if meta.get("format") != _FORMAT:
        raise CheckpointMismatch(f"{path} is not a training checkpoint of this version ({_FORMAT})")
    if meta["fingerprint"] != print_:
        theirs, ours = json.loads(meta["fingerprint"]), json.loads(print_)
        diff = _first_difference(theirs, ours)
        raise CheckpointMismatch(f"--resume: {path} was written by another run ({diff}); start afresh without "
                                 "--resume, or in another --out")
    host = _host_state(states)
    template = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), host)
    restored = tree_from_arrays(arrays, template, "state", str(path), CheckpointMismatch)
    restored = restored._replace(key=jax.random.wrap_key_data(restored.key))
    if select is not None and meta["select"]:
        ptemp = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), select.policy)
        select.policy = tree_from_arrays(arrays, ptemp, "best", str(path), CheckpointMismatch)
        select.rate, select.episode = np.array(arrays["best_rate"]), np.array(arrays["best_episode"])
        select.snapshots = [(ep, tree_from_arrays(arrays, ptemp, f"snap{k}", str(path), CheckpointMismatch),
                             np.array(arrays[f"snap{k}_ok"]), np.array(arrays[f"snap{k}_rate"]))
                            for k, ep in enumerate(meta["snapshots"])]
    return int(meta["rounds_done"]), restored, float(meta["train_s"])


def _first_difference(a, b, where: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return _first_difference(a.get(k), b.get(k), f"{where}.{k}" if where else k)
    return f"{where}: {a!r} in the checkpoint, {b!r} now"
