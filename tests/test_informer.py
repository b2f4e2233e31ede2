"""The Informer-style predictor (xsys_jax.predictor.informer): shapes, causality, the hold baseline at zero init,
decimation / upsampling worked out by hand, ProbSparse against full attention, learning on a tiny
sinusoid problem, checkpoints and determinism. Tiny configs only (w_p=40, h=20, 5 slots per token)."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.predictor import informer as inf
from xsys_jax import nn
from xsys_jax import optim

TINY = inf.InformerConfig(w_p=40, h=20, num_joints=2, token_slots=5, d_model=16, num_heads=2, d_ff=32,
                          encoder_layers=2, decoder_layers=1, label_tokens=4, attention="full")
TINY_PS = dataclasses.replace(TINY, attention="probsparse", probsparse_factor=1)

# The library is un-jitted; the tests jit once per (config, shape): eager ops each compile on the CPU.
# Compilation, not computing, is what these tests spend their time on, so shapes are reused on purpose:
# single windows [40, 2] for apply, batches of 64 for the forecast-and-loss pair.
_apply = jax.jit(inf.apply, static_argnums=(1,))


@functools.partial(jax.jit, static_argnums=(1,))
def _forecast_and_loss(params, cfg, norm, x, y):
    """(forecast [B, h, I], loss [], metrics) in one compilation."""
    value, metrics = inf.loss(params, cfg, norm, x, y)
    return inf.apply(params, cfg, norm, x), value, metrics


# Test inputs come from NumPy generators: every eager jax.random call of a new shape costs a compilation.


def _normal(seed, shape, scale=1.0):
    return jnp.asarray(scale * np.random.default_rng(seed).standard_normal(shape), jnp.float32)


def _random_output(params, seed):
    """``params`` with a random (nonzero) final dense, so the forecast depends on the whole network."""
    out = dict(params)
    d, i = params["output"]["w"].shape
    out["output"] = {"w": _normal(seed, (d, i), 1.0 / math.sqrt(d)), "b": _normal(seed + 1, (i,), 0.1)}
    return out


def _norm(cfg):
    return inf.Normaliser(mean=jnp.asarray(np.linspace(-0.5, 0.5, cfg.num_joints), jnp.float32),
                          std=jnp.asarray(np.linspace(0.5, 2.0, cfg.num_joints), jnp.float32))


def _windows(seed, shape, cfg):
    """Random walks ``shape + [w_p, I]`` (rad)."""
    steps = 0.1 * np.random.default_rng(seed).standard_normal(shape + (cfg.w_p, cfg.num_joints))
    return jnp.asarray(np.cumsum(steps, axis=-2), jnp.float32)


# ---------------------------------------------------------------------------------------------- config


def test_config_is_static_and_validated():
    assert hash(TINY) == hash(dataclasses.replace(TINY)) and TINY == dataclasses.replace(TINY)
    assert (TINY.input_tokens, TINY.output_tokens, TINY.decoder_tokens) == (8, 4, 8)
    assert TINY.encoder_lengths == (8, 4)
    assert inf.InformerConfig().encoder_lengths == (200, 100)
    assert dataclasses.replace(TINY, encoder_layers=3, w_p=35, h=10).encoder_lengths == (7, 4, 2)
    bad = [
        (dict(h=22), "h=22: must be a multiple of token_slots=5"),
        (dict(w_p=42), "w_p=42: must be a multiple of token_slots=5"),
        (dict(d_model=15), "d_model=15: must be a multiple of num_heads=2"),
        (dict(attention="sparse"), "attention='sparse'"),
        (dict(label_tokens=9), "label_tokens=9: must lie in 0..8"),
        (dict(encoder_layers=0), "encoder_layers=0: must be >= 1"),
        (dict(d_model=16.0), "d_model=16.0: must be an int"),
        (dict(distil=1), "distil=1: must be a bool"),
    ]
    for change, message in bad:
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            dataclasses.replace(TINY, **change)


def test_fit_normaliser():
    w = np.zeros((3, 40, 2), np.float32)
    w[..., 0] = np.arange(40.0)[None, :] + np.arange(3.0)[:, None]  # joint 0 moves, joint 1 is still
    norm = inf.fit_normaliser(w)
    flat = w.reshape(-1, 2)
    np.testing.assert_allclose(norm.mean, flat.mean(0), rtol=1e-6)
    np.testing.assert_allclose(norm.std[0], flat[:, 0].std(), rtol=1e-6)
    assert float(norm.std[1]) == pytest.approx(1e-3)  # floored


# ---------------------------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("cfg, batch", [(TINY_PS, ()), (TINY_PS, (3,)), (TINY_PS, (2, 3)), (TINY, (2, 3))],
                         ids=["probsparse-()", "probsparse-(3,)", "probsparse-(2,3)", "full-(2,3)"])
def test_output_shapes(cfg, batch):
    params = _random_output(inf.init(jax.random.PRNGKey(0), cfg), 1)
    x = _windows(2, batch, cfg)
    y = _apply(params, cfg, _norm(cfg), x)
    assert y.shape == batch + (cfg.h, cfg.num_joints)
    assert bool(jnp.all(jnp.isfinite(y)))
    if batch and cfg == TINY_PS:  # a batched call is the per-window call, window by window
        first = _apply(params, cfg, _norm(cfg), x.reshape((-1,) + x.shape[-2:])[0])
        np.testing.assert_allclose(y.reshape((-1,) + y.shape[-2:])[0], first, atol=1e-5)
    with pytest.raises(ValueError, match="must have shape"):
        inf.apply(params, cfg, _norm(cfg), x[..., 1:, :])


def test_network_keeps_a_lower_precision():
    """Parameters and tokens in bfloat16 give bfloat16 out (nothing in the network promotes to float32),
    close to the float32 network's."""
    params = _random_output(inf.init(jax.random.PRNGKey(0), TINY_PS), 1)
    tokens = jax.random.normal(jax.random.PRNGKey(1), (3, TINY_PS.input_tokens, TINY_PS.num_joints))
    full = jax.jit(inf.forward_tokens, static_argnums=(1,))
    low = full(jax.tree.map(lambda a: a.astype(jnp.bfloat16), params), TINY_PS, tokens.astype(jnp.bfloat16))
    want = full(params, TINY_PS, tokens)
    assert low.dtype == jnp.bfloat16 and low.shape == want.shape
    np.testing.assert_allclose(np.asarray(low, np.float32), want, atol=0.05 * float(jnp.max(jnp.abs(want))))


