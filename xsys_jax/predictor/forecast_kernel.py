"""The attention predictor's forecast (:func:`informer.apply_inputs`) as one Pallas kernel, for the pipeline
on a GPU.

In the pipeline the model runs at every predicting slot on every episode's window, and there a slot is
bound by the count of kernels it runs in sequence, not by their arithmetic (``results/bench/NOTES.md``):
XLA runs the model's small products, layer norms, softmaxes, the ProbSparse ``top_k`` and its gathers as
a chain of a hundred kernels. :func:`forecast` runs the whole forward pass as one, one program per
episode, with every activation kept on chip. It computes the same function as
:func:`informer.apply_inputs` (to float32 rounding, at float32 precision) for the networks it
:func:`fits`: one encoder and one decoder layer and the "mixture" head without offsets, the shipped
network's layout.

How it differs in form, not in value:

* every width is padded with zeros to a power of two of at least 16 (Triton's block shapes and matrix
  products), and padded tokens are masked out of every attention, mean and ranking;
* ProbSparse's selection is a mask: query ``i`` is among the ``u`` largest measurements when fewer than
  ``u`` valid queries rank before it (larger, or equal with a smaller index, as ``lax.top_k`` orders
  them); every query's full attention is computed and the mask picks it or ``mean(V)``;
* the decoder's label tokens are picked by a one-hot product, and its expert tokens are the block means
  of the classical forecasts in closed form (they are linear in the slot index and its square);
* the exact GELU's ``erf`` is XLA's float32 rational approximation (Triton has no ``erf``);
* the model's products run at JAX's default matmul precision, as XLA's do (on an H100 or H200 that is
  TF32 on tensor cores unless ``JAX_DEFAULT_MATMUL_PRECISION=highest``); the one-hot pick of the label
  tokens always in float32;
* the forecast's 500 slots are made in chunks of 128.

:func:`operands` packs a checkpoint's params and normaliser into the kernel's padded arrays once, outside
the pipeline's loop; :func:`forecast` takes them. :data:`ENABLED` says whether
:func:`xsys_jax.predictor.load.load_predictor` uses the kernel (None: on one GPU where the network
:func:`fits`). On the CPU the kernel runs only through Pallas's interpreter (``interpret=True``), which
the tests use to check it. No gradients are defined through it: offline training differentiates
:func:`informer.apply_inputs`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from xsys_jax.predictor import informer

__all__ = ["ENABLED", "enabled", "fits", "Operands", "operands", "forecast"]

ENABLED: bool | None = False  # None: the kernel on one GPU; read when the predictor is loaded

_CHUNK = 128  # forecast slots made at a time
_WARPS = 4  # warps a program (Triton's default; results/bench/attention-kernels/kernels_ab.py times 1-8)
_EXACT = jax.lax.Precision.HIGHEST  # the one-hot picks: float32 (Triton's IEEE path), never TF32
# XLA's float32 erf: x p(x^2) / q(x^2) on [-4, 4]
_ERF_ALPHA = (-2.72614225801306e-10, 2.77068142495902e-08, -2.10102402082508e-06, -5.69250639462346e-05,
              -7.34990630326855e-04, -2.95459980854025e-03, -1.60960333262415e-02)
_ERF_BETA = (-1.45660718464996e-05, -2.13374055278905e-04, -1.68282697438203e-03, -7.37332916720468e-03,
             -1.42647390514189e-02)


def enabled() -> bool:
    """Whether :func:`xsys_jax.predictor.load.load_predictor` uses the kernel: :data:`ENABLED`, or where
    it is None, one GPU."""
    if ENABLED is None:
        return jax.default_backend() == "gpu" and jax.device_count() == 1
    return bool(ENABLED)


def fits(cfg: informer.InformerConfig) -> bool:
    """Whether the kernel computes this network: one encoder and one decoder layer, the "mixture" head
    without offsets."""
    return (cfg.baseline == "mixture" and not cfg.mixture_offsets and cfg.encoder_layers == 1
            and cfg.decoder_layers == 1)


def _p2(n: int) -> int:
    return max(16, 1 << (int(n) - 1).bit_length())


class _Sizes(NamedTuple):
    tokens: int  # L, encoder tokens
    joints: int  # J
    heads: int
    d_model: int  # D
    picks: int  # keys the sparsity measure is taken on (all L when exact)
    top: int  # u, the queries that attend
    decoder: int  # label + output tokens
    label: int
    out_tokens: int
    h: int  # forecast slots
    span: float


def _sizes(cfg: informer.InformerConfig) -> tuple[_Sizes, np.ndarray]:
    length = cfg.input_tokens
    if cfg.attention == "full":
        top, picks = length, np.arange(length)
    else:
        top, n_sample = informer.probsparse_sizes(length, cfg.probsparse_factor, cfg.probsparse_sampled)
        picks = (np.arange(length) if n_sample is None
                 else np.unique(np.round(np.linspace(0, length - 1, n_sample)).astype(np.int32)))
    return _Sizes(length, cfg.num_joints, cfg.num_heads, cfg.d_model, len(picks), top, cfg.decoder_tokens,
                  cfg.label_tokens, cfg.output_tokens, cfg.h, float(cfg.mixture_span)), picks


class Operands(NamedTuple):
    """A checkpoint's params and normaliser as the kernel reads them: every width padded with zeros to a
    power of two of at least 16 (the normaliser's std with ones), per-head projections stacked on a
    leading axis, the head's logits split by expert, and the constant masks and matrices of the network's
    layout."""

    mean: jax.Array  # [Jp]
    std: jax.Array  # [Jp]
    enc_w: jax.Array  # [Jp, Dp]
    enc_b: jax.Array  # [Dp]
    enc_pos: jax.Array  # [Lp, Dp]
    enc_attn: tuple  # (wq, bq, wk, bk, wv, bv, wo, bo): [H, Dp, Ep], [H, Ep], ..., [H, Ep, Dp], [Dp]
    enc_norm1: tuple  # (scale, bias) [Dp]
    enc_ff: tuple  # (w1 [Dp, Fp], b1 [Fp], w2 [Fp, Dp], b2 [Dp])
    enc_norm2: tuple
    pick: jax.Array  # [Lp], 1 on the keys the sparsity measure reads
    label: jax.Array  # [Sp, Lp], one-hot: decoder position r < label reads input token L - label + r
    nbar: jax.Array  # [Sp], per decoder position the mean over its output block of n (0 off placeholders)
    n2bar: jax.Array  # [Sp], the same of n (n + span)
    dec_w_value: jax.Array  # [Jp, Dp], the decoder embedding's rows of the value channels
    dec_w_linear: jax.Array  # [Jp, Dp], ... of each joint's linear-expert channel
    dec_w_accel: jax.Array  # [Jp, Dp], ... of each joint's constant-acceleration channel
    dec_b: jax.Array  # [Dp]
    dec_pos: jax.Array  # [Sp, Dp]
    self_attn: tuple
    dec_norm1: tuple
    cross_attn: tuple
    dec_norm2: tuple
    dec_ff: tuple
    dec_norm3: tuple
    out_w: jax.Array  # [K, Dp, Jp], the head's logit columns per expert
    out_b: jax.Array  # [K, Jp]
    prior: jax.Array  # [K, Sp, Jp], the mixture prior on the placeholder rows
    upsample: jax.Array  # [Hp, Sp], output slot from the placeholder rows (interpolation_matrix)


def _pad(a, shape, value=0.0) -> jax.Array:
    a = jnp.asarray(a, jnp.float32)
    return jnp.pad(a, [(0, s - d) for d, s in zip(a.shape, shape)], constant_values=value)


def operands(params, cfg: informer.InformerConfig, norm: informer.Normaliser) -> Operands:
    """The kernel's :class:`Operands` of a checkpoint (``informer.load``'s params, config and normaliser)."""
    if not fits(cfg):
        raise ValueError(f"forecast_kernel: needs one encoder and one decoder layer and the mixture head without "
                         f"offsets, not {cfg}")
    sz, picks = _sizes(cfg)
    lp, jp, dp, sp = _p2(sz.tokens), _p2(sz.joints), _p2(sz.d_model), _p2(sz.decoder)
    hp = max(_p2(sz.h), _CHUNK)
    ep, fp = _p2(cfg.d_model // cfg.num_heads), _p2(cfg.d_ff)
    n_j, k_e, lab = sz.joints, len(informer.EXPERTS), sz.label

    def attn(p):
        w = lambda q: _pad(p[q]["w"].transpose(1, 0, 2), (sz.heads, dp, ep))  # noqa: E731  [H, D, E]
        b = lambda q: _pad(p[q]["b"], (sz.heads, ep))  # noqa: E731
        return (w("query"), b("query"), w("key"), b("key"), w("value"), b("value"),
                _pad(p["output"]["w"], (sz.heads, ep, dp)), _pad(p["output"]["b"], (dp,)))

    ln = lambda p: (_pad(p["scale"], (dp,)), _pad(p["bias"], (dp,)))  # noqa: E731
    ff = lambda p: (_pad(p["dense1"]["w"], (dp, fp)), _pad(p["dense1"]["b"], (fp,)),  # noqa: E731
                    _pad(p["dense2"]["w"], (fp, dp)), _pad(p["dense2"]["b"], (dp,)))
    enc, dec = params["encoder"][0], params["decoder"][0]
    positions = np.asarray(informer.nn.sinusoidal_positions(cfg.input_tokens + cfg.output_tokens, cfg.d_model))

    label = np.zeros((sp, lp), np.float32)
    label[np.arange(lab), sz.tokens - lab + np.arange(lab)] = 1.0
    n = np.arange(2, cfg.h + 2, dtype=np.float64).reshape(sz.out_tokens, cfg.token_slots)  # n of each output slot
    nbar, n2bar = np.zeros(sp, np.float32), np.zeros(sp, np.float32)
    nbar[lab:lab + sz.out_tokens] = n.mean(axis=1)
    n2bar[lab:lab + sz.out_tokens] = (n * (n + sz.span)).mean(axis=1)
    w_de = np.asarray(params["decoder_embedding"]["w"])  # [J (1 + K), D]: values, then joint-major experts
    expert_rows = lambda k: w_de[n_j + np.arange(n_j) * k_e + k]  # noqa: E731
    w_out, b_out = np.asarray(params["output"]["w"]), np.asarray(params["output"]["b"])
    cols = lambda k: n_j + np.arange(n_j) * k_e + k  # noqa: E731  the head's logit channels of expert k
    prior = np.zeros((k_e, sp, jp), np.float32)
    prior[:, lab:lab + sz.out_tokens, :n_j] = np.moveaxis(np.asarray(params["mixture_prior"]), 2, 0)
    up = np.zeros((hp, sp), np.float32)
    up[:cfg.h, lab:lab + sz.out_tokens] = informer.interpolation_matrix(cfg.h, cfg.token_slots, False)
    pick = np.zeros(lp, np.float32)
    pick[picks] = 1.0
    lin, acc = informer.EXPERTS.index("linear"), informer.EXPERTS.index("const_accel")
    return Operands(
        mean=_pad(norm.mean, (jp,)), std=_pad(norm.std, (jp,), 1.0),
        enc_w=_pad(params["encoder_embedding"]["w"], (jp, dp)), enc_b=_pad(params["encoder_embedding"]["b"], (dp,)),
        enc_pos=_pad(positions[:sz.tokens], (lp, dp)),
        enc_attn=attn(enc["attention"]), enc_norm1=ln(enc["norm1"]), enc_ff=ff(enc["feed_forward"]),
        enc_norm2=ln(enc["norm2"]),
        pick=jnp.asarray(pick), label=jnp.asarray(label), nbar=jnp.asarray(nbar), n2bar=jnp.asarray(n2bar),
        dec_w_value=_pad(w_de[:n_j], (jp, dp)), dec_w_linear=_pad(expert_rows(lin), (jp, dp)),
        dec_w_accel=_pad(expert_rows(acc), (jp, dp)), dec_b=_pad(params["decoder_embedding"]["b"], (dp,)),
        dec_pos=_pad(positions[sz.tokens - lab:], (sp, dp)),
        self_attn=attn(dec["self_attention"]), dec_norm1=ln(dec["norm1"]), cross_attn=attn(dec["cross_attention"]),
        dec_norm2=ln(dec["norm2"]), dec_ff=ff(dec["feed_forward"]), dec_norm3=ln(dec["norm3"]),
        out_w=jnp.stack([_pad(w_out[:, cols(k)], (dp, jp)) for k in range(k_e)]),
        out_b=jnp.stack([_pad(b_out[cols(k)], (jp,)) for k in range(k_e)]),
        prior=jnp.asarray(prior), upsample=jnp.asarray(up),
    )


# ------------------------------------------------------------------------------------------- the kernel


def _dot(a, b, precision=None):
    """A product of the model's, at JAX's default matmul precision as XLA's are (None)."""
    return jnp.dot(a, b, precision=precision, preferred_element_type=jnp.float32)


