"""The attention predictor's fused forecast kernel (xsys_jax.predictor.forecast_kernel) against
informer.apply_inputs, through Pallas's interpreter on the CPU."""

import dataclasses
from importlib import resources

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.config import SystemConfig
from xsys_jax.predictor import forecast_kernel as fk, informer, load
from xsys_jax.system import kinematics as K, pipeline as P, scheduling as S
from xsys_jax.trajectories import synthetic

# an odd-sized network beside the shipped one: 10 tokens (padded to 16), heads of 8 (padded to 16), 50 slots
_SMALL = informer.InformerConfig(w_p=100, h=50, num_joints=5, token_slots=10, d_model=16, num_heads=2, d_ff=24,
                                 encoder_layers=1, decoder_layers=1, label_tokens=4, baseline="mixture",
                                 mixture_span=20, mixture_offsets=False)


def _shipped():
    return informer.load(str(resources.files("xsys_jax").joinpath(load.DEFAULT_CHECKPOINT)))[:3]


def _perturbed(cfg, seed=1, scale=0.1):
    """Fresh params with every leaf moved (the zero-initialised head would make the model a fixed blend),
    on the host with NumPy's generator."""
    rng = np.random.default_rng(seed)
    params = informer.init(jax.random.key(seed), cfg)
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(np.asarray(a) + np.float32(scale) * rng.standard_normal(a.shape, dtype=np.float32)),
        params)