# ---------------------------------------------------------------------------------- causality, reach


def test_decoder_self_attention_is_causal():
    d = TINY.d_model
    layer = inf.decoder_layer_init(jax.random.PRNGKey(3), d, TINY.num_heads, TINY.d_ff)
    x = _normal(4, (TINY.decoder_tokens, d))
    memory = _normal(5, (TINY.encoder_lengths[-1], d))
    run = jax.jit(inf.decoder_layer_apply)
    base = run(layer, x, memory)
    for j in (TINY.label_tokens, TINY.decoder_tokens - 1):  # the first and the last placeholder token
        changed = run(layer, x + jnp.zeros_like(x).at[j].set(_normal(6, (d,))), memory)
        np.testing.assert_array_equal(changed[:j], base[:j])  # earlier outputs: bit-identical
        assert float(jnp.max(jnp.abs(changed[j] - base[j]))) > 1e-3  # the changed position moves
    # ...while the cross-attention reaches every encoder token.
    changed = run(layer, x, memory + jnp.zeros_like(memory).at[0].set(1.0))
    assert float(jnp.min(jnp.max(jnp.abs(changed - base), axis=-1))) > 1e-5


@pytest.mark.parametrize("cfg", [TINY, TINY_PS], ids=["full", "probsparse"])
def test_encoder_sees_the_whole_window(cfg):
    params = _random_output(inf.init(jax.random.PRNGKey(4), cfg), 5)
    x = _windows(6, (), cfg)
    norm = _norm(cfg)
    base = _apply(params, cfg, norm, x)
    oldest = np.zeros(x.shape, np.float32)
    oldest[0, :] = 0.5
    changed = _apply(params, cfg, norm, x + oldest)  # only the oldest slot changes
    assert float(jnp.max(jnp.abs(changed - base))) > 1e-4


# -------------------------------------------------------------------------------------- hold baseline


