"""The baseline sweep: its MCAP logs, the best-horizon aggregation, the table and the figure."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax import logs
from xsys_jax.config import Config
from xsys_jax.trajectories import sources

from conftest import load_experiment as load




def test_baseline_family_logs_and_aggregates(tmp_path):
    bl = load("baselines")
    cfg = Config().replace(system=dict(episode_ms=800.0, w_l_ms=200.0, w_p_ms=200.0, h_ms=100.0))
    traj = sources.episodes(cfg, jax.random.key(0), 2)
    path = bl.run_family("periodic_linear", cfg, traj.q, tmp_path)
    run = logs.read_run(path)
    assert run.complete and run.config["system"]["episode_ms"] == 800.0
    ev = run.table("/eval")
    fam = bl.FAMILIES["periodic_linear"]
    assert len(ev["episode"]) == len(fam.values) * len(fam.horizons) * 2
    value = np.array([v[0] for v in ev["value"]])
    # periodic k: exactly 5 joints * 1000 / k packets per second (800 slots), each joint a fifth of it
    for k in fam.values:
        m = value == k
        sent = np.ceil(800 / k) * 5
        np.testing.assert_allclose(ev["packet_rate_hz"][m], sent / 0.8, rtol=1e-6)
        np.testing.assert_allclose(np.stack(ev["per_joint_rate_hz"][m].tolist()), sent / 0.8 / 5, rtol=1e-6)
    rows = bl.aggregate(tmp_path)
    assert len(rows) == len(fam.values)
    for r in rows:  # the reported horizon is the one with the lowest mean CVaR of Q_c for that k
        m = value == r["value"]
        per_z = {z: ev["cost_cvar"][m & (ev["horizon"] == z)].mean() for z in fam.horizons}
        assert r["horizon"] == min(per_z, key=per_z.get)
        assert r["cost_cvar"] == pytest.approx(per_z[r["horizon"]])
    bl.table(rows, tmp_path / "t.md", "note")
    text = (tmp_path / "t.md").read_text()
    assert text.count("| periodic_linear |") == len(fam.values)
    bl.figure(rows, tmp_path / "f.png")
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert bl.main(["--episodes", "0", "--out", str(tmp_path / "none")]) == 2 and not (tmp_path / "none").exists()


def test_learned_points_average_the_evaluated_seeds(tmp_path):
    bl = load("baselines")
    for s, (rate, qc) in enumerate([(10.0, 1.8), (14.0, 2.2)]):
        with logs.RunWriter(tmp_path / "cppo" / f"seed{s}.mcap", config={}) as w:
            w.write("/summary", dict(packet_rate_hz=rate, mean_error=0.01 * (s + 1), error_cvar=0.05,
                                     constraint_statistic=qc, constraint_budget=2.0))
    with logs.RunWriter(tmp_path / "wjm" / "seed0.mcap", config={}) as w:  # no evaluation: left out
        w.write("/train/episodes", dict(episode=32, packet_rate_hz=50.0))
    (tmp_path / "notes").mkdir()
    pts = bl.learned_points(tmp_path)
    assert [p["name"] for p in pts] == ["cppo"]
    p = pts[0]
    assert p["seeds"] == 2 and p["budget"] == 2.0
    assert p["packet_rate_hz"] == pytest.approx(12.0) and p["packet_rate_hz_sd"] == pytest.approx(2.0)
    assert p["cost_cvar"] == pytest.approx(2.0) and p["mean_error"] == pytest.approx(0.015)


# A tiny learner (two 400-slot segments, 2 episodes, 1 seed, few minibatch and CVaR steps), shared by the two
# bench tests below (both slow: make bench runs the same code); no validation or evaluation.
TINY = ["system.episode_ms=800", "system.w_l_ms=200", "system.w_p_ms=200", "system.h_ms=100",
        "learn.parallel_episodes=2", "learn.seeds=1", "learn.episodes=4", "learn.cvar_steps=5", "learn.minibatch=64",
        "learn.minibatches=2", "learn.update_epochs=1", "learn.select_episodes=0", "learn.select_confirm=0",
        "learn.eval_episodes=0"]


@pytest.mark.slow
def test_bench_round_counts_and_split(tmp_path, capsys):
    import json

    bench = load("bench")
    args = ["--only", "round", "--predictors", "linear", "--repeats", "1", "--out", str(tmp_path), *TINY]
    assert bench.main(args) == 0
    res = json.loads((tmp_path / "round-cpu.json").read_text())
    assert {"command", "device", "jax_version", "date", "rows"} <= res.keys()
    (row,) = res["rows"]
    assert (row["predictor"], row["predict_every"], row["seeds"], row["parallel_episodes"]) == ("linear", 1, 1, 2)
    # 800 slots in sequence, 2 segments -> 2 updates (as the learner's own counter saw them); each update has
    # 2 episodes x 400 decisions = 800 transitions: min(2, 800 // 64) = 2 minibatches x 1 epoch; 5 CVaR steps
    assert row["sequential_slot_steps"] == 800 and row["num_slots"] == 800
    assert row["updates"] == row["updates_run"] == 2
    assert row["transitions_per_update"] == 800 and row["minibatch_size"] == 64
    assert row["minibatch_steps"] == 1 * 2 * 2 and row["cvar_iterations"] == 5 * 2
    assert row["update_s"] == pytest.approx(row["round_s"] - row["rollout_s"])
    for part in ("rollout", "round", "trajectories"):
        assert row[f"{part}_compile_s"] == pytest.approx(row[f"{part}_first_call_s"] - row[f"{part}_s"])
        assert row[f"{part}_first_call_s"] > row[f"{part}_s"] > 0  # the first call compiles
    assert "validation_s" not in row and row["peak_bytes_in_use"] is None  # no validation asked; the CPU
    out = capsys.readouterr().out
    assert out.index("compiling the rollout") < out.index("rollout first call") < out.index("compiling the round")


def test_bench_overrides_after_a_many_valued_flag(tmp_path, capsys):
    """``key=value`` after ``--predictors`` is an override, not a predictor: here refused as one (with
    --only kinematics), in one line, before anything runs; the command recorded keeps the order given."""
    bench = load("bench")
    argv = ["--only", "kinematics", "--predictors", "linear:1", "learn.seeds=1", "--out", str(tmp_path / "x")]
    assert bench.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: config overrides apply to the scaling") and err.count("\n") == 1
    assert not (tmp_path / "x").exists()
    assert bench._overrides_first(["--predictors", "linear:1", "learn.seeds=1", "--out", "/tmp/a=b"]) == \
        ["learn.seeds=1", "--predictors", "linear:1", "--out", "/tmp/a=b"]
    assert bench._overrides_first(["--kernel", "segment=off", "learn.seeds=1"]) == ["learn.seeds=1", "--kernel", "segment=off"]


def test_bench_rows_are_written_as_each_one_comes():
    """A benchmark's file is rewritten at every row appended, so that a call cut short keeps its rows."""
    seen = []
    rows = load("bench")._SavedRows(lambda r: seen.append(list(r)))
    rows.append({"batch": 1})
    rows.append({"batch": 2})
    assert seen == [[{"batch": 1}], [{"batch": 1}, {"batch": 2}]] and rows == [{"batch": 1}, {"batch": 2}]


