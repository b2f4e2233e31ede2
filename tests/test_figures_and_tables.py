"""Figures and tables drawn from MCAP logs: the helpers against hand-worked values, the figure functions
on tiny logs written and read back, and the ablation / sweep reports (end values, confidence intervals,
resume, grid validation) on fake runs."""

import math

import numpy as np
import pytest

from xsys_jax.system import trace
from xsys_jax import logs, plotting

from conftest import ROOT, load_experiment as load




def test_ccdf_and_local_rate_hand_worked():
    x, p = plotting.ccdf([3.0, 1.0, 2.0, 2.0])
    np.testing.assert_array_equal(x, [1, 2, 2, 3])
    np.testing.assert_allclose(p, [0.75, 0.5, 0.25, 0.0])
    send = np.zeros((1000, 2), bool)
    send[::10, 0] = True  # every 10 ms: 100 packets/s
    rate = plotting.local_rate(send, 100)
    np.testing.assert_allclose(rate[200:800, 0], 100.0)
    np.testing.assert_allclose(rate[:, 1], 0.0)


def _fake_training_run(path, seed, n=5, budget=2.0, summary=True, last=False):
    with logs.RunWriter(path, config={"seed": seed}, metadata={"device": "test-device"}) as w:
        for k in range(n):
            statistic = 3.0 - 0.2 * k
            w.write("/train/episodes", dict(episode=(k + 1) * 4, packet_rate_hz=100.0 - 10 * k + seed,
                                            mean_error=0.01 + 0.001 * seed, error_cvar=0.05, cost_cvar=statistic + 1.0,
                                            statistic=statistic, budget=budget, within_budget=False,
                                            mean_horizon=[10.0] * 5, wall_s=1.0 + k))
            for j in range(2):  # two updates per round, the first within the budget in even rounds
                w.write("/train", dict(episode=k * 4 + 2 * (j + 1), within_budget=k % 2 == 0 and j == 0,
                                       reward_step=float(k % 2 == 0), approx_kl=0.01 if k % 2 == 0 else 0.001))
        if summary:
            w.write("/summary", dict(train_wall_s=5.0, device="test-device", episodes=4 * n, packet_rate_hz=50.0 + seed,
                                     mean_error=0.01 + 0.002 * seed, error_cvar=0.04, constraint_statistic=1.9 + 0.1 * seed,
                                     constraint_budget=budget, constraint_ok=1.9 + 0.1 * seed <= budget,
                                     p_cost_return_within_budget=0.97,
                                     **(dict(last_packet_rate_hz=80.0 + 2 * seed, last_mean_error=0.02, last_error_cvar=0.06,
                                             last_constraint_statistic=2.5, last_constraint_ok=seed == 0,
                                             last_p_cost_return_within_budget=0.9, selected_episode=8,
                                             trained_packet_rate_hz=60.0 + seed, trained_mean_error=0.015,
                                             trained_error_cvar=0.05, trained_constraint_statistic=1.95,
                                             trained_constraint_ok=True, trained_p_cost_return_within_budget=0.95)
                                        if last else {})))


def test_training_curves_and_seed_curves_from_logs(tmp_path):
    for s in range(3):
        _fake_training_run(tmp_path / "v" / f"seed{s}.mcap", s, n=5 - s)  # ragged: truncated to the shortest
    runs = logs.read_runs(tmp_path / "v", "seed*.mcap")
    x, y = plotting.seed_curves(runs, "packet_rate_hz")
    np.testing.assert_array_equal(x, [4, 8, 12])
    np.testing.assert_allclose(y, [[100, 90, 80], [101, 91, 81], [102, 92, 82]])
    png = plotting.training_curves({"v": runs}, tmp_path / "curves.png")
    assert png.stat().st_size > 20_000


