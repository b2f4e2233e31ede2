"""The network blocks (xsys_jax.nn) against plain NumPy implementations, hand-computed values and the
invariants the policy and the predictor rely on (causality, finite masked rows, orthogonality)."""

import functools
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax import nn

ATOL = 1e-5

# The library is un-jitted; the tests jit once per shape, because on a small CPU every eager op costs a
# compilation (~50 ms each), which would make the file take half a minute.


@functools.partial(jax.jit, static_argnames=("causal",))
def _attend(params, q_in, kv_in, mask=None, causal=False):
    """(output [..., Lq, d], weights [..., H, Lq, Lk]) in one compilation."""
    return (
        nn.multi_head_attention_apply(params, q_in, kv_in, mask=mask, causal=causal),
        nn.attention_weights(params, q_in, kv_in, mask=mask, causal=causal),
    )


def _mha(params, q_in, kv_in, mask=None, causal=False):
    return _attend(params, q_in, kv_in, mask=mask, causal=causal)[0]


def _weights(params, q_in, kv_in, mask=None, causal=False):
    return _attend(params, q_in, kv_in, mask=mask, causal=causal)[1]

_mha_init = jax.jit(nn.multi_head_attention_init, static_argnums=(1, 2))
_encoder = jax.jit(nn.encoder_layer_apply, static_argnames=("causal",))
_encoder_init = jax.jit(nn.encoder_layer_init, static_argnums=(1, 2, 3))
_RNG = np.random.default_rng(0)


def _normal(shape, std=1.0, seed=None):
    """A float32 jnp array of NumPy noise (no JAX random ops, so no eager compilations)."""
    rng = _RNG if seed is None else np.random.default_rng(seed)
    return jnp.asarray((std * rng.standard_normal(shape)).astype(np.float32))


def _np(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), tree)


def _perturb(params, std, seed):
    """Every leaf plus NumPy noise (so zero-initialised biases and unit scales are exercised too)."""
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(np.asarray(x) + (std * rng.standard_normal(x.shape)).astype(np.float32)), params
    )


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
    init = jax.jit(nn.dense_init, static_argnums=(1, 2))(jax.random.key(0), 5, 3)
    assert init["w"].shape == (5, 3) and init["b"].shape == (3,)
    params = _perturb(init, 0.3, seed=0)
    for shape in [(5,), (7, 5), (2, 4, 5)]:
        x = _normal(shape)
        y = nn.dense_apply(params, x)  # eager, un-jitted
        p = _np(params)
        assert y.shape == shape[:-1] + (3,)
        np.testing.assert_allclose(np.asarray(y), np.asarray(x, np.float64) @ p["w"] + p["b"], atol=ATOL)
    # Default init: zero bias.
    np.testing.assert_array_equal(np.asarray(init["b"]), np.zeros(3))


def test_layer_norm_matches_numpy():
    x = 3.0 + _normal((4, 6, 8), std=2.0, seed=1)
    params = nn.layer_norm_init(8)
    y = np.asarray(nn.layer_norm_apply(params, x), np.float64)
    # Unit scale and zero bias: mean 0 and (biased) variance 1 over the last axis.
    np.testing.assert_allclose(y.mean(-1), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.var(-1), 1.0, atol=1e-4)  # var / (var + eps), var ~ 4
    # Then scale and bias.
    params = _perturb(params, 1.0, seed=1)
    y = nn.layer_norm_apply(params, x)
    np.testing.assert_allclose(np.asarray(y), np_layer_norm(_np(params), np.asarray(x, np.float64)), atol=ATOL)


def _attention_setup(seed=2, batch=(2,), lq=5, lk=7, d=8, num_heads=2):
    # NumPy-drawn params of the init's shapes (the init itself is tested in test_attention_param_shapes).
    dh = d // num_heads
    rng = np.random.default_rng(seed)
    draw = lambda *shape: jnp.asarray((rng.standard_normal(shape) / math.sqrt(d)).astype(np.float32))
    params = {name: {"w": draw(d, num_heads, dh), "b": draw(num_heads, dh)} for name in ("query", "key", "value")}
    params["output"] = {"w": draw(num_heads, dh, d), "b": draw(d)}
    xq = _normal(batch + (lq, d), seed=seed + 100)
    xkv = _normal(batch + (lk, d), seed=seed + 200)
    return params, xq, xkv


