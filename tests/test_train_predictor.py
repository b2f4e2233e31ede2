"""The train-predictor job end to end at its tiny scale (slow: about 90 s on two cores)."""

import numpy as np
import pytest

from xsys_jax import informer, logs
from xsys_jax.config import Config
from xsys_jax.train_predictor import SCALES, load_predictor, train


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
