"""The Informer predictor's network, :func:`xsys_jax.predictor.informer.forward_tokens`, as one Pallas
(Triton) kernel with one program per window, or as a kernel a layer (``stages=True``), with float32,
TF32 or bfloat16 products (``products=``).

A program holds its window's activations as kernel values of at most ``[64, 64]`` float32 (16 KB):
every token sequence is a tuple of row blocks (:class:`Block`, 16 to ``block_rows`` rows, a power of
two each); the heads and the feed-forward's 64-column chunks of its hidden width are loops, which read
their weights at the loop's index; every attention streams its keys by row block with an online
softmax. Weights are read where they are used, by volatile loads (:func:`_load`), so that none stays
in registers from one use to the next. Only the padded inputs, the weights and the output pass through
memory. ``README.md`` beside this file gives the blocking plan, the live set and the FLOPs.

What it computes differently from :mod:`xsys_jax.predictor.informer`:

- the encoder layer before a distilling layer holds its tokens in two halves, the even tokens then the
  odd ones, so the distilling layer's convolution and max-pool of stride 2 combine rows at the same
  position of the two halves; only shifts by one row are products (:func:`_shift_down`);
- ProbSparse's sampled keys, its top queries and the scatter of their context over ``mean(V)`` are
  products with one-hot matrices built from token indices; the top ``u`` queries of a head are taken
  by ``u`` rounds of arg-max (the lowest token index among equal measures first, as ``lax.top_k``);
- a softmax is the online softmax of its key blocks; the exact GELU's ``erfc`` is a rational
  approximation (:func:`_erfc`, within 13 ulp of XLA's on the CPU);
- widths are padded with zeros to powers of two (at least 16, Triton's smallest product): ``d_model``
  and the head width (the layer norms divide by the true width), the input and output channels, the
  hidden width to whole chunks. Padded key rows are masked with ``-inf``, padded token rows are zeros.

By default every product is float32 (``Precision.HIGHEST``: IEEE on a GPU, not TF32), so a one-hot
product moves values exactly; with TF32 or bfloat16 products a one-hot product that feeds an addition
(the distilling layer's shifts) moves its values in three parts the format holds exactly (:func:`_move`),
and one that only feeds products (the gathers and scatters) is one product (:func:`_gather`). Covered (:func:`fits`): ``d_model <= 64``, at most 64 selected queries and sampled keys
a layer, a distilling layer only after the first of at most two encoder layers; both attentions, both
ProbSparse measures, every head.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from xsys_jax import nn
from xsys_jax.predictor import informer

__all__ = ["Block", "Plan", "fits", "plan", "prepare", "forward_tokens", "forward_tokens_and_tops", "apply", "xla_tops",
           "same_tops"]

ROWS = 64  # the widest value: d_model, the feed-forward's chunk, the selected queries, the largest row block
MIN = 16  # Triton's smallest product dimension
_HI = lax.Precision.HIGHEST
_EPS = 1e-5  # nn.layer_norm_apply's
_CompilerParams = getattr(pl_triton, "CompilerParams", None) or getattr(pl_triton, "TritonCompilerParams")


def _pow2(n: int) -> int:
    return 1 << (max(int(n), 1) - 1).bit_length()


class Block(NamedTuple):
    """Rows of a token sequence held as one kernel value.

    Attributes:
      size: rows, a power of two in 16..64.
      start: the row of its first row in the kernel input or output it is loaded from or stored to.
      pos: the position of its first row in its (half-)sequence.
      token: the token index of its first row.
      step: token indices advance by ``step`` a row (2 in an even/odd half).
      valid: its first ``valid`` rows hold tokens; the rest are padding.
    """

    size: int
    start: int
    pos: int
    token: int
    step: int
    valid: int


def _sizes(rows: int, block: int) -> list[int]:
    """Block sizes for ``rows`` rows: ``block``s, then the fewest padded rows (the fewer blocks where
    equal)."""
    if rows <= 0:
        return []
    if rows >= block:
        return [block] + _sizes(rows - block, block)
    one = max(MIN, _pow2(rows))
    low = max(MIN, one // 2 if one > rows else one)
    split = [low] + _sizes(rows - low, block)
    return [one] if one <= sum(split) else split


def _layout(rows: int, count: int, block: int, token: int = 0, step: int = 1, start: int = 0) -> tuple[Block, ...]:
    """``rows`` positions in blocks of :func:`_sizes`; positions ``>= count`` are padding."""
    out, pos = [], 0
    for size in _sizes(rows, block):
        out.append(Block(size, start + pos, pos, token + step * pos, step, max(0, min(size, count - pos))))
        pos += size
    return tuple(out)


def _rows(blocks: tuple[Block, ...]) -> int:
    return sum(b.size for b in blocks)


class LayerPlan(NamedTuple):
    """One encoder layer. Attributes: blocks (its rows; both halves where ``split``); length (tokens);
    n_top (ProbSparse's selected queries; None: full attention); picks (the sampled keys' token indices;
    None: the exact measure over all keys)."""

    blocks: tuple[Block, ...]
    length: int
    n_top: int | None
    picks: tuple[int, ...] | None


class Plan(NamedTuple):
    """The kernel's static shapes for one config.

    Attributes:
      d, dp: ``d_model`` and its padded width; heads, dh, dhp: heads and their (padded) width;
      ff: the hidden width's chunks ``(start, width)``; ip, idp, op: the padded widths of the encoder
      input, the decoder input and the output; split: the first encoder layer holds even then odd
      tokens (a distilling layer follows it); encoder: one :class:`LayerPlan` a layer; decoder: the
      decoder's blocks; label, out_tokens, out_channels: the rows and channels of the result;
      tp, hp: the rows (selected queries) and columns (heads) of a layer's top-query table.
    """

    d: int
    dp: int
    heads: int
    dh: int
    dhp: int
    ff: tuple[tuple[int, int], ...]
    ip: int
    idp: int
    op: int
    split: bool
    encoder: tuple[LayerPlan, ...]
    decoder: tuple[Block, ...]
    label: int
    out_tokens: int
    out_channels: int
    tp: int
    hp: int


def _channels(cfg: informer.InformerConfig) -> tuple[int, int]:
    """(decoder input channels, output channels)."""
    k = len(informer.EXPERTS) if cfg.baseline == "mixture" else 0
    return cfg.num_joints * (1 + k), cfg.num_joints * (1 + k)


def fits(cfg: informer.InformerConfig) -> bool:
    """Whether the kernel computes this config's network (see the module docstring)."""
    if cfg.d_model > ROWS or (cfg.distil and cfg.encoder_layers > 2):
        return False
    for length in cfg.encoder_lengths:
        n_top, n_sample = informer.probsparse_sizes(length, cfg.probsparse_factor, cfg.probsparse_sampled)
        if cfg.attention == "probsparse" and max(n_top, n_sample or 0) > ROWS:
            return False
    return max(_channels(cfg)) <= ROWS