def _windows(cfg, norm, n, seed=0):
    """``n`` windows ``[n, W_p, I]`` (rad): sines of random amplitude, frequency and phase about the
    normaliser's mean, half of them with a random walk added."""
    rng = np.random.default_rng(seed)
    t = np.arange(cfg.w_p)[None, :, None] / 1000.0
    shape = (n, 1, cfg.num_joints)
    x = np.asarray(norm.mean) + rng.uniform(0.1, 1.0, shape) * np.sin(
        2 * np.pi * rng.uniform(0.1, 2.0, shape) * t + rng.uniform(0, 2 * np.pi, shape))
    walk = np.cumsum(rng.normal(0.0, 0.01, (n, cfg.w_p, cfg.num_joints)), axis=1)
    x[n // 2:] += walk[n // 2:]
    return jnp.asarray(x, jnp.float32)


def _both(params, cfg, norm, x):
    means, values = informer.window_inputs(cfg, x)
    want = jax.jit(lambda m, v: informer.apply_inputs(params, cfg, norm, m, v))(means, values)
    ops = fk.operands(params, cfg, norm)
    got = jax.jit(lambda m, v: fk.forecast(ops, cfg, m, v, interpret=True))(means, values)
    return np.asarray(got), np.asarray(want)


def test_the_kernel_is_the_shipped_network_on_windows():
    """The shipped network, ProbSparse as shipped and with full attention: the kernel's forecasts are
    XLA's to float32 rounding, and the two attentions differ by far more, so the selection is the same."""
    params, cfg, norm = _shipped()
    assert fk.fits(cfg)
    x = _windows(cfg, norm, 6)
    got, want = {}, {}
    for attention in ("probsparse", "full"):
        got[attention], want[attention] = _both(params, dataclasses.replace(cfg, attention=attention), norm, x)
        assert got[attention].shape == (6, cfg.h, cfg.num_joints)
        np.testing.assert_allclose(got[attention], want[attention], atol=3e-6, rtol=1e-6)
    assert np.max(np.abs(want["full"] - want["probsparse"])) > 1e-4
    assert np.max(np.abs(want["probsparse"] - np.asarray(x[:, -1:, :]))) > 0.1  # not the last value held


@pytest.mark.parametrize("sampled", [True, pytest.param(False, marks=pytest.mark.slow)], ids=["sampled", "exact"])
def test_the_kernel_is_an_odd_sized_network(sampled):
    """Widths that are not powers of two, padded in the kernel; the sparsity measure on sampled keys and
    on all of them."""
    cfg = dataclasses.replace(_SMALL, probsparse_sampled=sampled, probsparse_factor=1)
    assert informer.probsparse_sizes(cfg.input_tokens, 1, sampled)[0] == 3  # 3 of 10 queries attend
    params = _perturbed(cfg)
    norm = informer.Normaliser(jnp.zeros(5), jnp.full((5,), 0.3))
    got, want = _both(params, cfg, norm, _windows(cfg, norm, 5, seed=2))
    np.testing.assert_allclose(got, want, atol=3e-6, rtol=1e-6)


def test_the_kernel_refuses_other_networks_and_shapes():
    params, cfg, norm = _shipped()
    for other in (dataclasses.replace(cfg, mixture_offsets=True), dataclasses.replace(cfg, baseline="hold"),
                  dataclasses.replace(cfg, encoder_layers=2)):
        assert not fk.fits(other)
        with pytest.raises(ValueError, match="mixture head without offsets"):
            fk.operands(params, other, norm)
    ops = fk.operands(params, cfg, norm)
    means, values = jnp.zeros((cfg.input_tokens, 5)), jnp.zeros((4, 5))
    with pytest.raises(ValueError, match=r"means \[..., 40, 5\] and values \[..., 4, 5\]"):
        fk.forecast(ops, cfg, means[:-1], values, interpret=True)
    with pytest.raises(ValueError, match="same leading axes"):
        fk.forecast(ops, cfg, means[None], values, interpret=True)


def test_the_kernel_lowers_for_a_gpu_as_one_triton_call():
    """Lowered for CUDA (from any machine), a batch of windows is one Triton call (Pallas's Triton
    backend), one program per window."""
    params, cfg, norm = _shipped()
    ops = fk.operands(params, cfg, norm)
    means, values = jnp.zeros((7, cfg.input_tokens, 5)), jnp.zeros((7, 4, 5))
    text = jax.jit(lambda m, v: fk.forecast(ops, cfg, m, v, interpret=False)).trace(means, values).lower(
        lowering_platforms=("cuda",)).as_text()
    assert text.count("__gpu$xla.gpu.triton") == 1
    assert "grid_x = 7" in text


def test_load_predictor_takes_the_kernel_where_enabled(tmp_path, monkeypatch):
    """With the kernel enabled, ``load_predictor`` gives the kernel's operands and a predictor whose
    forecast is the model's (the kernel through the interpreter on the CPU); without, the params."""
    cfg = _SMALL
    params, norm = _perturbed(cfg, seed=3), informer.Normaliser(jnp.zeros(5), jnp.full((5,), 0.3))
    informer.save(tmp_path / "m.npz", params, cfg, norm, {"made_by": "test"})
    means, values = informer.window_inputs(cfg, _windows(cfg, norm, 1, seed=4)[0])
    forecasts = {}
    for on in (False, True):
        monkeypatch.setattr(fk, "ENABLED", on)
        predictor, pparams = load.load_predictor(tmp_path / "m.npz")
        assert isinstance(pparams, fk.Operands) == on
        assert predictor.window_means == (cfg.token_slots, informer.input_points(cfg))
        forecasts[on] = np.asarray(jax.jit(lambda p, predictor=predictor: predictor.predict(
            p, None, (means, values), jnp.int32(0), jnp.zeros(5)).values)(pparams))
    np.testing.assert_allclose(forecasts[True], forecasts[False], atol=3e-6)
    np.testing.assert_allclose(forecasts[False], informer.apply_inputs(params, cfg, norm, means, values), atol=1e-6)


@pytest.mark.slow
def test_load_predictor_puts_the_kernel_in_the_pipeline(tmp_path, monkeypatch):
    """With the kernel enabled, the loaded predictor's forecasts along an episode are those of the
    predictor without it (the kernel through the interpreter on the CPU)."""
    cfg = _SMALL
    params, norm = _perturbed(cfg, seed=3), informer.Normaliser(jnp.zeros(5), jnp.full((5,), 0.3))
    informer.save(tmp_path / "m.npz", params, cfg, norm, {"made_by": "test"})
    scfg = SystemConfig(episode_ms=600.0, w_l_ms=100.0, w_p_ms=100.0, h_ms=50.0, predict_every=50)
    q = synthetic.generate(jax.random.key(2), 600).q
    kin = K.along_trajectory(q, with_jacobian=False)
    forecasts = {}
    for on in (False, True):
        monkeypatch.setattr(fk, "ENABLED", on)
        predictor, pparams = load.load_predictor(tmp_path / "m.npz")
        assert isinstance(pparams, fk.Operands) == on
        pipe = P.Pipeline.build(scfg, predictor, "periodic", num_slots=600)
        ep = P.EpisodeParams(P.system_params(scfg), S.fixed_params(20, 3), pparams)
        forecasts[on] = np.asarray(jax.jit(lambda: P.episode(pipe, ep, jax.random.key(3), q, kin, trace=True))()[1]
                                   .forecast)
    np.testing.assert_allclose(forecasts[True], forecasts[False], atol=3e-6)
    assert np.ptp(forecasts[False][200:], axis=0).max() > 1e-2  # the forecasts move along the episode
