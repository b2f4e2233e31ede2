"""The segment kernel (xsys_jax.learn.segment_kernel) against the slot scan it replaces, through Pallas's
interpreter on the CPU."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.config import load_config
from xsys_jax.learn import cppo, policy as pol, rl, segment_kernel
from xsys_jax.learn.selection import trajectories
from xsys_jax.system import pipeline as P, twin

# a tiny learner with the held preset's network shape: 5 joints, the trigger head, the send state; a short
# ring (12 entries for delays of 10 +- 1.5 slots) so that delays clip, and lost packets
KERNEL = ["system.episode_ms=2048", "learn.segment_ms=64", "learn.parallel_episodes=2", "learn.episodes=4", "learn.predictor=linear",
          "learn.horizon_bins=10", "learn.hidden=16", "system.queue_capacity=12", "system.delay_std_ms=1.5",
          "system.loss_prob=0.1", "learn.init_threshold=0.0002"]


def test_draws_are_those_of_sample_action():
    """sample_action's send is its uniform below sigmoid(logit), its bin the arg-max of logits plus the
    Gumbel noise the kernel draws from the bins' key it is handed."""
    keys = jax.random.split(jax.random.key(0), 64)
    send_l = 2.0 * jax.random.normal(jax.random.key(1), (64, 5))
    hor_l = jax.random.normal(jax.random.key(2), (64, 5, 10))
    send, bins = jax.vmap(rl.sample_action)(keys, send_l, hor_l)
    u, k = segment_kernel._draws(keys, 5)
    g = jax.vmap(lambda kk: segment_kernel._gumbel(kk[0], kk[1], 64)[:50].reshape(5, 10))(k)
    np.testing.assert_array_equal(np.asarray(send), np.asarray(u < jax.nn.sigmoid(send_l)))
    np.testing.assert_array_equal(np.asarray(bins), np.asarray(jnp.argmax(hor_l + g, axis=-1)))
    assert 0 < np.asarray(send).mean() < 1 and len(np.unique(np.asarray(bins))) == 10


@pytest.mark.parametrize("shape", [(7, 25), (256,), (3, 2, 5)])
def test_gumbel_is_that_of_jax_random(shape):
    """The kernel's hash and bits are jax.random's for the same key, in every element of a draw of any
    shape (row-major); its noise is gumbel's to a unit in the last place (XLA's CPU logarithm rounds
    some shapes' elements by one, bit for bit in the kernel's own shape of 256 lanes)."""
    keys = jax.random.split(jax.random.key(11), 32)
    n = int(np.prod(shape))
    data = jax.random.key_data(keys)
    want = jax.vmap(lambda k: jax.random.gumbel(k, shape, jnp.float32).reshape(-1))(keys)
    got = jax.vmap(lambda d: segment_kernel._gumbel(d[0], d[1], n))(data)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-7, atol=2e-7)
    if shape == (256,):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    bits = jax.vmap(lambda k: jax.random.bits(k, shape, jnp.uint32).reshape(-1))(keys)
    count = jnp.arange(n, dtype=jnp.uint32)
    hashed = jax.vmap(lambda d: segment_kernel._threefry2x32(d[0], d[1], jnp.zeros_like(count), count))(data)
    np.testing.assert_array_equal(np.asarray(hashed[0] ^ hashed[1]), np.asarray(bits))
    assert len(np.unique(np.asarray(bits))) == bits.size  # distinct words: the count reaches the hash


def test_gumbel_in_a_kernel_is_that_of_jax_random():
    """The noise and bits drawn inside a Pallas kernel (Triton's on a GPU, the interpreter elsewhere)
    from each program's key are jax.random's: the bits equal, the noise within two units in the last
    place (the kernel's logarithm is Triton's)."""
    from jax.experimental import pallas as pl

    keys = jax.random.split(jax.random.key(12), 16)
    data = jax.random.key_data(keys)  # uint32 [16, 2]
    lanes = jnp.zeros((16, 8), jnp.uint32).at[:, :2].set(data)

    def kernel(k_ref, g_ref, b_ref):
        kv, lane = k_ref[...], jnp.arange(8)
        k1, k2 = (jnp.sum(jnp.where(lane == k, kv, jnp.uint32(0))) for k in (0, 1))
        g_ref[...] = segment_kernel._gumbel(k1, k2, 256)
        count = jnp.arange(256).astype(jnp.uint32)
        h1, h2 = segment_kernel._threefry2x32(k1, k2, jnp.zeros_like(count), count)
        b_ref[...] = h1 ^ h2

    call = pl.pallas_call(kernel, out_shape=[jax.ShapeDtypeStruct((256,), jnp.float32),
                                             jax.ShapeDtypeStruct((256,), jnp.uint32)],
                          interpret=jax.default_backend() != "gpu")
    g, b = jax.jit(jax.vmap(call))(lanes)
    want_b = jax.vmap(lambda k: jax.random.bits(k, (256,), jnp.uint32))(keys)
    want_g = jax.vmap(lambda k: jax.random.gumbel(k, (256,), jnp.float32))(keys)
    np.testing.assert_array_equal(np.asarray(b), np.asarray(want_b))
    np.testing.assert_allclose(np.asarray(g), np.asarray(want_g), rtol=3e-7, atol=3e-7)