def _dot_t(a, b):
    """``a @ b.T``."""
    return jax.lax.dot_general(a, b, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32)


def _erf(x):
    x = jnp.clip(x, -4.0, 4.0)
    x2 = x * x
    p = jnp.full_like(x, _ERF_ALPHA[0])
    for c in _ERF_ALPHA[1:]:
        p = p * x2 + c
    q = jnp.full_like(x, _ERF_BETA[0])
    for c in _ERF_BETA[1:]:
        q = q * x2 + c
    return x * p / q


def _layer_norm(x, norm, cols_valid, width):
    scale, bias = norm
    mean = jnp.sum(x, axis=1) / width
    centred = x - mean[:, None]
    var = jnp.sum(jnp.where(cols_valid[None, :], centred * centred, 0.0), axis=1) / width
    return centred * jax.lax.rsqrt(var + 1e-5)[:, None] * scale[...][None, :] + bias[...][None, :]


def _feed_forward(x, ff):
    w1, b1, w2, b2 = ff
    h = _dot(x, w1[...]) + b1[...][None, :]
    h = h * (_erf(h / np.sqrt(2.0).astype(np.float32)) + 1.0) / 2.0
    return _dot(h, w2[...]) + b2[...][None, :]


def _softmax_rows(logits, keys_valid):
    """Softmax over the valid keys (``keys_valid [Lq, Lk]``, or broadcastable); 0 on the others."""
    logits = jnp.where(keys_valid, logits, -1e30)
    e = jnp.exp(logits - jnp.max(logits, axis=1)[:, None])
    e = jnp.where(keys_valid, e, 0.0)
    return e / jnp.sum(e, axis=1)[:, None]


