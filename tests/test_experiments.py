"""The baseline sweep: its MCAP logs, the best-horizon aggregation, the table and the figure."""


import jax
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
