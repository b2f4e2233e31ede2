"""The attention predictor in the pipeline: a checkpoint loads into a Predictor whose forecasts are the
model applied to the reconstructed window (checked against the NumPy reference window); its predictions,
deferred to one batch per chunk of slots (``pipeline.scan_deferred``), are those of the slot-by-slot scan,
in an episode and in the learner's collection."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.predictor import informer
from xsys_jax.system import kinematics as K, network, pipeline as P, reference, scheduling as S
from xsys_jax.config import SystemConfig
from xsys_jax.predictor.load import attention_predictor, load_predictor
from xsys_jax.trajectories import synthetic

CFG = SystemConfig(episode_ms=600.0, w_l_ms=100.0, w_p_ms=100.0, h_ms=50.0, predict_every=50)


MCFG = informer.InformerConfig(w_p=100, h=50, num_joints=5, token_slots=10, d_model=16, num_heads=2, d_ff=32,
                               encoder_layers=1, decoder_layers=1, label_tokens=4)


def _model():
    """A small model made non-trivial: every leaf perturbed (the zero-initialised head would make it hold),
    on the host with NumPy's generator (no program to compile)."""
    params = informer.init(jax.random.key(0), MCFG)
    rng = np.random.default_rng(1)
    params = jax.tree_util.tree_map(
        lambda l: jnp.asarray(np.asarray(l) + np.float32(0.05) * rng.standard_normal(l.shape, dtype=np.float32)), params)
    return params, informer.Normaliser(jnp.zeros(5), jnp.full((5,), 0.3))


def test_checkpoint_plugs_into_the_pipeline(tmp_path):
    mcfg = MCFG
    params, norm = _model()
    informer.save(tmp_path / "m.npz", params, mcfg, norm, {"made_by": "test"})
    predictor, pparams = load_predictor(tmp_path / "m.npz")
    assert predictor.needs_window and predictor.name == "attention"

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

    # the episode deferred its predictions (12 blocks of 50 slots, one batch); slot by slot, and in chunks of
    # one block each, it sends the same and its forecasts agree to float32 rounding (the batched products)
    assert P.defers(pipe, True, 600)
    inputs = P.slot_inputs(pipe, q, kin, key)
    carry0 = P.init_carry(pipe, ep, q[0])

    def per_slot():
        body = lambda c, x, p: P.step(pipe, ep, q[0], c, x, p)  # noqa: E731
        return P.scan_slots(pipe, body, carry0, inputs, aligned=True)

    def by_block():
        moved = lambda c, x: (lambda r: (r[0], (r[1],)))(P.transport(pipe, ep, c, x))  # noqa: E731
        return P.scan_deferred(pipe, moved, lambda r, h, t: P.predict(pipe, ep, q[0], r, h, t),
                               lambda c, x, s: P.serve(pipe, ep, c, x, s), carry0, inputs, most_bytes=1)

    (c_slot, ref), (c_block, (_, blk)) = jax.jit(lambda: (per_slot(), by_block()))()
    for got in (tr, blk):
        for name in ("send", "horizon", "received"):
            np.testing.assert_array_equal(np.asarray(getattr(got, name)), np.asarray(getattr(ref, name)))
        for name in ("forecast", "target", "theta", "shown"):
            np.testing.assert_allclose(np.asarray(getattr(got, name)), np.asarray(getattr(ref, name)), atol=1e-5)
    assert float(np.max(np.abs(np.asarray(ref.forecast[200]) - np.asarray(ref.forecast[150])))) > 1e-3  # it moved
    for a, b in zip(jax.tree_util.tree_leaves(c_block), jax.tree_util.tree_leaves(c_slot)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), atol=1e-3, rtol=1e-5)


def test_the_learners_collection_defers_the_attention_predictions(monkeypatch):
    """cppo.collect_groups with a window predictor runs a segment's predictions as one batch: a segment of
    a sampled and a greedy group (stacked policies) gives the slot-by-slot scan's sends, bins and states
    exactly, its forecasts and pose errors to float32 rounding, and the same carry."""
    from xsys_jax.config import load_config
    from xsys_jax.learn import cppo
    from xsys_jax.learn.selection import trajectories, trajectory_program
    from xsys_jax.learn.train import run_keys

    cfg = load_config(None, ["system.episode_ms=600", "system.w_l_ms=100", "system.w_p_ms=100", "system.h_ms=50",
                             "system.predict_every=10", "learn.segment_ms=200", "learn.parallel_episodes=2",
                             "learn.seeds=1", "learn.predictor=linear", "learn.horizon_bins=5", "learn.hidden=8"])
    base, _ = cppo.make_learner(cfg)
    learner = dataclasses.replace(base, pipe=dataclasses.replace(base.pipe, predictor=attention_predictor(MCFG)))
    eparams = P.EpisodeParams(P.system_params(cfg.system), (), _model())
    keys = run_keys(cfg, [0])
    _, states = cppo.init_states(learner, trajectories(cfg, jax.random.key(0), 2), cppo.stream_keys(keys, cppo.Stream.INIT))
    policy = jax.tree_util.tree_map(lambda a: a[0], states).policy
    q = trajectory_program(cfg, 2)(cppo.stream_keys(keys, cppo.Stream.TRAIN, 0))[0]
    carry = jax.vmap(lambda qq: P.init_carry(learner.pipe, eparams, qq[0]))(q)
    noise = jax.random.split(jax.random.key(5), 2)
    start = jnp.asarray(learner.segment)  # the second segment: the window reaches back into the first

    def segment():
        groups = tuple(cppo.Group(policy, jnp.asarray(g), noise, q, carry) for g in (False, True))
        return cppo.collect_groups(learner, eparams, start, groups)

    assert P.defers(learner.pipe, True, learner.segment)
    deferred = jax.jit(segment)()
    monkeypatch.setattr(P, "defers", lambda *a: False)
    slot_by_slot = jax.jit(lambda: segment())()  # another function: traced again, without the deferral
    sent = 0
    for (c, seg, out), (c_w, seg_w, out_w) in zip(deferred, slot_by_slot):
        np.testing.assert_array_equal(np.asarray(out.send), np.asarray(out_w.send))
        np.testing.assert_array_equal(np.asarray(seg.bins), np.asarray(seg_w.bins))
        np.testing.assert_array_equal(np.asarray(seg.states), np.asarray(seg_w.states))
        np.testing.assert_allclose(np.asarray(out.forecast), np.asarray(out_w.forecast), atol=1e-5)
        np.testing.assert_allclose(np.asarray(out.e), np.asarray(out_w.e), atol=1e-6)
        for a, b in zip(jax.tree_util.tree_leaves(c), jax.tree_util.tree_leaves(c_w)):  # the control's gains
            b = np.asarray(b, np.float64)  # scale its input's rounding
            np.testing.assert_allclose(np.asarray(a, np.float64), b, atol=1e-4 * (1.0 + np.max(np.abs(b))))
        sent += int(np.sum(out.send))
    assert sent > 0
