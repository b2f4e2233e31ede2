"""JAX's persistent compilation cache for the commands: a program compiled once is read from disk by every
later process that builds the same one (same computation, shapes, device and JAX version).

Every command turns it on through :func:`xsys_jax.errors.run`. The folder is ``$XSYS_JAX_CACHE``, by
default ``xsys_jax-cache`` in the Python environment's prefix (``.venv/xsys_jax-cache`` for the Makefile's
environment, so that ``make clean`` removes it); ``XSYS_JAX_CACHE=off`` leaves the cache off, and so does a
folder that cannot be created. Programs that compile in under JAX's floor are not stored: a second, unless
``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` says otherwise.

Source paths inside the repository's folder are written relative to it in the programs' locations
(``jax_hlo_source_file_canonicalization_regex``, unless it is set already). The Pallas kernels' modules
carry their kernels' source locations, and those modules are part of a program's key: with absolute paths,
a clone in another folder would compile every program with a kernel again.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

__all__ = ["ENV", "folder", "enable"]

ENV = "XSYS_JAX_CACHE"


def folder() -> Path | None:
    """The cache folder the environment asks for, or None when it is off."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() in ("off", "0", "none", "false"):
        return None
    return Path(value).expanduser() if value else Path(sys.prefix) / "xsys_jax-cache"


def enable() -> Path | None:
    """Point JAX's persistent cache at :func:`folder` (if it is on and can be created); returns it."""
    path = folder()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only prefix: compile as without the cache
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    if not jax.config.jax_hlo_source_file_canonicalization_regex:
        jax.config.update("jax_hlo_source_file_canonicalization_regex", "^" + re.escape(str(ROOT) + os.sep))
    return path


ROOT = Path(__file__).resolve().parents[1]
"""The repository's folder (the package's parent)."""
