"""The output rule (xsys_jax.learn.selection): the bootstrap bound against a loop, and the validated and
confirmed outputs against their logs. (Fresh episodes from streams of their own: tests/test_cppo.py.)"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax import logs
from xsys_jax.config import LearnConfig, load_config
from xsys_jax.learn import train
from xsys_jax.learn.policy import load_policy
from xsys_jax.learn.selection import statistic_spread, trajectories, trajectory_program

from test_cppo import TINY


def test_one_trajectory_program_serves_configs_that_draw_the_same_episodes():
    """Configs that differ outside the system and the trajectory share one compiled trajectory program; a
    different count or episode length does not; and the program's first run draws bit for bit the
    episodes of :func:`trajectories` (the state's bounds are drawn so)."""
    cfg = load_config(None, ["system.episode_ms=2200"])
    other = load_config(None, ["system.episode_ms=2200", "learn.seeds=3", "learn.target_kl=0.002"])
    assert trajectory_program(cfg, 2) is trajectory_program(other, 2)
    assert trajectory_program(cfg, 2) is not trajectory_program(cfg, 3)
    assert trajectory_program(cfg, 2) is not trajectory_program(load_config(None, ["system.episode_ms=2300"]), 2)
    key = jax.random.key(7)
    got = np.asarray(trajectory_program(cfg, 2)(jnp.stack([key] * 3))[0])
    np.testing.assert_array_equal(got, np.asarray(trajectories(cfg, key, 2)))


def test_statistic_spread_is_a_bootstrap_over_whole_episodes():
    """The selection's upper bound: quantile - median of the statistic over resamples of whole episodes,
    against a plain loop; zero where the episodes cannot differ; linear in the returns' scale."""
    prog = LearnConfig().program()
    rng = np.random.default_rng(0)
    q = rng.gamma(2.0, 1.0, (6, 40)) * rng.uniform(0.5, 2.0, (6, 1))  # episodes of different severity
    got = statistic_spread(prog, q, 0.9, np.random.default_rng(5), resamples=50, per_episode=40)
    pick = np.random.default_rng(5).integers(0, 6, (50, 6))
    boot = []
    for row in pick:
        x = np.sort(np.concatenate([q[i] for i in row]))[::-1]
        boot.append(x[: int(np.ceil(0.05 * x.size))].mean())
    assert got == pytest.approx(np.quantile(boot, 0.9) - np.median(boot), rel=1e-12)
    assert got > 0.0
    assert statistic_spread(prog, 2.0 * q, 0.9, np.random.default_rng(5), 50, 40) == pytest.approx(2.0 * got)
    same = np.broadcast_to(q[:1], q.shape)
    assert statistic_spread(prog, same, 0.9, np.random.default_rng(5), 50, 40) == 0.0
    assert statistic_spread(prog, q, 0.0, np.random.default_rng(5)) == 0.0
    assert statistic_spread(prog, q[:1], 0.9, np.random.default_rng(5)) == 0.0
    # the mean constraint (WCVaR) bootstraps the mean; thinning keeps every k-th return of each episode
    mean = statistic_spread(LearnConfig(constraint="mean").program(), q, 0.9, np.random.default_rng(5), 50, 20)
    b = [np.mean(q[row][:, ::2]) for row in pick]
    assert mean == pytest.approx(max(0.0, np.quantile(b, 0.9) - np.median(b)), rel=1e-12)


def _policy_leaves(path):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(load_policy(path)[0])]


