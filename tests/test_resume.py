"""Training goes on after an interruption and ends bit for bit as if never interrupted; a non-finite
value stops it in the round it appears, naming what, where and which run."""

import dataclasses
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from xsys_jax import logs
from xsys_jax.config import load_config
from xsys_jax.learn import checkpoint, train
from xsys_jax.learn.policy import load_policy

TINY = ["system.episode_ms=2500", "learn.segment_ms=500", "learn.parallel_episodes=2", "learn.episodes=6",
        "learn.seeds=2", "learn.predictor=linear", "learn.cvar_steps=20", "learn.eval_episodes=1",
        "learn.horizon_bins=10", "learn.hidden=16", "learn.update_epochs=1", "learn.select_episodes=1",
        "learn.select_confirm=1", "learn.gamma_c=0.05", "learn.cvar_pool=2"]


def _leaves(path):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(load_policy(path)[0])]


def _same_run(a: Path, b: Path, seeds: int):
    """The same output and last policies, the same /summary and the same training log, wall times aside."""
    for s in range(seeds):
        for name in (f"seed{s}_policy.npz", f"seed{s}_last_policy.npz"):
            for x, y in zip(_leaves(a / name), _leaves(b / name), strict=True):
                np.testing.assert_array_equal(x, y)
        ra, rb = logs.read_run(a / f"seed{s}.mcap"), logs.read_run(b / f"seed{s}.mcap")
        assert ra.complete and rb.complete
        drop = ("wall_s", "train_wall_s")
        for topic in ("/train", "/train/episodes", "/select", "/confirm", "/eval", "/summary"):
            ma = [{k: v for k, v in m.items() if k not in drop} for m in ra.messages.get(topic, [])]
            mb = [{k: v for k, v in m.items() if k not in drop} for m in rb.messages.get(topic, [])]
            assert ma == mb, topic


def test_a_run_stopped_after_each_round_and_resumed_ends_as_an_uninterrupted_one(tmp_path):
    cfg = load_config(None, TINY)
    whole = train.train(cfg, tmp_path / "whole", "cppo", progress=False)
    for k in (1, 2):  # stop after round 1, resume and stop after round 2, resume to the end
        part = train.train(cfg, tmp_path / "parts", "cppo", progress=False, resume=k > 1, stop_after=k)
        assert part["stopped_after"] == k
        assert logs.read_run(tmp_path / "parts/cppo/seed0.mcap").table("/train")["update"][-1] == 5 * k
    rest = train.train(cfg, tmp_path / "parts", "cppo", progress=False, resume=True)
    assert [r["constraint_statistic"] for r in rest["eval"]] == [r["constraint_statistic"] for r in whole["eval"]]
    _same_run(tmp_path / "whole/cppo", tmp_path / "parts/cppo", cfg.learn.seeds)
    # one name per quantity: no bare "cvar" anywhere in a run's log (error_cvar, cost_cvar, statistic)
    run = logs.read_run(tmp_path / "whole/cppo/seed0.mcap")
    keys = {k for msgs in run.messages.values() for m in msgs for k in m}
    assert "cvar" not in keys and {"error_cvar", "cost_cvar", "constraint_statistic"} <= keys
    # another config cannot resume from this checkpoint
    other = cfg.replace(learn=dataclasses.replace(cfg.learn, lr_actor=1e-3))
    with pytest.raises(checkpoint.CheckpointMismatch, match="learn.lr_actor: 0.0003 in the checkpoint, 0.001 now"):
        train.train(other, tmp_path / "parts", "cppo", progress=False, resume=True)


def test_a_non_finite_value_stops_training_in_its_round_naming_it(tmp_path):
    cfg = load_config(None, TINY + ["learn.lr_actor=1e30", "learn.lr_reward_critic=1e30", "learn.lr_cost_critic=1e30"])
    with pytest.raises(train.NonFiniteError) as info:
        train.train(cfg, tmp_path / "nan", "cppo", progress=False)
    msg = str(info.value)
    assert "stopped in round 1" in msg and "is not finite" in msg and "of run seed" in msg
    assert "update" in msg
    run = logs.read_run(tmp_path / "nan/cppo/seed0.mcap")  # the log up to the stop, closed properly
    assert run.complete and len(run.messages["/train"]) == 5
    assert not (tmp_path / "nan/cppo/checkpoint.npz").exists()  # none was good


def _rounds_done(ckpt: Path) -> int:
    if not ckpt.exists():
        return 0
    with np.load(ckpt) as data:
        return json.loads(str(data["meta"]))["rounds_done"]


def _cli(out: Path, resume: bool) -> list[str]:
    return [sys.executable, "-m", "xsys_jax", "train", "--out", str(out), *TINY, "learn.episodes=12",
            *(["--resume"] if resume else [])]


@pytest.mark.slow
def test_sigkill_at_random_points_then_resume_is_bit_identical(tmp_path):
    """The CLI run (6 rounds) killed with SIGKILL four times at random moments (during start-up and
    compilation, or just after a new checkpoint: in the next round, its validation or its logs), resumed
    each time, then let finish; against one run never killed."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    subprocess.run(_cli(tmp_path / "whole", False), check=True, env=env, capture_output=True)
    rng = random.Random(0)
    ckpt = tmp_path / "killed/cppo/checkpoint.npz"
    kills, resume, rounds_at_kill = 0, False, []
    while True:
        proc = subprocess.Popen(_cli(tmp_path / "killed", resume), env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        if kills < 4:
            seen = ckpt.stat().st_mtime_ns if ckpt.exists() else 0
            if rng.random() < 0.25:
                time.sleep(rng.uniform(1.0, 10.0))  # start-up, compilation or the log's replay
            else:
                while proc.poll() is None and (not ckpt.exists() or ckpt.stat().st_mtime_ns == seen):
                    time.sleep(0.02)
                time.sleep(rng.uniform(0.0, 0.6))
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                kills += 1
                rounds_at_kill.append(_rounds_done(ckpt))
                resume = True
                continue
        assert proc.wait() == 0
        break
    assert kills == 4, kills
    print("rounds done at each kill:", rounds_at_kill)
    _same_run(tmp_path / "whole/cppo", tmp_path / "killed/cppo", 2)
