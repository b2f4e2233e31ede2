"""Files written whole or not at all, and checkpoints opened with errors that name the file."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["write_text_atomic", "write_npz_atomic", "open_npz"]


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
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise error(f"{path} is not an .npz {what} ({e})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise error(f"{path} is not an .npz {what} (it holds a single array)")
    return data