@pytest.mark.slow
def test_validated_output_is_the_cheapest_snapshot_within_the_budget(tmp_path):
    """learn.select_episodes: after every round each seed's policy is validated on fresh episodes; the output
    is the snapshot of lowest validation packet rate among those within the budget: the very policy a run
    stopped at that round ends with. Without a qualifying snapshot the output is the last iterate."""
    cfg = load_config(None, TINY)
    lc = cfg.learn
    sel = cfg.replace(learn=dataclasses.replace(lc, episodes=4 * lc.parallel_episodes, select_episodes=1, gamma_c=0.1))
    res = train.train(sel, tmp_path / "sel", "cppo", progress=False)
    budget = 0.1 / (1 - lc.gamma)
    assert sorted(e["selected_episode"] > 0 for e in res["eval"]) == [True] * lc.seeds  # a loose budget: all qualify
    for s in range(lc.seeds):
        run = logs.read_run(tmp_path / f"sel/cppo/seed{s}.mcap")
        v = run.table("/select")
        np.testing.assert_array_equal(v["episode"], lc.parallel_episodes * np.arange(0, 5))  # 0: the start
        np.testing.assert_allclose(v["limit"], budget, rtol=1e-6)
        np.testing.assert_array_equal(v["upper_bound"], v["statistic"])  # one validation episode: no spread
        ok = v["upper_bound"] <= v["limit"]
        best, chosen, picked = np.inf, [], -1  # the running choice, by hand
        for k in range(5):
            better = bool(ok[k] and v["packet_rate_hz"][k] < best)
            chosen.append(better)
            if better:
                best, picked = v["packet_rate_hz"][k], int(v["episode"][k])
        np.testing.assert_array_equal(v["chosen"], chosen)
        summ = run.messages["/summary"][-1]
        assert summ["selected_episode"] == picked == res["eval"][s]["selected_episode"]
        for k in ("packet_rate_hz", "constraint_statistic", "constraint_ok"):
            assert f"last_{k}" in summ
        sel_pol = _policy_leaves(tmp_path / f"sel/cppo/seed{s}_policy.npz")
        # the chosen snapshot is what training stopped after `picked` episodes ends with
        short = cfg.replace(learn=dataclasses.replace(lc, episodes=picked, gamma_c=0.1))
        train.train(short, tmp_path / f"short{s}", "cppo", progress=False)
        ref = _policy_leaves(tmp_path / f"short{s}/cppo/seed{s}_policy.npz")
        for a, b in zip(sel_pol, ref):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    # an impossible budget leaves every seed its last iterate
    none = sel.replace(learn=dataclasses.replace(sel.learn, gamma_c=1e-6))
    res = train.train(none, tmp_path / "none", "cppo", progress=False)
    for s in range(lc.seeds):
        assert res["eval"][s]["selected_episode"] == -1
        for a, b in zip(_policy_leaves(tmp_path / f"none/cppo/seed{s}_policy.npz"),
                        _policy_leaves(tmp_path / f"none/cppo/seed{s}_last_policy.npz")):
            np.testing.assert_array_equal(a, b)
        assert res["eval"][s]["packet_rate_hz"] == res["eval"][s]["last_packet_rate_hz"]


@pytest.mark.slow
def test_confirmed_output_is_the_cheapest_snapshot_passing_a_second_validation(tmp_path):
    """learn.select_confirm: every snapshot within the limit on validation is a candidate; after training
    the candidates are run again on fresh episodes, each seed's cheapest first, and the output is the first
    that passes again (the last iterate where none does). Checked against the /select and /confirm logs."""
    cfg = load_config(None, TINY)
    lc = cfg.learn
    sel = cfg.replace(learn=dataclasses.replace(lc, episodes=4 * lc.parallel_episodes, select_episodes=1,
                                                select_confirm=1, gamma_c=0.05))
    res = train.train(sel, tmp_path / "conf", "cppo", progress=False)
    for s in range(lc.seeds):
        run = logs.read_run(tmp_path / f"conf/cppo/seed{s}.mcap")
        v = run.table("/select")
        np.testing.assert_array_equal(v["chosen"], v["upper_bound"] <= v["limit"])  # every qualifier kept
        cand = sorted(zip(v["packet_rate_hz"][v["chosen"]], v["episode"][v["chosen"]]))
        conf = run.messages.get("/confirm", [])
        # the tries: the candidates in order of validation packet rate, up to the first that passed
        n_try = next((k + 1 for k, c in enumerate(conf) if c["passed"]), len(cand))
        assert len(conf) == n_try
        for c, (rate, ep) in zip(conf, cand):
            assert c["episode"] == ep and c["validation_packet_rate_hz"] == pytest.approx(rate, rel=1e-12)
            assert c["passed"] == (c["upper_bound"] <= c["limit"])
        picked = conf[-1]["episode"] if conf and conf[-1]["passed"] else -1
        assert res["eval"][s]["selected_episode"] == picked == run.messages["/summary"][-1]["selected_episode"]
        sel_pol = _policy_leaves(tmp_path / f"conf/cppo/seed{s}_policy.npz")
        last_pol = _policy_leaves(tmp_path / f"conf/cppo/seed{s}_last_policy.npz")
        same = all(np.array_equal(a, b) for a, b in zip(sel_pol, last_pol))
        assert same == (picked < 0 or picked == 4 * lc.parallel_episodes)