def test_ablation_end_values_confidence_intervals_and_resume(tmp_path, capsys):
    ab = load("ablation")
    for s in range(3):
        _fake_training_run(tmp_path / "cppo" / f"seed{s}.mcap", s)
    (tmp_path / "cppo_summary.json").write_text("{}")
    e = ab.end_values(logs.read_runs(tmp_path / "cppo", "seed*.mcap"))
    # packet rates 50, 51, 52: mean 51, sd 1, t(2) = 4.303 -> half-width 4.303 / sqrt(3)
    assert e["packet_rate_hz"][0] == pytest.approx(51.0)
    assert e["packet_rate_hz"][1] == pytest.approx(4.303 / math.sqrt(3))
    assert e["constraint_ok"] == 2 and e["source"] == "evaluation"  # 1.9, 2.0 within 2.0; 2.1 not
    # a run stopped before its evaluation falls back to the last training round
    for s in range(2):
        _fake_training_run(tmp_path / "wjm" / f"seed{s}.mcap", s, summary=False)
    e2 = ab.end_values(logs.read_runs(tmp_path / "wjm", "seed*.mcap"))
    assert e2["source"] == "training" and e2["packet_rate_hz"][0] == pytest.approx(60.5)
    # its statistic is the one the learner acted on (not the CVaR, for a mean constraint), and P(within) is
    # over the last round's two updates only (round 4: the first within the budget, the second not)
    assert e2["constraint_statistic"][0] == pytest.approx(3.0 - 0.2 * 4)
    assert e2["p_within"][0] == pytest.approx(0.5)
    # rerun: finished variants are skipped, the report is rebuilt from the logs
    assert ab.main(["--out", str(tmp_path), "--variants", "cppo", "wjm", "--no-train"]) == 0
    out = capsys.readouterr().out
    assert "cppo: finished, skipped" in out
    table = (tmp_path / "ablation.md").read_text()
    assert "test-device" in table and "| cppo | 3 | 20 | evaluation | 51.0 +- 2.5 |" in table
    assert "| wjm | 2 | 20 | training |" in table
    assert (tmp_path / "ablation.png").stat().st_size > 20_000
    assert ab.main(["--out", str(tmp_path), "--variants", "nope"]) == 2
    # a validated output: its evaluation, then the last iterate's on the same episodes as a second row
    for s in range(2):
        _fake_training_run(tmp_path / "sel" / f"seed{s}.mcap", s, last=True)
    assert ab.end_values(logs.read_runs(tmp_path / "cppo", "seed*.mcap"), "last_") == {}
    e3 = ab.end_values(logs.read_runs(tmp_path / "sel", "seed*.mcap"), "last_")
    assert e3["packet_rate_hz"][0] == pytest.approx(81.0) and e3["constraint_ok"] == 1
    assert e3["source"] == "evaluation, last iterate" and e3["constraint_budget"] == 2.0
    ab.table({"sel": logs.read_runs(tmp_path / "sel", "seed*.mcap")}, tmp_path / "sel.md", "note")
    md = (tmp_path / "sel.md").read_text()
    assert "| sel | 2 | 20 | evaluation, validated output | 50.5 +- " in md
    assert "| sel | 2 | 20 | evaluation, last iterate | 81.0 +- " in md and "| 1/2 |" in md
    # and the calibrated trained snapshot (where the calibrated start competed), between them
    e4 = ab.end_values(logs.read_runs(tmp_path / "sel", "seed*.mcap"), "trained_")
    assert e4["packet_rate_hz"][0] == pytest.approx(60.5) and e4["constraint_ok"] == 2
    assert md.index("| sel | 2 | 20 | evaluation, trained snapshot (calibrated; before the start competed) | 60.5 +- ") \
        < md.index("| sel | 2 | 20 | evaluation, last iterate |")