@pytest.mark.slow
def test_bench_training_rates_and_time_limit(tmp_path, capsys):
    import json

    bench = load("bench")
    # a bad argument: one line on stderr, exit code 2, nothing run
    for args, start in ((["--predictors", "lstm"], "error: --predictors lstm"), (["--bogus"], "error: unrecognized"),
                        (["learn.predictor=linear"], "error: override learn.predictor")):
        assert bench.main(["--only", "round", "--out", str(tmp_path / "x"), *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith(start) and err.count("\n") == 1
    assert not (tmp_path / "x").exists()
    assert bench.main(["--only", "training", "--predictors", "linear:1", "--out", str(tmp_path), *TINY]) == 0
    res = json.loads((tmp_path / "training-cpu.json").read_text())
    assert {"command", "device", "date", "rows"} <= res.keys() and res["complete"]
    assert res["kernels"] == dict.fromkeys(("policy", "segment", "kinematics"), False)  # the CPU's
    (row,) = res["rows"]
    assert (row["seeds"], row["episodes"], row["episodes_asked"], row["rounds"]) == (1, 4, 4, 2)
    assert row["samples_per_s"] == pytest.approx(1 * 4 * 800 / row["train_s"])
    assert row["compile_s"] == pytest.approx(row["first_round_s"] - row["round_s_median"])
    assert row["round_s_median"] == pytest.approx(row["round_s"][1])  # the wall time between the two rounds
    assert row["whole_command_s"] >= row["train_s"] and "stopped_by_time_limit" not in row
    assert row["compilation_cache"] == {"folder": "off", "programs_before": 0}  # the tests keep the cache off
    now = bench.machine_uptime_s()  # the machine's uptime when the run began: before now, by at least the run
    assert now is None or 0.0 < row["machine_uptime_s"] <= now - row["whole_command_s"] + 1.0
    # a time limit shorter than a round stops after the first round and says so
    assert bench.main(["--only", "training", "--predictors", "linear", "--time-limit", "1e-6", "--tag", "cut",
                       "--out", str(tmp_path), *TINY]) == 0
    (cut,) = json.loads((tmp_path / "training-cpu-cut.json").read_text())["rows"]
    assert cut["stopped_by_time_limit"] and (cut["episodes"], cut["episodes_asked"]) == (2, 4)
    assert cut["samples_per_s"] == pytest.approx(1 * 2 * 800 / cut["train_s"])


def test_profile_round_default_episode_fits_the_preset():
    """profile_round.py shortens the preset's episodes by default; the short episode must still be a whole
    number of the preset's segments, or the command stops before it profiles anything."""
    from xsys_jax.config import load_config

    prof = load("profile_round")
    cfg = load_config(prof.HELD, [prof.SHORT])
    cfg.check_learner()  # raises ConfigError where the episode is not a whole number of segments
    assert cfg.system.episode_slots % cfg.system.slots(cfg.learn.segment_ms) == 0


def test_profile_round_and_bench_force_the_kernels_or_refuse_in_one_line(monkeypatch, capsys, tmp_path):
    """--kernel NAME=on|off sets the kernel modules' ENABLED before anything is traced; anything else is
    one line and exit code 2, before any work."""
    from xsys_jax.learn import policy_kernel, segment_kernel
    from xsys_jax.system import kinematics_kernel

    prof = load("profile_round")
    for module in (policy_kernel, segment_kernel, kinematics_kernel):
        monkeypatch.setattr(module, "ENABLED", None)  # on one GPU: off here
    assert prof.set_kernels(["segment=on", "policy=off"]) == {"policy": False, "segment": True, "kinematics": False}
    assert segment_kernel.ENABLED is True and policy_kernel.ENABLED is False and kinematics_kernel.ENABLED is None
    assert prof.set_kernels(["kinematics=on"]) == {"policy": False, "segment": True, "kinematics": True}
    assert prof.set_kernels([]) == {"policy": False, "segment": True, "kinematics": True}  # nothing named: as they are
    names = "policy, segment, kinematics"
    for bad in ("segment=maybe", "cvar=on", "policy", "means=on"):
        assert prof.main(["--kernel", bad, "--out", str(tmp_path / "x")]) == 2
        assert capsys.readouterr().err.strip().splitlines() == [
            f"error: --kernel {bad}: expected NAME=on or NAME=off, NAME one of {names}"]
        assert load("bench").main(["--only", "round", "--kernel", "policy=on", "--kernel", bad,
                                   "--out", str(tmp_path / "x")]) == 2
        assert capsys.readouterr().err.strip().splitlines() == [
            f"error: --kernel {bad}: expected NAME=on or NAME=off, NAME one of {names}"]
        assert policy_kernel.ENABLED is False  # nothing set where an item is bad
    assert not (tmp_path / "x").exists()


def test_profile_summary_of_a_hand_made_trace(tmp_path):
    """summarise_trace on a two-process trace written by hand: the host's events are left out; on the
    device, the busy time is the union of the kernels' intervals (overlaps counted once)."""
    import gzip
    import json

    prof = load("profile_round")
    events = [dict(ph="M", name="process_name", pid=1, args=dict(name="/device:GPU:0")),
              dict(ph="M", name="process_name", pid=2, args=dict(name="/host:CPU")),
              dict(ph="X", pid=1, name="fusion_a", ts=0.0, dur=10.0, args=dict(hlo_module="jit_eval_round")),
              dict(ph="X", pid=1, name="fusion_a", ts=5.0, dur=10.0, args=dict(hlo_module="jit_eval_round")),
              dict(ph="X", pid=1, name="gemm_b", ts=30.0, dur=4.0, args=dict(hlo_module="jit_run_round")),
              dict(ph="X", pid=2, name="host_thing", ts=0.0, dur=100.0)]
    path = tmp_path / "perfetto_trace.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump(dict(traceEvents=events), f)
    out = prof.summarise_trace(tmp_path)
    assert list(out["devices"]) == ["/device:GPU:0"]
    dev = out["devices"]["/device:GPU:0"]
    assert dev["kernels"] == 3 and dev["busy_us"] == pytest.approx(15.0 + 4.0) and dev["span_us"] == pytest.approx(34.0)
    assert dev["top"][0] == dict(name="fusion_a", us=20.0, count=2)
    assert dev["modules"]["jit_eval_round"] == dict(us=20.0, kernels=2)


def test_latency_chain_runs_its_kernels_one_after_another():
    """The floor's latency probe (bench.dependent_chain) keeps its k products apart: k dots in the loop of
    the compiled program, each on the one before, and the result is the k-fold map applied n times."""
    bench = load("bench")
    x = jnp.full((4, 64), 0.1, jnp.float32)
    w = jax.random.normal(jax.random.key(0), (3, 64, 64), jnp.float32) / 8.0
    fn = bench.dependent_chain(3)
    text = fn.lower(x, w, 5).compile().as_text()
    assert text.count(" dot(") == 3 and "while" in text
    want = np.asarray(x, np.float64)
    for _ in range(5):
        for j in range(3):
            want = np.tanh(want @ np.asarray(w[j], np.float64))
    np.testing.assert_allclose(np.asarray(fn(x, w, 5)), want, rtol=1e-4, atol=1e-6)
    zero = bench.dependent_chain(0)(x, jnp.zeros((0, 64, 64)), 3)
    np.testing.assert_allclose(np.asarray(zero), ((0.1 * 0.999 + 0.001) * 0.999 + 0.001) * 0.999 + 0.001, rtol=1e-6)