class _Stub:
    """A stand-in for :class:`~xsys_jax.learn.selection.Runs`: each policy is one number per run, its id,
    and a policy's cost returns are a table's entry for that id (every episode alike: no bootstrap spread)."""

    def __init__(self, cost: dict[float, list[float]], rate: dict[float, float], confirm: int):
        self.cfg = load_config(None, ["learn.select_episodes=2", f"learn.select_confirm={confirm}"])
        self.learner = type("L", (), {"program": self.cfg.learn.program()})()
        self.budgets = np.array([2.0, 2.0])
        self.cost, self.rate = cost, rate

    def fresh(self, states, stream, index, n):
        ids = np.asarray(states.policy)
        q_c = np.stack([np.full(n * 20, self.cost[float(i)][s]) for s, i in enumerate(ids)])
        return np.array([self.rate[float(i)] for i in ids]), q_c

    def result(self, m, q_c, s):
        return dict(packet_rate_hz=float(m[s]), mean_error=0.0,
                    constraint_statistic=float(np.mean(q_c[s])))


class _States(NamedTuple):
    policy: np.ndarray


class _Log:
    def __init__(self):
        self.messages = []

    def write(self, topic, message):
        self.messages.append((topic, message))


def test_the_initial_policy_is_the_snapshot_of_episode_0():
    """The initial policies are validated as the snapshot of episode 0: a run whose trained snapshots all
    fail (confirmation, or validation) outputs its start where the start held; one whose trained snapshot
    holds and is cheaper outputs that. Against a stub whose policies are ids with hand-set cost returns."""
    from xsys_jax.learn.selection import Selection

    # ids: 0 the initial policies, 1 after round 0, 2 after round 1; cost returns per run (budget 2.0)
    for confirm in (0, 1):
        # on validation; without confirmation run 0's round-0 snapshot misses there (2.5)
        valid = {0.0: [1.5, 1.5], 1.0: [1.8 if confirm else 2.5, 1.0], 2.0: [9.0, 9.0]}
        rate = {0.0: 20.0, 1.0: 15.0, 2.0: 10.0}
        runs = _Stub(valid, rate, confirm)
        sel = Selection(runs, np.array([2.0, 2.0]), e_n=8)
        logs_ = [_Log(), _Log()]
        for r, pid in ((-1, 0.0), (0, 1.0), (1, 2.0)):
            st = _States(np.array([pid, pid]))
            sel.validate(r, st, logs_, runs.fresh(st, None, r, 2))
        eps = [m["episode"] for t, m in logs_[0].messages if t == "/select"]
        assert eps == [0, 8, 16]
        if confirm:  # on confirmation run 0's round-0 snapshot misses (3.0); its start holds again (1.5)
            runs.cost = {0.0: [1.5, 1.5], 1.0: [3.0, 1.0], 2.0: [9.0, 9.0]}
            sel.confirm(_States(np.array([2.0, 2.0])), logs_)
            tried = [m["episode"] for t, m in logs_[0].messages if t == "/confirm"]
            assert tried == [8, 0]  # the cheapest first, then the start
            np.testing.assert_array_equal(sel.episode, [0, 8])
            np.testing.assert_array_equal(sel.output(_States(np.array([2.0, 2.0]))).policy, [0.0, 1.0])
        else:  # without confirmation the cheapest qualifying validation: the start in run 0
            np.testing.assert_array_equal(sel.episode, [0, 8])
            np.testing.assert_array_equal(sel.output(_States(np.array([2.0, 2.0]))).policy, [0.0, 1.0])


class _CalStub:
    """A stand-in for :class:`~xsys_jax.learn.selection.Runs` for calibration: a policy is an id per run
    (``net["id"]``) and its threshold offset is its send bias; its cost returns (every episode alike) and
    its rate are linear in the offset, from hand-set tables per id and run."""

    def __init__(self, cost, rate):
        self.learner = type("L", (), {"program": load_config(None, []).learn.program(),
                                      "pcfg": type("P", (), {"num_joints": 2})()})()
        self.budgets = np.array([2.0, 2.0, 2.0])
        self.cost, self.rate = cost, rate  # {id: [(at 0, per decade) per run]}

    def fresh_many(self, tries, stream, index, n):
        out = []
        for st, _ in tries:
            ids, offs = np.asarray(st.policy.net["id"]), np.asarray(st.policy.net["send"][-1]["b"])[:, 0]
            line = lambda table, s: table[float(ids[s])][s][0] + table[float(ids[s])][s][1] * offs[s]  # noqa: E731
            rates = np.array([line(self.rate, s) for s in range(3)])
            out.append((rates, np.stack([np.full(n * 20, line(self.cost, s)) for s in range(3)])))
        return out

    def result(self, m, q_c, s):
        return dict(packet_rate_hz=float(m[s]), mean_error=0.0, constraint_statistic=float(np.mean(q_c[s])))