@pytest.mark.parametrize("latency", [0, 2])
def test_display_is_the_capture_scan(latency):
    """The display as a selection over the segment equals twin.capture at each refresh slot."""
    length = 40
    refresh = jax.random.bernoulli(jax.random.key(3), 0.2, (length,)).at[0].set(False)
    shown_now = jax.random.normal(jax.random.key(4), (length, 7))
    disp = twin.Display(jax.random.normal(jax.random.key(5), (latency + 1, 7)), jnp.zeros(7))
    disp = disp._replace(shown=disp.frames[0])

    def body(d, x):
        d = jax.tree_util.tree_map(lambda a, b: jnp.where(x[1], a, b), twin.capture(d, x[0]), d)
        return d, d.shown

    want_disp, want = jax.lax.scan(body, disp, (shown_now, refresh))
    got_disp, got = segment_kernel._display(disp, shown_now, refresh)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    np.testing.assert_array_equal(np.asarray(got_disp.frames), np.asarray(want_disp.frames))
    np.testing.assert_array_equal(np.asarray(got_disp.shown), np.asarray(want_disp.shown))
    assert int(refresh.sum()) > latency + 1  # frames older than the segment's are pushed out


# the other branches of the step: decisions every 2 slots, predictions every 4, control every slot, the
# hold predictor, no Jacobian in the state, the logit head, a display one frame late
VARIANT = ["system.episode_ms=2048", "learn.segment_ms=64", "learn.parallel_episodes=2", "learn.episodes=4",
           "learn.predictor=hold", "learn.horizon_bins=10", "learn.hidden=16", "system.decide_every=2",
           "system.predict_every=4", "system.n_c_ms=1", "system.render_latency_frames=1", "learn.use_jacobian=false",
           "learn.send_head=logit", "learn.init_send_prob=0.1", "system.loss_prob=0.1"]


def _setup(overrides=KERNEL):
    cfg = load_config(None, overrides)
    learner, pred = cppo.make_learner(cfg)
    assert segment_kernel.fits(learner)
    n_ep = 2
    q = trajectories(cfg, jax.random.key(3), n_ep)
    bounds = pol.fit_bounds(learner.program, cfg.system, learner.backend, q)
    st = cppo.init_state(learner, jax.random.key(4), bounds)
    other = st.policy._replace(net=jax.tree_util.tree_map(
        lambda a: a + 0.3 * jax.random.normal(jax.random.key(6), a.shape), st.policy.net))
    ep = P.EpisodeParams(P.system_params(cfg.system), pol.acting(st.policy), pred)
    return cfg, learner, ep, q, st.policy, other


def _collect(learner, ep, q, policies, greedy, kernel: bool, monkeypatch, segments=2):
    """``segments`` segments of the groups (one per policy) through collect_groups, kernel on or off."""
    monkeypatch.setattr(segment_kernel, "ENABLED", kernel)
    keys = list(jax.random.split(jax.random.key(5), len(policies) * q.shape[0]).reshape(len(policies), q.shape[0]))
    carry = jax.vmap(lambda qe: P.init_carry(learner.pipe, ep, qe[0]))(q)

    def one(carries, start, keys):
        groups = tuple(cppo.Group(p, jnp.asarray(g), k, q, c) for p, g, k, c in zip(policies, greedy, keys, carries))
        return cppo.collect_groups(learner, ep, start, groups)

    step = jax.jit(one)
    carries, results = [carry] * len(policies), []
    for j in range(segments):
        res = step(carries, jnp.asarray(j * learner.segment, jnp.int32), keys)
        carries = [r[0] for r in res]
        results.append(res)
    return results