def _attention(x_q, x_kv, p, heads, scale, keys_valid, select=None):
    """Multi-head attention of ``x_q [Lq, Dp]`` on ``x_kv [Lk, Dp]`` with the packed ``p``, over the keys
    ``keys_valid`` allows; ``select``, for ProbSparse self-attention: :func:`_sparse`'s last four arguments."""
    wq, bq, wk, bk, wv, bv, wo, bo = p
    out = None
    for h in range(heads):
        q = _dot(x_q, wq[h]) + bq[h][None, :]
        k = _dot(x_kv, wk[h]) + bk[h][None, :]
        v = _dot(x_kv, wv[h]) + bv[h][None, :]
        scores = _dot_t(q, k) * scale
        context = _dot(_softmax_rows(scores, keys_valid), v)
        if select is not None:
            context = _sparse(scores, v, context, *select)
        term = _dot(context, wo[h])
        out = term if out is None else out + term
    return out + bo[...][None, :]


def _sparse(scores, v, context, rows_valid, picked, top, n_picks):
    """ProbSparse: the ``top`` queries by ``max - mean`` of their scores on the picked keys keep their
    attention; the others get ``mean(V)`` over the valid rows."""
    measure = (jnp.max(jnp.where(picked[None, :], scores, -1e30), axis=1)
               - jnp.sum(jnp.where(picked[None, :], scores, 0.0), axis=1) / n_picks)
    n = measure.shape[0]
    i = jax.lax.broadcasted_iota(jnp.int32, (n, n), 0)
    j = jax.lax.broadcasted_iota(jnp.int32, (n, n), 1)
    m_i, m_j = measure[:, None], measure[None, :]
    before = ((m_j > m_i) | ((m_j == m_i) & (j < i))) & rows_valid[None, :]
    chosen = (jnp.sum(before.astype(jnp.int32), axis=1) < top) & rows_valid
    n_rows = jnp.sum(rows_valid.astype(jnp.float32))
    lazy = jnp.sum(jnp.where(rows_valid[:, None], v, 0.0), axis=0) / n_rows
    return jnp.where(chosen[:, None], context, lazy[None, :])


