"""Files written whole or not at all, and checkpoints opened with errors that name the file."""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["write_text_atomic", "write_npz_atomic", "open_npz", "tree_arrays", "tree_from_arrays"]


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to a temporary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_npz_atomic(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> Path:
    """``np.savez`` to a temporary file beside ``path`` (flushed to disk), then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def open_npz(path: str | os.PathLike, what: str, error: type[Exception] = ValueError) -> np.lib.npyio.NpzFile:
    """Open an ``.npz`` for reading: FileNotFoundError if missing, ``error`` (naming the file and
    ``what`` it should be) if it is not an npz archive."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    with path.open("rb") as f:
        head = f.read(6)
    if head == b"\x93NUMPY":
        raise error(f"{path} is not an .npz {what} (it is an .npy file: a single array)")
    if head[:4] != b"PK\x03\x04":
        kind = "an MCAP file" if head[:5] == b"\x89MCAP" else "empty" if not head else "not a zip archive"
        raise error(f"{path} is not an .npz {what} ({kind})")
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise error(f"{path} is not a readable .npz {what} (a damaged or cut-short zip archive: {e})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise error(f"{path} is not an .npz {what} (it holds a single array)")
    return data


def tree_arrays(tree: Any, prefix: str) -> dict[str, np.ndarray]:
    """A pytree of arrays as ``.npz`` entries: ``<prefix>_0000 ...`` (the leaves in flattening order) and
    ``<prefix>_paths``, their key paths (``jax.tree_util.keystr``) as JSON."""
    import jax

    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    arrays = {f"{prefix}_{i:04d}": np.asarray(leaf) for i, (_, leaf) in enumerate(flat)}
    arrays[f"{prefix}_paths"] = np.array(json.dumps([jax.tree_util.keystr(k) for k, _ in flat]))
    return arrays


def tree_from_arrays(data: Mapping[str, np.ndarray], template: Any, prefix: str, where: str,
                     error: type[Exception] = ValueError, fill: Mapping[str, np.ndarray] | None = None) -> Any:
    """The pytree of :func:`tree_arrays` in the structure of ``template`` (a pytree of arrays or of
    ``jax.ShapeDtypeStruct``), leaves as jnp arrays. Every key path, shape and dtype must match the
    template's; ``fill`` supplies leaves (by key path) that older files lack. Raises ``error`` naming
    ``where`` otherwise."""
    import jax
    import jax.numpy as jnp

    if f"{prefix}_paths" not in data:
        raise error(f"{where}: no {prefix}_paths entry")
    paths = json.loads(str(data[f"{prefix}_paths"]))
    stored = dict(fill or {})
    for i, p in enumerate(paths):
        name = f"{prefix}_{i:04d}"
        if name not in data:
            raise error(f"{where} lacks key {name!r} (the leaf {p})")
        stored[p] = data[name]
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    want = [jax.tree_util.keystr(k) for k, _ in flat]
    if sorted(want) != sorted(stored):
        extra, lacking = sorted(set(stored) - set(want)), sorted(set(want) - set(stored))
        raise error(f"{where}: the stored leaves do not match the config (unexpected {extra}, missing {lacking})")
    leaves = []
    for p, (_, spec) in zip(want, flat):
        arr = np.asarray(stored[p])
        if arr.shape != tuple(spec.shape) or arr.dtype != spec.dtype:
            raise error(f"{where}: leaf {p} is {arr.dtype}{list(arr.shape)}, the config wants "
                        f"{spec.dtype}{list(spec.shape)}")
        leaves.append(jnp.asarray(arr))
    return jax.tree_util.tree_unflatten(treedef, leaves)