def test_attention_param_shapes_and_count():
    d, h = 12, 3
    params = _mha_init(jax.random.key(0), d, h)
    for name in ("query", "key", "value"):
        assert params[name]["w"].shape == (d, h, d // h) and params[name]["b"].shape == (h, d // h)
    assert params["output"]["w"].shape == (h, d // h, d) and params["output"]["b"].shape == (d,)
    assert nn.count_params(params) == 4 * (d * d + d)
    with pytest.raises(ValueError):
        nn.multi_head_attention_init(jax.random.key(0), 10, 3)


@pytest.mark.parametrize("num_heads", [1, 2, 4])
def test_attention_matches_numpy(num_heads):
    params, xq, xkv = _attention_setup(num_heads=num_heads)
    out = _mha(params, xq, xkv)
    w = _weights(params, xq, xkv)
    ref_out, ref_w = np_attention(_np(params), np.asarray(xq, np.float64), np.asarray(xkv, np.float64))
    assert out.shape == (2, 5, 8) and w.shape == (2, num_heads, 5, 7)
    np.testing.assert_allclose(np.asarray(out), ref_out, atol=ATOL)
    np.testing.assert_allclose(np.asarray(w), ref_w, atol=ATOL)
    np.testing.assert_allclose(np.asarray(w).sum(-1), 1.0, atol=1e-6)


def test_attention_with_mask_matches_numpy():
    params, xq, xkv = _attention_setup(seed=3)
    mask = np.random.default_rng(4).random((2, 5, 7)) < 0.6
    mask[..., 0] = True  # every row attends somewhere (the NumPy reference would give NaN otherwise)
    out = _mha(params, xq, xkv, mask=jnp.asarray(mask))
    ref_out, ref_w = np_attention(_np(params), np.asarray(xq, np.float64), np.asarray(xkv, np.float64), mask)
    np.testing.assert_allclose(np.asarray(out), ref_out, atol=ATOL)
    w = np.asarray(_weights(params, xq, xkv, mask=jnp.asarray(mask)))
    np.testing.assert_allclose(w, ref_w, atol=ATOL)
    assert np.all(w[np.broadcast_to(~mask[:, None], w.shape)] == 0.0)
    # A mask without the batch axis is broadcast over it.
    out_2d = _mha(params, xq, xkv, mask=jnp.asarray(mask[0]))
    ref_2d, _ = np_attention(_np(params), np.asarray(xq, np.float64), np.asarray(xkv, np.float64), mask[0][None])
    np.testing.assert_allclose(np.asarray(out_2d), ref_2d, atol=ATOL)


def test_causal_attention_ignores_the_future():
    params, x, _ = _attention_setup(seed=5, lq=6)
    length = x.shape[-2]
    out = _mha(params, x, x, causal=True)
    w = np.asarray(_weights(params, x, x, causal=True))
    upper = np.triu(np.ones((length, length), bool), k=1)
    assert np.all(w[..., upper] == 0.0)  # exactly zero above the diagonal
    assert np.all(w[..., ~upper] > 0.0)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-6)
    ref, _ = np_attention(_np(params), np.asarray(x, np.float64), np.asarray(x, np.float64), ~upper[None])
    np.testing.assert_allclose(np.asarray(out), ref, atol=ATOL)
    # Changing the inputs at positions > i leaves the output at i unchanged (and changes it at > i).
    for i in range(length - 1):
        noise = np.zeros(x.shape, np.float32)
        noise[:, i + 1 :, :] = 5.0 * np.random.default_rng(i).standard_normal((2, length - i - 1, 8))
        x_changed = x + jnp.asarray(noise)
        out_changed = _mha(params, x_changed, x_changed, causal=True)
        np.testing.assert_allclose(np.asarray(out_changed[:, : i + 1]), np.asarray(out[:, : i + 1]), atol=1e-6)
        assert not np.allclose(np.asarray(out_changed[:, i + 1 :]), np.asarray(out[:, i + 1 :]))
    # Without the causal mask the past does see the future.
    out_nc = _mha(params, x, x)
    noise = np.zeros(x.shape, np.float32)
    noise[:, -1, :] = 5.0
    x_changed = x + jnp.asarray(noise)
    assert not np.allclose(np.asarray(_mha(params, x_changed, x_changed)[:, 0]), np.asarray(out_nc[:, 0]))
    # causal combines with an explicit mask by AND.
    mask = np.ones((length, length), bool)
    mask[:, 0] = False
    mask[0, 0] = True
    w_both = np.asarray(_weights(params, x, x, mask=jnp.asarray(mask), causal=True))
    assert np.all(w_both[..., ~(mask & ~upper)] == 0.0)


def test_fully_masked_row_is_finite():
    params, xq, xkv = _attention_setup(seed=6)
    mask = np.ones((2, 5, 7), bool)
    mask[0, 2, :] = False  # query 2 of batch 0 may attend to nothing
    mask = jnp.asarray(mask)
    out = _mha(params, xq, xkv, mask=mask)
    w = np.asarray(_weights(params, xq, xkv, mask=mask))
    assert np.all(np.isfinite(np.asarray(out)))
    assert np.all(w[0, :, 2, :] == 0.0)
    # It attends to nothing: the output is the output-projection bias; the other rows are untouched.
    np.testing.assert_allclose(np.asarray(out[0, 2]), np.asarray(params["output"]["b"]), atol=1e-6)
    full = _mha(params, xq, xkv)
    np.testing.assert_allclose(np.asarray(out[0, :2]), np.asarray(full[0, :2]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(out[1]), np.asarray(full[1]), atol=1e-6)
    # Gradients through it are finite too.
    grads = jax.jit(jax.grad(lambda p: jnp.sum(nn.multi_head_attention_apply(p, xq, xkv, mask=mask) ** 2)))(params)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))


