"""The kernel of ``kernel.py`` against :mod:`xsys_jax.predictor.informer`, through Pallas's interpreter.

    cd /work/main && python -m pytest -q -p no:xdist results/bench/informer-kernel/test_kernel.py

Float32 throughout; the kernel's sums run in another order than XLA's, so outputs agree to a few ulp of
their largest value, not bit for bit (:data:`RTOL`). ProbSparse's selected queries must be the same
sets as ``lax.top_k``'s.
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import functools  # noqa: E402
import sys  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import kernel as K  # noqa: E402

from xsys_jax import nn  # noqa: E402
from xsys_jax.config import SystemConfig  # noqa: E402
from xsys_jax.predictor import data as D, informer  # noqa: E402
from xsys_jax.trajectories import human  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

CHECKPOINT = os.path.join(os.path.dirname(informer.__file__), "..", "data", "predictor.npz")
RTOL = 1e-5  # max |kernel - XLA| <= RTOL * max(1, max |XLA|)

SMALL = dict(  # 33 input tokens (odd: halves of 17 and 16), d_model 48 and 3 heads (padded widths),
    w_p=330, h=80, num_joints=3, token_slots=10, d_model=48, num_heads=3, d_ff=80,  # d_ff 80: a 16-wide chunk
    encoder_layers=2, decoder_layers=2, distil=True, label_tokens=8, baseline="linear")


def measure_gaps(params, cfg, tokens):
    """Per ProbSparse layer, ``[N, H]``: the ``u``-th largest measure less the next (inf where u = L),
    computed as :func:`informer.probsparse_heads` does."""
    x = nn.dense_apply(params["encoder_embedding"], tokens) + nn.sinusoidal_positions(cfg.input_tokens, cfg.d_model)[None]
    gaps = []
    for i, layer in enumerate(params["encoder"]):
        length = x.shape[-2]
        n_top, n_sample = informer.probsparse_sizes(length, cfg.probsparse_factor, cfg.probsparse_sampled)
        p = layer["attention"]
        q, k = informer._heads(p["query"], x), informer._heads(p["key"], x)
        if n_sample is not None:
            k = k[..., np.unique(np.round(np.linspace(0, length - 1, n_sample)).astype(np.int32)), :]
        s = jnp.einsum("...hqd,...hkd->...hqk", q, k) * (1.0 / np.sqrt(q.shape[-1]))
        m = jnp.sort(jnp.max(s, axis=-1) - jnp.mean(s, axis=-1), axis=-1)[..., ::-1]
        gaps.append(m[..., n_top - 1] - m[..., n_top] if n_top < length else jnp.full(m.shape[:-1], jnp.inf))
        x = informer.encoder_layer_apply(layer, x, cfg)
        if i < len(params["distil"]):
            x = informer.distil_apply(params["distil"][i], x)
    return gaps


def check_tops(kernel_tops, ref_tops):
    """The kernel's ``[N, layers, tp, H]`` table holds, per window, layer and head, XLA's set, then -1."""
    assert kernel_tops.shape[1] == len(ref_tops)
    for layer, ref in enumerate(ref_tops):
        assert np.all(np.asarray(kernel_tops[:, layer, ref.shape[-1]:, :]) == -1)
    assert bool(jnp.all(K.same_tops(kernel_tops, ref_tops)))


def assert_close(got, want, rtol=RTOL):
    scale = max(1.0, float(jnp.max(jnp.abs(want))))
    err = float(jnp.max(jnp.abs(got - want)))
    assert err <= rtol * scale, f"max |difference| {err:.3g} > {rtol:g} * {scale:.3g}"
    return err


def perturbed(params, key, scale=0.3):
    """``params`` plus ``scale`` times unit normals on every leaf (so zero-initialised layers count)."""
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(tree, [a + scale * jax.random.normal(k, a.shape, a.dtype) for a, k in zip(leaves, keys)])


@functools.lru_cache(maxsize=None)
def shipped():
    return informer.load(CHECKPOINT)


@functools.lru_cache(maxsize=None)
def real_windows():
    """24 reconstructed windows of a held-out participant (ADL003) under three of the training
    schedules: every slot, periodic 20, random 0.005 (:func:`xsys_jax.predictor.data.build_dataset`)."""
    q = human.human_episodes(4000, participants=["ADL003"], stride=4000).q[:2]
    schedules = [D.SCHEDULES[0], D.SCHEDULES[2], D.SCHEDULES[7]]
    return D.build_dataset(SystemConfig(), jax.random.key(0), q, stride=400, schedules=schedules).x


def kernel_forward(cfg, **options):
    return jax.jit(lambda p, t, e: K.forward_tokens_and_tops(p, cfg, t, e, interpret=True, **options))


def test_erfc_is_within_16_ulp_of_xla():
    x = jnp.linspace(-10.0, 10.0, 200_001, dtype=jnp.float32)
    want = jax.lax.erfc(x)
    got = jax.jit(K._erfc)(x)
    ulp = jnp.where(want > 1e-30, jnp.abs(got - want) / jnp.spacing(want), 0.0)
    assert float(jnp.max(ulp)) <= 16


def test_block_layouts():
    params, cfg, _, _ = shipped()
    pl_ = K.plan(cfg)
    assert [b.size for b in K.plan(cfg, 32).encoder[0].blocks] == [32, 32, 32, 16] * 2
    first, second = pl_.encoder
    assert [b.size for b in first.blocks] == [64, 32, 16] * 2 and [b.step for b in first.blocks] == [2] * 6
    assert sorted(np.concatenate([b.token + 2 * np.arange(b.valid) for b in first.blocks])) == list(range(200))
    assert [b.size for b in second.blocks] == [64, 32, 16] and [b.size for b in pl_.decoder] == [64, 16]
    assert (first.n_top, len(first.picks), second.n_top, len(second.picks)) == (30, 30, 25, 25)
    assert not K.fits(informer.InformerConfig(encoder_layers=3))


def test_shipped_model_on_real_windows():
    """The forecast (rad) of ``kernel.apply`` against ``informer.apply``, and the network's output and
    selected queries on the same windows' tokens."""
    params, cfg, norm, _ = shipped()
    x = real_windows()
    got = jax.jit(lambda p, n, w: K.apply(p, cfg, n, w, interpret=True))(params, norm, x)
    want = informer.apply(params, cfg, norm, x)
    err = assert_close(got, want)
    # the network itself, on the tokens and expert tokens _apply_mixture makes
    std = norm.std[None, None, :]
    tokens = informer.decimate((x - norm.mean[None, None, :]) / std, cfg.token_slots)
    ex = informer.experts(cfg, x)
    rel = (ex - x[..., -1:, :, None]) / std[..., None]
    ex_tokens = informer.decimate(rel.reshape(rel.shape[:-2] + (-1,)), cfg.token_slots)
    out, tops = kernel_forward(cfg)(params, tokens, ex_tokens)
    err_net = assert_close(out, informer.forward_tokens(params, cfg, tokens, ex_tokens))
    check_tops(tops, K.xla_tops(params, cfg, tokens))
    assert not bool(K.same_tops(tops.at[0, 0, 0, 0].set(-5), K.xla_tops(params, cfg, tokens))[0])
    gaps = [float(jnp.min(g)) for g in measure_gaps(params, cfg, tokens)]
    print(f"\nshipped, {x.shape[0]} real windows: forecast max |diff| {err:.3g} rad, network {err_net:.3g}; "
          f"smallest measure gap at the u-th query per layer {gaps}")


