"""The optimiser (xsys_jax.optim) against a plain NumPy Adam, hand-worked clipping, a quadratic it must
solve, and the jit / vmap / schedule behaviour the training loop relies on."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax import optim


def _np_adam(params, grads_seq, lrs, b1=0.9, b2=0.999, eps=1e-8):
    """Kingma & Ba (2015), Algorithm 1, in float64: one dict of arrays per step.

    Returns the params after each step, the updates of each step and the final (m, v, t)."""
    theta = {k: np.asarray(v, np.float64) for k, v in params.items()}
    m = {k: np.zeros_like(v) for k, v in theta.items()}
    v = {k: np.zeros_like(x) for k, x in theta.items()}
    history, updates = [], []
    for t, (g, lr) in enumerate(zip(grads_seq, lrs), start=1):
        updates.append({})
        for k in theta:
            gk = np.asarray(g[k], np.float64)
            m[k] = b1 * m[k] + (1 - b1) * gk
            v[k] = b2 * v[k] + (1 - b2) * gk**2
            m_hat = m[k] / (1 - b1**t)
            v_hat = v[k] / (1 - b2**t)
            updates[-1][k] = -lr * m_hat / (np.sqrt(v_hat) + eps)
            theta[k] = theta[k] + updates[-1][k]
        history.append({k: x.copy() for k, x in theta.items()})
    return history, updates, (m, v, t)


def _random_problem(n_steps, seed=0):
    rng = np.random.default_rng(seed)
    params = {"w": rng.normal(size=(3, 4)).astype(np.float32), "b": rng.normal(size=(5,)).astype(np.float32)}
    grads = [
        {"w": rng.normal(size=(3, 4)).astype(np.float32), "b": (0.1 * rng.normal(size=(5,))).astype(np.float32)}
        for _ in range(n_steps)
    ]
    return params, grads


def _run(opt, params, grads_seq):
    """Steps ``opt`` over ``grads_seq`` with a jitted update; returns the params after each step, the
    updates of each step and the final state."""
    step = jax.jit(opt.update)
    state = opt.init(params)
    history, updates_seq = [], []
    for g in grads_seq:
        updates, state = step(g, state, params)
        params = optim.apply_updates(params, updates)
        history.append(params)
        updates_seq.append(updates)
    return history, updates_seq, state


def _apply(opt, params, state, grads):
    updates, state = opt.update(grads, state, params)
    return optim.apply_updates(params, updates), state


def _assert_updates_close(got, ref, lr):
    """float32 updates against the float64 reference: 1e-6 relative, with an absolute floor of 1e-6 of
    the step size (where m ~ 0, the update is a difference of nearly equal float32 sums)."""
    for step, (u, r) in enumerate(zip(got, ref)):
        for k in r:
            np.testing.assert_allclose(np.asarray(u[k]), r[k], rtol=1e-6, atol=1e-6 * lr, err_msg=f"step {step}")


def test_adam_matches_numpy_reference_for_50_steps():
    params, grads = _random_problem(50)
    lr = 1e-2
    ref, ref_updates, (m, v, t) = _np_adam(params, grads, [lr] * 50)
    got, got_updates, state = _run(optim.adam(lr), {k: jnp.asarray(x) for k, x in params.items()}, grads)
    _assert_updates_close(got_updates, ref_updates, lr)
    # float32 params: the only extra error is the rounding of 50 additions (~ulp each).
    for k in params:
        np.testing.assert_allclose(np.asarray(got[-1][k]), ref[-1][k], rtol=1e-5, atol=1e-6)
    assert isinstance(state, optim.ScaleByAdamState)
    assert state.count.dtype == jnp.int32 and int(state.count) == t == 50
    for k in params:
        np.testing.assert_allclose(np.asarray(state.mu[k]), m[k], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(np.asarray(state.nu[k]), v[k], rtol=1e-5, atol=1e-9)


def test_adam_in_float64_equals_numpy_reference():
    # In double precision the two implementations agree to rounding: the formula is the same.
    params, grads = _random_problem(50, seed=6)
    lr = 1e-2
    ref, _, _ = _np_adam(params, grads, [lr] * 50)
    with jax.enable_x64(True):
        p = {k: jnp.asarray(x, jnp.float64) for k, x in params.items()}
        g64 = [{k: jnp.asarray(x, jnp.float64) for k, x in g.items()} for g in grads]
        got, _, _ = _run(optim.adam(lr), p, g64)
        for step in range(50):
            for k in params:
                assert got[step][k].dtype == jnp.float64
                np.testing.assert_allclose(np.asarray(got[step][k]), ref[step][k], rtol=1e-10)


def test_adam_first_update_by_hand():
    # Step 1: mhat = g, nhat = g^2, so the update is -lr * g / (|g| + eps) = -lr * sign(g).
    opt = optim.adam(0.1)
    g = jnp.array([2.0, -0.5, 1e-3])
    updates, state = opt.update(g, opt.init(jnp.zeros(3)))
    np.testing.assert_allclose(np.asarray(updates), [-0.1, 0.1, -0.1 * 1e-3 / (1e-3 + 1e-8)], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(state.mu), 0.1 * np.asarray(g), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(state.nu), 0.001 * np.asarray(g) ** 2, rtol=1e-6)


def test_global_norm_and_clipping_by_hand():
    assert float(optim.global_norm({"a": jnp.array([3.0]), "b": jnp.array([[4.0]])})) == pytest.approx(5.0)
    clip = optim.clip_by_global_norm(1.0)
    g = jnp.array([3.0, 4.0])  # |g| = 5 -> scaled by 1/5
    out, state = clip.update(g, clip.init(g))
    np.testing.assert_allclose(np.asarray(out), [0.6, 0.8], rtol=1e-6)
    assert state == optim.EmptyState()
    # Across leaves: the norm is global (5), not per leaf.
    tree = {"a": jnp.array([3.0]), "b": jnp.array([4.0])}
    out, _ = clip.update(tree, clip.init(tree))
    np.testing.assert_allclose(np.asarray(out["a"]), [0.6], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out["b"]), [0.8], rtol=1e-6)
    # Below the threshold: unchanged, bit for bit.
    out, _ = optim.clip_by_global_norm(10.0).update(g, optim.EmptyState())
    np.testing.assert_array_equal(np.asarray(out), np.asarray(g))
    # All-zero gradients stay zero (no 0/0), even with max_norm 0.
    for max_norm in (1.0, 0.0):
        out, _ = optim.clip_by_global_norm(max_norm).update(jnp.zeros(3), optim.EmptyState())
        np.testing.assert_array_equal(np.asarray(out), np.zeros(3))


def test_chain_and_adam_with_clipping_equal_clip_then_adam():
    params, grads = _random_problem(10, seed=1)
    grads = [{k: 10.0 * x for k, x in g.items()} for g in grads]  # norms ~ 35 > 1: clipping is active
    lr, max_norm = 3e-3, 1.0
    clipped = []
    for g in grads:
        norm = np.sqrt(sum(np.sum(np.asarray(x, np.float64) ** 2) for x in g.values()))
        clipped.append({k: x * min(1.0, max_norm / norm) for k, x in g.items()})
    _, ref_updates, _ = _np_adam(params, clipped, [lr] * len(grads))
    _, got_updates, state = _run(optim.adam_with_clipping(lr, max_norm), params, grads)
    assert isinstance(state[0], optim.EmptyState) and isinstance(state[1], optim.ScaleByAdamState)
    _assert_updates_close(got_updates, ref_updates, lr)
    # The same through chain() built by hand.
    _, chained, _ = _run(optim.chain(optim.clip_by_global_norm(max_norm), optim.adam(lr)), params, grads)
    _assert_updates_close(chained, ref_updates, lr)


def test_adam_converges_on_a_quadratic():
    # f(x) = sum a_i (x_i - c_i)^2, badly scaled on purpose (Adam is invariant to the scale of a).
    a = jnp.array([1.0, 10.0, 0.1, 3.0])
    c = jnp.array([1.0, -2.0, 3.0, 0.5])
    loss = lambda x: jnp.sum(a * (x - c) ** 2)
    opt = optim.adam(lambda count: 0.1 * 0.998 ** count.astype(jnp.float32))

    @jax.jit
    def solve(x0):
        def body(carry, _):
            x, state = carry
            updates, state = opt.update(jax.grad(loss)(x), state, x)
            return (optim.apply_updates(x, updates), state), None

        (x, _), _ = jax.lax.scan(body, (x0, opt.init(x0)), None, length=3000)
        return x

    x = solve(jnp.zeros(4))
    np.testing.assert_allclose(np.asarray(x), np.asarray(c), atol=1e-3)
    assert float(loss(x)) < 1e-6


def test_vmap_over_learning_rates_equals_separate_runs():
    params, grads = _random_problem(20, seed=2)
    grads_stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *grads)  # leaves [T, ...]

    def run(lr):
        opt = optim.adam_with_clipping(lr, 2.0)

        def body(carry, g):
            p, state = carry
            return _apply(opt, p, state, g), None

        (p, state), _ = jax.lax.scan(body, (params, opt.init(params)), grads_stacked)
        return p, state

    lrs = jnp.array([1e-3, 1e-2, 1e-1])
    batched, batched_state = jax.jit(jax.vmap(run))(lrs)
    assert batched["w"].shape == (3, 3, 4) and batched_state[1].count.shape == (3,)
    run_one = jax.jit(run)
    for i, lr in enumerate([1e-3, 1e-2, 1e-1]):
        single, _ = run_one(jnp.float32(lr))  # three separate, un-vmapped runs
        for k in params:
            np.testing.assert_allclose(np.asarray(batched[k][i]), np.asarray(single[k]), rtol=1e-6, atol=1e-7)
    # The learning rate really differs between the rows.
    assert not np.allclose(np.asarray(batched["w"][0]), np.asarray(batched["w"][2]))


def test_vmap_of_one_update_over_a_batch_of_states():
    params, grads = _random_problem(1, seed=3)
    n = 3
    lrs = jnp.array([1e-3, 1e-2, 1e-1])
    p_b = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), params)
    g_b = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), grads[0])
    state_b = jax.jit(jax.vmap(optim.adam(0.0).init))(p_b)

    def update(lr, g, state, p):
        return optim.adam(lr).update(g, state, p)

    updates, new_state = jax.jit(jax.vmap(update))(lrs, g_b, state_b, p_b)
    assert new_state.count.tolist() == [1, 1, 1]
    for i in range(n):
        expected, _ = optim.adam(float(lrs[i])).update(grads[0], optim.adam(0.0).init(params))
        np.testing.assert_allclose(np.asarray(updates["w"][i]), np.asarray(expected["w"]), rtol=1e-6)


def test_jit_equals_eager_and_lr_is_a_traced_argument():
    params, grads = _random_problem(3, seed=4)
    opt = optim.adam(1e-2)
    state = opt.init(params)
    eager = opt.update(grads[0], state, params)
    jitted = jax.jit(opt.update)(grads[0], state, params)
    for a, b in zip(jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(jitted)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)

    traces = []

    @jax.jit
    def step(lr, p, s, g):
        traces.append(None)
        return _apply(optim.adam(lr), p, s, g)

    p1, _ = step(jnp.float32(1e-2), params, state, grads[0])
    p2, _ = step(jnp.float32(1e-1), params, state, grads[0])
    assert len(traces) == 1  # a new learning rate does not recompile
    np.testing.assert_allclose(np.asarray(p2["w"] - params["w"]), 10 * np.asarray(p1["w"] - params["w"]), rtol=1e-5)


def test_schedule_is_called_with_the_update_count():
    # lr_t = 0.1 for the first 3 updates (count 0, 1, 2), then 0.01: count-dependent, traceable.
    schedule = lambda count: jnp.where(count < 3, 0.1, 0.01)
    params, grads = _random_problem(8, seed=5)
    lrs = [0.1, 0.1, 0.1] + [0.01] * 5
    _, ref_updates, _ = _np_adam(params, grads, lrs)
    _, got_updates, state = _run(optim.adam(schedule), params, grads)
    assert int(state.count) == 8
    _assert_updates_close(got_updates, ref_updates, 0.01)
    # A schedule that is zero after the first update freezes the params from the second on.
    got, _, _ = _run(optim.adam(lambda count: jnp.where(count == 0, 0.1, 0.0)), params, grads[:3])
    np.testing.assert_array_equal(np.asarray(got[2]["w"]), np.asarray(got[0]["w"]))
    assert not np.allclose(np.asarray(got[0]["w"]), params["w"])


def test_scale_by_schedule_and_apply_updates_keep_dtype():
    opt = optim.scale_by_schedule(lambda count: -(count.astype(jnp.float32) + 1.0))
    g = jnp.ones(2)
    state = opt.init(g)
    u1, state = opt.update(g, state)
    u2, state = opt.update(g, state)
    np.testing.assert_allclose(np.asarray(u1), [-1.0, -1.0])
    np.testing.assert_allclose(np.asarray(u2), [-2.0, -2.0])
    assert int(state.count) == 2
    p = {"a": jnp.ones(2, jnp.bfloat16)}
    out = optim.apply_updates(p, {"a": jnp.full(2, 0.5, jnp.float32)})
    assert out["a"].dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(out["a"], np.float32), [1.5, 1.5])


def test_warmup_cosine_schedule_against_the_formula():
    """Linear warm-up 0 -> peak over 10 updates, then a half cosine to 0.1 peak at 110, flat after; a
    hand-worked value (the cosine's midpoint, update 60, is halfway between peak and end)."""
    peak, total, warm, endf = 1e-3, 110, 10, 0.1
    sched = jax.jit(optim.warmup_cosine_schedule(peak, total, warm, endf))
    for c in [0, 1, 5, 9, 10, 11, 37, 60, 109, 110, 500]:
        if c < warm:
            want = peak * c / warm
        else:
            frac = min(1.0, (c - warm) / (total - warm))
            want = endf * peak + 0.5 * (1 - endf) * peak * (1 + math.cos(math.pi * frac))
        np.testing.assert_allclose(float(sched(jnp.asarray(c, jnp.int32))), want, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(float(sched(jnp.asarray(60))), 0.5 * (peak + endf * peak), rtol=1e-5)
    with pytest.raises(ValueError, match="warmup_steps"):
        optim.warmup_cosine_schedule(1.0, 10, 10)


def test_per_key_runs_each_subtree_with_a_state_of_its_own():
    """Three steps of per_key({"b": sgd}, adam) on {"a", "b"} equal Adam alone on "a" and SGD alone on "b"."""
    params = {"a": jnp.array([1.0, -2.0]), "b": {"w": jnp.array([0.5])}}
    grads = [{"a": jnp.array([0.3 * k, -1.0]), "b": {"w": jnp.array([2.0 + k])}} for k in range(3)]
    t = optim.per_key({"b": optim.scale(-0.1)}, optim.adam(0.01))
    state = t.init(params)
    adam, s_a = optim.adam(0.01), optim.adam(0.01).init(params["a"])
    for g in grads:
        u, state = t.update(g, state, params)
        u_a, s_a = adam.update(g["a"], s_a, params["a"])
        np.testing.assert_array_equal(np.asarray(u["a"]), np.asarray(u_a))
        np.testing.assert_allclose(np.asarray(u["b"]["w"]), -0.1 * np.asarray(g["b"]["w"]), rtol=1e-7)
    assert int(state["a"].count) == 3


def test_skip_if_leaves_the_params_and_the_state_as_they_are():
    """A skipped step: zero updates and the inner state unchanged, also where the flag is traced; an
    unskipped one is the inner step exactly."""
    params = {"w": jnp.array([1.0, 2.0])}
    g = {"w": jnp.array([0.5, -0.5])}
    inner = optim.adam(0.1)
    s0 = inner.init(params)
    s1 = inner.update(g, s0, params)[1]

    @jax.jit
    def step(skip, state):
        return optim.skip_if(inner, skip).update(g, state, params)

    u, s = step(jnp.asarray(True), s1)
    np.testing.assert_array_equal(np.asarray(u["w"]), np.zeros(2))
    assert int(s.count) == 1 and np.array_equal(np.asarray(s.mu["w"]), np.asarray(s1.mu["w"]))
    u, s = step(jnp.asarray(False), s1)
    want_u, want_s = inner.update(g, s1, params)
    np.testing.assert_allclose(np.asarray(u["w"]), np.asarray(want_u["w"]), rtol=1e-6)
    assert int(s.count) == 2 == int(want_s.count)
