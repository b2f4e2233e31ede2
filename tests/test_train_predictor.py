"""The train-predictor job end to end at its tiny scale (slow: about 90 s on two cores)."""

import numpy as np
import pytest

from xsys_jax.predictor import informer
from xsys_jax import logs
from xsys_jax.config import Config
from xsys_jax.predictor.load import load_predictor
from xsys_jax.predictor.train import SCALES, train


@pytest.mark.slow
def test_train_predictor_tiny(tmp_path):
    ckpt = train(Config(), SCALES["tiny"], tmp_path, "test", tmp_path / "p.npz")
    run = logs.read_run(tmp_path / "train_predictor.mcap")
    assert run.complete
    tr = run.table("/train")
    np.testing.assert_array_equal(tr["epoch"], [1, 2])
    forecasters = {m["forecaster"] for m in run.messages["/eval"]}
    assert forecasters == {"hold", "linear", "const_accel", "attention"}
    kept = run.messages["/checkpoint"][0]
    assert kept["val_mse_rad2"] == pytest.approx(min(tr["val_mse_rad2"]))
    params, mcfg, norm, meta = informer.load(ckpt)
    assert meta["command"] == "test" and mcfg.baseline == "mixture" and not mcfg.mixture_offsets
    predictor, _ = load_predictor(ckpt)
    assert predictor.name == "attention"
    assert (tmp_path / "predictor_eval.md").read_text().count("| attention |") == len(run.messages["/eval"]) // 4
    assert (tmp_path / "predictor_eval.png").stat().st_size > 10_000
    # a time limit already passed: one epoch, its model checkpointed and evaluated
    ckpt2 = train(Config(), SCALES["tiny"], tmp_path / "limited", "test", tmp_path / "q.npz", time_limit_s=0.0)
    run2 = logs.read_run(tmp_path / "limited" / "train_predictor.mcap")
    np.testing.assert_array_equal(run2.table("/train")["epoch"], [1])
    assert informer.load(ckpt2)[3]["kept_epoch"]["epoch"] == 1 and run2.messages["/eval"]


@pytest.mark.parametrize("power", [1.0, 2.0])
def test_horizon_weights_against_numpy(power):
    """w_h = 1 / RMS_h^power of linear extrapolation's normalised error over windows and joints, mean 1;
    linear extrapolation here is a NumPy line through the window's last two samples."""
    import jax
    import jax.numpy as jnp

    from xsys_jax.predictor import data as D
    from xsys_jax.predictor.train import horizon_weights

    cfg = informer.InformerConfig(w_p=40, h=20, num_joints=2, token_slots=5, d_model=16, num_heads=2, d_ff=32,
                                  encoder_layers=1, label_tokens=2)
    x = jnp.cumsum(jax.random.normal(jax.random.key(1), (6, 40, 2)) * 0.01, axis=1)
    y = x[:, -1:, :] + jnp.cumsum(jax.random.normal(jax.random.key(2), (6, 20, 2)) * 0.01, axis=1)
    norm = informer.fit_normaliser(x)
    w = np.asarray(horizon_weights(D.Windows(x, y, jnp.zeros(6)), norm, cfg, power))
    xn, yn, std = np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(norm.std, np.float64)
    k = np.arange(2, 22)[None, :, None]  # tau_hat(t1 + n) lies n + 1 slots past the window (t1 - 1)
    lin = xn[:, -1:, :] + k * (xn[:, -1:, :] - xn[:, -2:-1, :])
    rms = np.sqrt(np.mean(((lin - yn) / std) ** 2, axis=(0, 2)))
    want = 1.0 / rms ** power
    np.testing.assert_allclose(w, want / want.mean(), rtol=2e-4)


def test_the_shipped_checkpoint_is_what_make_predictor_trains():
    """The package's checkpoint has the network `TrainSettings.model` makes at `--scale cpu` (so `make
    predictor` rebuilds it), and its meta records that scale's settings."""
    from xsys_jax.predictor.load import DEFAULT_CHECKPOINT
    from xsys_jax.predictor.train import model_config
    from importlib import resources

    params, mcfg, norm, meta = informer.load(str(resources.files("xsys_jax").joinpath(DEFAULT_CHECKPOINT)))
    assert mcfg == model_config(Config(), SCALES["cpu"])
    assert [list(kv) for kv in SCALES["cpu"].model] == meta["settings"]["model"]
    assert (mcfg.token_slots, mcfg.d_model, mcfg.encoder_layers, mcfg.input_tokens) == (50, 32, 1, 40)
    assert norm.mean.shape == norm.std.shape == (mcfg.num_joints,)
