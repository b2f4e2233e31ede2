"""The network blocks (xsys_jax.nn) against plain NumPy implementations, hand-computed values and the
invariants the policy and the predictor rely on (causality, finite masked rows, orthogonality)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax import nn

ATOL = 1e-5


def _np(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), tree)


def _randomise(key, params, std=0.3):
    """Every leaf replaced by noise (so zero-initialised biases and unit scales are tested too)."""
    leaves, treedef = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(key, len(leaves))
    return treedef.unflatten([std * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)])


# ------------------------------------------------------------------------------------ NumPy references


def np_layer_norm(p, x, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def np_softmax(z):
    z = z - z.max(-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(-1, keepdims=True)


def np_attention(p, xq, xkv, mask=None):
    """Textbook multi-head attention: project with [d, d] matrices, split the columns into heads,
    softmax(Q K^T / sqrt(d_head)) V per head, concatenate, project. Returns (out, weights [.., H, Lq, Lk])."""
    d = xq.shape[-1]
    num_heads = p["query"]["w"].shape[1]
    dh = d // num_heads

    def proj(name, x):
        return x @ p[name]["w"].reshape(d, d) + p[name]["b"].reshape(d)

    def split(y):  # [..., L, d] -> [..., H, L, dh]
        return np.swapaxes(y.reshape(*y.shape[:-1], num_heads, dh), -2, -3)

    q, k, v = split(proj("query", xq)), split(proj("key", xkv)), split(proj("value", xkv))
    logits = q @ np.swapaxes(k, -1, -2) / math.sqrt(dh)
    if mask is not None:
        logits = np.where(mask[..., None, :, :], logits, -np.inf)
    w = np_softmax(logits)
    heads = np.swapaxes(w @ v, -2, -3)  # [..., Lq, H, dh]
    concat = heads.reshape(*heads.shape[:-2], d)
    return concat @ p["output"]["w"].reshape(d, d) + p["output"]["b"], w


_np_erf = np.vectorize(math.erf)


def np_feed_forward(p, x):
    h = x @ p["dense1"]["w"] + p["dense1"]["b"]
    h = 0.5 * h * (1.0 + _np_erf(h / math.sqrt(2.0)))  # exact GELU
    return h @ p["dense2"]["w"] + p["dense2"]["b"]


# -------------------------------------------------------------------------------------------- tests


def test_dense_matches_numpy_with_batch_dims():
    key_p, key_r, key_x = jax.random.split(jax.random.key(0), 3)
    params = _randomise(key_r, nn.dense_init(key_p, 5, 3))
    assert params["w"].shape == (5, 3) and params["b"].shape == (3,)
    for shape in [(5,), (7, 5), (2, 4, 5)]:
        x = jax.random.normal(key_x, shape)
        y = nn.dense_apply(params, x)
        p = _np(params)
        assert y.shape == shape[:-1] + (3,)
        np.testing.assert_allclose(np.asarray(y), np.asarray(x, np.float64) @ p["w"] + p["b"], atol=ATOL)
    # Default init: zero bias.
    np.testing.assert_array_equal(np.asarray(nn.dense_init(key_p, 5, 3)["b"]), np.zeros(3))


def test_layer_norm_matches_numpy():
    key_x, key_p = jax.random.split(jax.random.key(1))
    x = 3.0 + 2.0 * jax.random.normal(key_x, (4, 6, 8))
    params = nn.layer_norm_init(8)
    y = np.asarray(nn.layer_norm_apply(params, x), np.float64)
    # Unit scale and zero bias: mean 0 and (biased) variance 1 over the last axis.
    np.testing.assert_allclose(y.mean(-1), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.var(-1), 1.0, atol=1e-4)  # var / (var + eps), var ~ 4
    # Then scale and bias.
    params = _randomise(key_p, params, std=1.0)
    y = nn.layer_norm_apply(params, x)
    np.testing.assert_allclose(np.asarray(y), np_layer_norm(_np(params), np.asarray(x, np.float64)), atol=ATOL)


def _attention_setup(seed=2, batch=(2,), lq=5, lk=7, d=8, num_heads=2):
    key_p, key_r, key_q, key_kv = jax.random.split(jax.random.key(seed), 4)
    params = nn.multi_head_attention_init(key_p, d, num_heads)
    params = jax.tree_util.tree_map(lambda a, b: a + b, params, _randomise(key_r, params, std=0.1))
    xq = jax.random.normal(key_q, batch + (lq, d))
    xkv = jax.random.normal(key_kv, batch + (lk, d))
    return params, xq, xkv


def test_attention_param_shapes_and_count():
    d, h = 12, 3
    params = nn.multi_head_attention_init(jax.random.key(0), d, h)
    for name in ("query", "key", "value"):
        assert params[name]["w"].shape == (d, h, d // h) and params[name]["b"].shape == (h, d // h)
    assert params["output"]["w"].shape == (h, d // h, d) and params["output"]["b"].shape == (d,)
    assert nn.count_params(params) == 4 * (d * d + d)
    with pytest.raises(ValueError):
        nn.multi_head_attention_init(jax.random.key(0), 10, 3)


@pytest.mark.parametrize("num_heads", [1, 2, 4])
def test_attention_matches_numpy(num_heads):
    params, xq, xkv = _attention_setup(num_heads=num_heads)
    out = nn.multi_head_attention_apply(params, xq, xkv)
    w = nn.attention_weights(params, xq, xkv)
    ref_out, ref_w = np_attention(_np(params), np.asarray(xq, np.float64), np.asarray(xkv, np.float64))
    assert out.shape == (2, 5, 8) and w.shape == (2, num_heads, 5, 7)
    np.testing.assert_allclose(np.asarray(out), ref_out, atol=ATOL)
    np.testing.assert_allclose(np.asarray(w), ref_w, atol=ATOL)
    np.testing.assert_allclose(np.asarray(w).sum(-1), 1.0, atol=1e-6)


def test_attention_with_mask_matches_numpy():
    params, xq, xkv = _attention_setup(seed=3)
    mask = np.array(jax.random.bernoulli(jax.random.key(4), 0.6, (2, 5, 7)))
    mask[..., 0] = True  # every row attends somewhere (the NumPy reference would give NaN otherwise)
    out = nn.multi_head_attention_apply(params, xq, xkv, mask=jnp.asarray(mask))
    ref_out, ref_w = np_attention(_np(params), np.asarray(xq, np.float64), np.asarray(xkv, np.float64), mask)
    np.testing.assert_allclose(np.asarray(out), ref_out, atol=ATOL)
    w = np.asarray(nn.attention_weights(params, xq, xkv, mask=jnp.asarray(mask)))
    np.testing.assert_allclose(w, ref_w, atol=ATOL)
    assert np.all(w[np.broadcast_to(~mask[:, None], w.shape)] == 0.0)
    # A mask without the batch axis is broadcast over it.
    out_2d = nn.multi_head_attention_apply(params, xq, xkv, mask=jnp.asarray(mask[0]))
    ref_2d, _ = np_attention(_np(params), np.asarray(xq, np.float64), np.asarray(xkv, np.float64), mask[0][None])
    np.testing.assert_allclose(np.asarray(out_2d), ref_2d, atol=ATOL)


def test_causal_attention_ignores_the_future():
    params, x, _ = _attention_setup(seed=5, lq=6)
    length = x.shape[-2]
    out = nn.multi_head_attention_apply(params, x, x, causal=True)
    w = np.asarray(nn.attention_weights(params, x, x, causal=True))
    upper = np.triu(np.ones((length, length), bool), k=1)
    assert np.all(w[..., upper] == 0.0)  # exactly zero above the diagonal
    assert np.all(w[..., ~upper] > 0.0)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-6)
    ref, _ = np_attention(_np(params), np.asarray(x, np.float64), np.asarray(x, np.float64), ~upper[None])
    np.testing.assert_allclose(np.asarray(out), ref, atol=ATOL)
    # Changing the inputs at positions > i leaves the output at i unchanged (and changes it at > i).
    for i in range(length - 1):
        x_changed = x.at[:, i + 1 :, :].add(5.0 * jax.random.normal(jax.random.key(i), (2, length - i - 1, 8)))
        out_changed = nn.multi_head_attention_apply(params, x_changed, x_changed, causal=True)
        np.testing.assert_allclose(np.asarray(out_changed[:, : i + 1]), np.asarray(out[:, : i + 1]), atol=1e-6)
        assert not np.allclose(np.asarray(out_changed[:, i + 1 :]), np.asarray(out[:, i + 1 :]))
    # Without the causal mask the past does see the future.
    out_nc = nn.multi_head_attention_apply(params, x, x)
    x_changed = x.at[:, -1, :].add(5.0)
    assert not np.allclose(np.asarray(nn.multi_head_attention_apply(params, x_changed, x_changed)[:, 0]), np.asarray(out_nc[:, 0]))
    # causal combines with an explicit mask by AND.
    mask = np.ones((length, length), bool)
    mask[:, 0] = False
    mask[0, 0] = True
    w_both = np.asarray(nn.attention_weights(params, x, x, mask=jnp.asarray(mask), causal=True))
    assert np.all(w_both[..., ~(mask & ~upper)] == 0.0)


def test_fully_masked_row_is_finite():
    params, xq, xkv = _attention_setup(seed=6)
    mask = np.ones((2, 5, 7), bool)
    mask[0, 2, :] = False  # query 2 of batch 0 may attend to nothing
    mask = jnp.asarray(mask)
    out = nn.multi_head_attention_apply(params, xq, xkv, mask=mask)
    w = np.asarray(nn.attention_weights(params, xq, xkv, mask=mask))
    assert np.all(np.isfinite(np.asarray(out)))
    assert np.all(w[0, :, 2, :] == 0.0)
    # It attends to nothing: the output is the output-projection bias; the other rows are untouched.
    np.testing.assert_allclose(np.asarray(out[0, 2]), np.asarray(params["output"]["b"]), atol=1e-6)
    full = nn.multi_head_attention_apply(params, xq, xkv)
    np.testing.assert_allclose(np.asarray(out[0, :2]), np.asarray(full[0, :2]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(out[1]), np.asarray(full[1]), atol=1e-6)
    # Gradients through it are finite too.
    grads = jax.grad(lambda p: jnp.sum(nn.multi_head_attention_apply(p, xq, xkv, mask=mask) ** 2))(params)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))


def test_sinusoidal_positions_by_hand():
    pe = np.asarray(nn.sinusoidal_positions(10, 8), np.float64)
    assert pe.shape == (10, 8)
    np.testing.assert_allclose(pe[0], [0, 1, 0, 1, 0, 1, 0, 1], atol=1e-7)  # sin 0, cos 0
    # PE[pos, 2i] = sin(pos / 10000^(2i/d)), PE[pos, 2i+1] = cos(pos / 10000^(2i/d)), d = 8:
    assert pe[1, 0] == pytest.approx(math.sin(1.0), abs=1e-6)  # i = 0: 10000^0 = 1
    assert pe[1, 1] == pytest.approx(math.cos(1.0), abs=1e-6)
    assert pe[5, 2] == pytest.approx(math.sin(0.5), abs=1e-6)  # i = 1: 10000^(2/8) = 10
    assert pe[5, 3] == pytest.approx(math.cos(0.5), abs=1e-6)
    assert pe[3, 4] == pytest.approx(math.sin(0.03), abs=1e-6)  # i = 2: 10000^(4/8) = 100
    assert pe[3, 5] == pytest.approx(math.cos(0.03), abs=1e-6)
    assert pe[9, 6] == pytest.approx(math.sin(0.009), abs=1e-6)  # i = 3: 10000^(6/8) = 1000
    assert pe[9, 7] == pytest.approx(math.cos(0.009), abs=1e-6)
    # Every entry, by a Python loop over the formula, for an even and an odd width.
    for length, d in [(10, 8), (7, 5)]:
        pe = np.asarray(nn.sinusoidal_positions(length, d), np.float64)
        assert pe.shape == (length, d)
        for pos in range(length):
            for j in range(d):
                angle = pos / 10000 ** ((j - j % 2) / d)
                assert pe[pos, j] == pytest.approx(math.sin(angle) if j % 2 == 0 else math.cos(angle), abs=1e-6)


@pytest.mark.parametrize("shape,scale", [((8, 4), math.sqrt(2.0)), ((6, 6), 1.0), ((3, 7), 0.01)])
def test_orthogonal_init(shape, scale):
    w = np.asarray(nn.orthogonal(scale)(jax.random.key(7), shape), np.float64)
    assert w.shape == shape
    rows, cols = shape
    gram = w.T @ w if rows >= cols else w @ w.T
    np.testing.assert_allclose(gram, scale**2 * np.eye(min(rows, cols)), atol=1e-5 * max(scale**2, 1e-2))
    # Different keys give different matrices.
    assert not np.allclose(w, np.asarray(nn.orthogonal(scale)(jax.random.key(8), shape)))


def test_glorot_and_lecun_statistics():
    n_in, n_out = 300, 200
    limit = math.sqrt(6.0 / (n_in + n_out))
    w = np.asarray(nn.glorot_uniform(jax.random.key(9), (n_in, n_out)))
    assert w.shape == (n_in, n_out) and w.dtype == np.float32
    assert np.all(np.abs(w) <= limit)
    assert np.abs(w).max() > 0.99 * limit  # the whole interval is used
    assert w.var() == pytest.approx(limit**2 / 3.0, rel=0.02)  # U(-a, a) has variance a^2 / 3
    assert abs(w.mean()) < 0.01 * limit
    v = np.asarray(nn.lecun_normal(jax.random.key(10), (n_in, n_out)))
    assert v.var() == pytest.approx(1.0 / n_in, rel=0.02)
    assert np.abs(v).max() <= 2.0 * math.sqrt(1.0 / n_in) / 0.87962566103423978 + 1e-6  # truncated at 2 sigma
    np.testing.assert_array_equal(np.asarray(nn.zeros(None, (2, 3))), np.zeros((2, 3)))


def test_mlp_shapes_gradients_and_count():
    key_init, key_x = jax.random.split(jax.random.key(11))
    sizes = [3, 5, 2]
    params = nn.mlp_init(key_init, sizes, w_init=nn.orthogonal(math.sqrt(2.0)), final_w_init=nn.orthogonal(0.01))
    assert [p["w"].shape for p in params] == [(3, 5), (5, 2)]
    # count by hand: (3*5 + 5) + (5*2 + 2) = 20 + 12 = 32
    assert nn.count_params(params) == 32
    np.testing.assert_allclose(np.asarray(params[-1]["w"].T @ params[-1]["w"]), 1e-4 * np.eye(2), atol=1e-9)
    x = jax.random.normal(key_x, (4, 6, 3))
    y = nn.mlp_apply(params, x)
    assert y.shape == (4, 6, 2)
    # Against NumPy: tanh between layers, none after the last.
    p = _np(params)
    ref = np.tanh(np.asarray(x, np.float64) @ p[0]["w"] + p[0]["b"]) @ p[1]["w"] + p[1]["b"]
    np.testing.assert_allclose(np.asarray(y), ref, atol=ATOL)
    y_relu = nn.mlp_apply(params, x, activation=jax.nn.relu, final_activation=jnp.tanh)
    ref_relu = np.tanh(np.maximum(np.asarray(x, np.float64) @ p[0]["w"] + p[0]["b"], 0) @ p[1]["w"] + p[1]["b"])
    np.testing.assert_allclose(np.asarray(y_relu), ref_relu, atol=ATOL)
    # Gradient flows to every leaf (zero-initialised biases included).
    grads = jax.grad(lambda p: jnp.sum((nn.mlp_apply(p, x) - 1.0) ** 2))(params)
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        assert np.all(np.isfinite(np.asarray(g))), path
        assert float(jnp.abs(g).max()) > 0.0, path
    assert nn.count_params(nn.mlp_init(key_init, [4, 8, 8, 1])) == (4 * 8 + 8) + (8 * 8 + 8) + (8 * 1 + 1)


def test_feed_forward_matches_numpy():
    key_p, key_r, key_x = jax.random.split(jax.random.key(12), 3)
    params = _randomise(key_r, nn.feed_forward_init(key_p, 6, 16), std=0.5)
    x = jax.random.normal(key_x, (3, 4, 6))
    np.testing.assert_allclose(
        np.asarray(nn.feed_forward_apply(params, x)), np_feed_forward(_np(params), np.asarray(x, np.float64)), atol=ATOL
    )
    assert nn.count_params(params) == (6 * 16 + 16) + (16 * 6 + 6)


@pytest.mark.parametrize("causal", [False, True])
def test_encoder_layer_matches_numpy_post_norm(causal):
    key_p, key_r, key_x = jax.random.split(jax.random.key(13), 3)
    d, length = 8, 5
    params = nn.encoder_layer_init(key_p, d, num_heads=2, d_ff=16)
    params = jax.tree_util.tree_map(lambda a, b: a + b, params, _randomise(key_r, params, std=0.1))
    x = jax.random.normal(key_x, (2, length, d))
    y = nn.encoder_layer_apply(params, x, causal=causal)
    p, xn = _np(params), np.asarray(x, np.float64)
    mask = np.tril(np.ones((length, length), bool))[None] if causal else None
    h = np_layer_norm(p["norm1"], xn + np_attention(p["attention"], xn, xn, mask)[0])
    ref = np_layer_norm(p["norm2"], h + np_feed_forward(p["feed_forward"], h))
    assert y.shape == x.shape
    np.testing.assert_allclose(np.asarray(y), ref, atol=ATOL)
    # Under jit and vmap (over an extra leading axis) it gives the same.
    y_vj = jax.jit(jax.vmap(lambda xi: nn.encoder_layer_apply(params, xi, causal=causal)))(x)
    np.testing.assert_allclose(np.asarray(y_vj), np.asarray(y), atol=1e-5)