@pytest.mark.parametrize("cfg", [TINY, TINY_PS], ids=["full", "probsparse"])
def test_zero_initialised_residual_model_is_hold(cfg):
    params = inf.init(jax.random.PRNGKey(7), cfg)
    assert not bool(jnp.any(params["output"]["w"])) and not bool(jnp.any(params["output"]["b"]))
    x = _windows(8, (64,), cfg) + 0.3
    future = _windows(9, (64,), cfg)[:, : cfg.h]
    y, _, m = _forecast_and_loss(params, cfg, _norm(cfg), x, future)
    np.testing.assert_array_equal(y, jnp.broadcast_to(x[:, -1:, :], y.shape))  # exactly hold
    # ...and the loss is then the hold predictor's mse.
    assert float(m["mse_rad2"]) == pytest.approx(float(m["hold_mse_rad2"]), rel=1e-6)
    want = np.mean(np.square((np.asarray(x[:, -1:, :]) - np.asarray(future)) / np.asarray(_norm(cfg).std)))
    assert float(m["loss"]) == pytest.approx(want, rel=1e-5)  # the loss is in normalised units


# --------------------------------------------------------------------------- decimation and upsampling


def test_decimation_by_hand():
    x = jnp.stack([jnp.arange(10.0), jnp.full((10,), 3.0)], axis=-1)  # [10, 2]
    tokens = jax.jit(inf.decimate, static_argnums=(1,))(x, 5)
    # block means: (0+1+2+3+4)/5 = 2 and (5+..+9)/5 = 7; a constant joint gives constant tokens.
    np.testing.assert_allclose(tokens, [[2.0, 3.0], [7.0, 3.0]], rtol=1e-6)
    const = jnp.full((2, 40, 2), -1.25)
    np.testing.assert_array_equal(inf.decimate(const, 5), jnp.full((2, 8, 2), -1.25))


def test_upsampling_by_hand():
    # h = 10, s = 5: token centres at slots 2 and 7; the anchor (window's last slot) at slot -1.
    tokens = jnp.array([[1.0], [3.0]])
    with_anchor = inf.upsample(tokens, 5, anchor=jnp.array([0.0]))[:, 0]
    # slots 0, 1: 1/3, 2/3 of the way from 0 (slot -1) to 1 (slot 2); slots 3..6: +2/5 per slot; then hold.
    np.testing.assert_allclose(with_anchor, [1 / 3, 2 / 3, 1.0, 1.4, 1.8, 2.2, 2.6, 3.0, 3.0, 3.0], rtol=1e-6)
    without = inf.upsample(tokens, 5)[:, 0]
    np.testing.assert_allclose(without, [1.0, 1.0, 1.0, 1.4, 1.8, 2.2, 2.6, 3.0, 3.0, 3.0], rtol=1e-6)
    # Rows are convex combinations; batched tokens with a per-joint anchor.
    for anchor in (False, True):
        np.testing.assert_allclose(inf.interpolation_matrix(20, 5, anchor).sum(axis=1), 1.0, rtol=1e-6)
    batch = jnp.full((3, 4, 2), 0.7)
    np.testing.assert_allclose(inf.upsample(batch, 5, anchor=jnp.full((3, 2), 0.7)), 0.7, rtol=1e-6)


def test_distilling_halves_and_matches_numpy():
    x = _normal(10, (2, 7, 4))
    params = inf.distil_init(jax.random.PRNGKey(10), 4)
    y = jax.jit(inf.distil_apply)(params, x)
    assert y.shape == (2, 4, 4)  # ceil(7 / 2)
    xn, w, b = np.asarray(x, np.float64), np.asarray(params["conv"]["w"], np.float64), np.asarray(params["conv"]["b"])
    padded = np.pad(xn, ((0, 0), (1, 1), (0, 0)))
    conv = sum(padded[:, j:j + 7, :] @ w[j] for j in range(3)) + b
    elu = np.where(conv > 0, conv, np.expm1(conv))
    pooled = np.pad(elu, ((0, 0), (1, 1), (0, 0)), constant_values=-np.inf)
    want = np.stack([pooled[:, 2 * t:2 * t + 3].max(axis=1) for t in range(4)], axis=1)
    np.testing.assert_allclose(y, want, atol=1e-5)


# ------------------------------------------------------------------------------------------ ProbSparse


