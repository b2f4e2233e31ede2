"""The attention predictor in the pipeline: a checkpoint loads into a Predictor whose forecasts are the
model applied to the reconstructed window (checked against the NumPy reference window)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.predictor import informer
from xsys_jax.system import kinematics as K, network, pipeline as P, reference, scheduling as S
from xsys_jax.config import SystemConfig
from xsys_jax.predictor.load import load_predictor
from xsys_jax.trajectories import synthetic

CFG = SystemConfig(episode_ms=600.0, w_l_ms=100.0, w_p_ms=100.0, h_ms=50.0, predict_every=50)


@pytest.mark.parametrize("head", [{}, {"baseline": "mixture", "mixture_span": 20}])
def test_checkpoint_plugs_into_the_pipeline(tmp_path, head):
    """The pipeline feeds the model the window's block means and values from the ring; its forecasts are
    the model on the NumPy reference's whole window (the "hold" head reads one value, the mixture four)."""
    mcfg = informer.InformerConfig(w_p=100, h=50, num_joints=5, token_slots=10, d_model=16, num_heads=2, d_ff=32,
                                   encoder_layers=1, decoder_layers=1, label_tokens=4, **head)
    params = informer.init(jax.random.key(0), mcfg)
    # make the model non-trivial: perturb every leaf (the zero-initialised head would make it hold), on the
    # host with NumPy's generator (no program to compile)
    rng = np.random.default_rng(1)
    params = jax.tree_util.tree_map(
        lambda l: jnp.asarray(np.asarray(l) + np.float32(0.05) * rng.standard_normal(l.shape, dtype=np.float32)), params)
    norm = informer.Normaliser(jnp.zeros(5), jnp.full((5,), 0.3))
    informer.save(tmp_path / "m.npz", params, mcfg, norm, {"made_by": "test"})
    predictor, pparams = load_predictor(tmp_path / "m.npz")
    assert predictor.needs_window and predictor.name == "attention"
    assert predictor.window_means == (10, informer.input_points(mcfg))

    q = synthetic.generate(jax.random.key(2), 600).q
    kin = K.along_trajectory(q, with_jacobian=False)
    pipe = P.Pipeline.build(CFG, predictor, "periodic", num_slots=600)
    ep = P.EpisodeParams(P.system_params(CFG), S.fixed_params(20, 3), pparams)
    key = jax.random.key(3)
    _, tr = jax.jit(lambda: P.episode(pipe, ep, key, q, kin, trace=True))()
    d = jax.jit(jax.vmap(lambda t: network.noise(key, t, 5)))(jnp.arange(600))
    apply = jax.jit(lambda p, n, w: informer.apply(p, mcfg, n, w))  # one compile for the three windows
    zeta, u = np.asarray(d.zeta, np.float64), np.asarray(d.u, np.float64)
    for t1 in (200, 350, 500):  # prediction slots (predict_every = 50); the target reads tau_hat(t1 + 20)
        window = reference.reference_window(CFG, np.asarray(q, np.float64), zeta, u, "hold", "periodic", t1, period=3)
        want = apply(params, norm, jnp.asarray(window, jnp.float32))[19]
        np.testing.assert_allclose(np.asarray(tr.forecast[t1]), np.asarray(want), atol=2e-4)
        np.testing.assert_allclose(np.asarray(tr.forecast[t1 + 49]), np.asarray(want), atol=2e-4)  # held