def _assert_same(got, want, where="", float_rtol=None):
    """Every leaf equal; the pose error and what is made of it (computed by XLA after the slots, from
    equal configurations) to float32 rounding, as two programs' fusions on a GPU may round it. With
    ``float_rtol``, every float leaf to that relative tolerance (integers and booleans still equal)."""
    flat_g = jax.tree_util.tree_flatten_with_path(got)[0]
    flat_w = jax.tree_util.tree_flatten_with_path(want)[0]
    assert [p for p, _ in flat_g] == [p for p, _ in flat_w]
    for (path, a), (_, b) in zip(flat_g, flat_w):
        name = jax.tree_util.keystr(path)
        if float_rtol is not None and np.issubdtype(np.asarray(a).dtype, np.floating):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=float_rtol, atol=1e-7, err_msg=where + name)
        elif name.endswith((".cost", ".e", ".disp_pos", ".disp_quat")) and jax.default_backend() == "gpu":
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-7, err_msg=where + name)
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=where + name)


def _slots(learner, ep, q, policies, greedy, segments=2):
    """The inputs, carries and policies of ``segments`` segments of the groups (one per policy) as
    collect_groups batches them: ``(acts, which, q0s, carry, [inputs per segment])``."""
    n_ep = q.shape[0]
    keys = jax.random.split(jax.random.key(5), len(policies) * n_ep)
    qs = jnp.concatenate([q] * len(policies))
    prepare = jax.jit(jax.vmap(lambda qe, ke, start: cppo._segment_inputs(learner, qe, ke, start)[0], (0, 0, None)))
    inputs = [jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), prepare(qs, keys, jnp.int32(j * learner.segment)))
              for j in range(segments)]
    if len(policies) == 1:
        acts, which = pol.acting(policies[0], greedy[0]), None
    else:
        acts = pol.acting_stacked(policies, greedy)
        which = jnp.repeat(jnp.arange(len(policies), dtype=jnp.int32), n_ep)
    carry = jax.vmap(lambda qe: P.init_carry(learner.pipe, ep, qe[0]))(qs)
    return acts, which, qs[:, 0], carry, inputs


def _scan_groups(learner, ep, slots, kernel: bool, monkeypatch):
    """cppo.scan_groups over the segments of ``slots``, the kernel on or off: [(carry, (out, scheds))]."""
    monkeypatch.setattr(segment_kernel, "ENABLED", kernel)
    acts, which, q0s, carry, inputs = slots
    run = jax.jit(lambda c, x: cppo.scan_groups(learner, ep, acts, which, q0s, c, x, True))
    results = []
    for x in inputs:
        res = run(carry, x)
        carry = res[0]
        results.append(res)
    return results


def test_kernel_equals_the_slot_scan(monkeypatch):
    """Two segments of two groups (a sampled policy and a greedy other one, stacked as a validation's
    are) through cppo.scan_groups, the kernel against the slot scan: every slot's outputs, the scheduler
    states the decisions read and the carry after each segment are equal."""
    cfg, learner, ep, q, policy, other = _setup()
    slots = _slots(learner, ep, q, (policy, other), (False, True))
    want = _scan_groups(learner, ep, slots, False, monkeypatch)
    got = _scan_groups(learner, ep, slots, True, monkeypatch)
    for j, (g, w) in enumerate(zip(got, want)):
        _assert_same(g, w, f"segment {j}: ")
    sends = np.asarray(want[-1][1][0].send)
    assert 0 < sends.mean() < 1  # some joints send, some wait
    carry = want[-1][0]
    assert int(np.sum(carry.clipped)) > 0  # delays were clipped at the ring's length
    assert int(np.sum(carry.received.count)) < int(np.sum(carry.packets))  # packets were lost


@pytest.mark.slow  # collect_groups around the slots: the kinematics and the transitions, two programs more
def test_kernel_segments_equal_the_slot_scan(monkeypatch):
    """Two segments of two groups (a sampled policy and a greedy other one), through the kernel and
    through the slot scan: every output, every transition and the carry after each segment are equal."""
    cfg, learner, ep, q, policy, other = _setup()
    args = (learner, ep, q, (policy, other), (False, True))
    want = _collect(*args, kernel=False, monkeypatch=monkeypatch)
    got = _collect(*args, kernel=True, monkeypatch=monkeypatch)
    for j, (g, w) in enumerate(zip(got, want)):
        _assert_same(g, w, f"segment {j}: ")
    sends = np.concatenate([np.asarray(w[k][1].send) for w in want for k in range(2)])
    assert 0 < sends.mean() < 1  # some joints send, some wait
    carry = want[-1][0][0]
    assert int(np.sum(carry.clipped)) > 0  # delays were clipped at the ring's length
    assert int(np.sum(carry.received.count)) < int(np.sum(carry.packets))  # packets were lost