def test_probsparse_sizes():
    assert inf.probsparse_sizes(200, 5, True) == (30, 30)  # 5 * ceil(ln 200) = 5 * 6
    assert inf.probsparse_sizes(200, 5, False) == (30, None)
    assert inf.probsparse_sizes(8, 5, True) == (8, None)  # capped at L: exact
    assert inf.probsparse_sizes(1, 5, True) == (1, None)


@pytest.mark.parametrize("n_sample", [None, 4], ids=["exact", "sampled"])
def test_probsparse_with_all_queries_is_full_attention(n_sample):
    params = nn.multi_head_attention_init(jax.random.PRNGKey(11), 16, 2)
    x = _normal(11, (3, 10, 16))
    sparse = jax.jit(inf.probsparse_self_attention_apply, static_argnums=(2, 3))(params, x, 10, n_sample)
    full = jax.jit(nn.multi_head_attention_apply)(params, x, x)
    np.testing.assert_allclose(sparse, full, atol=1e-5)


def test_probsparse_lazy_queries_output_mean_v():
    params = nn.multi_head_attention_init(jax.random.PRNGKey(12), 16, 2)
    x = _normal(12, (12, 16))
    n_top = 3
    context, top = jax.jit(inf.probsparse_heads, static_argnums=(2, 3))(params, x, n_top, None)
    assert context.shape == (2, 12, 8) and top.shape == (2, n_top)
    # Reference in NumPy: per head the scores, M = max - mean, full-attention rows, mean(V).
    xn = np.asarray(x, np.float64)
    proj = {n: np.einsum("ld,dhk->hlk", xn, np.asarray(params[n]["w"])) + np.asarray(params[n]["b"])[:, None, :]
            for n in ("query", "key", "value")}
    s = np.einsum("hqd,hkd->hqk", proj["query"], proj["key"]) / math.sqrt(8)
    measure = s.max(-1) - s.mean(-1)
    p = np.exp(s - s.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    full_rows = p @ proj["value"]  # [H, L, dh]
    mean_v = proj["value"].mean(axis=1)  # [H, dh]
    for head in range(2):
        chosen = set(np.argsort(-measure[head])[:n_top].tolist())
        assert set(np.asarray(top[head]).tolist()) == chosen
        for i in range(12):
            want = full_rows[head, i] if i in chosen else mean_v[head]
            np.testing.assert_allclose(context[head, i], want, atol=1e-5)


# ------------------------------------------------------------------------------------------- learning


def _sinusoids(seed, n, cfg):
    """Windows and futures of ``a sin(w t + phi)`` per sample and joint: ``w`` 1/80..1/25 cycles per
    slot, ``phi`` uniform, ``a`` 0.5..1.5 rad."""
    rng = np.random.default_rng(seed)
    shape = (n, 1, cfg.num_joints)
    w = rng.uniform(2 * np.pi / 80, 2 * np.pi / 25, shape)
    phi = rng.uniform(0.0, 2 * np.pi, shape)
    a = rng.uniform(0.5, 1.5, shape)
    t = np.arange(cfg.w_p + cfg.h)[None, :, None]
    s = jnp.asarray(a * np.sin(w * t + phi), jnp.float32)
    return inf.Batch(x=s[:, : cfg.w_p], y=s[:, cfg.w_p:])


@functools.lru_cache(maxsize=None)
def _epoch_fn(cfg):
    data = _sinusoids(20, 256, cfg)
    norm = inf.fit_normaliser(data.x)
    optimiser = optim.adam(3e-3)
    return jax.jit(inf.make_epoch(cfg, norm, optimiser, batch_size=64)), data, norm, optimiser


def _train(cfg, epochs):
    """``epochs`` x 4 minibatches of Adam from a fixed seed: (params, per-step loss [4 * epochs])."""
    epoch, data, norm, optimiser = _epoch_fn(cfg)
    params = inf.init(jax.random.PRNGKey(21), cfg)
    opt_state = optimiser.init(params)
    losses = []
    for key in (jax.random.PRNGKey(1000 + e) for e in range(epochs)):
        params, opt_state, metrics = epoch(params, opt_state, data, key)
        losses.append(np.asarray(metrics["loss"]))
    return params, np.concatenate(losses), norm


@pytest.fixture(scope="module")
def trained():
    return _train(TINY, 50)  # 200 steps


def test_training_reduces_loss_and_beats_hold(trained):
    params, losses, norm = trained
    assert losses.shape == (200,)
    assert losses[-1] < 0.3 * losses[0], (losses[0], losses[-1])
    test = _sinusoids(23, 64, TINY)  # held out: other phases and frequencies
    _, _, metrics = _forecast_and_loss(params, TINY, norm, test.x, test.y)
    assert float(metrics["mse_rad2"]) < 0.5 * float(metrics["hold_mse_rad2"]), metrics


def test_epoch_minibatches_and_metrics():
    # make_epoch scans train_step over minibatches of a permutation drawn from the key: its first step's
    # metrics (taken before the update) are the loss of the initial params on the first minibatch.
    # (train_step is exercised jitted inside the scan; a separate jit would cost one more compilation.)
    epoch, data, norm, optimiser = _epoch_fn(TINY)
    params = inf.init(jax.random.PRNGKey(21), TINY)
    opt_state = optimiser.init(params)
    key = jax.random.PRNGKey(24)
    new_params, new_state, metrics = epoch(params, opt_state, data, key)
    assert {k: v.shape for k, v in metrics.items()} == {"loss": (4,), "mse_rad2": (4,), "hold_mse_rad2": (4,)}
    assert int(new_state.count) == 4  # 256 // 64 Adam steps
    first = np.asarray(jax.random.permutation(key, 256))[:64]
    _, value, m0 = _forecast_and_loss(params, TINY, norm, data.x[first], data.y[first])
    assert float(metrics["loss"][0]) == pytest.approx(float(value), rel=1e-5)
    assert float(metrics["mse_rad2"][0]) == pytest.approx(float(m0["hold_mse_rad2"]), rel=1e-5)  # zero init = hold
    assert not np.array_equal(new_params["output"]["w"], params["output"]["w"])
    with pytest.raises(ValueError, match="fewer than batch_size"):
        epoch(params, opt_state, inf.Batch(data.x[:10], data.y[:10]), key)


def test_determinism():
    a, b = inf.init(jax.random.PRNGKey(30), TINY), inf.init(jax.random.PRNGKey(30), TINY)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for la, lb in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(la, lb)
    c = inf.init(jax.random.PRNGKey(31), TINY)
    assert not np.array_equal(a["encoder_embedding"]["w"], c["encoder_embedding"]["w"])
    p1, l1, _ = _train(TINY, 3)
    p2, l2, _ = _train(TINY, 3)
    np.testing.assert_array_equal(l1, l2)
    for la, lb in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(p2)):
        np.testing.assert_array_equal(la, lb)