def test_the_calibrated_start_replaces_an_output_it_beats_on_the_same_episodes():
    """calibrate_with_start calibrates the outputs (id 1) and the starts (id 0) on the same episodes and keeps
    the start where it passed and sends less at its own offset, or where the output passed nothing. Run 0:
    the output reaches 0.45 decades (cost 1.05 + 2 o) at 10.5 packets/s, the start (cost 0.45 + 2 o) 0.75
    at 12.5: the output stays. Run 1: the output passes at 0 only (15.0), the start reaches 0.75 at 5.0:
    the start. Run 2: the output passes nothing (offset 0), the start passes: the start. The starts pass
    the grid's first twelve offsets (to 0.55), so their calibration goes on past them, three at a time,
    until the largest tried (0.85) fails in every run."""
    from xsys_jax.learn.policy import PolicyParams
    from xsys_jax.learn.selection import calibrate_with_start

    cost = {1.0: [(1.05, 2.0), (1.95, 2.0), (2.5, 1.0)], 0.0: [(0.45, 2.0), (0.45, 2.0), (0.45, 2.0)]}
    rate = {1.0: [(15.0, -10.0), (15.0, -10.0), (15.0, -10.0)], 0.0: [(20.0, -10.0), (20.0, -20.0), (20.0, -10.0)]}
    runs = _CalStub(cost, rate)
    policy = lambda pid: PolicyParams({"send": [{"b": jnp.zeros((3, 2))}], "id": jnp.full(3, pid)}, None)  # noqa: E731
    logs_ = [_Log() for _ in range(3)]
    states, offsets, won, trained, trained_offsets = calibrate_with_start(runs, _States(policy(1.0)), policy(0.0),
                                                                          logs_, 2, 0.9)
    np.testing.assert_allclose(offsets, [0.45, 0.75, 0.75], atol=1e-6)
    np.testing.assert_array_equal(won, [False, True, True])
    np.testing.assert_array_equal(np.asarray(states.policy.net["id"]), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(states.policy.net["send"][-1]["b"])[:, 0], offsets, atol=1e-6)
    # the calibrated outputs as they were before the start competed: every run's own snapshot at its offset
    np.testing.assert_array_equal(np.asarray(trained.policy.net["id"]), [1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(trained.policy.net["send"][-1]["b"])[:, 0], [0.45, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(trained_offsets, [0.45, 0.0, 0.0], atol=1e-6)
    # each run's log: the output's tries under /calibrate (12 + 3), then the start's under /calibrate/start
    # (12 + 6 on the first set, to 0.85, + 3)
    topics = [t for t, _ in logs_[0].messages]
    assert topics == ["/calibrate"] * 15 + ["/calibrate/start"] * 21
    start = [m for t, m in logs_[0].messages if t == "/calibrate/start"]
    assert [m["offset"] for m in start[:18]] == pytest.approx([0.05 * k for k in range(18)])
    assert [m["passed"] for m in start[:18]] == [True] * 16 + [False] * 2


def test_the_constraint_statistic_is_the_worst_tails_mean_or_the_mean():
    """CVaR, on the host: the mean of the worst ceil(alpha N) returns (5 % of 2,000 is 100 even in float32,
    5 % of 1,999 is 100, of 3 is 1), summed in float64, and rl.cvar_sorted's value to float32 rounding;
    returns [episodes, K] pooled; otherwise the mean."""
    from xsys_jax.learn import rl, selection

    cvar = dataclasses.replace(LearnConfig(), constraint="cvar", cvar_level=0.95).program()
    reference = jax.jit(rl.cvar_sorted)
    for n, k in ((2000, 100), (1999, 100), (3, 1)):
        q_c = np.random.default_rng(n).gamma(2.0, 1.0, n).astype(np.float32)
        got = selection.constraint_statistic(cvar, q_c)
        assert got == pytest.approx(float(np.sort(q_c.astype(np.float64))[-k:].mean()), rel=1e-12), n
        assert got == pytest.approx(float(reference(jnp.asarray(q_c), 0.05)), rel=1e-6), n
    q_c = np.random.default_rng(3).gamma(2.0, 1.0, (4, 500)).astype(np.float32)
    pooled = np.sort(q_c.ravel().astype(np.float64))[-100:].mean()
    assert selection.constraint_statistic(cvar, q_c) == pytest.approx(pooled, rel=1e-12)
    mean = dataclasses.replace(LearnConfig(), constraint="mean").program()
    assert selection.constraint_statistic(mean, q_c) == pytest.approx(float(np.mean(q_c)), rel=1e-6)
