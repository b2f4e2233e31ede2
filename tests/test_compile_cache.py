"""The commands' persistent compilation cache (xsys_jax/compile_cache.py)."""

import os
import subprocess
import sys
from pathlib import Path

from xsys_jax import compile_cache
from conftest import ROOT


def test_the_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(compile_cache.ENV, "off")
    assert compile_cache.folder() is None and compile_cache.enable() is None
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "c"))
    assert compile_cache.folder() == tmp_path / "c"
    monkeypatch.delenv(compile_cache.ENV)
    assert compile_cache.folder() == Path(sys.prefix) / "xsys_jax-cache"  # .venv's own, gone with it


CHILD = """
import logging, sys, jax, jax.numpy as jnp
from xsys_jax import errors

logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(message)s")
jax.config.update("jax_log_compiles", True)  # cache hits and misses logged as warnings

def main():
    x = jnp.ones((64, 64))
    jax.block_until_ready(jax.jit(lambda x: jnp.sin(x @ x.T) + 1.0)(x))
    return 0

sys.exit(errors.run(main))
"""


def test_a_command_stores_its_programs_and_the_next_reads_them(tmp_path):
    """Two processes build the same program through errors.run: the first misses the cache and writes the
    program to the folder, the second hits it (JAX's own log says which) and writes nothing. The floor is
    JAX's setting: at 0 s every program is stored; at its default (a second) this quick one is not."""
    def run(cache, **floor):
        env = {k: v for k, v in os.environ.items() if k != "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"}
        env.update({compile_cache.ENV: str(tmp_path / cache), "PYTHONPATH": str(ROOT), **floor})
        return subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True,
                              check=True, timeout=300)

    hit = "Persistent compilation cache hit for 'jit__lambda'"
    first = run("cache", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    entries = sorted(p.name for p in (tmp_path / "cache").iterdir())
    second = run("cache", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    assert hit not in first.stderr and hit in second.stderr
    assert any(e.startswith("jit__lambda-") for e in entries), entries
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == entries
    run("default")
    assert not any(p.name.startswith("jit__lambda-") for p in (tmp_path / "default").iterdir())


KERNEL = """
import jax, jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

def double(x_ref, o_ref):
    o_ref[...] = x_ref[...] * 2.0

def lowered():
    f = jax.jit(lambda x: pl.pallas_call(double, out_shape=jax.ShapeDtypeStruct((16, 16), jnp.float32),
                                         compiler_params=plt.CompilerParams(num_warps=4, num_stages=1))(x))
    return f.trace(jnp.ones((16, 16))).lower(lowering_platforms=("cuda",)).as_text()
"""

LOWER = """
import hashlib, sys
from xsys_jax import compile_cache
compile_cache.enable()
import kernel
print(hashlib.sha256(kernel.lowered().encode()).hexdigest())
"""


def test_a_kernel_lowers_to_the_same_program_in_any_folder(tmp_path):
    """A Pallas kernel's module carries its source locations, and it is part of the compiled program (and
    so of the cache's key): with the cache on, paths inside the repository are relative, so two copies of a
    repository in different folders lower a kernel to the same program; with it off they do not."""
    for copy in ("a", "b"):
        (tmp_path / copy / "xsys_jax").mkdir(parents=True)
        (tmp_path / copy / "xsys_jax" / "__init__.py").write_text("")
        (tmp_path / copy / "xsys_jax" / "compile_cache.py").write_text((ROOT / "xsys_jax" / "compile_cache.py").read_text())
        (tmp_path / copy / "kernel.py").write_text(KERNEL)

    def digest(copy, cache):
        env = {**os.environ, compile_cache.ENV: cache, "PYTHONPATH": str(tmp_path / copy)}
        out = subprocess.run([sys.executable, "-c", LOWER], env=env, cwd=tmp_path / copy, capture_output=True,
                             text=True, check=True, timeout=120)
        return out.stdout.split()[-1]

    cache = str(tmp_path / "cache")
    assert digest("a", cache) == digest("b", cache)
    assert digest("a", "off") != digest("b", "off")  # the absolute paths differ in one letter