# ---------------------------------------------------------------------------------------- checkpoints


def test_save_load_round_trip(tmp_path, trained):
    params, _, norm = trained
    meta = {"command": "pytest tests/test_informer.py", "data": "sinusoids, 256 windows"}
    path = inf.save(tmp_path / "model.npz", params, TINY, norm, meta)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.npz"]  # no temporary left behind
    params2, cfg2, norm2, meta2 = inf.load(path)
    assert cfg2 == TINY and meta2 == meta
    assert jax.tree_util.tree_structure(params2) == jax.tree_util.tree_structure(params)
    for la, lb in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(params2)):
        assert la.dtype == lb.dtype
        np.testing.assert_array_equal(la, lb)
    np.testing.assert_array_equal(norm2.mean, norm.mean)
    np.testing.assert_array_equal(norm2.std, norm.std)
    x = _sinusoids(40, 1, TINY).x[0]
    np.testing.assert_array_equal(_apply(params, TINY, norm, x), _apply(params2, cfg2, norm2, x))
    # A probsparse config without distilling (no distil params) round-trips too.
    cfg = dataclasses.replace(TINY_PS, distil=False, decoder_layers=2)
    p = inf.init(jax.random.PRNGKey(41), cfg)
    p_back, cfg_back, _, _ = inf.load(inf.save(tmp_path / "ps.npz", p, cfg, _norm(cfg), {}))
    assert cfg_back == cfg and jax.tree_util.tree_structure(p_back) == jax.tree_util.tree_structure(p)


