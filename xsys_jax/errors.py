"""The errors a user's input causes, and how every command reports them.

:class:`UserError` is the base of every error that names a mistake in what was given (a config value, a
file, a policy or checkpoint, a command-line argument): ``ConfigError``, ``TrajectoryFileError``,
``PolicyError``, ``CheckpointError``, ``RunLogError`` and ``UsageError`` derive from it. :func:`run`
calls a command's ``main`` and turns any of them, and a missing or unreadable file, into one line on
stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Callable

__all__ = ["UserError", "UsageError", "ArgumentParser", "writable_folder", "run"]


class UserError(ValueError):
    """A mistake in the user's input; the message says what is wrong and where."""


class UsageError(UserError):
    """A command-line argument that cannot work, found before any computation."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose usage mistakes raise :class:`UsageError` (one line on stderr and exit code 2 through
    :func:`run`), pointing to ``--help``."""

    def error(self, message: str):
        raise UsageError(f"{message} (see {self.prog} --help)")


def writable_folder(path: str | Path, what: str = "--out") -> None:
    """:class:`UsageError` where folder ``path`` could not be made (a file on its way, or the nearest
    existing folder not writable), found without making anything."""
    path = Path(path)
    ancestor = next(p for p in (path, *path.parents) if p.exists() or p == p.parent)
    if not ancestor.is_dir():
        raise UsageError(f"{what} {path}: {ancestor} is not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise UsageError(f"{what} {path}: {ancestor} is not writable")


def message(err: BaseException) -> str:
    """One line for a user error or a file-system error."""
    if isinstance(err, OSError) and err.filename is not None:
        return f"{err.filename}: {err.strerror or err}"
    return " ".join(str(err).split("\n")[:1]) if not isinstance(err, UserError) else str(err)


def run(main: Callable[..., int], *args, **kwargs) -> int:
    """``main(*args, **kwargs)``, with a user error or a missing/unreadable file reported as one line
    (exit code 2) and Ctrl-C as ``interrupted`` (130). Turns on the persistent compilation cache
    (:mod:`xsys_jax.compile_cache`) first."""
    from xsys_jax import compile_cache

    compile_cache.enable()
    try:
        return main(*args, **kwargs)
    except (UserError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as err:
        print(f"error: {message(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
