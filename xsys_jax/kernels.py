"""The Pallas kernels that stand in for XLA's programs on a GPU, by name, for the commands that time them
on and off (``experiments/bench.py --kernel``, ``experiments/profile_round.py --kernel``).

=============  ==============================================  =========================================
name           module                                          default (``ENABLED``)
=============  ==============================================  =========================================
policy         :mod:`xsys_jax.learn.policy_kernel`             on one GPU
segment        :mod:`xsys_jax.learn.segment_kernel`            on one GPU
kinematics     :mod:`xsys_jax.system.kinematics_kernel`        on one GPU
=============  ==============================================  =========================================

Each module reads its ``ENABLED`` when its program is traced, so set them before anything runs.
"""

from __future__ import annotations

import importlib

from xsys_jax.errors import UserError

__all__ = ["NAMES", "states", "set_from"]

_MODULES = {"policy": "xsys_jax.learn.policy_kernel", "segment": "xsys_jax.learn.segment_kernel",
            "kinematics": "xsys_jax.system.kinematics_kernel"}
NAMES = tuple(_MODULES)


def _module(name: str):
    return importlib.import_module(_MODULES[name])


def states() -> dict[str, bool]:
    """Whether each kernel runs (its module's ``enabled()``)."""
    return {name: _module(name).enabled() for name in NAMES}


def set_from(items: list[str], flag: str = "--kernel") -> dict[str, bool]:
    """``NAME=on|off`` items -> each named kernel module's ``ENABLED``; returns :func:`states`. A bad item
    raises :class:`UserError` naming it (``flag``), before anything is set."""
    wanted = {}
    for item in items:
        name, _, value = item.partition("=")
        if name not in _MODULES or value not in ("on", "off"):
            raise UserError(f"{flag} {item}: expected NAME=on or NAME=off, NAME one of {', '.join(NAMES)}")
        wanted[name] = value == "on"
    for name, on in wanted.items():
        _module(name).ENABLED = on
    return states()