def test_load_errors_name_the_file(tmp_path):
    missing = tmp_path / "absent.npz"
    with pytest.raises(FileNotFoundError, match="absent.npz"):
        inf.load(missing)
    text = tmp_path / "text.npz"
    text.write_text("not a zip file\n")
    with pytest.raises(inf.CheckpointError, match="text.npz is not an .npz"):
        inf.load(text)
    single = tmp_path / "single.npz"
    with open(single, "wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(inf.CheckpointError, match="single.npz is not an .npz"):
        inf.load(single)
    other = tmp_path / "other.npz"
    np.savez(other, foo=np.zeros(3))
    with pytest.raises(inf.CheckpointError, match=r"other.npz is not an informer checkpoint: it lacks keys"):
        inf.load(other)
    # A checkpoint whose leaves do not match its config.
    good = inf.save(tmp_path / "good.npz", inf.init(jax.random.PRNGKey(0), TINY), TINY, _norm(TINY), {})
    with np.load(good) as data:
        arrays = dict(data)
    arrays["param_0000"] = arrays["param_0000"][..., :1]
    np.savez(tmp_path / "bent.npz", **arrays)
    with pytest.raises(inf.CheckpointError, match="bent.npz: leaf"):
        inf.load(tmp_path / "bent.npz")
    with pytest.raises(TypeError, match="JSON"):
        inf.save(tmp_path / "m.npz", inf.init(jax.random.PRNGKey(0), TINY), TINY, _norm(TINY), {"x": object()})


def test_linear_baseline_at_init_is_linear_extrapolation():
    """With baseline="linear" the zero-initialised model is exactly the pipeline's linear extrapolation."""
    from xsys_jax.system import prediction

    cfg = inf.InformerConfig(w_p=40, h=20, num_joints=3, token_slots=5, d_model=16, num_heads=2, d_ff=32,
                                  encoder_layers=1, label_tokens=2, baseline="linear")
    params = inf.init(jax.random.key(0), cfg)
    x = jax.random.normal(jax.random.key(1), (4, 40, 3))
    norm = inf.fit_normaliser(x)
    out = inf.apply(params, cfg, norm, x)
    want = jax.vmap(lambda w: prediction.window_linear(w, 20))(x)
    np.testing.assert_allclose(np.asarray(out), np.asarray(want), atol=1e-5)


def test_offset_ramp_scales_the_learned_offsets():
    """offset_ramp_slots = 10: at output slot k the offset is scaled by min(1, (k + 1) / 10)."""
    base = dict(w_p=40, h=20, num_joints=2, token_slots=5, d_model=16, num_heads=2, d_ff=32, encoder_layers=1,
                label_tokens=2, baseline="linear")
    plain, ramped = inf.InformerConfig(**base), inf.InformerConfig(**base, offset_ramp_slots=10)
    params = inf.init(jax.random.key(0), plain)
    leaves, tree = jax.tree_util.tree_flatten(params)
    params = jax.tree_util.tree_unflatten(tree, [l + 0.1 for l in leaves])  # non-zero offsets
    x = jax.random.normal(jax.random.key(1), (3, 40, 2))
    norm = inf.fit_normaliser(x)
    lin = inf.apply(inf.init(jax.random.key(0), plain), plain, norm, x)  # zero head: the baseline itself
    off_plain = inf.apply(params, plain, norm, x) - lin
    off_ramped = inf.apply(params, ramped, norm, x) - lin
    ramp = np.minimum(1.0, np.arange(1, 21) / 10.0)[None, :, None]
    np.testing.assert_allclose(np.asarray(off_ramped), np.asarray(off_plain) * ramp, atol=1e-5)


def test_horizon_weights_weight_each_output_slot():
    """Weights [H] multiply each output slot's squared error: with weight 2 on slot 0 and 0 elsewhere the
    loss is 2 * mean over (batch, joints) of slot 0's normalised squared error / H."""
    cfg = inf.InformerConfig(w_p=40, h=20, num_joints=2, token_slots=5, d_model=16, num_heads=2, d_ff=32,
                             encoder_layers=1, label_tokens=2)
    params = inf.init(jax.random.key(0), cfg)
    x = jax.random.normal(jax.random.key(1), (3, 40, 2))
    y = jax.random.normal(jax.random.key(2), (3, 20, 2))
    norm = inf.fit_normaliser(x)
    w = jnp.zeros(20).at[0].set(2.0)
    weighted, _ = inf.loss(params, cfg, norm, x, y, w)
    pred = inf.apply(params, cfg, norm, x)
    slot0 = jnp.square((pred[:, 0] - y[:, 0]) / norm.std[None, :])
    np.testing.assert_allclose(float(weighted), float(2.0 * jnp.mean(slot0) / 20), rtol=1e-5)
    plain, _ = inf.loss(params, cfg, norm, x, y)
    ones, _ = inf.loss(params, cfg, norm, x, y, jnp.ones(20))
    np.testing.assert_allclose(float(plain), float(ones), rtol=1e-6)


def test_mixture_experts_are_the_classical_forecasts_and_the_untrained_blend_is_mostly_linear():
    """baseline="mixture": experts() equals prediction.window_hold / window_linear / window_const_accel;
    the untrained head's weights are softmax([0, 2, 0]) = (0.107, 0.787, 0.107) at every slot."""
    from xsys_jax.system import prediction

    cfg = inf.InformerConfig(w_p=60, h=20, num_joints=2, token_slots=5, d_model=16, num_heads=2, d_ff=32,
                             encoder_layers=1, label_tokens=2, baseline="mixture", mixture_span=10,
                             mixture_offsets=False)
    x = jnp.cumsum(jax.random.normal(jax.random.key(1), (3, 60, 2)) * 0.05, axis=1)
    ex = inf.experts(cfg, x)
    for b in range(3):
        want = np.stack([prediction.window_hold(x[b], 20), prediction.window_linear(x[b], 20),
                         prediction.window_const_accel(x[b], 20, span=10)], axis=-1)
        np.testing.assert_allclose(np.asarray(ex[b]), want, atol=1e-5)
    w = np.exp([0.0, 2.0, 0.0]) / np.exp([0.0, 2.0, 0.0]).sum()
    out = inf.apply(inf.init(jax.random.key(0), cfg), cfg, inf.fit_normaliser(x), x)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ex) @ w, atol=1e-5)
    # offsets on: zero-initialised, so the same forecast
    cfg_off = dataclasses.replace(cfg, mixture_offsets=True)
    out_off = inf.apply(inf.init(jax.random.key(0), cfg_off), cfg_off, inf.fit_normaliser(x), x)
    np.testing.assert_allclose(np.asarray(out_off), np.asarray(out), atol=1e-6)