def plan(cfg: informer.InformerConfig, block_rows: int = ROWS) -> Plan:
    """The :class:`Plan` of ``cfg`` with row blocks of at most ``block_rows`` (16, 32 or 64) rows
    (ValueError where not :func:`fits`)."""
    if not fits(cfg):
        raise ValueError(f"informer kernel: the config is not one the kernel computes: {cfg}")
    if block_rows not in (16, 32, 64):
        raise ValueError(f"informer kernel: block_rows={block_rows} must be 16, 32 or 64")
    split = cfg.distil and cfg.encoder_layers == 2
    layers = []
    for i, length in enumerate(cfg.encoder_lengths):
        if i == 0 and split:
            even, odd = -(-length // 2), length // 2
            evens = _layout(even, even, block_rows, token=0, step=2)
            blocks = evens + _layout(even, odd, block_rows, token=1, step=2, start=_rows(evens))
        else:
            blocks = _layout(length, length, block_rows)
        n_top, picks = None, None
        if cfg.attention == "probsparse":
            n_top, n_sample = informer.probsparse_sizes(length, cfg.probsparse_factor, cfg.probsparse_sampled)
            if n_sample is not None:
                picks = tuple(int(p) for p in np.unique(np.round(np.linspace(0, length - 1, n_sample)).astype(np.int32)))
        layers.append(LayerPlan(blocks, length, n_top, picks))
    n_in, n_out = _channels(cfg)
    dh = cfg.d_model // cfg.num_heads
    fp = -(-cfg.d_ff // MIN) * MIN
    ff = tuple((s, min(ROWS, _pow2(fp - s))) for s in range(0, fp, ROWS))
    tops = [max(p.n_top, len(p.picks or ())) for p in layers if p.n_top is not None]
    return Plan(d=cfg.d_model, dp=max(MIN, _pow2(cfg.d_model)), heads=cfg.num_heads, dh=dh, dhp=max(MIN, _pow2(dh)),
                ff=ff, ip=max(MIN, _pow2(cfg.num_joints)), idp=max(MIN, _pow2(n_in)), op=max(MIN, _pow2(n_out)),
                split=split, encoder=tuple(layers), decoder=_layout(cfg.decoder_tokens, cfg.decoder_tokens, block_rows),
                label=cfg.label_tokens, out_tokens=cfg.output_tokens, out_channels=n_out,
                tp=max([MIN] + [_pow2(t) for t in tops]), hp=_pow2(cfg.num_heads))


# ---------------------------------------------------------------------------------- weights, inputs


def _pad(a, shape) -> jax.Array:
    a = jnp.asarray(a, jnp.float32)
    return jnp.pad(a, [(0, s - d) for d, s in zip(a.shape, shape)])


def _attention_weights(p: dict, pl_: Plan) -> dict:
    h, dp, dhp = pl_.heads, pl_.dp, pl_.dhp
    out = {}
    for name in ("query", "key", "value"):
        out[name[0] + "w"] = _pad(jnp.transpose(p[name]["w"], (1, 0, 2)), (h, dp, dhp))  # [H, D, dh]
        out[name[0] + "b"] = _pad(p[name]["b"], (h, dhp))
    out["ow"] = _pad(p["output"]["w"], (h, dhp, dp))
    out["ob"] = _pad(p["output"]["b"], (dp,))
    return out


def _norm_weights(p: dict, pl_: Plan) -> dict:
    return {"scale": _pad(p["scale"], (pl_.dp,)), "bias": _pad(p["bias"], (pl_.dp,))}


def _ff_weights(p: dict, pl_: Plan) -> dict:
    fp = sum(w for _, w in pl_.ff)
    return {"w1": _pad(p["dense1"]["w"], (pl_.dp, fp)), "b1": _pad(p["dense1"]["b"], (fp,)),
            "w2": _pad(p["dense2"]["w"], (fp, pl_.dp)), "b2": _pad(p["dense2"]["b"], (pl_.dp,))}


def _row_tokens(blocks: tuple[Block, ...]) -> np.ndarray:
    """The token index held at each row of ``blocks`` (-1: padding)."""
    rows = np.full(_rows(blocks), -1, np.int64)
    for b in blocks:
        rows[b.start: b.start + b.valid] = b.token + b.step * np.arange(b.valid)
    return rows


def _storage_order(pl_: Plan, length: int) -> np.ndarray:
    """The token index held at each row of the first layer's input (-1: padding)."""
    return _row_tokens(pl_.encoder[0].blocks)


def prepare(params, cfg: informer.InformerConfig, block_rows: int = ROWS) -> dict:
    """The kernel's weights, padded with zeros to its widths and laid out per head; the same for every
    program. ``{"enc_emb", "enc_pos", "dec_emb", "dec_pos", "encoder", "distil", "decoder", "output"}``
    (the positions as the blocks of ``plan(cfg, block_rows)`` hold them; a ProbSparse layer's sampled
    keys as ``"picks"``)."""
    pl_ = plan(cfg, block_rows)
    dp = pl_.dp
    order = _storage_order(pl_, cfg.input_tokens)
    pos = nn.sinusoidal_positions(cfg.input_tokens + cfg.output_tokens, cfg.d_model)
    enc_pos = jnp.where(jnp.asarray(order >= 0)[:, None], pos[np.maximum(order, 0)], 0.0)
    dec_pos = pos[cfg.input_tokens - cfg.label_tokens:]
    encoder = []
    for layer, lp in zip(params["encoder"], pl_.encoder):
        w = {"attn": _attention_weights(layer["attention"], pl_), "norm1": _norm_weights(layer["norm1"], pl_),
             "ff": _ff_weights(layer["feed_forward"], pl_), "norm2": _norm_weights(layer["norm2"], pl_)}
        if lp.picks is not None:
            w["picks"] = jnp.asarray(np.pad(lp.picks, (0, pl_.tp - len(lp.picks)), constant_values=-1), jnp.int32)
        encoder.append(w)
    decoder = [{"self": _attention_weights(layer["self_attention"], pl_), "norm1": _norm_weights(layer["norm1"], pl_),
                "cross": _attention_weights(layer["cross_attention"], pl_), "norm2": _norm_weights(layer["norm2"], pl_),
                "ff": _ff_weights(layer["feed_forward"], pl_), "norm3": _norm_weights(layer["norm3"], pl_)}
               for layer in params["decoder"]]
    return {
        "enc_emb": {"w": _pad(params["encoder_embedding"]["w"], (pl_.ip, dp)), "b": _pad(params["encoder_embedding"]["b"], (dp,))},
        "enc_pos": _pad(enc_pos, (len(order), dp)),
        "dec_emb": {"w": _pad(params["decoder_embedding"]["w"], (pl_.idp, dp)), "b": _pad(params["decoder_embedding"]["b"], (dp,))},
        "dec_pos": _pad(dec_pos, (_rows(pl_.decoder), dp)),
        "encoder": encoder,
        "distil": [{"w": _pad(d["conv"]["w"], (3, dp, dp)), "b": _pad(d["conv"]["b"], (dp,))} for d in params["distil"]],
        "decoder": decoder,
        "output": {"w": _pad(params["output"]["w"], (dp, pl_.op)), "b": _pad(params["output"]["b"], (pl_.op,))},
    }


def _inputs(pl_: Plan, cfg: informer.InformerConfig, tokens: jax.Array, expert_tokens) -> tuple[jax.Array, jax.Array]:
    """The per-window inputs: the first layer's tokens in its row order ``[N, R0, ip]`` and the decoder's
    input ``[N, Rd, idp]`` (:func:`informer.decoder_input`), zero-padded."""
    n = tokens.shape[0]
    order = _storage_order(pl_, cfg.input_tokens)
    rows = jnp.take(tokens, jnp.asarray(np.maximum(order, 0)), axis=1)
    rows = jnp.where(jnp.asarray(order >= 0)[None, :, None], rows, 0.0)
    dec = informer.decoder_input(cfg, tokens, expert_tokens)
    return (_pad(rows, (n, len(order), pl_.ip)), _pad(dec, (n, _rows(pl_.decoder), pl_.idp)))


# ------------------------------------------------------------------------------------ in the kernel


PRODUCTS = {"float32": (23, lax.Precision.HIGHEST),  # format: (explicit mantissa bits, the products' precision)
            "tf32": (10, lax.DotAlgorithmPreset.TF32_TF32_F32),
            "bf16": (7, lax.DotAlgorithmPreset.BF16_BF16_F32)}
_MODE = {"products": "float32", "interpret": False}  # set by _run while it traces the kernels


def _product(a, b, dims):
    """``a`` times ``b`` contracted on ``dims``, accumulated in float32, the operands in the products'
    format. Through the interpreter (a CPU has no TF32 or bfloat16 products) the format is emulated: each
    operand rounded to its mantissa bits, to nearest even, and the product taken in float32."""
    bits, precision = PRODUCTS[_MODE["products"]]
    if bits < 23 and _MODE["interpret"]:
        a, b = (lax.reduce_precision(v, exponent_bits=8, mantissa_bits=bits) for v in (a, b))
        precision = _HI
    return lax.dot_general(a, b, (dims, ((), ())), precision=precision, preferred_element_type=jnp.float32)


def _dot(a, b):
    """``a @ b`` in the products' format (:data:`PRODUCTS`)."""
    return _product(a, b, ((1,), (0,)))


def _dot_t(a, b):
    """``a @ b.T`` in the products' format."""
    return _product(a, b, ((1,), (1,)))


def _truncate(v, bits: int):
    """``v`` with its mantissa cut to ``bits`` explicit bits (toward zero), by the float32 bit pattern."""
    mask = jnp.uint32((0xFFFFFFFF << (23 - bits)) & 0xFFFFFFFF)
    return lax.bitcast_convert_type(lax.bitcast_convert_type(v, jnp.uint32) & mask, jnp.float32)


def _gather(one_hot, v):
    """``one_hot @ v`` for a 0/1 matrix with at most one 1 a row, where the result only feeds products in
    the products' format: one product in every format. In a narrow one it moves ``v`` rounded to the
    format, the value the next product would take anyway (a format's rounding leaves a value it holds
    as it is), so the outputs are those of an exact move (:func:`_move`)."""
    return _dot(one_hot, v)


def _move(one_hot, v):
    """``one_hot @ v`` exactly, for a 0/1 matrix with at most one 1 a row (a gather, a scatter, a shift):
    in float32 one product; in a narrower format ``v`` is split into three parts that the format holds
    exactly (``bits + 1`` significant bits each, 24 in all: ``v - hi`` and its rest are exact in float32),
    each moved by its own product, and summed."""
    bits, _ = PRODUCTS[_MODE["products"]]
    if bits >= 23:
        return _dot(one_hot, v)
    hi = _truncate(v, bits)
    rest = v - hi
    mid = _truncate(rest, bits)
    return _dot(one_hot, hi) + _dot(one_hot, mid) + _dot(one_hot, rest - mid)


def _load(ref, *idx):
    """A weight, read where it is used by a volatile load: the compiler neither merges it with another
    read of the same weight nor moves it, so no weight stays in registers from one use to the next."""
    idx = tuple(jnp.int32(i) if isinstance(i, int) else i for i in idx)
    return pl_triton.load(ref.at[idx] if idx else ref, volatile=True)


def _iota(shape, dim: int = 0):
    return lax.broadcasted_iota(jnp.int32, shape, dim)


def _tokens(b: Block):
    """``[size]`` the token index of each row."""
    return b.token + b.step * _iota((b.size,))


def _valid(b: Block):
    """``[size]`` whether each row holds a token."""
    return _iota((b.size,)) < b.valid


def _zero_padding(x, b: Block):
    return x if b.valid == b.size else jnp.where(_valid(b)[:, None], x, 0.0)


def _poly(x, coefficients):
    y = jnp.full_like(x, coefficients[0])
    for c in coefficients[1:]:
        y = y * x + c
    return y


# erf(x) = x p(x^2) / q(x^2) for |x| <= 3.8325 (XLA's float32 erf, the same coefficients), and the
# Cephes erfc of |x| >= 1: exp(-x^2) / |x| * P(1 / x^2) below 2, R(1 / x^2) above
_ERF_P = (0.00022905065861350646, 0.0034082910107109506, 0.050955695062380861, 0.18520832239976145, 1.128379143519084)
_ERF_Q = (-1.1791602954361697e-7, 0.000023547966471313185, 0.0010179625278914885, 0.014070470171167667,
          0.11098505178285362, 0.49746925110067538, 1.0)
_ERFC_P = (2.326819970068386e-02, -1.387039388740657e-01, 3.687424674597105e-01, -5.824733027278666e-01,
           6.210004621745983e-01, -4.944515323274145e-01, 3.404879937665872e-01, -2.741127028184656e-01,
           5.638259427386472e-01)
_ERFC_R = (-1.047766399936249e+01, 1.297719955372516e+01, -7.495518717768503e+00, 2.921019019210786e+00,
           -1.015265279202700e+00, 4.218463358204948e-01, -2.820767439740514e-01, 5.641895067754075e-01)


def _erfc(x):
    """``erfc(x)``: ``1 - erf(x)`` for ``|x| < 1``, the Cephes form above."""
    a = jnp.abs(x)
    x2 = x * x
    erf = jnp.where(a <= 3.832506856900711, x * _poly(x2, _ERF_P) / _poly(x2, _ERF_Q), jnp.sign(x))
    q = 1.0 / jnp.maximum(a, 1.0)
    y = jnp.exp(-x2) * q * jnp.where(a < 2.0, _poly(q * q, _ERFC_P), _poly(q * q, _ERFC_R))
    return jnp.where(a < 1.0, 1.0 - erf, jnp.where(x < 0, 2.0 - y, y))


def _gelu(x):
    """The exact GELU as ``jax.nn.gelu(approximate=False)`` writes it, ``x erfc(-x / sqrt 2) / 2``."""
    return 0.5 * x * _erfc(-x * np.float32(math.sqrt(0.5)))


def _elu(x):
    return jnp.where(x > 0, x, jnp.expm1(jnp.where(x > 0, 0.0, x)))


def _layer_norm(x, p, d: int):
    """:func:`xsys_jax.nn.layer_norm_apply` over the first ``d`` columns of ``x [n, dp]`` (padded columns
    are zeros in and out)."""
    mean = jnp.sum(x, axis=1) / d
    centred = x - mean[:, None]
    if x.shape[1] > d:
        centred = jnp.where(_iota((1, x.shape[1]), 1) < d, centred, 0.0)
    var = jnp.sum(centred * centred, axis=1) / d
    y = centred * lax.rsqrt(var + _EPS)[:, None]
    return y * _load(p["scale"])[None, :] + _load(p["bias"])[None, :]


def _feed_forward(x, p, pl_: Plan):
    """``dense2(gelu(dense1(x)))`` over the hidden width's chunks (a loop over the full ones)."""

    def chunk(start, width, out):
        h = _gelu(_dot(x, _load(p["w1"], slice(None), pl.ds(start, width))) + _load(p["b1"], pl.ds(start, width))[None, :])
        return out + _dot(h, _load(p["w2"], pl.ds(start, width), slice(None)))

    out = jnp.zeros_like(x) + _load(p["b2"])[None, :]
    full = sum(w == ROWS for _, w in pl_.ff)
    out = lax.fori_loop(0, full, lambda c, out: chunk(c * ROWS, ROWS, out), out)
    for start, width in pl_.ff[full:]:
        out = chunk(start, width, out)
    return out


def _heads(pl_: Plan, body, init):
    """``body(h, carry)`` over the heads, a loop (the weights are read at the head's index)."""
    return lax.fori_loop(0, pl_.heads, body, init)


def _pick(values, h):
    """``values[h]`` of a tuple of arrays at a traced index."""
    out = values[0]
    for k, v in enumerate(values[1:], 1):
        out = jnp.where(h == k, v, out)
    return out


def _project(x, p, name: str, h: int):
    """Head ``h``'s query, key or value ``[n, dhp]`` of ``x [n, dp]``."""
    return _dot(x, _load(p[name + "w"], h)) + _load(p[name + "b"], h)[None, :]


class _Softmax(NamedTuple):
    """An online softmax's state over the keys seen so far. Attributes: m ``[q]`` the largest logit;
    l ``[q]`` the sum of ``exp(logit - m)``; acc ``[q, dhp]`` the sum of ``exp(logit - m) v``."""

    m: jax.Array
    l: jax.Array
    acc: jax.Array


def _softmax_init(q: int, dhp: int) -> _Softmax:
    return _Softmax(jnp.full((q,), -jnp.inf, jnp.float32), jnp.zeros((q,), jnp.float32), jnp.zeros((q, dhp), jnp.float32))


def _softmax_step(s: _Softmax, logits, v) -> _Softmax:
    """Add a key block: ``logits [q, k]`` (``-inf`` where masked; the first block has a key for every
    query), ``v [k, dhp]``."""
    m = jnp.maximum(s.m, jnp.max(logits, axis=1))
    alpha = jnp.exp(s.m - m)
    p = jnp.exp(logits - m[:, None])
    return _Softmax(m, s.l * alpha + jnp.sum(p, axis=1), s.acc * alpha[:, None] + _dot(p, v))


def _attention(p, xq, bq, xkv, bkv, pl_: Plan, causal: bool = False):
    """Multi-head attention (:func:`xsys_jax.nn.multi_head_attention_apply`) of query blocks ``xq`` on
    key blocks ``xkv``: padded keys masked, and with ``causal`` keys of a later token. Returns the
    output blocks."""
    scale = np.float32(math.sqrt(pl_.dh))

    def head(h, out):
        keys = [_project(x, p, "k", h) for x in xkv]
        values = [_project(x, p, "v", h) for x in xkv]
        out = list(out)
        for i, (x, bi) in enumerate(zip(xq, bq)):
            q = _project(x, p, "q", h)
            s = _softmax_init(bi.size, pl_.dhp)
            for k, v, bk in zip(keys, values, bkv):
                if causal and bk.token > bi.token + bi.step * (bi.size - 1):
                    continue
                mask = _valid(bk)[None, :]
                if causal:
                    mask = mask & (_tokens(bk)[None, :] <= _tokens(bi)[:, None])
                s = _softmax_step(s, jnp.where(mask, _dot_t(q, k) / scale, -jnp.inf), v)
            out[i] = out[i] + _dot(s.acc / s.l[:, None], _load(p["ow"], h))
        return tuple(out)

    out = tuple(jnp.zeros((b.size, pl_.dp), jnp.float32) + _load(p["ob"])[None, :] for b in bq)
    return list(_heads(pl_, head, out))


def _measure(p, x, blocks, lp: LayerPlan, pl_: Plan, picks_ref):
    """ProbSparse's ``M(q, K) = max - mean`` of each query's scaled scores, over the sampled keys or all
    keys: ``[size, hp]`` a block (``-inf`` on padded rows and on the columns of absent heads)."""
    scale = np.float32(1.0 / math.sqrt(pl_.dh))
    if lp.picks is not None:
        picks = picks_ref[...]  # [tp], -1 past the sampled keys
        sample = sum(_gather(((picks[:, None] == _tokens(b)[None, :]) & _valid(b)[None, :]).astype(jnp.float32), xb)
                     for xb, b in zip(x, blocks))  # [tp, dp]: the sampled keys' rows
        key_ok = _iota((1, pl_.tp), 1) < len(lp.picks)
    n_keys = lp.length if lp.picks is None else len(lp.picks)

    def head(h, out):
        out = list(out)
        if lp.picks is not None:
            k_sample = _project(sample, p, "k", h)
        else:
            keys = [_project(xb, p, "k", h) for xb in x]
        for i, (xb, b) in enumerate(zip(x, blocks)):
            q = _project(xb, p, "q", h)
            if lp.picks is not None:
                s = _dot_t(q, k_sample) * scale
                top = jnp.max(jnp.where(key_ok, s, -jnp.inf), axis=1)
                total = jnp.sum(jnp.where(key_ok, s, 0.0), axis=1)
            else:
                top = jnp.full((b.size,), -jnp.inf, jnp.float32)
                total = jnp.zeros((b.size,), jnp.float32)
                for k, bk in zip(keys, blocks):
                    s = _dot_t(q, k) * scale
                    top = jnp.maximum(top, jnp.max(jnp.where(_valid(bk)[None, :], s, -jnp.inf), axis=1))
                    total = total + jnp.sum(jnp.where(_valid(bk)[None, :], s, 0.0), axis=1)
            m = jnp.where(_valid(b), top - total / n_keys, -jnp.inf)
            out[i] = jnp.where(_iota((1, pl_.hp), 1) == h, m[:, None], out[i])
        return tuple(out)

    return list(_heads(pl_, head, tuple(jnp.full((b.size, pl_.hp), -jnp.inf, jnp.float32) for b in blocks)))


def _top_k(measure, blocks, n_top: int, pl_: Plan):
    """Each head's ``n_top`` largest measures by rounds of arg-max, the lowest token index first among
    equal ones: ``[tp, hp]`` token indices, in ``lax.top_k``'s order, -1 past ``n_top``."""
    tokens = [jnp.broadcast_to(_tokens(b)[:, None], (b.size, pl_.hp)) for b in blocks]
    big = np.int32(2 ** 30)

    def round_(t, carry):
        measure, table = carry
        best = measure[0].max(axis=0)
        for m in measure[1:]:
            best = jnp.maximum(best, m.max(axis=0))
        pick = jnp.full((pl_.hp,), big, jnp.int32)
        for m, tok in zip(measure, tokens):
            pick = jnp.minimum(pick, jnp.min(jnp.where(m == best[None, :], tok, big), axis=0))
        table = jnp.where(_iota((pl_.tp, 1)) == t, pick[None, :], table)
        measure = tuple(jnp.where(tok == pick[None, :], -jnp.inf, m) for m, tok in zip(measure, tokens))
        return measure, table

    table = jnp.full((pl_.tp, pl_.hp), -1, jnp.int32)
    _, table = lax.fori_loop(0, n_top, round_, (tuple(measure), table))
    return table


class _Heads(NamedTuple):
    """ProbSparse's result for every head. Attributes: table ``[tp, hp]`` the selected queries' token
    indices (:func:`_top_k`); contexts ``[tp, dhp]`` a head, their attention's output; lazies ``[dhp]``
    a head, ``mean(V)``, every other query's."""

    table: jax.Array
    contexts: tuple
    lazies: tuple


def _probsparse_heads(p, x, lp: LayerPlan, pl_: Plan, picks_ref):
    """ProbSparse self-attention (:func:`informer.probsparse_heads`) of the blocks ``x``, before the
    output projection (:class:`_Heads`)."""
    blocks = lp.blocks
    table = _top_k(_measure(p, x, blocks, lp, pl_, picks_ref), blocks, lp.n_top, pl_)
    scale = np.float32(1.0 / math.sqrt(pl_.dh))

    def head(h, done):
        top = _top_column(table, h, pl_)
        q_top = sum(_gather(((top[:, None] == _tokens(b)[None, :]) & _valid(b)[None, :]).astype(jnp.float32),
                         _project(xb, p, "q", h)) for xb, b in zip(x, blocks))  # [tp, dhp], gathered
        s = _softmax_init(pl_.tp, pl_.dhp)
        v_sum = jnp.zeros((pl_.dhp,), jnp.float32)
        for xb, b in zip(x, blocks):
            k, v = _project(xb, p, "k", h), _project(xb, p, "v", h)
            s = _softmax_step(s, jnp.where(_valid(b)[None, :], _dot_t(q_top, k) * scale, -jnp.inf), v)
            v_sum = v_sum + jnp.sum(jnp.where(_valid(b)[:, None], v, 0.0), axis=0)
        context, lazy = s.acc / s.l[:, None], v_sum / lp.length
        return (tuple(jnp.where(h == k, context, c) for k, c in enumerate(done[0])),
                tuple(jnp.where(h == k, lazy, c) for k, c in enumerate(done[1])))

    init = (tuple(jnp.zeros((pl_.tp, pl_.dhp), jnp.float32) for _ in range(pl_.heads)),
            tuple(jnp.zeros((pl_.dhp,), jnp.float32) for _ in range(pl_.heads)))
    contexts, lazies = _heads(pl_, head, init)
    return _Heads(table, contexts, lazies)


def _top_column(table, h, pl_: Plan):
    """``[tp]`` head ``h``'s column of the top-query table."""
    return jnp.sum(jnp.where(_iota((1, pl_.hp), 1) == h, table, 0), axis=1)


def _probsparse_output(p, heads, b: Block, pl_: Plan):
    """Block ``b``'s rows of :func:`informer.probsparse_self_attention_apply`: each head's context
    scattered over its ``mean(V)`` rows, then the output projection."""

    def head(h, out):
        top = _top_column(heads.table, h, pl_)
        scatter = ((_tokens(b)[:, None] == top[None, :]) & _valid(b)[:, None]).astype(jnp.float32)  # [size, tp]
        chosen = jnp.sum(scatter, axis=1) > 0
        ctx = jnp.where(chosen[:, None], _gather(scatter, _pick(heads.contexts, h)), _pick(heads.lazies, h)[None, :])
        return out + _dot(ctx, _load(p["ow"], h))

    return _heads(pl_, head, jnp.zeros((b.size, pl_.dp), jnp.float32) + _load(p["ob"])[None, :])


def _encoder_layer(p, x, lp: LayerPlan, pl_: Plan):
    """A post-norm encoder layer (:func:`informer.encoder_layer_apply`): ``(blocks, top table or None)``.
    With ProbSparse the output projection runs block by block, after every head's context is known."""
    if lp.n_top is None:
        attended, table = _attention(p["attn"], x, lp.blocks, x, lp.blocks, pl_), None
    else:
        heads = _probsparse_heads(p["attn"], x, lp, pl_, p.get("picks"))
        attended, table = [None] * len(x), heads.table
    out = []
    for xb, ab, b in zip(x, attended, lp.blocks):
        ab = _probsparse_output(p["attn"], heads, b, pl_) if ab is None else ab
        y = _layer_norm(xb + ab, p["norm1"], pl_.d)
        out.append(_zero_padding(_layer_norm(y + _feed_forward(y, p["ff"], pl_), p["norm2"], pl_.d), b))
    return out, table


def _shift_down(x):
    """Blocks of one sequence moved one row later: row ``r`` gets row ``r - 1``, the first row zeros."""
    out = []
    for i, v in enumerate(x):
        n = v.shape[0]
        y = _move((_iota((n, n), 0) == _iota((n, n), 1) + 1).astype(jnp.float32), v)
        if i > 0:
            prev = x[i - 1]
            last = jnp.sum(jnp.where(_iota((prev.shape[0], 1)) == prev.shape[0] - 1, prev, 0.0), axis=0)
            y = jnp.where(_iota((n, 1)) == 0, last[None, :], y)
        out.append(y)
    return out


def _shift_up(x):
    """Blocks of one sequence moved one row earlier: row ``r`` gets row ``r + 1``, the last row zeros."""
    out = []
    for i, v in enumerate(x):
        n = v.shape[0]
        y = _move((_iota((n, n), 1) == _iota((n, n), 0) + 1).astype(jnp.float32), v)
        if i + 1 < len(x):
            first = jnp.sum(jnp.where(_iota((x[i + 1].shape[0], 1)) == 0, x[i + 1], 0.0), axis=0)
            y = jnp.where(_iota((n, 1)) == n - 1, first[None, :], y)
        out.append(y)
    return out


def _distil(p, x, lp: LayerPlan, out_blocks):
    """:func:`informer.distil_apply` of a layer held as even then odd tokens: with ``E[m] = x[2m]`` and
    ``O[m] = x[2m + 1]``, the convolution is ``y[2m] = O[m - 1] W0 + E[m] W1 + O[m] W2 + b`` and
    ``y[2m + 1] = E[m] W0 + O[m] W1 + E[m + 1] W2 + b``, the pooled token ``m`` the largest of
    ``y[2m - 1], y[2m], y[2m + 1]`` (those in the sequence). Returns the blocks of ``out_blocks``."""
    half = len(x) // 2
    even, odd = x[:half], x[half:]
    w = lambda j: _load(p["w"], j)  # noqa: E731
    bias = lambda: _load(p["b"])[None, :]  # noqa: E731
    y_even = [a + _dot(e, w(1)) + _dot(o, w(2)) + bias() for a, e, o in zip(_shift_down([_dot(o, w(0)) for o in odd]), even, odd)]
    y_odd = [_dot(e, w(0)) + _dot(o, w(1)) + a + bias() for a, e, o in zip(_shift_up([_dot(e, w(2)) for e in even]), even, odd)]
    y_even, y_odd = [_elu(y) for y in y_even], [_elu(y) for y in y_odd]
    n_odd = lp.length // 2
    out = []
    for e, o, before, b in zip(y_even, y_odd, _shift_down(y_odd), out_blocks):
        pos = b.pos + _iota((b.size, 1))
        pooled = jnp.maximum(jnp.where(pos >= 1, before, -jnp.inf), e)
        pooled = jnp.maximum(pooled, jnp.where(pos < n_odd, o, -jnp.inf))
        out.append(_zero_padding(pooled, b))
    return out


def _decoder_layer(p, y, memory, pl_: Plan, mem_blocks):
    """:func:`informer.decoder_layer_apply` of the decoder blocks ``y`` on the encoder's ``memory``."""
    blocks = pl_.decoder
    attended = _attention(p["self"], y, blocks, y, blocks, pl_, causal=True)
    y = [_layer_norm(a + b, p["norm1"], pl_.d) for a, b in zip(y, attended)]
    attended = _attention(p["cross"], y, blocks, memory, mem_blocks, pl_)
    z = [_layer_norm(a + b, p["norm2"], pl_.d) for a, b in zip(y, attended)]
    return [_layer_norm(a + _feed_forward(a, p["ff"], pl_), p["norm3"], pl_.d) for a in z]


def _embed(w, ref, blocks):
    """The first encoder layer's input blocks: the tokens of ``ref`` embedded, plus the positions."""
    return [_zero_padding(_dot(ref[pl.ds(b.start, b.size), :], _load(w["enc_emb"]["w"])) + _load(w["enc_emb"]["b"])[None, :]
                          + w["enc_pos"][pl.ds(b.start, b.size), :], b) for b in blocks]


def _decode(w, dec_ref, memory, pl_: Plan, out_ref):
    """The decoder on the encoder's output blocks ``memory``, and the output dense stored to ``out_ref``."""
    y = [_dot(dec_ref[pl.ds(b.start, b.size), :], _load(w["dec_emb"]["w"])) + _load(w["dec_emb"]["b"])[None, :]
         + w["dec_pos"][pl.ds(b.start, b.size), :] for b in pl_.decoder]
    for layer in w["decoder"]:
        y = _decoder_layer(layer, y, memory, pl_, pl_.encoder[-1].blocks)
    for yb, b in zip(y, pl_.decoder):
        out_ref[pl.ds(b.start, b.size), :] = _dot(yb, _load(w["output"]["w"])) + _load(w["output"]["b"])[None, :]


def _kernel(pl_: Plan, treedef, n_weights: int, with_tops: bool):
    def kernel(tok_ref, dec_ref, *refs):
        w = jax.tree_util.tree_unflatten(treedef, refs[:n_weights])
        out_ref = refs[n_weights]
        top_ref = refs[n_weights + 1] if with_tops else None
        first = pl_.encoder[0].blocks
        x = _embed(w, tok_ref, first)
        n_top = 0
        for i, lp in enumerate(pl_.encoder):
            x, table = _encoder_layer(w["encoder"][i], x, lp, pl_)
            if table is not None and top_ref is not None:
                top_ref[n_top] = table
                n_top += 1
            if i < len(w["distil"]):
                x = _distil(w["distil"][i], x, lp, pl_.encoder[i + 1].blocks)
        _decode(w, dec_ref, x, pl_, out_ref)

    return kernel


def _stages(pl_: Plan) -> tuple[tuple[str, int], ...]:
    """The network split by layer: ``("layer", i)`` kernels (the embedding before the first), the
    distilling layer ``("distil", i)`` after layer ``i`` by XLA (:func:`_distil_xla`), then the
    ``("decoder", 0)`` kernel (the decoder's layers and output)."""
    out = []
    for i in range(len(pl_.encoder)):
        out.append(("layer", i))
        if i == 0 and pl_.split:
            out.append(("distil", 0))
    return tuple(out) + (("decoder", 0),)


def _distil_xla(w, x, lp: LayerPlan, nxt: LayerPlan):
    """The distilling layer between two kernels, by XLA (:func:`informer.distil_apply` on the prepared,
    zero-padded weights): ``x [N, rows, dp]`` in ``lp``'s row order -> ``[N, rows', dp]`` in ``nxt``'s, its
    padded rows zeros. By XLA it reads and writes a window's tokens once."""
    rows = _row_tokens(lp.blocks)
    natural = jnp.take(x, jnp.asarray(np.argsort(np.where(rows >= 0, rows, rows.size))[: lp.length]), axis=1)
    precision = {"float32": "highest", "tf32": "tensorfloat32", "bf16": "bfloat16"}[_MODE["products"]]
    with jax.default_matmul_precision(precision):  # XLA's products in the kernels' format (a CPU's stay float32)
        y = informer.distil_apply({"conv": {"w": w["w"], "b": w["b"]}}, natural)  # [N, nxt.length, dp]
    out = _row_tokens(nxt.blocks)
    return jnp.where(jnp.asarray(out >= 0)[None, :, None], jnp.take(y, jnp.asarray(np.maximum(out, 0)), axis=1), 0.0)


def _stage_kernel(pl_: Plan, treedef, n_weights: int, stage: tuple[str, int], with_top: bool):
    """A kernel of :func:`_stages`: its input and output token blocks pass through memory
    (``[rows, dp]`` a window, in the layer's row order), the rest as in :func:`_kernel`."""
    kind, i = stage

    def load(ref, blocks):
        return [ref[pl.ds(b.start, b.size), :] for b in blocks]

    def store(ref, x, blocks):
        for xb, b in zip(x, blocks):
            ref[pl.ds(b.start, b.size), :] = xb

    def kernel(in_ref, *refs):
        dec_ref, refs = (refs[0], refs[1:]) if kind == "decoder" else (None, refs)
        w = jax.tree_util.tree_unflatten(treedef, refs[:n_weights])
        out_ref = refs[n_weights]
        if kind == "layer":
            lp = pl_.encoder[i]
            x = _embed(w, in_ref, lp.blocks) if i == 0 else load(in_ref, lp.blocks)
            x, table = _encoder_layer(w["encoder"][i], x, lp, pl_)
            store(out_ref, x, lp.blocks)
            if with_top:
                refs[n_weights + 1][...] = table
        else:
            _decode(w, dec_ref, load(in_ref, pl_.encoder[-1].blocks), pl_, out_ref)

    return kernel


def _run(params, cfg, tokens, expert_tokens, with_tops: bool, products: str = "float32", interpret: bool = False,
         **options):
    if products not in PRODUCTS:
        raise ValueError(f"informer kernel: products={products!r} must be one of {sorted(PRODUCTS)}")
    saved = dict(_MODE)
    _MODE.update(products=products, interpret=interpret)
    try:
        return _traced(params, cfg, tokens, expert_tokens, with_tops, interpret=interpret, **options)
    finally:
        _MODE.update(saved)


def _traced(params, cfg, tokens, expert_tokens, with_tops: bool, num_warps: int = 4, block_rows: int = ROWS,
            interpret: bool = False, weights: dict | None = None, stages: bool = False):
    pl_ = plan(cfg, block_rows)
    lead = tokens.shape[:-2]
    tokens = tokens.reshape((-1,) + tokens.shape[-2:]).astype(jnp.float32)
    if expert_tokens is not None:
        expert_tokens = expert_tokens.reshape((-1,) + expert_tokens.shape[-2:]).astype(jnp.float32)
    tok, dec = _inputs(pl_, cfg, tokens, expert_tokens)
    weights_tree = prepare(params, cfg, block_rows) if weights is None else weights
    weights, treedef = jax.tree_util.tree_flatten(weights_tree)
    n_sparse = sum(lp.n_top is not None for lp in pl_.encoder)
    params_ = _CompilerParams(num_warps=num_warps, num_stages=1)
    if stages:
        x, tables = tok, []
        for stage in _stages(pl_):
            kind, i = stage
            top = with_tops and kind == "layer" and pl_.encoder[i].n_top is not None
            if kind == "distil":
                x = _distil_xla(weights_tree["distil"][i], x, pl_.encoder[i], pl_.encoder[i + 1])
                continue
            if kind == "decoder":
                rows, args = _rows(pl_.decoder), (x, dec)
            else:
                rows, args = _rows(pl_.encoder[i + (kind == "distil")].blocks), (x,)
            out_shape = [jax.ShapeDtypeStruct((rows, pl_.op if kind == "decoder" else pl_.dp), jnp.float32)]
            if top:
                out_shape.append(jax.ShapeDtypeStruct((pl_.tp, pl_.hp), jnp.int32))
            call = pl.pallas_call(_stage_kernel(pl_, treedef, len(weights), stage, top), out_shape=tuple(out_shape),
                                  interpret=interpret, compiler_params=params_)
            res = jax.vmap(call, in_axes=(0,) * len(args) + (None,) * len(weights))(*args, *weights)
            x = res[0]
            if top:
                tables.append(res[1])
        res = (x, jnp.stack(tables, axis=1) if tables else jnp.zeros((x.shape[0], 1, pl_.tp, pl_.hp), jnp.int32))
    else:
        out_shape = [jax.ShapeDtypeStruct((_rows(pl_.decoder), pl_.op), jnp.float32)]
        if with_tops:
            out_shape.append(jax.ShapeDtypeStruct((max(n_sparse, 1), pl_.tp, pl_.hp), jnp.int32))
        call = pl.pallas_call(_kernel(pl_, treedef, len(weights), with_tops), out_shape=tuple(out_shape),
                              interpret=interpret, compiler_params=params_)
        res = jax.vmap(call, in_axes=(0, 0) + (None,) * len(weights))(tok, dec, *weights)
    out = res[0][:, pl_.label: pl_.label + pl_.out_tokens, : pl_.out_channels]
    out = out.reshape(lead + out.shape[1:])
    if not with_tops:
        return out
    return out, res[1][:, :n_sparse, :, : pl_.heads].reshape(lead + (n_sparse, pl_.tp, pl_.heads))


def forward_tokens(params, cfg: informer.InformerConfig, tokens: jax.Array, expert_tokens: jax.Array | None = None,
                   **options) -> jax.Array:
    """:func:`informer.forward_tokens` by the kernel: ``tokens [..., W_p / s, I]`` (and for the "mixture"
    head ``expert_tokens [..., H / s, I K]``) -> ``[..., H / s, I]`` (``[..., H / s, I (1 + K)]``), one
    program per window.

    Options: ``num_warps`` (4) a program; ``block_rows`` (64), the largest row block (:func:`plan`);
    ``interpret`` (False): through Pallas's interpreter (off a GPU); ``weights``: :func:`prepare`'s
    result for the same ``block_rows``, used in place of ``params`` (then unused), so that the weights are
    not padded again in each call; ``stages`` (False): a kernel per layer (:func:`_stages`), each
    window's tokens passing through memory between them, rather than one kernel; ``products``
    ("float32"): the format of the network's products, "tf32" or "bf16" for the tensor cores (operands
    in that format, float32 accumulation; emulated through the interpreter), the one-hot products exact in
    every format (:func:`_move`).
    """
    return _run(params, cfg, tokens, expert_tokens, False, **options)


def forward_tokens_and_tops(params, cfg: informer.InformerConfig, tokens: jax.Array,
                            expert_tokens: jax.Array | None = None, **options):
    """:func:`forward_tokens` and each ProbSparse layer's selected queries, ``[..., layers, tp, H]``
    token indices: column ``h`` holds head ``h``'s ``u`` queries in ``lax.top_k``'s order, then -1."""
    return _run(params, cfg, tokens, expert_tokens, True, **options)


def apply(params, cfg: informer.InformerConfig, norm: informer.Normaliser, x: jax.Array, **kw) -> jax.Array:
    """:func:`informer.apply` with the network run by :func:`forward_tokens` (``kw``: its keywords):
    ``x [..., W_p, I]`` (rad) -> ``[..., H, I]`` (rad). The same steps as ``informer.apply`` and
    ``informer._apply_mixture`` around the network."""
    lead = lambda v, ndim: v.reshape((1,) * (ndim - v.ndim) + v.shape)  # noqa: E731
    mean, std = lead(norm.mean, x.ndim), lead(norm.std, x.ndim)
    xn = (x - mean) / std
    tokens = informer.decimate(xn, cfg.token_slots)
    if cfg.baseline == "mixture":
        i_n, k_e = cfg.num_joints, len(informer.EXPERTS)
        ex = informer.experts(cfg, x)
        rel = (ex - x[..., -1:, :, None]) / std[..., None]
        ex_tokens = informer.decimate(rel.reshape(rel.shape[:-2] + (i_n * k_e,)), cfg.token_slots)
        out = forward_tokens(params, cfg, tokens, ex_tokens, **kw)
        offsets = informer.upsample(out[..., :i_n], cfg.token_slots, anchor=jnp.zeros_like(out[..., 0, :i_n]))
        prior = params["mixture_prior"].reshape(cfg.output_tokens, i_n * k_e)
        logits = informer.upsample(out[..., i_n:] + lead(prior, out.ndim), cfg.token_slots)
        weights = jax.nn.softmax(logits.reshape(logits.shape[:-1] + (i_n, k_e)), axis=-1)
        base = jnp.sum(weights * ex, axis=-1)
        if not cfg.mixture_offsets:
            return base
        return base + offsets * informer._ramp(cfg, offsets.ndim, x.dtype) * std
    out = forward_tokens(params, cfg, tokens, **kw)
    if cfg.residual_to_last:
        offsets = informer.upsample(out, cfg.token_slots, anchor=jnp.zeros_like(out[..., 0, :]))
        base = x[..., -1:, :]
        if cfg.baseline == "linear":
            n = lead(jnp.arange(2, cfg.h + 2, dtype=x.dtype)[:, None], x.ndim)
            base = base + (x[..., -1:, :] - x[..., -2:-1, :]) * n
        return base + offsets * informer._ramp(cfg, offsets.ndim, x.dtype) * std
    return informer.upsample(out, cfg.token_slots) * std + mean


def xla_tops(params, cfg: informer.InformerConfig, tokens: jax.Array) -> list[jax.Array]:
    """XLA's selected queries to check the kernel's against: each ProbSparse layer's ``top [N, H, u]``
    of :func:`informer.probsparse_heads`, along :func:`informer.encode` for ``tokens [N, W_p / s, I]``."""
    x = nn.dense_apply(params["encoder_embedding"], tokens)
    x = x + nn.sinusoidal_positions(cfg.input_tokens, cfg.d_model)[None]
    tops = []
    for i, layer in enumerate(params["encoder"]):
        n_top, n_sample = informer.probsparse_sizes(x.shape[-2], cfg.probsparse_factor, cfg.probsparse_sampled)
        tops.append(informer.probsparse_heads(layer["attention"], x, n_top, n_sample)[1])
        x = informer.encoder_layer_apply(layer, x, cfg)
        if i < len(params["distil"]):
            x = informer.distil_apply(params["distil"][i], x)
    return tops


def same_tops(kernel_tops: jax.Array, tops: list[jax.Array]) -> jax.Array:
    """``[N]`` whether every layer and head of window ``n`` selected the same query set in the kernel's
    table ``[N, layers, tp, H]`` as in :func:`xla_tops`'s."""
    ok = jnp.ones(kernel_tops.shape[:1], bool)
    for layer, ref in enumerate(tops):
        got = jnp.swapaxes(kernel_tops[:, layer, : ref.shape[-1], :], 1, 2)  # [N, H, u]
        ok = ok & jnp.all(jnp.sort(got, axis=-1) == jnp.sort(ref, axis=-1), axis=(1, 2))
    return ok
