"""The front (xsys_jax.front) and the triggers it is made of: the pose weights against a finite difference
of the KPI, the task trigger against the predictive deadband it reduces to, the learned trigger head at
its start against the task trigger, a family's statistic against the pipeline and the learner's own
evaluation statistic, and the interpolation of a curve."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax import front
from xsys_jax.config import load_config
from xsys_jax.learn import cppo, policy as pol, rl
from xsys_jax.learn.selection import trajectories
from xsys_jax.system import kinematics, kpi, pipeline as P, scheduling as S
from xsys_jax.system.model import NOMINAL_POSE

SHORT = ["system.episode_ms=2500", "learn.segment_ms=500", "learn.predictor=linear", "learn.horizon_bins=10",
         "learn.hidden=16"]


def test_rate_at_interpolates_the_hull_in_log_log():
    # (statistic, rate): (1, 100) and (4, 25) -> at 2, 100 * 2 ** (log(1/4) / log 4) = 50
    assert front.rate_at([100.0, 25.0], [1.0, 4.0], 2.0) == pytest.approx(50.0)
    # a point beaten in both rate and statistic (3, 60) is off the hull; (2, 40) is on it
    assert front.rate_at([100.0, 60.0, 40.0, 25.0], [1.0, 3.0, 2.0, 4.0], 3.0) == pytest.approx(40.0 * (25 / 40) ** (np.log(1.5) / np.log(2)))
    assert np.isnan(front.rate_at([100.0, 25.0], [1.0, 4.0], 0.5))  # outside the swept range
    assert np.isnan(front.rate_at([100.0, 25.0], [1.0, 4.0], 5.0))
    pts = {name: front.Points(name, np.arange(2.0), np.array([10]), np.array([[[r1], [r2]]]), np.zeros((1, 2, 1)),
                              np.zeros((1, 2, 1)), np.array([[[1.0], [4.0]]]), np.zeros((1, 2, 1, 2)))
           for name, r1, r2 in (("predictive_deadband", 100.0, 25.0), ("task_trigger", 80.0, 20.0), ("random", 10.0, 1.0))}
    assert front.front_rate(pts, 0, 2.0) == (pytest.approx(40.0), "task_trigger")  # random is not in FRONT


def test_pose_weights_are_the_first_order_growth_of_the_pose_error():
    q = jnp.asarray(NOMINAL_POSE + np.array([0.3, -0.2, 0.4, 0.3, -0.5, 0.2, 0.1]), jnp.float32)
    pose, jac = kinematics.ee_pose_and_jacobian(q, "chain")
    w = np.asarray(S.pose_weights(jac, 5, 0.5, 0.5))
    eps = 1e-3
    for i in range(5):
        moved = kinematics.ee_pose(q.at[i].add(eps), "chain")
        e = float(kpi.pose_error(pose.pos, pose.quat, moved.pos, moved.quat, 0.5, 0.5))
        assert e / eps == pytest.approx(w[i], rel=2e-2)


def test_task_trigger_with_equal_weights_is_the_predictive_deadband():
    """With every column of the Jacobian giving the same weight w, thresholding w |d| at c is the
    predictive deadband at c / w, send for send."""
    rng = np.random.default_rng(0)
    q = np.cumsum(rng.normal(0, 2e-3, (400, 7)), axis=0).astype(np.float32)
    jac = np.zeros((6, 7), np.float32)
    jac[0, :] = 0.6
    jac[3, :] = 0.8  # w = 0.5 * 0.6 + 0.5 * 0.8 / 2 = 0.5
    trig, dead = S.task_trigger(5), S.deadband_linear(5)
    tp, dp = S.trigger_params(5e-3, 10), S.deadband_params(1e-2, 10)

    def run(sched, params):
        def step(st, x):
            t, qt = x
            a, st = sched.act(params, st, S.Observation(t, qt, jnp.asarray(jac)), jax.random.key(0))
            return st, a.send
        return np.asarray(jax.lax.scan(step, sched.init(params, jnp.asarray(q[0])), (jnp.arange(400), jnp.asarray(q)))[1])

    a, b = run(trig, tp), run(dead, dp)
    assert 20 < a.sum() < 1000 and np.array_equal(a, b)


def _sends(sched, params, q, jac):
    def step(st, x):
        t, qt = x
        a, st = sched.act(params, st, S.Observation(t, qt, jnp.asarray(jac)), jax.random.key(0))
        return st, a.send
    init = sched.init(params, jnp.asarray(q[0]))
    return np.asarray(jax.lax.scan(step, init, (jnp.arange(len(q)), jnp.asarray(q)))[1])


def test_the_pose_error_estimate_by_hand():
    """Joint 0 moves the flange along x at 0.6 m/rad and turns it about z at 0.8 rad/rad; joint 1 the
    opposite; joint 2 along y at 0.3. With omega = (0.5, 0.5): d = (0.01, 0, 0) gives 0.5 * 0.006 +
    0.25 * 0.008 = 0.005; d = (0.01, 0.01, 0) cancels to 0; d = (0.01, 0, 0.02) gives 0.5 * |(0.006,
    0.006, 0)| + 0.002."""
    jac = np.zeros((6, 7), np.float32)
    jac[0, 0], jac[5, 0], jac[0, 1], jac[5, 1], jac[1, 2] = 0.6, 0.8, -0.6, -0.8, 0.3
    est = lambda d: float(S.pose_error_estimate(jnp.asarray(jac), jnp.asarray(d, jnp.float32), 0.5, 0.5))  # noqa: E731
    assert est([0.01, 0, 0, 0, 0]) == pytest.approx(0.005, rel=1e-6)
    assert est([0.01, 0.01, 0, 0, 0]) == pytest.approx(0.0, abs=1e-9)
    assert est([0.01, 0, 0.02, 0, 0]) == pytest.approx(0.5 * np.hypot(0.006, 0.006) + 0.002, rel=1e-6)


def test_the_pose_trigger_waits_where_the_joints_cancel_and_is_the_task_trigger_for_one_joint():
    """Joints 0 and 1 turn together with opposite Jacobian columns: the task trigger sends both, the pose
    trigger neither (their pose error is 0). Joint 0 alone moving: the pose error is its share, and the
    two triggers send alike, send for send."""
    rng = np.random.default_rng(1)
    walk = np.cumsum(rng.normal(0, 2e-3, 400)).astype(np.float32)
    jac = np.zeros((6, 7), np.float32)
    jac[0, 0], jac[5, 0], jac[0, 1], jac[5, 1] = 0.6, 0.8, -0.6, -0.8
    tp = S.trigger_params(2e-3, 10)
    both = np.zeros((400, 7), np.float32)
    both[:, 0] = both[:, 1] = walk
    task, pose = _sends(S.task_trigger(5), tp, both, jac), _sends(S.pose_trigger(5), tp, both, jac)
    assert task[:, :2].sum() > 20 and pose.sum() == 0
    one = np.zeros((400, 7), np.float32)
    one[:, 0] = walk
    task, pose = _sends(S.task_trigger(5), tp, one, jac), _sends(S.pose_trigger(5), tp, one, jac)
    assert task.sum() > 20 and np.array_equal(task, pose)


@pytest.fixture(scope="module")
def short():
    cfg = load_config(None, SHORT)
    q = trajectories(cfg, jax.random.key(1), 2)
    return cfg, q


@pytest.mark.slow  # two episode programs of its own; the pose trigger itself is checked by hand above
def test_the_untrained_trigger_head_run_greedily_is_the_pose_trigger(short):
    """With the send branch's output at zero the trigger head's greedy policy sends exactly where the
    pose trigger at ``init_threshold`` does (the share floor of 1e-7 aside)."""
    cfg, q = short
    learner = cppo.make_learner(cfg)[0]
    st = cppo.init_state(learner, jax.random.key(0), pol.fit_bounds(learner.program, cfg.system, "chain", q))
    net = st.policy.net
    net["send"][-1] = dict(net["send"][-1], w=jnp.zeros_like(net["send"][-1]["w"]))
    policy = st.policy._replace(net=net)
    kin = kinematics.along_trajectory(q[0], backend="chain")
    sysp = P.system_params(cfg.system)
    z = int(rl.bin_to_horizon(jnp.asarray(pol.initial_horizon_bin(learner.program, cfg.system)), 10, cfg.system.h))
    trig = P.Pipeline.build(cfg.system, "linear", "pose_trigger", backend="chain")
    tp = S.trigger_params(cfg.learn.init_threshold, z, cfg.system.omega_pos, cfg.system.omega_rot)
    _, a = P.episode(learner.pipe, P.EpisodeParams(sysp, pol.acting(policy, True), ()), jax.random.key(2), q[0], kin,
                     trace=True)
    _, b = P.episode(trig, P.EpisodeParams(sysp, tp, ()), jax.random.key(2), q[0], kin, trace=True)
    assert 5 < int(np.asarray(b.send).sum()) and np.array_equal(np.asarray(a.send), np.asarray(b.send))


def test_a_family_statistic_is_the_pooled_cvar_of_the_pipelines_cost_returns(short):
    cfg, q = short
    qs, keys = q[None], jax.random.split(jax.random.key(3), 2)[None]
    pts = front.sweep(cfg, "predictive_deadband", qs, keys, backend="chain", chunk=5)  # 12 values: chunks 5, 5, 2+3 padded
    assert pts.statistic.shape == (1, len(front.FAMILIES["predictive_deadband"].values), 3)
    i, j = 7, 1
    pipe = P.Pipeline.build(cfg.system, "linear", "deadband_linear", backend="chain")
    sp = S.deadband_params(float(pts.values[i]), int(pts.horizons[j]))
    errors, rates, joints = [], [], []

    @jax.jit  # one program for both episodes
    def episode(key, qe):
        kin = kinematics.along_trajectory(qe, backend="chain", with_jacobian=False)
        return P.episode(pipe, P.EpisodeParams(P.system_params(cfg.system), sp, ()), key, qe, kin, trace=True)

    for e in range(2):
        summary, tr = episode(keys[0, e], q[e])
        errors.append(np.asarray(tr.e))
        rates.append(float(summary.packet_rate_hz))
        joints.append(np.asarray(summary.packets_per_joint) / 2.5)
    q_c = np.asarray(cppo.cost_returns(jnp.asarray(np.stack(errors)), cfg.learn.gamma, 1, front.eval_drop(cfg, 2500)))
    k = int(np.ceil(0.05 * q_c.size))
    assert pts.statistic[0, i, j] == pytest.approx(np.sort(q_c)[-k:].mean(), rel=1e-4)
    assert pts.packet_rate_hz[0, i, j] == pytest.approx(np.mean(rates), rel=1e-5)
    np.testing.assert_allclose(pts.joint_rate_hz[0, i, j], np.mean(joints, axis=0), rtol=1e-5)
    rate, stat, z = front.curve(pts, 0)
    assert np.all(stat <= pts.statistic[0].min(axis=1) + 1e-9) and set(z) <= set(pts.horizons)


def test_scheduler_compares_each_seed_with_random_and_the_front_at_its_own_cvar(tmp_path, capsys):
    from conftest import load_experiment

    sched = load_experiment("scheduler")
    one = lambda name, r1, r2: front.Points(name, np.arange(2.0), np.array([10]), np.array([[[r1], [r2]]]),  # noqa: E731
                                            np.zeros((1, 2, 1)), np.zeros((1, 2, 1)), np.array([[[1.0], [4.0]]]),
                                            np.array([[[[r1 / 2, r1 / 2]], [[r2 / 4, 3 * r2 / 4]]]]))
    points = {"random": one("random", 400.0, 100.0), "predictive_deadband": one("predictive_deadband", 40.0, 10.0)}
    row = dict(packet_rate_hz=10.0, mean_error=0.01, constraint_statistic=2.0, constraint_ok=True,
               greedy_packet_rate_hz=30.0, greedy_mean_error=0.01, greedy_constraint_statistic=8.0,
               greedy_constraint_ok=False, joint_rate_hz=[4.0, 6.0], greedy_joint_rate_hz=[10.0, 20.0])
    (s,) = sched.compare([row], points)
    assert s["random_rate_at_same_cvar_hz"] == pytest.approx(200.0) and s["front_rate_at_same_cvar_hz"] == pytest.approx(20.0)
    assert s["front_family"] == "predictive_deadband" and s["held"]
    assert np.isnan(s["greedy"]["front_rate_at_same_cvar_hz"])  # 8.0 is past the swept range
    # per joint, the same log-log weights (halfway from CVaR 1 to 4): joint 0 from 20 to 2.5, joint 1 from 20 to 7.5
    np.testing.assert_allclose(s["front_joint_rate_hz"], [np.sqrt(20 * 2.5), np.sqrt(20 * 7.5)], rtol=1e-9)
    assert s["greedy"]["front_joint_rate_hz"] == []
    assert "trained" not in s  # no trained_* results: no trained row
    sched.report([s], points, 2.0, tmp_path, "note")
    text = (tmp_path / "scheduler.md").read_text()
    assert f"| sampled | output - front | {4 - np.sqrt(50):.2f} | {6 - np.sqrt(150):.2f} |" in text
    assert "trained" not in text
    # the trained snapshot, at CVaR 1 (the sweep's first point): random 400, the front 40, 50 packets/s sent
    row.update(trained_packet_rate_hz=50.0, trained_mean_error=0.01, trained_constraint_statistic=1.0,
               trained_constraint_ok=True, trained_joint_rate_hz=[25.0, 25.0])
    (s,) = sched.compare([row], points)
    assert s["trained"]["random_rate_at_same_cvar_hz"] == pytest.approx(400.0)
    assert s["trained"]["front_rate_at_same_cvar_hz"] == pytest.approx(40.0) and s["packet_rate_hz"] == 10.0
    sched.report([s], points, 2.0, tmp_path, "note")
    text = (tmp_path / "scheduler.md").read_text()
    assert "| trained snapshot (sampled) | 1/1 | 50.00 +- nan | 1.00 +- nan | 400.00 +- nan | 40.00 +- nan | " \
           "8.00 +- nan | 1.25 +- nan |" in text
    assert "| 0 | 10.00 | 2.000 | True | 200.0 | 20.00 | predictive_deadband | 30.00 | 8.000 | 50.00 | 1.000 |" in text
    assert sched.main(["--families", "predictive_deadband", "--out", str(tmp_path / "a")]) == 2
    assert sched.main(["--policies", str(tmp_path / "none"), "--out", str(tmp_path / "b")]) == 2
    from xsys_jax import logs
    from xsys_jax.config import to_dict

    made = sched.load_config(str(sched.HELD), sched.SCALES["cpu"] + ["seed=3"])
    with logs.RunWriter(tmp_path / "front.mcap", config=to_dict(made)):
        pass
    sched.check_front(tmp_path / "front.mcap", made)  # the same episodes: accepted
    assert sched.main(["--front", str(tmp_path / "front.mcap"), "--out", str(tmp_path / "c")]) == 2  # seed 0
    # saved outputs of another learner are refused before anything runs
    import jax as _jax
    from xsys_jax.learn import policy as pol

    other = made.replace(seed=0, learn=dict(hidden=16))
    template = _jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), pol._template(other))
    pol.save_policy(tmp_path / "pol/cppo/seed0_policy.npz", template, other)
    assert sched.main(["--policies", str(tmp_path / "pol"), "--out", str(tmp_path / "d")]) == 2
    assert "learn.hidden = 16 (given 64)" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in "abcd")
