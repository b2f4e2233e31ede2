"""Strict JAX settings for every test, and the GPU skip."""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# the commands' persistent compilation cache stays off in tests (tests/test_compile_cache.py turns it on in
# a folder of its own), so that a test's first compile is a compile and nothing is written to the home
os.environ.setdefault("XSYS_JAX_CACHE", "off")
# The suite's programs are small and compiled once each, so LLVM's time dominates: optimisation level 1
# halves it (a tiny C-PPO training: 92 s of compilation -> 45 s); every test passes as at the default level
# and the whole suite takes about a third less time. Level 0 is not used: MJX's kinematics then runs for minutes.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1").strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "standard")
jax.config.update("jax_debug_nans", False)


def pytest_collection_modifyitems(config, items):
    if jax.default_backend() in ("gpu", "cuda", "rocm"):
        return
    skip = pytest.mark.skip(reason="needs a GPU (JAX sees only the CPU)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def load_experiment(name: str):
    """An ``experiments/<name>.py`` script imported as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