@pytest.mark.parametrize("block_rows", [64, 32])
def test_random_params_of_the_shipped_config(block_rows):
    params, cfg, _, _ = shipped()
    key_p, key_t, key_e = jax.random.split(jax.random.key(1), 3)
    params = perturbed(params, key_p)
    tokens = jax.random.normal(key_t, (6, cfg.input_tokens, cfg.num_joints))
    ex_tokens = 0.3 * jax.random.normal(key_e, (6, cfg.output_tokens, cfg.num_joints * len(informer.EXPERTS)))
    out, tops = kernel_forward(cfg, block_rows=block_rows)(params, tokens, ex_tokens)
    err = assert_close(out, informer.forward_tokens(params, cfg, tokens, ex_tokens))
    check_tops(tops, K.xla_tops(params, cfg, tokens))
    print(f"\nrandom params, shipped config, row blocks of {block_rows}: max |diff| {err:.3g} (outputs up to "
          f"{float(jnp.max(jnp.abs(out))):.3g})")


@pytest.mark.parametrize("variant", [
    dict(),  # ProbSparse, sampled measure
    dict(probsparse_sampled=False),  # the exact measure over all keys
    dict(attention="full", distil=False, encoder_layers=3, decoder_layers=1, d_model=32, num_heads=4,
         baseline="hold", residual_to_last=False),  # heads of 8 (padded to 16), no distilling
    dict(encoder_layers=1, w_p=80, h=40, label_tokens=8),  # 8 tokens: u = L, every query selected
])
def test_small_configs(variant):
    cfg = informer.InformerConfig(**{**SMALL, **variant})
    key_p, key_t = jax.random.split(jax.random.key(2))
    params = perturbed(informer.init(key_p, cfg), jax.random.fold_in(key_p, 1))
    tokens = jax.random.normal(key_t, (3, cfg.input_tokens, cfg.num_joints))
    out, tops = kernel_forward(cfg)(params, tokens, None)
    err = assert_close(out, informer.forward_tokens(params, cfg, tokens))
    if cfg.attention == "probsparse":
        check_tops(tops, K.xla_tops(params, cfg, tokens))
    print(f"\n{variant}: max |diff| {err:.3g}")