def test_mixture_forecast_is_a_convex_blend_of_the_experts_whatever_the_weights():
    """Without offsets a trained (here: random) mixture stays within the experts' range per slot and joint."""
    cfg = inf.InformerConfig(w_p=60, h=20, num_joints=2, token_slots=5, d_model=16, num_heads=2, d_ff=32,
                             encoder_layers=1, label_tokens=2, baseline="mixture", mixture_span=10,
                             mixture_offsets=False)
    params = inf.init(jax.random.key(0), cfg)
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(3), len(leaves))
    params = jax.tree_util.tree_unflatten(tree, [l + jax.random.normal(k, l.shape) for l, k in zip(leaves, keys)])
    x = jnp.cumsum(jax.random.normal(jax.random.key(1), (3, 60, 2)) * 0.05, axis=1)
    out = np.asarray(inf.apply(params, cfg, inf.fit_normaliser(x), x))
    ex = np.asarray(inf.experts(cfg, x))
    assert np.all(out >= ex.min(-1) - 1e-5) and np.all(out <= ex.max(-1) + 1e-5)
    assert not np.allclose(out, ex[..., 1], atol=1e-3)  # the weights did move away from the prior


def test_mixture_config_is_checked():
    with pytest.raises(ValueError, match="mixture_span"):
        inf.InformerConfig(w_p=40, h=20, token_slots=5, label_tokens=2, baseline="mixture", mixture_span=25)
    with pytest.raises(ValueError, match="residual_to_last"):
        inf.InformerConfig(w_p=40, h=20, token_slots=5, label_tokens=2, baseline="mixture", mixture_span=5,
                           residual_to_last=False)