def test_sinusoidal_positions_by_hand():
    positions = jax.jit(nn.sinusoidal_positions, static_argnums=(0, 1))
    pe = np.asarray(positions(10, 8), np.float64)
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
        pe = np.asarray(positions(length, d), np.float64)
        assert pe.shape == (length, d)
        for pos in range(length):
            for j in range(d):
                angle = pos / 10000 ** ((j - j % 2) / d)
                assert pe[pos, j] == pytest.approx(math.sin(angle) if j % 2 == 0 else math.cos(angle), abs=1e-6)


@pytest.mark.parametrize("shape,scale", [((8, 4), math.sqrt(2.0)), ((6, 6), 1.0), ((3, 7), 0.01)])
def test_orthogonal_init(shape, scale):
    init = jax.jit(nn.orthogonal(scale), static_argnums=1)
    w = np.asarray(init(jax.random.key(7), shape), np.float64)
    assert w.shape == shape
    rows, cols = shape
    gram = w.T @ w if rows >= cols else w @ w.T
    np.testing.assert_allclose(gram, scale**2 * np.eye(min(rows, cols)), atol=1e-5 * max(scale**2, 1e-2))
    # Different keys give different matrices.
    assert not np.allclose(w, np.asarray(init(jax.random.key(8), shape)))


def test_qr_under_vmap_is_the_batched_decomposition():
    """nn.qr under vmap (one matrix at a time) gives the batched jnp.linalg.qr's numbers, bit for bit,
    for one and two vmapped axes and for an unbatched operand closed over."""
    a = jnp.asarray(_normal((3, 2, 9, 6), seed=21))
    want = jax.jit(jnp.linalg.qr)(a)
    got = jax.jit(jax.vmap(jax.vmap(nn.qr)))(a)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    got1 = jax.jit(jax.vmap(nn.qr))(a[0])
    np.testing.assert_array_equal(np.asarray(got1[0]), np.asarray(want.Q[0]))
    shared = jax.jit(jax.vmap(lambda x: nn.qr(a[0, 0])[0] * x))(jnp.arange(2.0))
    np.testing.assert_array_equal(np.asarray(shared[1]), np.asarray(want.Q[0, 0]))