def test_leading_axes_and_apply_without_mixture():
    """``[B1, B2, W_p, I]`` windows through ``kernel.apply`` with the linear head and an offset ramp."""
    cfg = informer.InformerConfig(**{**SMALL, "offset_ramp_slots": 30})
    params = perturbed(informer.init(jax.random.key(3), cfg), jax.random.key(4), 0.1)
    x = 0.2 * jnp.cumsum(jax.random.normal(jax.random.key(5), (2, 2, cfg.w_p, cfg.num_joints)), axis=2) / 30.0
    norm = informer.fit_normaliser(x.reshape(-1, cfg.w_p, cfg.num_joints))
    got = jax.jit(lambda p, n, w: K.apply(p, cfg, n, w, interpret=True))(params, norm, x)
    assert got.shape == (2, 2, cfg.h, cfg.num_joints)
    assert_close(got, informer.apply(params, cfg, norm, x))


@pytest.mark.parametrize("variant", [
    None,  # the shipped model: layer, distilling, layer, decoder
    dict(attention="full", distil=False, encoder_layers=3, decoder_layers=1, d_model=32, num_heads=4,
         baseline="hold", residual_to_last=False),  # three layers, full attention
])
def test_a_kernel_per_layer_is_the_one_kernel(variant):
    """The network split into a kernel per layer (``stages=True``, the tokens through memory between
    them) gives the one kernel's selected queries, and its output to a few ulp (through the interpreter
    each stage is its own XLA program, whose products may fuse with their neighbours otherwise)."""
    if variant is None:
        params, cfg, _, _ = shipped()
        params = perturbed(params, jax.random.key(6))
    else:
        cfg = informer.InformerConfig(**{**SMALL, **variant})
        params = perturbed(informer.init(jax.random.key(7), cfg), jax.random.key(8))
    key_t, key_e = jax.random.split(jax.random.key(9))
    tokens = jax.random.normal(key_t, (4, cfg.input_tokens, cfg.num_joints))
    ex_tokens = None
    if cfg.baseline == "mixture":
        ex_tokens = 0.3 * jax.random.normal(key_e, (4, cfg.output_tokens, cfg.num_joints * len(informer.EXPERTS)))
    assert len(K._stages(K.plan(cfg))) == cfg.encoder_layers + (cfg.distil and cfg.encoder_layers == 2) + 1
    one, one_tops = kernel_forward(cfg)(params, tokens, ex_tokens)
    staged, staged_tops = kernel_forward(cfg, stages=True)(params, tokens, ex_tokens)
    assert_close(staged, one)
    if cfg.attention == "probsparse":
        np.testing.assert_array_equal(np.asarray(staged_tops), np.asarray(one_tops))
    assert_close(staged, informer.forward_tokens(params, cfg, tokens, ex_tokens))