def test_fitted_mixture_prior_picks_the_exact_expert_and_old_checkpoints_still_load(tmp_path):
    """Windows of parabolas (each joint a t^2 + b t + c, continued into the future): constant acceleration
    is exact and hold and linear are not, so the prior fitted on them puts nearly all weight on it at every
    output slot and brings the loss to near zero (from the untrained blend's). A checkpoint written
    without the prior loads with a zero one."""
    cfg = inf.InformerConfig(w_p=60, h=20, num_joints=2, token_slots=5, d_model=16, num_heads=2, d_ff=32,
                             encoder_layers=1, label_tokens=2, baseline="mixture", mixture_span=10,
                             mixture_offsets=False)
    k = jax.random.split(jax.random.key(5), 3)
    a, b, c = (jax.random.normal(kk, (64, 1, 2)) for kk in k)
    t = jnp.arange(81.0)[None, :, None] / 80.0
    traj = 0.5 * a * t ** 2 + 0.3 * b * t + 0.1 * c
    x, y = traj[:, :60], traj[:, 61:]  # output slot k lies k + 2 slots past the window's last
    norm = inf.fit_normaliser(x)
    params = inf.init(jax.random.key(0), cfg)
    fitted = jax.jit(lambda p: inf.fit_mixture_prior(p, cfg, norm, x, y, steps=300))(params)
    before = float(inf.loss(params, cfg, norm, x, y)[0])
    after = float(inf.loss(fitted, cfg, norm, x, y)[0])
    assert after < 0.05 * before
    w = jax.nn.softmax(fitted["mixture_prior"] + fitted["output"]["b"][None, 2:].reshape(1, 2, 3), axis=-1)
    assert float(jnp.min(w[..., inf.EXPERTS.index("const_accel")])) > 0.9
    np.testing.assert_allclose(np.asarray(params["mixture_prior"]), 0.0)
    # a checkpoint of the earlier format (no mixture_prior leaf) loads with the prior at zero
    path = inf.save(tmp_path / "old.npz", {k_: v for k_, v in params.items() if k_ != "mixture_prior"}, cfg, norm, {})
    loaded, _, _, _ = inf.load(path)
    np.testing.assert_allclose(np.asarray(loaded["mixture_prior"]), 0.0)
    np.testing.assert_allclose(np.asarray(inf.apply(loaded, cfg, norm, x)), np.asarray(inf.apply(params, cfg, norm, x)))


def test_window_power_weights_each_window_by_its_linear_error():
    """loss(..., window_power=p) against NumPy: each window's mean squared (normalised) error weighted by
    (e_b + 1e-4)^(-p/2), e_b linear extrapolation's own mean normalised squared error on that window (the
    line through its last two samples, output slot k at k + 2 slots), the weights scaled to mean 1."""
    cfg = inf.InformerConfig(w_p=60, h=20, num_joints=2, token_slots=5, d_model=16, num_heads=2, d_ff=32,
                             encoder_layers=1, label_tokens=2, baseline="mixture", mixture_span=10,
                             mixture_offsets=False)
    x = jnp.cumsum(jax.random.normal(jax.random.key(1), (4, 60, 2)) * 0.05, axis=1)
    x = x.at[0].multiply(10.0)  # one window far rougher than the others
    y = x[:, -1:, :] + jnp.cumsum(jax.random.normal(jax.random.key(2), (4, 20, 2)) * 0.05, axis=1)
    norm = inf.fit_normaliser(x)
    params = inf.init(jax.random.key(0), cfg)
    xn, yn, std = np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(norm.std, np.float64)
    pred = np.asarray(inf.apply(params, cfg, norm, x), np.float64)
    per_window = np.mean(((pred - yn) / std) ** 2, axis=(1, 2))
    n = np.arange(2, 22)[None, :, None]
    lin = xn[:, -1:, :] + (xn[:, -1:, :] - xn[:, -2:-1, :]) * n
    for p in (0.0, 1.0, 2.0):
        e = np.mean(((lin - yn) / std) ** 2, axis=(1, 2))
        w = (e + 1e-4) ** (-p / 2)
        want = np.mean(w / w.mean() * per_window)
        got = float(inf.loss(params, cfg, norm, x, y, window_power=p)[0])
        np.testing.assert_allclose(got, want, rtol=2e-4)
    assert float(inf.loss(params, cfg, norm, x, y, window_power=1.0)[0]) != pytest.approx(
        float(inf.loss(params, cfg, norm, x, y)[0]), rel=1e-3)
