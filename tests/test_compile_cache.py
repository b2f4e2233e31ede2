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
import logging, sys, time, jax, jax.numpy as jnp
from xsys_jax import errors

logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(message)s")
jax.config.update("jax_log_compiles", True)  # cache hits and misses logged as warnings

def main():
    def f(x):  # a program that takes several seconds to compile on the CPU, so well over the cache's floor
        for _ in range(1200):
            x = jnp.sin(x @ x.T)[:, :64] + jax.lax.fori_loop(0, 3, lambda i, y: jnp.tanh(y), x)
        return x
    lowered = jax.jit(f).lower(jnp.ones((64, 64)))
    t = time.perf_counter()
    lowered.compile()
    print(time.perf_counter() - t)
    return 0

sys.exit(errors.run(main))
"""


def test_a_command_stores_its_programs_and_the_next_reads_them(tmp_path):
    """Two processes build the same program through errors.run: the first misses the cache and writes the
    program to the folder, the second hits it (JAX's own log says which) and writes nothing."""
    env = {**os.environ, compile_cache.ENV: str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    run = lambda: subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True,  # noqa: E731
                                 check=True, timeout=300)
    first = run()
    assert float(first.stdout.split()[-1]) >= 1.0, "the test program compiles under the cache's one-second floor"
    entries = sorted(p.name for p in (tmp_path / "cache").iterdir())
    second = run()
    assert "Persistent compilation cache hit for 'jit_f'" not in first.stderr
    assert "Persistent compilation cache hit for 'jit_f'" in second.stderr
    assert len(entries) == 1 and sorted(p.name for p in (tmp_path / "cache").iterdir()) == entries