def test_round_half_even_is_jnp_round():
    x = jnp.concatenate([jnp.arange(-8, 8) * 0.5, jax.random.uniform(jax.random.key(8), (1000,), minval=0, maxval=600),
                         (jnp.arange(50) + 1.0) * (500.0 / 50.0), (jnp.arange(50) + 1.0) * (500.0 / 30.0)])
    np.testing.assert_array_equal(np.asarray(segment_kernel._round_half_even(x)), np.asarray(jnp.round(x)))


@pytest.mark.slow  # a second learner to compile twice (about 40 s on the CPU)
def test_kernel_segments_equal_the_slot_scan_on_the_other_branches(monkeypatch):
    """As above for one group, with every periodic step of the slot on another schedule than the held
    preset's, the hold predictor, the logit head and no Jacobian in the state. Every send, bin, count and
    stamp is equal; floats to 1e-6, as XLA on the CPU rounds the hold predictor's control input
    ``kp (x - theta) + kd (0 - omega)`` by one unit in the last place in one of the two programs."""
    cfg, learner, ep, q, policy, _ = _setup(VARIANT)
    args = (learner, ep, q, (policy,), (False,))
    want = _collect(*args, kernel=False, monkeypatch=monkeypatch)
    got = _collect(*args, kernel=True, monkeypatch=monkeypatch)
    for j, (g, w) in enumerate(zip(got, want)):
        _assert_same(g, w, f"segment {j}: ", float_rtol=1e-6)
    sends = np.asarray(want[-1][0][2].send)  # [E, L] per slot
    assert 0 < sends.mean() < 1 and not sends[:, 1::2].any()  # decisions at even slots only


def test_kernel_in_chunks_equals_the_slot_scan(monkeypatch):
    """With a budget of inputs that holds 16 slots, the segment runs as four kernel calls (a scan over
    chunks, the state carried between them), with the same results as the slot scan."""
    cfg, learner, ep, q, policy, other = _setup()
    slots = _slots(learner, ep, q, (policy,), (False,), segments=1)
    bytes_per_slot = 2 * 4 * (64 + 8 * 15)  # 2 episodes of 4-byte words: the state, 15 x 8 lanes
    monkeypatch.setattr(segment_kernel, "MAX_CHUNK_BYTES", 16 * bytes_per_slot)
    assert segment_kernel._chunk_slots(learner.segment, bytes_per_slot) == 16
    want = _scan_groups(learner, ep, slots, False, monkeypatch)
    got = _scan_groups(learner, ep, slots, True, monkeypatch)
    _assert_same(got, want)


def test_kernel_only_under_the_draws_it_repeats(monkeypatch):
    """Forced on, the kernel still gives way to the slot scan where JAX's keys would draw otherwise than
    its threefry arithmetic (the original, unpartitionable threefry; the high-range Gumbel mode)."""
    monkeypatch.setattr(segment_kernel, "ENABLED", True)
    assert segment_kernel.enabled()
    names = [n for n in ("jax_threefry_partitionable", "jax_high_dynamic_range_gumbel") if hasattr(jax.config, n)]
    assert "jax_threefry_partitionable" in names
    for name in names:
        old = getattr(jax.config, name)
        jax.config.update(name, not old)
        try:
            assert not segment_kernel.enabled(), name
        finally:
            jax.config.update(name, old)
    assert segment_kernel.enabled()


def test_kernel_refuses_keys_of_another_implementation():
    """Slot keys of another PRNG implementation (rbg) stop the kernel with one clear error: its noise
    would not be theirs."""
    cfg, learner, ep, q, policy, other = _setup()
    acts, which, q0s, carry, (inputs,) = _slots(learner, ep, q, (policy,), (False,), segments=1)
    rbg = jax.random.split(jax.random.key(0, impl="rbg"), inputs.noise.key.size).reshape(inputs.noise.key.shape)
    inputs = inputs._replace(noise=inputs.noise._replace(key=rbg))
    with pytest.raises(ValueError, match="not threefry2x32 keys"):
        segment_kernel.scan(learner, ep, acts, which, q0s, carry, inputs, interpret=True)