@pytest.mark.parametrize("products", ["tf32", "bf16"])
def test_narrow_products_move_the_network_as_much_as_they_move_xlas(products):
    """With the products in TF32 or bfloat16 (emulated through the interpreter), the kernel's output on
    real windows is as far from float32 as :func:`informer.forward_tokens`'s with every product's operands
    rounded to that format (``../attention-precision/precision.py``'s interpreter of the jaxpr): RMS within
    a factor of two. Not closer: the two round different operands (the kernel's online softmax multiplies
    ``V`` by unnormalised probabilities), so each is its own draw of the format's rounding."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "attention-precision"))
    import precision as P

    params, cfg, norm, _ = shipped()
    x = real_windows()
    std = norm.std[None, None, :]
    tokens = informer.decimate((x - norm.mean[None, None, :]) / std, cfg.token_slots)
    rel = (informer.experts(cfg, x) - x[..., -1:, :, None]) / std[..., None]
    ex_tokens = informer.decimate(rel.reshape(rel.shape[:-2] + (-1,)), cfg.token_slots)
    closed = jax.make_jaxpr(lambda p, t, e: informer.forward_tokens(p, cfg, t, e))(params, tokens, ex_tokens)
    flat = jax.tree_util.tree_leaves((params, tokens, ex_tokens))
    want, = jax.jit(lambda *xs: P.Interpreter(P.EMULATED[products]).eval(closed.jaxpr, closed.consts, list(xs)))(*flat)
    got, _ = kernel_forward(cfg, products=products, stages=True)(params, tokens, ex_tokens)
    wide = informer.forward_tokens(params, cfg, tokens, ex_tokens)
    rms = lambda a: float(jnp.sqrt(jnp.mean(jnp.square(a - wide))))  # noqa: E731
    ratio = rms(got) / rms(want)
    assert rms(want) > 1e-5 and 0.5 <= ratio <= 2.0, (rms(got), rms(want))
    print(f"\n{products}: RMS from float32, kernel {rms(got):.3g}, XLA's network {rms(want):.3g} (network outputs "
          f"up to {float(jnp.max(jnp.abs(wide))):.3g})")


def test_an_exact_move_in_a_narrow_format_moves_every_bit():
    """``_move`` in TF32 and bfloat16 (three parts, each exact in the format) is the gather, bit for bit,
    on values of every magnitude; one product in the format would not be."""
    v = jax.random.normal(jax.random.key(12), (32, 16)) * jnp.exp(jax.random.normal(jax.random.key(13), (32, 16)) * 10)
    picks = jax.random.permutation(jax.random.key(14), 32)[:16]
    one_hot = (picks[:, None] == jnp.arange(32)[None, :]).astype(jnp.float32)
    for products in ("tf32", "bf16"):
        K._MODE.update(products=products, interpret=True)
        try:
            moved = jax.jit(lambda a, b: K._move(a, b))(one_hot, v)  # a new function a format: traced anew
            single = jax.jit(lambda a, b: K._dot(a, b))(one_hot, v)
        finally:
            K._MODE.update(products="float32", interpret=False)
        np.testing.assert_array_equal(np.asarray(moved), np.asarray(v[picks]))
        assert not np.array_equal(np.asarray(single), np.asarray(v[picks]))


def test_a_gather_that_feeds_a_narrow_product_gives_what_an_exact_gather_gives():
    """``_gather`` is one product in every format; in TF32 or bfloat16 it rounds the values it moves, and
    the product it feeds rounds them anyway, so that product's result is the exact gather's, bit for bit."""
    v = jax.random.normal(jax.random.key(15), (32, 16)) * 3.0
    w = jax.random.normal(jax.random.key(16), (16, 16))
    picks = jax.random.permutation(jax.random.key(17), 32)[:16]
    one_hot = (picks[:, None] == jnp.arange(32)[None, :]).astype(jnp.float32)
    for products in ("tf32", "bf16"):
        K._MODE.update(products=products, interpret=True)
        try:
            got = jax.jit(lambda o, a, b: K._dot(K._gather(o, a), b))(one_hot, v, w)
            want = jax.jit(lambda a, b: K._dot(a, b))(v[picks], w)  # a new function a format: traced anew
            moved = jax.jit(lambda a, b: K._gather(a, b))(one_hot, v)
        finally:
            K._MODE.update(products="float32", interpret=False)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        assert not np.array_equal(np.asarray(moved), np.asarray(v[picks]))  # the moved values are rounded
