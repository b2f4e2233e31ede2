"""Training with its programs kept traced (xsys_jax/program_cache.py) is the run tracing gives: once
exported, and once read back by a later process.

Slow (three trainings, each compiling its round and evaluation programs); the
default suite covers the mechanism on small programs in tests/test_program_cache.py (a program read back
is not traced and gives what tracing gives; the key; entries cut short; programs that cannot be
exported)."""

import numpy as np
import pytest

from xsys_jax import logs, program_cache
from xsys_jax.config import load_config
from xsys_jax.learn import selection, train

TINY = ["system.episode_ms=2500", "learn.segment_ms=500", "learn.parallel_episodes=2", "learn.episodes=4",
        "learn.seeds=2", "learn.predictor=linear", "learn.cvar_steps=20", "learn.eval_episodes=1",
        "learn.horizon_bins=10", "learn.hidden=16", "learn.update_epochs=1", "learn.cvar_pool=2",
        "learn.select_episodes=0"]


def _forget():  # the in-process programs, as a new process has none
    train._round_program.cache_clear()
    train._validating_round_program.cache_clear()
    selection._eval_program.cache_clear()


def _log(path):
    run = logs.read_run(path)
    drop = ("wall_s", "train_wall_s")
    return {t: [{k: v for k, v in m.items() if k not in drop} for m in run.messages.get(t, [])]
            for t in ("/train", "/train/episodes", "/eval", "/summary")}


@pytest.mark.slow
def test_training_exported_and_read_back_is_the_traced_run(tmp_path, monkeypatch):
    cfg = load_config(None, TINY)
    _forget()
    train.train(cfg, tmp_path / "traced", "cppo", progress=False)  # the cache off: jax.jit
    monkeypatch.setattr(program_cache, "folder", lambda: tmp_path / "programs")
    for run in ("exported", "read"):
        _forget()
        train.train(cfg, tmp_path / run, "cppo", progress=False)
        for s in range(2):
            with np.load(tmp_path / "traced/cppo" / f"seed{s}_policy.npz") as a, \
                    np.load(tmp_path / run / "cppo" / f"seed{s}_policy.npz") as b:
                for k in a.files:
                    np.testing.assert_array_equal(a[k], b[k])
            assert _log(tmp_path / run / "cppo" / f"seed{s}.mcap") == _log(tmp_path / "traced/cppo" / f"seed{s}.mcap")
    names = sorted(p.name.split("-")[0] for p in (tmp_path / "programs").glob("*.bin"))
    assert names == ["evaluation", "round"]  # both programs kept, none refused
    _forget()