def test_ablation_config_file_applies_to_every_variant_and_child(tmp_path, capsys):
    ab = load("ablation")
    preset = ROOT / "experiments" / "cppo-held.toml"
    args = ab.build_parser().parse_args(["--scale", "paper", "--config", str(preset), "learn.select_confirm=4"])
    cfg = ab.ablation_config(args)
    # the file, then the scale, then the overrides (the last word wins)
    assert cfg.learn.cvar_pool == 25 and cfg.learn.target_kl == pytest.approx(0.001)
    assert cfg.learn.select_episodes == 8 and cfg.learn.select_confirm == 4 and cfg.learn.predictor == "linear"
    child = ab.child_command(args, tmp_path)
    assert child[child.index("--config") + 1] == str(preset) and "learn.select_confirm=4" in child
    bad = tmp_path / "bad.toml"
    bad.write_text("[learn]\ncvar_pool = 0\n")
    assert ab.main(["--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "cvar_pool" in err
    assert not (tmp_path / "o").exists()


def test_sweep_grid_validation_and_summary(tmp_path):
    sw = load("sweep")
    bad = tmp_path / "bad.toml"
    bad.write_text('[vmapped]\nhidden = [32, 64]\n')
    with pytest.raises(sw.GridError, match="hidden is not a vmappable"):
        sw.read_grid(bad)
    bad.write_text('[vmapped]\ngamma_c = []\n')
    with pytest.raises(sw.GridError, match="non-empty list"):
        sw.read_grid(bad)
    bad.write_text('[looped]\nnot_a_field = [1]\n')
    with pytest.raises(sw.GridError, match="not a learn field"):
        sw.read_grid(bad)
    with pytest.raises(sw.GridError, match="does not exist"):
        sw.read_grid(tmp_path / "missing.toml")
    grid = sw.read_grid(ROOT / "experiments" / "sweep.toml")
    assert grid["vmapped"]["gamma_c"] and grid["seeds"] >= 1
    assert sw.point_name({"gamma_c": 0.02, "cvar_step_size": 0.002}) == "gamma_c0.02_cvar_step_size0.002"
    for point in ("gamma_c0.01", "gamma_c0.02"):
        for s in range(2):
            _fake_training_run(tmp_path / "default" / "cppo" / f"{point}_seed{s}.mcap", s)
    rows = sw.summarise(tmp_path)
    assert [r["point"] for r in rows] == ["gamma_c0.01", "gamma_c0.02"]
    assert rows[0]["seeds"] == 2 and rows[0]["packet_rate_hz"] == pytest.approx(50.5)
    # the switch over the second half (updates 5..9: rounds 2, 3, 3, 4, 4): reward steps in rounds 2 and 4 (KL
    # 0.01), cost steps in round 3; read from reward_step, not from within_budget (which gives 1/5)
    assert rows[0]["reward_share"] == pytest.approx(3 / 5)
    assert rows[0]["kl_reward"] == pytest.approx(0.01) and rows[0]["kl_cost"] == pytest.approx(0.001)
    sw.write_outputs(rows, tmp_path, "note")
    md = (tmp_path / "sweep.md").read_text()
    assert "| default | gamma_c0.01 | 2 | 50.5 |" in md and "| 2/2 | 0.60 | 0.01 / 0.001 |" in md
    assert (tmp_path / "sweep.png").stat().st_size > 10_000


def test_a_sweep_slice_resumes_from_its_own_checkpoint(tmp_path, capsys, monkeypatch):
    """Slices train other runs into the same folder, so each keeps its own checkpoint; --resume passes
    it on, and a loop value whose runs all finished is not trained again."""
    sw = load("sweep")
    grid = tmp_path / "g.toml"
    grid.write_text('seeds = 2\n[vmapped]\ngamma_c = [0.01, 0.02]\n')
    calls = []
    from xsys_jax.learn import train

    monkeypatch.setattr(train, "train", lambda cfg, out, variant, **kw: calls.append(kw))
    sw.run_grid(sw.read_grid(grid), tmp_path, "cmd", part=(1, 2), resume=True)
    (kw,) = calls
    assert kw["resume"] and kw["checkpoint_name"] == "checkpoint-slice1of2.npz"
    assert kw["run_names"] == ["gamma_c0.01_seed1", "gamma_c0.02_seed1"] and kw["run_seeds"] == [1, 1]
    np.testing.assert_allclose(np.asarray(kw["hyper"].gamma_c), [0.01, 0.02])
    sw.run_grid(sw.read_grid(grid), tmp_path, "cmd")
    assert calls[-1]["checkpoint_name"] == "checkpoint.npz" and not calls[-1]["resume"]
    for name in calls[-1]["run_names"]:
        _fake_training_run(tmp_path / "default" / "cppo" / f"{name}.mcap", 0)
    sw.run_grid(sw.read_grid(grid), tmp_path, "cmd", resume=True)
    assert len(calls) == 2 and "4 runs finished, skipped" in capsys.readouterr().out
    assert sw.main([str(grid), "--out", str(tmp_path / "x"), "--fresh", "--resume"]) == 2
    assert not (tmp_path / "x").exists()


def test_paper_style_figures_from_a_logged_trace(tmp_path):
    """Figs. 8, 9 and 11: a tiny per-slot trace written to MCAP, read back, drawn."""
    rng = np.random.default_rng(0)
    n = 600
    with logs.RunWriter(tmp_path / "t.mcap", config={}) as w:
        for t in range(n):
            w.write("/trace/ep", dict(slot=t, e=float(rng.uniform(0, 0.02)), send=(rng.random(5) < 0.05).astype(int).tolist(),
                                      horizon=[10, 20, 10, 30, 10], q=np.sin(t / 100 + np.arange(5)).tolist(),
                                      theta=[0.0] * 5, real_pos=[0.0, 0.0, 0.5], disp_pos=[0.0, 0.0, 0.5]))
    tr = trace.trace_table(logs.read_run(tmp_path / "t.mcap"), "ep")
    assert tr["send"].shape == (n, 5) and tr["q"].shape == (n, 5)
    assert plotting.shaded_joints_figure(tr, tmp_path / "fig8.png", window=50).stat().st_size > 20_000
    png = plotting.ccdf_figure({"ep": tr["e"]}, tmp_path / "fig11.png", xlabel="e(t)", threshold=0.01)
    assert png.stat().st_size > 10_000


def test_convergence_episode_is_where_the_rate_settles(tmp_path):
    ab = load("ablation")
    rates = [50.0, 40.0, 30.0, 21.0, 19.5, 20.0, 20.5, 20.0, 19.5]  # final 20: within 10 % from the 4th round
    with logs.RunWriter(tmp_path / "r.mcap", config={}) as w:
        for k, r in enumerate(rates):
            w.write("/train/episodes", dict(episode=32 * (k + 1), packet_rate_hz=r))
    run = logs.read_run(tmp_path / "r.mcap")
    assert ab.convergence_episode(run) == 32 * 4
    assert ab.convergence_episode(run, tol=0.01) == 32 * 9  # 20 +- 0.2: only the last round


def test_sweep_slices_partition_the_runs(tmp_path, monkeypatch):
    sw = load("sweep")
    from xsys_jax.learn import train

    calls = []
    monkeypatch.setattr(train, "train", lambda cfg, out, variant, **kw: calls.append(kw))
    grid = {"variant": "cppo", "seeds": 2, "vmapped": {"gamma_c": [0.01, 0.02, 0.03]}}
    for k in range(3):
        sw.run_grid(grid, tmp_path, "cmd", part=(k, 3))
    names = [n for c in calls for n in c["run_names"]]
    assert sorted(names) == sorted(f"gamma_c{g:g}_seed{s}" for g in (0.01, 0.02, 0.03) for s in range(2))
    for c in calls:  # each run keeps its own hyperparameters and seed
        for n, g, s in zip(c["run_names"], np.asarray(c["hyper"].gamma_c), c["run_seeds"]):
            assert n == f"gamma_c{float(g):.3g}_seed{s}"
    with pytest.raises(sw.GridError, match="K/N"):
        sw.parse_slice("2")
    with pytest.raises(sw.GridError, match="0 <= K < N"):
        sw.parse_slice("3/3")


def test_every_shipped_grid_and_config_file_is_valid():
    """The grid files and config presets under experiments/ load, and each grid's overrides and looped values
    make a valid config (a typo there would otherwise surface only when a run starts). The files under
    results/ record the runs made with the code of their day and are not checked against today's."""
    from xsys_jax.config import Config, apply_overrides, load_config

    sw = load("sweep")
    files = sorted((ROOT / "experiments").glob("*.toml"))
    grids = 0
    for path in files:
        text = path.read_text()
        if "[vmapped]" in text or "[looped]" in text or "variant" in text:
            grid = sw.read_grid(path)
            base = apply_overrides(Config(), grid.get("config", {}).get("overrides", []))
            for k, values in grid.get("looped", {}).items():
                for v in values:
                    assert getattr(base.replace(learn={k: v}).learn, k) == v, path
            grids += 1
        else:
            load_config(path)
    assert grids >= 3
    held = load_config(ROOT / "experiments" / "cppo-held.toml").learn
    assert (held.cvar_pool, held.target_kl, held.select_episodes, held.select_confirm, held.calibrate_episodes) == (
        25, 0.001, 8, 8, 8)
