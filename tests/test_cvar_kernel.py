"""The CVaR threshold kernel (xsys_jax.learn.cvar_kernel) against rl.cvar_threshold_update's loop, through
Pallas's interpreter on the CPU."""

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from xsys_jax.learn import cvar_kernel, rl


def _loop(v, samples, alpha, beta, steps):
    """The loop itself, whatever cvar_kernel.ENABLED says."""
    return jax.vmap(lambda vv, xx: lax.fori_loop(
        0, steps, lambda _, w: w - beta * rl.cvar_subgradient(w, xx, alpha), vv))(v, samples)


def _samples(n, seeds=3, ties=False):
    x = jax.random.gamma(jax.random.key(n), 2.0, (seeds, n)) * jnp.array([[0.5], [3.0], [30.0]])[:seeds]
    return jnp.round(x) if ties else x


@pytest.mark.parametrize("n,ties", [(37, False), (1000, False), (1000, True)], ids=["37", "1000", "ties"])
def test_the_kernel_takes_the_loops_steps_over_seeds(n, ties):
    """Vmapped over seeds (the grid), from starts below, inside and above the samples, with traced
    alpha and beta: the same thresholds as the loop, bit for bit in the interpreter."""
    samples = _samples(n, ties=ties)
    v0 = jnp.array([-5.0, 4.0, 1e3], jnp.float32)  # below the samples, inside, above
    kernel = jax.jit(jax.vmap(lambda v, x, a, b: cvar_kernel.threshold_update(v, x, a, b, 500, interpret=True),
                              (0, 0, None, None)))
    loop = jax.jit(_loop, static_argnums=4)
    for alpha, beta in ((0.05, 2e-3), (0.2, 5e-2)):
        got = kernel(v0, samples, jnp.float32(alpha), jnp.float32(beta))
        want = loop(v0, samples, jnp.float32(alpha), jnp.float32(beta), 500)
        np.testing.assert_array_equal(got, want)
        assert float(jnp.max(jnp.abs(got - v0))) > 1.0  # the thresholds moved


def test_cvar_threshold_update_runs_the_kernel_where_enabled(monkeypatch):
    """With the kernel on, rl.cvar_threshold_update (and so the update) gives what the loop gives; one
    float32 row of at most MAX_SAMPLES fits, anything else is refused with a line naming it."""
    samples, v0 = _samples(1000), jnp.array([0.0, 4.0, 1e3], jnp.float32)
    want = jax.vmap(lambda v, x: rl.cvar_update(v, x, 0.05, 2e-3, 300))(v0, samples)
    calls = []

    def interpreted(*args, **kwargs):
        calls.append(1)
        return threshold_update(*args, **kwargs, interpret=True)

    threshold_update = cvar_kernel.threshold_update
    monkeypatch.setattr(cvar_kernel, "ENABLED", True)
    monkeypatch.setattr(cvar_kernel, "threshold_update", interpreted)
    got = jax.vmap(lambda v, x: rl.cvar_update(v, x, 0.05, 2e-3, 300))(v0, samples)
    assert calls  # the kernel ran
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    assert cvar_kernel.fits(jnp.zeros(cvar_kernel.MAX_SAMPLES))
    for bad in (jnp.zeros(cvar_kernel.MAX_SAMPLES + 1), jnp.zeros((2, 8)), jnp.zeros(8, jnp.int32)):
        assert not cvar_kernel.fits(bad)
        with pytest.raises(ValueError, match="cvar_kernel: needs one float32 row"):
            threshold_update(0.0, bad, 0.05, 2e-3, 10, interpret=True)


def test_the_kernel_lowers_for_a_gpu_as_one_triton_call():
    """Lowered for CUDA (from any machine): one Triton call for every seed, a program per seed."""
    f = jax.vmap(functools.partial(cvar_kernel.threshold_update, alpha=0.05, beta=2e-3, steps=500))
    text = jax.jit(f).trace(jnp.zeros(10), jnp.zeros((10, 32000))).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("xla.gpu.triton") == 1
    assert re.findall(r"grid_x = (\d+) : i32, grid_y = (\d+) : i32", text) == [("10", "1")]