_MANY_INITS = """
import os, sys
os.sched_setaffinity(0, [int(c) for c in sys.argv[1:]])  # before jax sizes its pools
import jax
from xsys_jax import nn
init = nn.orthogonal(1.0)
shapes = [(35, 64), (64, 64), (64, 3)] * 3
f = jax.jit(lambda keys: [jax.vmap(lambda k: init(jax.random.fold_in(k, i), s))(keys) for i, s in enumerate(shapes)])
for _ in range(5):
    jax.block_until_ready(f(jax.random.split(jax.random.key(0), 10)))
print("finished")
"""


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs two CPUs to pin to")
def test_vmapped_orthogonal_inits_finish_on_two_cpus():
    """Nine vmapped orthogonal initialisers in one program, on a process pinned to two CPUs (XLA's
    intra-op pool then has two threads). With a batched LAPACK QR each, two kernels block both threads
    waiting for tasks that no thread is left to run, and the first call never returns."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    two = sorted(os.sched_getaffinity(0))[:2]
    proc = subprocess.run([sys.executable, "-c", _MANY_INITS, *map(str, two)], env=env, capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["finished"]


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
    sizes = [3, 5, 2]
    hidden, head = nn.orthogonal(math.sqrt(2.0)), nn.orthogonal(0.01)  # PPO's policy initialisation
    init = jax.jit(lambda key: nn.mlp_init(key, sizes, w_init=hidden, final_w_init=head))
    params = init(jax.random.key(11))
    assert [p["w"].shape for p in params] == [(3, 5), (5, 2)]
    # count by hand: (3*5 + 5) + (5*2 + 2) = 20 + 12 = 32
    assert nn.count_params(params) == 32
    np.testing.assert_allclose(np.asarray(params[-1]["w"].T @ params[-1]["w"]), 1e-4 * np.eye(2), atol=1e-9)
    x = _normal((4, 6, 3), seed=11)

    @jax.jit
    def run(params, x):
        loss = lambda p: jnp.sum((nn.mlp_apply(p, x) - 1.0) ** 2)
        relu = nn.mlp_apply(params, x, activation=jax.nn.relu, final_activation=jnp.tanh)
        return nn.mlp_apply(params, x), relu, jax.grad(loss)(params)

    y, y_relu, grads = run(params, x)
    assert y.shape == (4, 6, 2)
    # Against NumPy: tanh between layers, none after the last.
    p = _np(params)
    ref = np.tanh(np.asarray(x, np.float64) @ p[0]["w"] + p[0]["b"]) @ p[1]["w"] + p[1]["b"]
    np.testing.assert_allclose(np.asarray(y), ref, atol=ATOL)
    ref_relu = np.tanh(np.maximum(np.asarray(x, np.float64) @ p[0]["w"] + p[0]["b"], 0) @ p[1]["w"] + p[1]["b"])
    np.testing.assert_allclose(np.asarray(y_relu), ref_relu, atol=ATOL)
    # Gradient flows to every leaf (zero-initialised biases included).
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        assert np.all(np.isfinite(np.asarray(g))), path
        assert float(jnp.abs(g).max()) > 0.0, path
    shapes = jax.eval_shape(lambda key: nn.mlp_init(key, [4, 8, 8, 1]), jax.random.key(0))
    assert nn.count_params(shapes) == (4 * 8 + 8) + (8 * 8 + 8) + (8 * 1 + 1)


def test_feed_forward_matches_numpy():
    params = _perturb(jax.jit(nn.feed_forward_init, static_argnums=(1, 2))(jax.random.key(12), 6, 16), 0.5, seed=12)
    x = _normal((3, 4, 6), seed=12)
    y = jax.jit(nn.feed_forward_apply)(params, x)
    np.testing.assert_allclose(np.asarray(y), np_feed_forward(_np(params), np.asarray(x, np.float64)), atol=ATOL)
    assert nn.count_params(params) == (6 * 16 + 16) + (16 * 6 + 6)


@pytest.mark.parametrize("causal", [False, True])
def test_encoder_layer_matches_numpy_post_norm(causal):
    d, length = 8, 5
    params = _perturb(_encoder_init(jax.random.key(13), d, 2, 16), 0.1, seed=13)
    x = _normal((2, length, d), seed=13)
    y = _encoder(params, x, causal=causal)
    p, xn = _np(params), np.asarray(x, np.float64)
    mask = np.tril(np.ones((length, length), bool))[None] if causal else None
    h = np_layer_norm(p["norm1"], xn + np_attention(p["attention"], xn, xn, mask)[0])
    ref = np_layer_norm(p["norm2"], h + np_feed_forward(p["feed_forward"], h))
    assert y.shape == x.shape
    np.testing.assert_allclose(np.asarray(y), ref, atol=ATOL)
    if causal:  # vmapped over the batch axis (one example at a time inside), it gives the same
        y_vj = jax.jit(jax.vmap(lambda xi: nn.encoder_layer_apply(params, xi, causal=True)))(x)
        np.testing.assert_allclose(np.asarray(y_vj), np.asarray(y), atol=1e-5)