def _make_kernel(sz: _Sizes, treedef):
    d_head = sz.d_model // sz.heads
    scale = np.float32(1.0 / math.sqrt(d_head))
    span = np.float32(sz.span)

    def kernel(means_ref, values_ref, *refs):
        out_ref = refs[-1]
        o = jax.tree_util.tree_unflatten(treedef, refs[:-1])
        lp, dp = o.enc_pos.shape
        sp = o.dec_pos.shape[0]
        tok_valid = jax.lax.broadcasted_iota(jnp.int32, (lp,), 0) < sz.tokens
        d_valid = jax.lax.broadcasted_iota(jnp.int32, (dp,), 0) < sz.d_model
        mean, std = o.mean[...], o.std[...]

        # encoder: embedding, ProbSparse self-attention, feed-forward, two post-norms
        tokens = (means_ref[...] - mean[None, :]) / std[None, :]  # [Lp, Jp]
        x = _dot(tokens, o.enc_w[...]) + o.enc_b[...][None, :] + o.enc_pos[...]
        picked = (o.pick[...] > 0.5) & tok_valid
        select = (tok_valid, picked, sz.top, np.float32(sz.picks))
        x = _layer_norm(x + _attention(x, x, o.enc_attn, sz.heads, scale, tok_valid[None, :], select),
                        o.enc_norm1, d_valid, sz.d_model)
        memory = _layer_norm(x + _feed_forward(x, o.enc_ff), o.enc_norm2, d_valid, sz.d_model)

        # decoder input: label tokens, and the classical forecasts' block means on the placeholders
        x0, x1, xs1, xs2 = (values_ref[r, :] for r in range(4))
        d1 = (x0 - x1) / std
        vel, acc = (x0 - xs1) / span, (x0 - 2.0 * xs1 + xs2) / (span * span)
        nbar, n2bar = o.nbar[...][:, None], o.n2bar[...][:, None]
        rel_lin = nbar * d1[None, :]
        rel_acc = (nbar * vel[None, :] + 0.5 * n2bar * acc[None, :]) / std[None, :]
        y = (_dot(o.label[...], _dot(tokens, o.dec_w_value[...]), _EXACT) + _dot(rel_lin, o.dec_w_linear[...])
             + _dot(rel_acc, o.dec_w_accel[...]) + o.dec_b[...][None, :] + o.dec_pos[...])
        causal = (jax.lax.broadcasted_iota(jnp.int32, (sp, sp), 1)
                  <= jax.lax.broadcasted_iota(jnp.int32, (sp, sp), 0))
        y = _layer_norm(y + _attention(y, y, o.self_attn, sz.heads, scale, causal), o.dec_norm1, d_valid, sz.d_model)
        y = _layer_norm(y + _attention(y, memory, o.cross_attn, sz.heads, scale, tok_valid[None, :]),
                        o.dec_norm2, d_valid, sz.d_model)
        y = _layer_norm(y + _feed_forward(y, o.dec_ff), o.dec_norm3, d_valid, sz.d_model)

        # the head: per expert its logits on the placeholders, upsampled to slots, blended per slot
        logits = [_dot(y, o.out_w[k]) + o.out_b[k][None, :] + o.prior[k] for k in range(3)]
        for c in range(out_ref.shape[0] // _CHUNK):
            rows = pl.ds(c * _CHUNK, _CHUNK)
            up = o.upsample[rows, :]
            l0, l1, l2 = (_dot(up, lg) for lg in logits)
            top = jnp.maximum(jnp.maximum(l0, l1), l2)
            e0, e1, e2 = jnp.exp(l0 - top), jnp.exp(l1 - top), jnp.exp(l2 - top)
            total = e0 + e1 + e2
            n = (jax.lax.broadcasted_iota(jnp.int32, (_CHUNK, 1), 0) + (c * _CHUNK + 2)).astype(jnp.float32)
            hold = x0[None, :]
            linear = hold + (x0 - x1)[None, :] * n
            accel = hold + vel[None, :] * n + 0.5 * acc[None, :] * n * (n + span)
            out_ref[rows, :] = (e0 / total) * hold + (e1 / total) * linear + (e2 / total) * accel

    return kernel


def forecast(ops: Operands, cfg: informer.InformerConfig, means: jax.Array, values: jax.Array,
             interpret: bool | None = None) -> jax.Array:
    """:func:`informer.apply_inputs` by the kernel: ``means [..., W_p / s, I]``, ``values [..., 4, I]``
    (rad) -> ``[..., H, I]`` (rad); one program per window (leading axes are vmapped). ``interpret``:
    through Pallas's interpreter (None: off a GPU)."""
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    if not fits(cfg):
        raise ValueError(f"forecast_kernel: needs one encoder and one decoder layer and the mixture head without "
                         f"offsets, not {cfg}")
    want = ((cfg.input_tokens, cfg.num_joints), (len(informer.input_points(cfg)), cfg.num_joints))
    if tuple(means.shape[-2:]) != want[0] or tuple(values.shape[-2:]) != want[1] or means.ndim != values.ndim:
        raise ValueError(f"forecast_kernel: means [..., {want[0][0]}, {want[0][1]}] and values [..., {want[1][0]}, "
                         f"{want[1][1]}] with the same leading axes, got {means.shape} and {values.shape}")
    if means.ndim > 2:
        return jax.vmap(lambda m, v: forecast(ops, cfg, m, v, interpret))(means, values)
    sz, _ = _sizes(cfg)
    lp, jp = ops.enc_pos.shape[0], ops.mean.shape[0]
    hp = ops.upsample.shape[0]
    leaves, treedef = jax.tree_util.tree_flatten(ops)
    call = pl.pallas_call(_make_kernel(sz, treedef), out_shape=jax.ShapeDtypeStruct((hp, jp), jnp.float32),
                          interpret=interpret, compiler_params=pl_triton.CompilerParams(num_warps=_WARPS))
    out = call(_pad(means, (lp, jp)), _pad(values, (values.shape[0], jp)), *leaves)
    return out[:cfg.h, :cfg.num_joints]
