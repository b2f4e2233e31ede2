"""The predictor of docs/design.md section 7: an Informer-style forecaster (Zhou et al. 2021, "Informer:
Beyond Efficient Transformer for Long Sequence Time-Series Forecasting") that maps the server's
reconstructed past window ``x [W_p, I]`` (rad) to the next ``H`` slots ``[H, I]`` (rad) of every joint
in one pass.

Pipeline of :func:`apply` for one window (any leading batch shape ``[...]`` is carried through):

1. **decimate**: average each block of ``token_slots`` slots into one token, ``[W_p / s, I]``
   (:func:`decimate`);
2. **normalise**: ``(token - mean) / std`` with the per-joint :class:`Normaliser` fitted on training
   windows (the block means of the normalised window, with ``s`` times fewer operations);
3. **encoder**: dense value embedding to ``d_model`` plus the sinusoidal positional encoding, then
   ``encoder_layers`` post-norm self-attention layers; with ``distil`` a distilling layer between
   consecutive layers (Informer's ``ConvLayer``: conv1d over 3 tokens, ELU, max-pool of 3 with stride 2,
   halving the sequence, :func:`distil_apply`);
4. **generative-style decoder**: the last ``label_tokens`` input tokens followed by ``H / s`` zero
   placeholder tokens, embedded like the encoder input with positions continuing the encoder's; each
   :func:`decoder_layer_apply` is masked (causal) self-attention, cross-attention to the encoder output
   and a feed-forward, each followed by a residual add and a layer norm (post-norm, as Informer's
   ``DecoderLayer``);
5. a final dense ``d_model -> I`` on the placeholder positions gives ``[H / s, I]`` tokens in normalised
   units; with ``residual_to_last`` they are *offsets from the last input value* of each joint;
6. **upsample** to ``[H, I]`` slots by linear interpolation between token centres (a token is the mean
   over its block of ``s`` slots, so it sits at the block's centre; :func:`interpolation_matrix`); with
   ``residual_to_last`` the curve starts from offset 0 at the last input slot, so the forecast is
   continuous with the window; then de-normalise.

Time convention: output slot ``k`` (0-based) lies ``k + 1`` slots after the window's last slot, as
:func:`xsys_jax.system.prediction.window_linear` counts it.

With ``residual_to_last`` the final dense is zero-initialised, so an untrained model *is* the hold
predictor (the forecast is ``x[-1]`` exactly), and training starts from the obvious baseline.

**Attention.** ``attention="full"`` is plain multi-head attention (:mod:`xsys_jax.nn`).
``attention="probsparse"`` replaces the *encoder* self-attention with ProbSparse self-attention
(:func:`probsparse_heads`): per head the ``u = min(L, c * ceil(ln L))`` queries with the largest sparsity
measurement ``M(q, K) = max_j(q k_j / sqrt(d)) - mean_j(q k_j / sqrt(d))`` attend normally, the others
output ``mean(V)``. With ``probsparse_sampled`` M is measured, as in the paper, on
``U = min(L, c * ceil(ln L))`` keys only; here those are ``U`` evenly spaced key positions (always
including the first and the newest), fixed at trace time, so the forward pass stays a deterministic
function without a key. Without it M is computed on all keys, which is exact (but costs the full
``L x L`` score matrix, so it can never be faster than full attention). Decoder self-attention and
cross-attention stay full in both modes: Informer's *masked* ProbSparse is not causal (which queries are
selected depends on all of them, so a later token can change an earlier output), and the decoder
sequence is short (``label_tokens + H / s``). The params are the same in both modes, so a model trained
with one can be run with the other. ``experiments/attention_speed.py`` measures which is faster
(``results/bench/attention-cpu.json``: 2-core CPU, batch 64, the whole jitted forward pass, median of
20): at the default 200 input tokens ProbSparse with sampled M takes 71 ms against 164 ms for full
attention (2.3x faster; exact M: 131 ms), at 1000 tokens (2 slots per token) 0.81 s against 2.85 s
(3.5x), hence the default ``attention="probsparse"``. Not measured on a GPU, where the full ``L x L``
matmul may well win at 200 tokens: measure before changing the default there.

Departures from the reference Informer, on purpose: no BatchNorm in the distilling layer (it would make
the forward pass depend on the batch) and zero rather than circular padding in its convolution (circular
padding would mix the oldest token into the newest); a dense rather than a conv1d value embedding and
no calendar (temporal) embedding; no dropout; no extra layer norm after the last post-norm layer.

Training: :func:`loss` is the paper's eq. 3, the mean over batch, horizon and joints of the squared
error, computed in *normalised* units (each joint's error divided by its ``std``, so the joints weigh
alike); its metrics report the same error in rad^2. :func:`train_step` and :func:`make_epoch` are pure
and jittable; the optimiser is any :class:`xsys_jax.optim.GradientTransformation`.

Checkpoints: :func:`save` / :func:`load`, one ``.npz`` file holding params, config, normaliser and meta.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax import nn
from xsys_jax import optim
from xsys_jax.errors import UserError
from xsys_jax.fileio import open_npz, tree_arrays, tree_from_arrays, write_npz_atomic

__all__ = [
    "InformerConfig",
    "Normaliser",
    "Batch",
    "EpochCarry",
    "CheckpointError",
    "fit_normaliser",
    "fit_mixture_prior",
    "decimate",
    "interpolation_matrix",
    "upsample",
    "conv1d_init",
    "conv1d_apply",
    "distil_init",
    "distil_apply",
    "probsparse_sizes",
    "probsparse_heads",
    "probsparse_self_attention_apply",
    "encoder_layer_apply",
    "decoder_layer_init",
    "decoder_layer_apply",
    "init",
    "encode",
    "decoder_input",
    "forward_tokens",
    "experts",
    "experts_at",
    "input_points",
    "window_inputs",
    "apply",
    "apply_inputs",
    "loss",
    "train_step",
    "make_epoch",
    "save",
    "load",
]

Params = Any

ATTENTIONS = ("full", "probsparse")
BASELINES = ("hold", "linear", "mixture")
EXPERTS = ("hold", "linear", "const_accel")  # the "mixture" head's classical forecasts, in this order
_MIX_PRIOR = 2.0  # the untrained mixture's logit for linear (softmax 0.79), 0 for the others
STD_FLOOR = 1e-3  # rad: the smallest per-joint std of the normaliser


# -------------------------------------------------------------------------------------------- types


@dataclasses.dataclass(frozen=True)
class InformerConfig:
    """The static (shape-fixing) configuration of the forecaster; frozen and hashable.

    Attributes:
      w_p: input length ``W_p`` (slots).
      h: output horizon ``H`` (slots); a multiple of ``token_slots``.
      num_joints: ``I``, the joints forecast together.
      token_slots: slots averaged into one token (decimation); ``w_p`` and ``h`` are multiples of it.
      d_model: width of the token embeddings.
      num_heads: attention heads; ``d_model`` is a multiple of it.
      d_ff: hidden width of the feed-forward blocks.
      encoder_layers: self-attention layers of the encoder (>= 1).
      decoder_layers: decoder layers (>= 1).
      distil: a distilling layer (conv1d + ELU + max-pool, halving the length) between encoder layers.
      attention: ``"full"`` or ``"probsparse"`` (encoder self-attention; see the module doc).
      label_tokens: decoder start tokens taken from the end of the input tokens (0..input tokens).
      baseline: with ``residual_to_last``, what the offsets are added to: ``"hold"`` (the last input
        value) or ``"linear"`` (the line through the last two input slots, continued: the pipeline's
        linear extrapolation). With ``"linear"`` the untrained model *is* linear extrapolation and
        training learns its corrections (deceleration, reversals), which is what beats it at long horizons.
        ``"mixture"``: a per-joint, per-token softmax blend of the three classical forecasts (hold, linear,
        constant acceleration over ``mixture_span``), chosen by the network, plus the learned offsets; the
        decoder's placeholder tokens carry the three forecasts, so the network sees what each would do.
        The untrained model is mostly linear (weights 0.79 / 0.11 / 0.11 for linear / hold / const accel).
      mixture_span: slots between the three points of the "mixture" head's constant-acceleration forecast.
      mixture_offsets: the "mixture" head adds learned offsets to the blend (False: the forecast is the
        blend alone, a convex combination of the three classical forecasts per joint and slot).
      offset_ramp_slots: with ``residual_to_last``, the learned offsets are scaled by
        ``min(1, (k + 1) / offset_ramp_slots)`` at output slot k, so short horizons stay at the baseline
        (which is hard to beat there) and the network spends itself on the long ones; 0 = no ramp.
      residual_to_last: the network predicts the offset from the last input value of each joint (and its
        final layer is zero-initialised, so the untrained model is hold).
      probsparse_factor: ``c`` in ``u = c * ceil(ln L)``, the selected queries (and sampled keys).
      probsparse_sampled: measure ``M(q, K)`` on ``U = c * ceil(ln L)`` evenly spaced keys (as the paper
        samples them) rather than on all keys (exact).
    """

    w_p: int = 2000
    h: int = 500
    num_joints: int = 5
    token_slots: int = 10
    d_model: int = 64
    num_heads: int = 4
    d_ff: int = 128
    encoder_layers: int = 2
    decoder_layers: int = 1
    distil: bool = True
    attention: str = "probsparse"
    label_tokens: int = 20
    residual_to_last: bool = True
    baseline: str = "hold"
    offset_ramp_slots: int = 0
    mixture_span: int = 50
    mixture_offsets: bool = True
    probsparse_factor: int = 5
    probsparse_sampled: bool = True

    def _fail(self, name: str, why: str):
        raise ValueError(f"InformerConfig.{name}={getattr(self, name)!r}: {why}")

    def __post_init__(self):
        positive = ("w_p", "h", "num_joints", "token_slots", "d_model", "num_heads", "d_ff",
                    "encoder_layers", "decoder_layers", "probsparse_factor")
        if isinstance(self.offset_ramp_slots, bool) or not isinstance(self.offset_ramp_slots, (int, np.integer)) \
                or self.offset_ramp_slots < 0:
            self._fail("offset_ramp_slots", "must be an int >= 0")
        for name in positive + ("label_tokens",):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                self._fail(name, "must be an int")
        for name in positive:
            if getattr(self, name) < 1:
                self._fail(name, "must be >= 1")
        for name in ("distil", "residual_to_last", "probsparse_sampled", "mixture_offsets"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                self._fail(name, "must be a bool")
        if self.w_p % self.token_slots:
            self._fail("w_p", f"must be a multiple of token_slots={self.token_slots}")
        if self.h % self.token_slots:
            self._fail("h", f"must be a multiple of token_slots={self.token_slots}")
        if self.d_model % self.num_heads:
            self._fail("d_model", f"must be a multiple of num_heads={self.num_heads}")
        if self.baseline not in BASELINES:
            self._fail("baseline", f"must be one of {BASELINES}")
        if self.baseline == "mixture":
            if not self.residual_to_last:
                self._fail("baseline", 'the "mixture" head needs residual_to_last=True')
            if isinstance(self.mixture_span, bool) or not isinstance(self.mixture_span, (int, np.integer)) \
                    or self.mixture_span < 1 or 2 * self.mixture_span + 1 > self.w_p:
                self._fail("mixture_span", f"must be an int in 1..(w_p - 1) / 2 = {(self.w_p - 1) // 2}")
        if self.attention not in ATTENTIONS:
            self._fail("attention", f"must be one of {ATTENTIONS}")
        if not 0 <= self.label_tokens <= self.input_tokens:
            self._fail("label_tokens", f"must lie in 0..{self.input_tokens} (the input tokens, "
                                       f"w_p / token_slots = {self.w_p} / {self.token_slots})")

    @property
    def input_tokens(self) -> int:
        """Encoder input tokens, ``w_p / token_slots``."""
        return self.w_p // self.token_slots

    @property
    def output_tokens(self) -> int:
        """Forecast tokens, ``h / token_slots``."""
        return self.h // self.token_slots

    @property
    def decoder_tokens(self) -> int:
        """Decoder sequence length, ``label_tokens + output_tokens``."""
        return self.label_tokens + self.output_tokens

    @property
    def encoder_lengths(self) -> tuple[int, ...]:
        """Sequence length seen by each encoder layer (halved, rounded up, by each distilling layer);
        the encoder output has the last length."""
        lengths = [self.input_tokens]
        for _ in range(self.encoder_layers - 1):
            lengths.append(-(-lengths[-1] // 2) if self.distil else lengths[-1])
        return tuple(lengths)


class Normaliser(NamedTuple):
    """Per-joint affine normalisation ``(x - mean) / std``. Attributes: mean ``[I]`` (rad); std ``[I]``
    (rad, >= 1e-3)."""

    mean: jax.Array
    std: jax.Array


class Batch(NamedTuple):
    """Training pairs. Attributes: x ``[B, W_p, I]`` (rad), the reconstructed window; y ``[B, H, I]``
    (rad), the true future (slot ``k`` lies ``k + 1`` slots after the window's last)."""

    x: jax.Array
    y: jax.Array


class EpochCarry(NamedTuple):
    """The carry of :func:`make_epoch`'s scan. Attributes: params (the model pytree); opt_state (the
    optimiser's state)."""

    params: Params
    opt_state: Any


class CheckpointError(UserError):
    """A checkpoint file that is not one :func:`save` wrote (not an npz, keys or leaves missing)."""


def _lead(v: jax.Array, ndim: int) -> jax.Array:
    """``v`` with leading unit axes added up to rank ``ndim`` (explicit broadcasting)."""
    return v.reshape((1,) * (ndim - v.ndim) + v.shape)


def fit_normaliser(windows: jax.Array) -> Normaliser:
    """Per-joint mean and std over every slot of every window: ``windows [N, W_p, I]`` (or any
    ``[..., I]``) -> :class:`Normaliser` with ``[I]`` leaves; the std is floored at 1e-3 rad (a joint
    that never moves would otherwise divide by zero)."""
    w = jnp.asarray(windows, jnp.float32)
    if w.ndim < 2:
        raise ValueError(f"fit_normaliser needs windows [N, W_p, I], got shape {w.shape}")
    flat = w.reshape(-1, w.shape[-1])
    mean = jnp.mean(flat, axis=0)
    std = jnp.maximum(jnp.std(flat, axis=0), STD_FLOOR)
    return Normaliser(mean=mean, std=std)


# ------------------------------------------------------------------------------ decimation, upsampling


def decimate(x: jax.Array, token_slots: int) -> jax.Array:
    """Block means: ``x [..., L, I] -> [..., L / token_slots, I]``, token ``m`` the mean of slots
    ``m * s .. m * s + s - 1``."""
    length, joints = x.shape[-2], x.shape[-1]
    if length % token_slots:
        raise ValueError(f"decimate: length {length} is not a multiple of token_slots={token_slots}")
    blocks = x.reshape(x.shape[:-2] + (length // token_slots, token_slots, joints))
    return jnp.mean(blocks, axis=-2)


def interpolation_matrix(h: int, token_slots: int, anchor: bool) -> np.ndarray:
    """The linear map from tokens to slots, a NumPy constant ``[h, h / s + anchor]``.

    Token ``m`` (the mean over output slots ``m s .. m s + s - 1``) sits at its block's centre
    ``c_m = m s + (s - 1) / 2``; slot ``k`` is linearly interpolated between the two neighbouring
    centres. With ``anchor`` column 0 is an extra point at slot ``-1`` (the window's last slot), so the
    slots before ``c_0`` run from the anchor to token 0; without it they hold token 0. Slots after the last
    centre hold the last token (no extrapolation).
    """
    n_tokens = h // token_slots
    centres = np.arange(n_tokens) * token_slots + (token_slots - 1) / 2.0
    points = np.concatenate([[-1.0], centres]) if anchor else centres
    slots = np.arange(h, dtype=np.float64)
    eye = np.eye(points.size)
    columns = [np.interp(slots, points, eye[j]) for j in range(points.size)]
    return np.stack(columns, axis=1).astype(np.float32)


def upsample(tokens: jax.Array, token_slots: int, anchor: jax.Array | None = None) -> jax.Array:
    """``tokens [..., h / s, I] -> [..., h, I]`` by :func:`interpolation_matrix`; ``anchor [..., I]``
    (or None) is the value at the window's last slot the curve starts from."""
    n_tokens = tokens.shape[-2]
    h = n_tokens * token_slots
    weights = interpolation_matrix(h, token_slots, anchor is not None)
    if anchor is None:
        return jnp.einsum("km,...mi->...ki", jnp.asarray(weights, tokens.dtype), tokens)
    w_anchor = jnp.asarray(weights[:, 0], tokens.dtype)  # [h]
    out = jnp.einsum("km,...mi->...ki", jnp.asarray(weights[:, 1:], tokens.dtype), tokens)
    return out + _lead(w_anchor[:, None], out.ndim) * anchor[..., None, :]


# ------------------------------------------------------------------------------------------ distilling


def conv1d_init(key: jax.Array, d_in: int, d_out: int, width: int = 3) -> dict[str, jax.Array]:
    """A 1-D convolution over tokens: ``{"w": [width, d_in, d_out], "b": [d_out]}`` (LeCun normal with
    fan-in ``width * d_in``)."""
    return {"w": nn.lecun_normal(key, (width, d_in, d_out)), "b": jnp.zeros((d_out,), jnp.float32)}


def conv1d_apply(params: dict[str, jax.Array], x: jax.Array) -> jax.Array:
    """'Same' convolution with zero padding: ``y[t] = sum_j x[t + j - (width - 1) / 2] @ w[j] + b``,
    ``x [..., L, d_in] -> [..., L, d_out]``; an einsum over ``width`` shifted copies of ``x``."""
    width = params["w"].shape[0]
    length = x.shape[-2]
    left = (width - 1) // 2
    pad = [(0, 0)] * (x.ndim - 2) + [(left, width - 1 - left), (0, 0)]
    padded = jnp.pad(x, pad)
    shifted = jnp.stack([padded[..., j:j + length, :] for j in range(width)], axis=-3)  # [..., W, L, d]
    y = jnp.einsum("...jld,jde->...le", shifted, params["w"])
    return y + _lead(params["b"], y.ndim)


def distil_init(key: jax.Array, d_model: int) -> dict[str, dict[str, jax.Array]]:
    """Informer's distilling ``ConvLayer`` (without its BatchNorm): ``{"conv": conv1d d -> d}``."""
    return {"conv": conv1d_init(key, d_model, d_model)}


def distil_apply(params: dict[str, dict[str, jax.Array]], x: jax.Array) -> jax.Array:
    """``maxpool_{3, stride 2, pad 1}(ELU(conv1d_3(x)))``: ``x [..., L, d] -> [..., ceil(L / 2), d]``."""
    y = jax.nn.elu(conv1d_apply(params["conv"], x))
    lead = (1,) * (y.ndim - 2)
    return jax.lax.reduce_window(
        y, -jnp.inf, jax.lax.max,
        window_dimensions=lead + (3, 1),
        window_strides=lead + (2, 1),
        padding=((0, 0),) * (y.ndim - 2) + ((1, 1), (0, 0)),
    )


# ------------------------------------------------------------------------------------------ ProbSparse


def probsparse_sizes(length: int, factor: int, sampled: bool) -> tuple[int, int | None]:
    """``(u, U)`` for a sequence of ``length``: the selected queries ``u = min(L, max(1, c ceil(ln L)))``
    and the sampled keys ``U`` (same formula; None for exact: all keys, or when ``U >= L``)."""
    n = factor * math.ceil(math.log(length)) if length > 1 else 1
    n = int(min(length, max(1, n)))
    return n, (n if sampled and n < length else None)


def _heads(p: dict[str, jax.Array], x: jax.Array) -> jax.Array:
    """``x [..., L, d_model] -> [..., H, L, d_head]`` (a query/key/value projection, heads first)."""
    y = jnp.einsum("...ld,dhk->...hlk", x, p["w"])
    return y + _lead(p["b"][:, None, :], y.ndim)


def probsparse_heads(
    params: dict[str, dict[str, jax.Array]],
    x: jax.Array,
    n_top: int,
    n_sample: int | None = None,
) -> tuple[jax.Array, jax.Array]:
    """ProbSparse self-attention before the output projection (Zhou et al. 2021, eqs. 3-4).

    ``x [..., L, d_model]`` with the params of :func:`xsys_jax.nn.multi_head_attention_init`. Returns
    ``(context [..., H, L, d_head], top [..., H, n_top])``: per head the ``n_top`` queries with the
    largest ``M(q_i, K) = max_j s_ij - mean_j s_ij`` (``s_ij = q_i . k_j / sqrt(d_head)``; over all keys,
    or over ``n_sample`` evenly spaced keys when given) get ``softmax_j(s_ij) v_j``; the others get
    ``mean_j(v_j)``. ``top`` are the selected query indices (``lax.top_k`` order, static shape).
    """
    length = x.shape[-2]
    if not 1 <= n_top <= length:
        raise ValueError(f"probsparse: n_top={n_top} must lie in 1..L={length}")
    q = _heads(params["query"], x)  # [..., H, L, dh]
    k = _heads(params["key"], x)
    v = _heads(params["value"], x)
    scale = 1.0 / math.sqrt(q.shape[-1])
    if n_sample is None:
        scores = jnp.einsum("...hqd,...hkd->...hqk", q, k) * scale  # [..., H, L, L]
        measure = jnp.max(scores, axis=-1) - jnp.mean(scores, axis=-1)  # [..., H, L]
        _, top = jax.lax.top_k(measure, n_top)  # [..., H, u]
        top_scores = jnp.take_along_axis(scores, top[..., None], axis=-2)  # [..., H, u, L]
    else:
        picks = np.unique(np.round(np.linspace(0, length - 1, n_sample)).astype(np.int32))
        k_sample = k[..., picks, :]  # [..., H, U, dh]
        sampled = jnp.einsum("...hqd,...hkd->...hqk", q, k_sample) * scale  # [..., H, L, U]
        measure = jnp.max(sampled, axis=-1) - jnp.mean(sampled, axis=-1)
        _, top = jax.lax.top_k(measure, n_top)
        q_top = jnp.take_along_axis(q, top[..., None], axis=-2)  # [..., H, u, dh]
        top_scores = jnp.einsum("...hud,...hkd->...huk", q_top, k) * scale  # [..., H, u, L]
    weights = jax.nn.softmax(top_scores, axis=-1)
    top_context = jnp.einsum("...huk,...hkd->...hud", weights, v)  # [..., H, u, dh]
    lazy = jnp.broadcast_to(jnp.mean(v, axis=-2, keepdims=True), v.shape)  # mean(V) for every query
    rows = jnp.broadcast_to(top[..., None], top_context.shape)  # [..., H, u, dh]
    context = jnp.put_along_axis(lazy, rows, top_context, axis=-2, inplace=False)
    return context, top


def probsparse_self_attention_apply(
    params: dict[str, dict[str, jax.Array]],
    x: jax.Array,
    n_top: int,
    n_sample: int | None = None,
) -> jax.Array:
    """ProbSparse self-attention ``x [..., L, d_model] -> [..., L, d_model]``: :func:`probsparse_heads`
    followed by the output projection (with ``n_top = L`` it equals full self-attention)."""
    context, _ = probsparse_heads(params, x, n_top, n_sample)
    out = jnp.einsum("...hqd,hdo->...qo", context, params["output"]["w"])
    return out + _lead(params["output"]["b"], out.ndim)


# --------------------------------------------------------------------------------------------- layers


def encoder_layer_apply(params: dict[str, dict], x: jax.Array, cfg: InformerConfig) -> jax.Array:
    """A post-norm encoder layer (params of :func:`xsys_jax.nn.encoder_layer_init`), with full or
    ProbSparse self-attention as ``cfg.attention`` says: ``x [..., L, d] -> [..., L, d]``."""
    if cfg.attention == "full":
        return nn.encoder_layer_apply(params, x)
    n_top, n_sample = probsparse_sizes(x.shape[-2], cfg.probsparse_factor, cfg.probsparse_sampled)
    attended = probsparse_self_attention_apply(params["attention"], x, n_top, n_sample)
    y = nn.layer_norm_apply(params["norm1"], x + attended)
    return nn.layer_norm_apply(params["norm2"], y + nn.feed_forward_apply(params["feed_forward"], y))


def decoder_layer_init(key: jax.Array, d_model: int, num_heads: int, d_ff: int) -> dict[str, dict]:
    """``{"self_attention", "norm1", "cross_attention", "norm2", "feed_forward", "norm3"}``."""
    key_self, key_cross, key_ff = jax.random.split(key, 3)
    return {
        "self_attention": nn.multi_head_attention_init(key_self, d_model, num_heads),
        "norm1": nn.layer_norm_init(d_model),
        "cross_attention": nn.multi_head_attention_init(key_cross, d_model, num_heads),
        "norm2": nn.layer_norm_init(d_model),
        "feed_forward": nn.feed_forward_init(key_ff, d_model, d_ff),
        "norm3": nn.layer_norm_init(d_model),
    }


def decoder_layer_apply(params: dict[str, dict], x: jax.Array, memory: jax.Array) -> jax.Array:
    """Informer's post-norm ``DecoderLayer`` without dropout: ``y = LN1(x + CausalSelfAttn(x))``,
    ``z = LN2(y + CrossAttn(y, memory))``, ``out = LN3(z + FF(z))``. ``x [..., Ld, d]``,
    ``memory [..., Le, d]`` (the encoder output) -> ``[..., Ld, d]``; position ``i`` of the output depends
    on decoder positions ``<= i`` only."""
    y = nn.layer_norm_apply(
        params["norm1"], x + nn.multi_head_attention_apply(params["self_attention"], x, x, causal=True))
    z = nn.layer_norm_apply(
        params["norm2"], y + nn.multi_head_attention_apply(params["cross_attention"], y, memory))
    return nn.layer_norm_apply(params["norm3"], z + nn.feed_forward_apply(params["feed_forward"], z))


# ---------------------------------------------------------------------------------------------- model


def init(key: jax.Array, cfg: InformerConfig) -> Params:
    """The model's params pytree::

        {"encoder_embedding": dense I -> d, "decoder_embedding": dense I -> d,
         "encoder": [encoder layer] * encoder_layers, "distil": [distilling] * (encoder_layers - 1 or 0),
         "decoder": [decoder layer] * decoder_layers, "output": dense d -> I}

    With ``residual_to_last`` the output dense is all zeros (the untrained model is hold). The "mixture"
    head adds ``"mixture_prior": [H / s, I, K]``, per output token and joint the experts' logits added to
    the network's (zeros; :func:`fit_mixture_prior` fits them to data).
    """
    key_enc_emb, key_dec_emb, key_enc, key_distil, key_dec, key_out = jax.random.split(key, 6)
    d, i_n = cfg.d_model, cfg.num_joints
    n_distil = cfg.encoder_layers - 1 if cfg.distil else 0
    w_out = nn.zeros if cfg.residual_to_last else nn.lecun_normal
    mix = cfg.baseline == "mixture"
    k_e = len(EXPERTS)
    output = nn.dense_init(key_out, d, i_n * (1 + k_e) if mix else i_n, w_init=w_out)
    if mix:  # channels: I offsets, then I x K expert logits (joint-major)
        prior = jnp.zeros((i_n, k_e), jnp.float32).at[:, EXPERTS.index("linear")].set(_MIX_PRIOR)
        output["b"] = jnp.concatenate([jnp.zeros((i_n,), jnp.float32), prior.reshape(-1)])
    return {
        "encoder_embedding": nn.dense_init(key_enc_emb, i_n, d),
        "decoder_embedding": nn.dense_init(key_dec_emb, i_n * (1 + k_e) if mix else i_n, d),
        "encoder": [nn.encoder_layer_init(k, d, cfg.num_heads, cfg.d_ff)
                    for k in jax.random.split(key_enc, cfg.encoder_layers)],
        "distil": [distil_init(k, d) for k in jax.random.split(key_distil, max(n_distil, 1))[:n_distil]],
        "decoder": [decoder_layer_init(k, d, cfg.num_heads, cfg.d_ff)
                    for k in jax.random.split(key_dec, cfg.decoder_layers)],
        "output": output,
        **({"mixture_prior": jnp.zeros((cfg.output_tokens, i_n, k_e), jnp.float32)} if mix else {}),
    }


def encode(params: Params, cfg: InformerConfig, tokens: jax.Array) -> jax.Array:
    """Encoder: ``tokens [..., W_p / s, I]`` (normalised) -> ``[..., encoder_lengths[-1], d_model]``."""
    positions = nn.sinusoidal_positions(cfg.input_tokens, cfg.d_model)
    x = nn.dense_apply(params["encoder_embedding"], tokens)
    x = x + _lead(positions, x.ndim).astype(x.dtype)
    for i, layer in enumerate(params["encoder"]):
        x = encoder_layer_apply(layer, x, cfg)
        if i < len(params["distil"]):
            x = distil_apply(params["distil"][i], x)
    return x


def decoder_input(cfg: InformerConfig, tokens: jax.Array, expert_tokens: jax.Array | None = None) -> jax.Array:
    """The decoder's value tokens ``[..., label_tokens + H / s, I]``: the last ``label_tokens`` input
    tokens, then ``H / s`` zeros (the placeholders the forecast is read from). With ``expert_tokens
    [..., H / s, I * K]`` (the "mixture" head) ``I * K`` channels follow: zeros on the label tokens, the
    classical forecasts on the placeholders."""
    label = tokens[..., cfg.input_tokens - cfg.label_tokens:, :]
    placeholders = jnp.zeros(tokens.shape[:-2] + (cfg.output_tokens, tokens.shape[-1]), tokens.dtype)
    values = jnp.concatenate([label, placeholders], axis=-2)
    if expert_tokens is None:
        return values
    label_experts = jnp.zeros(label.shape[:-1] + (expert_tokens.shape[-1],), tokens.dtype)
    return jnp.concatenate([values, jnp.concatenate([label_experts, expert_tokens], axis=-2)], axis=-1)


def experts(cfg: InformerConfig, x: jax.Array) -> jax.Array:
    """The classical forecasts of :data:`EXPERTS` for windows ``x [..., W_p, I]`` (rad) -> ``[..., H, I, K]``
    (rad); the same formulas as :func:`xsys_jax.system.prediction.window_hold`, ``window_linear`` and
    ``window_const_accel`` (output slot ``k`` lies ``n = k + 2`` slots past the window's last slot)."""
    span = cfg.mixture_span
    points = [x[..., -1:, :], x[..., -2:-1, :], x[..., -1 - span:-span, :], x[..., -1 - 2 * span:-2 * span, :]]
    return experts_at(cfg, jnp.concatenate(points, axis=-2))


def experts_at(cfg: InformerConfig, values: jax.Array) -> jax.Array:
    """:func:`experts` from the window's values at the "mixture" head's :func:`input_points`
    ``[..., 4, I]`` (rad)."""
    span = cfg.mixture_span
    n = _lead(jnp.arange(2, cfg.h + 2, dtype=values.dtype)[:, None], values.ndim)  # [..., H, 1]
    x0, x1, xs1, xs2 = (values[..., k:k + 1, :] for k in range(4))
    hold = jnp.broadcast_to(x0, values.shape[:-2] + (cfg.h, values.shape[-1]))
    linear = x0 + (x0 - x1) * n
    v, a = (x0 - xs1) / span, (x0 - 2 * xs1 + xs2) / (span * span)
    accel = x0 + v * n + 0.5 * a * n * (n + span)
    return jnp.stack([hold, linear, accel], axis=-1)


def input_points(cfg: InformerConfig) -> tuple[int, ...]:
    """The window's slots the head reads besides the token means, as offsets from its end (-1: the last
    slot): for the "mixture" head the last, the one before, and ``mixture_span`` and ``2 mixture_span``
    slots before the last (its experts); with ``residual_to_last`` the last (and the one before for the
    "linear" baseline); none otherwise."""
    if cfg.baseline == "mixture":
        return (-1, -2, -1 - cfg.mixture_span, -1 - 2 * cfg.mixture_span)
    if cfg.residual_to_last:
        return (-1, -2) if cfg.baseline == "linear" else (-1,)
    return ()


def window_inputs(cfg: InformerConfig, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """All :func:`apply_inputs` reads of windows ``x [..., W_p, I]`` (rad): the block means ``[..., W_p / s,
    I]`` and the values at :func:`input_points` ``[..., P, I]`` (one gather: slicing the points apart makes
    XLA:CPU recompute a fused window for each of them)."""
    idx = jnp.asarray([cfg.w_p + p for p in input_points(cfg)], jnp.int32)
    return decimate(x, cfg.token_slots), jnp.take(x, idx, axis=-2)


def forward_tokens(params: Params, cfg: InformerConfig, tokens: jax.Array,
                   expert_tokens: jax.Array | None = None) -> jax.Array:
    """The network on tokens: ``tokens [..., W_p / s, I]`` (normalised) -> ``[..., H / s, I]`` (normalised;
    offsets from the last input value with ``residual_to_last``); for the "mixture" head ``[..., H / s,
    I * (1 + K)]``: the offsets, then each joint's K expert logits."""
    memory = encode(params, cfg, tokens)
    positions = nn.sinusoidal_positions(cfg.input_tokens + cfg.output_tokens, cfg.d_model)
    positions = positions[cfg.input_tokens - cfg.label_tokens:]  # continue the encoder's positions
    y = nn.dense_apply(params["decoder_embedding"], decoder_input(cfg, tokens, expert_tokens))
    y = y + _lead(positions, y.ndim).astype(y.dtype)
    for layer in params["decoder"]:
        y = decoder_layer_apply(layer, y, memory)
    return nn.dense_apply(params["output"], y[..., cfg.label_tokens:, :])


def _check_window(cfg: InformerConfig, x: jax.Array, name: str = "x") -> None:
    want = (cfg.w_p, cfg.num_joints)
    if x.ndim < 2 or tuple(x.shape[-2:]) != want:
        raise ValueError(f"{name} must have shape [..., w_p={cfg.w_p}, num_joints={cfg.num_joints}], "
                         f"got {tuple(x.shape)}")


def apply(params: Params, cfg: InformerConfig, norm: Normaliser, x: jax.Array) -> jax.Array:
    """The forecast: ``x [..., W_p, I]`` (rad) -> ``[..., H, I]`` (rad), output slot ``k`` being ``k + 1``
    slots after the window's last slot. Un-jitted; ``cfg`` is static."""
    _check_window(cfg, x)
    return apply_inputs(params, cfg, norm, *window_inputs(cfg, x))


def apply_inputs(params: Params, cfg: InformerConfig, norm: Normaliser, means: jax.Array,
                 values: jax.Array) -> jax.Array:
    """:func:`apply` from what it reads of a window (:func:`window_inputs`): its block means ``means
    [..., W_p / s, I]`` and its values at :func:`input_points` ``values [..., P, I]`` (rad)."""
    mean, std = _lead(norm.mean, means.ndim), _lead(norm.std, means.ndim)
    tokens = (means - mean) / std  # the normalised window's block means, s times fewer operations
    if cfg.baseline == "mixture":
        return _apply_mixture(params, cfg, tokens, values, std)
    out = forward_tokens(params, cfg, tokens)  # [..., H / s, I]
    if cfg.residual_to_last:
        offsets = upsample(out, cfg.token_slots, anchor=jnp.zeros_like(out[..., 0, :]))
        base = values[..., 0:1, :]  # exactly x[-1] when the offsets are 0
        if cfg.baseline == "linear":  # slot k is k + 2 slots past the window's last
            n = _lead(jnp.arange(2, cfg.h + 2, dtype=values.dtype)[:, None], values.ndim)
            base = base + (values[..., 0:1, :] - values[..., 1:2, :]) * n
        if cfg.offset_ramp_slots > 0:
            ramp = jnp.minimum(1.0, jnp.arange(1, cfg.h + 1, dtype=values.dtype) / cfg.offset_ramp_slots)
            offsets = offsets * _lead(ramp[:, None], offsets.ndim)
        return base + offsets * std
    return upsample(out, cfg.token_slots) * std + mean


def _ramp(cfg: InformerConfig, ndim: int, dtype) -> jax.Array:
    if cfg.offset_ramp_slots <= 0:
        return jnp.ones((1,) * ndim, dtype)
    ramp = jnp.minimum(1.0, jnp.arange(1, cfg.h + 1, dtype=dtype) / cfg.offset_ramp_slots)
    return _lead(ramp[:, None], ndim)


def _apply_mixture(params: Params, cfg: InformerConfig, tokens: jax.Array, values: jax.Array,
                   std: jax.Array) -> jax.Array:
    """The "mixture" head: ``sum_k w_k expert_k + ramp * offset * std`` (see :class:`InformerConfig`);
    ``tokens`` are the normalised window's block means, ``values`` its values at :func:`input_points`."""
    i_n, k_e = cfg.num_joints, len(EXPERTS)
    ex = experts_at(cfg, values)  # [..., H, I, K] rad
    rel = (ex - values[..., 0:1, :, None]) / std[..., None]  # normalised, relative to the last value
    ex_tokens = decimate(rel.reshape(rel.shape[:-2] + (i_n * k_e,)), cfg.token_slots)
    out = forward_tokens(params, cfg, tokens, ex_tokens)  # [..., H / s, I (1 + K)]
    offsets = upsample(out[..., :i_n], cfg.token_slots, anchor=jnp.zeros_like(out[..., 0, :i_n]))
    prior = params["mixture_prior"].reshape(cfg.output_tokens, i_n * k_e)
    logits = upsample(out[..., i_n:] + _lead(prior, out.ndim), cfg.token_slots)  # [..., H, I K]
    weights = jax.nn.softmax(logits.reshape(logits.shape[:-1] + (i_n, k_e)), axis=-1)
    base = jnp.sum(weights * ex, axis=-1)
    if not cfg.mixture_offsets:
        return base
    return base + offsets * _ramp(cfg, offsets.ndim, values.dtype) * std


def fit_mixture_prior(params: Params, cfg: InformerConfig, norm: Normaliser, x: jax.Array, y: jax.Array,
                      horizon_weights: jax.Array | None = None, window_power: float = 0.0, steps: int = 200,
                      lr: float = 0.05) -> Params:
    """The "mixture" head's ``mixture_prior`` fitted by ``steps`` of Adam on :func:`loss` over the windows
    ``x [B, W_p, I]``, ``y [B, H, I]`` (rad), every other parameter held: for a freshly initialised model
    (whose network adds nothing yet) the result is the best blend of the classical forecasters per output
    token and joint, the model's starting point. Data-dependent, like the normaliser."""
    if cfg.baseline != "mixture":
        raise ValueError(f'fit_mixture_prior needs the "mixture" head, not baseline={cfg.baseline!r}')
    opt = optim.adam(lr)

    def objective(prior):
        return loss({**params, "mixture_prior": prior}, cfg, norm, x, y, horizon_weights, window_power)[0]

    def body(carry, _):
        prior, state = carry
        g = jax.grad(objective)(prior)
        u, state = opt.update(g, state)
        return (optim.apply_updates(prior, u), state), None

    prior0 = params["mixture_prior"]
    (prior, _), _ = jax.lax.scan(body, (prior0, opt.init(prior0)), None, length=steps)
    return {**params, "mixture_prior": prior}


def loss(params: Params, cfg: InformerConfig, norm: Normaliser, x: jax.Array, y: jax.Array,
         horizon_weights: jax.Array | None = None, window_power: float = 0.0) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The paper's eq. 3 for ``x [B, W_p, I]``, ``y [B, H, I]`` (rad): the mean over batch, horizon and
    joints of the squared error in *normalised* units, ``((y_hat - y) / std)^2``; with
    ``horizon_weights [H]`` each output slot's term is weighted (mean 1 keeps the scale). With
    ``window_power`` p > 0 each window's terms are weighted by ``(e + 1e-4)^(-p / 2)``, e being linear
    extrapolation's mean normalised squared error on that window, the weights scaled to mean 1 over the
    batch: windows of stale data (whose errors are orders of magnitude larger) then no longer drown the
    fresh ones.

    Returns ``(loss [], metrics)``; metrics (all scalars): ``loss`` (normalised), ``mse_rad2`` (the same
    mean in rad^2), ``hold_mse_rad2`` (the hold predictor's mse on this batch, rad^2, for comparison).
    """
    _check_window(cfg, x)
    want = x.shape[:-2] + (cfg.h, cfg.num_joints)
    if tuple(y.shape) != tuple(want):
        raise ValueError(f"y must have shape {tuple(want)} for x of shape {tuple(x.shape)}, got {tuple(y.shape)}")
    pred = apply(params, cfg, norm, x)
    err = pred - y
    sq = jnp.square(err / _lead(norm.std, err.ndim))
    if horizon_weights is not None:
        sq = sq * _lead(horizon_weights.astype(sq.dtype)[:, None], sq.ndim)
    if window_power:
        lin = experts(cfg, x)[..., EXPERTS.index("linear")]
        e = jnp.mean(jnp.square((lin - y) / _lead(norm.std, y.ndim)), axis=(-2, -1))  # [B]
        w = jax.lax.stop_gradient((e + 1e-4) ** (-0.5 * window_power))
        sq = sq * (w / jnp.mean(w))[..., None, None]
    value = jnp.mean(sq)
    metrics = {
        "loss": value,
        "mse_rad2": jnp.mean(jnp.square(err)),
        "hold_mse_rad2": jnp.mean(jnp.square(x[..., -1:, :] - y)),
    }
    return value, metrics


# ------------------------------------------------------------------------------------------- training


def train_step(params: Params, opt_state: Any, batch: Batch, cfg: InformerConfig, norm: Normaliser,
               optimiser: optim.GradientTransformation, horizon_weights: jax.Array | None = None,
               window_power: float = 0.0) -> tuple[Params, Any, dict[str, jax.Array]]:
    """One gradient step on ``batch`` (:class:`Batch`, ``[B, ...]``): returns ``(params, opt_state,
    metrics)`` (the metrics of :func:`loss` *before* the step). Pure; jit it with ``cfg`` and
    ``optimiser`` closed over (or static)."""
    grad_fn = jax.value_and_grad(loss, has_aux=True)
    (_, metrics), grads = grad_fn(params, cfg, norm, batch.x, batch.y, horizon_weights, window_power)
    updates, opt_state = optimiser.update(grads, opt_state, params)
    return optim.apply_updates(params, updates), opt_state, metrics


def make_epoch(cfg: InformerConfig, norm: Normaliser, optimiser: optim.GradientTransformation,
               batch_size: int, horizon_weights: jax.Array | None = None, window_power: float = 0.0
               ) -> Callable[..., tuple[Params, Any, dict[str, jax.Array]]]:
    """``epoch(params, opt_state, data: Batch [N, ...], key) -> (params, opt_state, metrics)``: one pass
    over ``N // batch_size`` minibatches of a permutation of ``data`` drawn from ``key`` (the remainder
    is dropped), by ``lax.scan``; ``metrics`` are :func:`loss`'s, stacked ``[N // batch_size]``.
    Pure and jittable (``jax.jit(make_epoch(...))``)."""
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")

    def epoch(params, opt_state, data: Batch, key):
        n = data.x.shape[0]
        n_batches = n // batch_size
        if n_batches < 1:
            raise ValueError(f"make_epoch: {n} samples are fewer than batch_size={batch_size}")
        order = jax.random.permutation(key, n)[: n_batches * batch_size].reshape(n_batches, batch_size)

        def body(carry: EpochCarry, idx):
            batch = Batch(x=data.x[idx], y=data.y[idx])
            params, opt_state, metrics = train_step(carry.params, carry.opt_state, batch, cfg, norm, optimiser,
                                                    horizon_weights, window_power)
            return EpochCarry(params, opt_state), metrics

        carry, metrics = jax.lax.scan(body, EpochCarry(params, opt_state), order)
        return carry.params, carry.opt_state, metrics

    return epoch


# ----------------------------------------------------------------------------------------- checkpoints

_FORMAT = "xsys_jax.informer/1"  # the format name, unchanged since the first checkpoint
_REQUIRED = ("format", "config", "param_paths", "norm_mean", "norm_std", "meta")


def save(path: str | os.PathLike, params: Params, cfg: InformerConfig, norm: Normaliser,
         meta: dict | None = None) -> Path:
    """Write one ``.npz`` checkpoint atomically (a temporary file in the same folder, then renamed):
    the params leaves ``param_0000 ...`` with their key paths (``jax.tree_util.keystr``) as JSON in
    ``param_paths``, the config and ``meta`` (e.g. the command that trained it, the data) as JSON, and
    the normaliser's ``norm_mean`` / ``norm_std``. Returns the path."""
    path = Path(path)
    try:
        meta_json = json.dumps({} if meta is None else meta, sort_keys=True)
    except TypeError as e:
        raise TypeError(f"save({path}): meta must be JSON-serialisable: {e}") from None
    arrays = tree_arrays(params, "param")
    arrays.update(
        format=np.array(_FORMAT),
        config=np.array(json.dumps({k: v.item() if isinstance(v, np.generic) else v
                                    for k, v in dataclasses.asdict(cfg).items()}, sort_keys=True)),
        norm_mean=np.asarray(norm.mean, np.float32),
        norm_std=np.asarray(norm.std, np.float32),
        meta=np.array(meta_json),
    )
    return write_npz_atomic(path, arrays)


def load(path: str | os.PathLike) -> tuple[Params, InformerConfig, Normaliser, dict]:
    """Read a checkpoint of :func:`save`: ``(params, cfg, norm, meta)``, the params in exactly the
    pytree structure :func:`init` builds for ``cfg`` (leaves as jnp arrays, bit-identical).

    Raises FileNotFoundError (no such file) or :class:`CheckpointError` (not an npz, keys missing, or
    leaves that do not match the config), each naming the file."""
    path = Path(path)
    data = open_npz(path, "informer checkpoint", CheckpointError)
    with data:
        missing = [k for k in _REQUIRED if k not in data.files]
        if missing:
            raise CheckpointError(f"{path} is not an informer checkpoint: it lacks keys {missing}")
        if str(data["format"]) != _FORMAT:
            raise CheckpointError(f"{path}: unknown checkpoint format {str(data['format'])!r} (want {_FORMAT!r})")
        try:
            cfg = InformerConfig(**json.loads(str(data["config"])))
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{path}: bad config: {e}") from None
        norm = Normaliser(mean=jnp.asarray(data["norm_mean"]), std=jnp.asarray(data["norm_std"]))
        meta = json.loads(str(data["meta"]))
        stored = {k: data[k] for k in data.files if k.startswith("param_")}

    template = jax.eval_shape(lambda k: init(k, cfg), jax.random.PRNGKey(0))
    # a checkpoint from before the fitted mixture prior: zeros
    prior = jax.tree_util.tree_flatten_with_path(template)[0]
    fill = {jax.tree_util.keystr(k): np.zeros(v.shape, v.dtype) for k, v in prior
            if jax.tree_util.keystr(k) == "['mixture_prior']"}
    params = tree_from_arrays(stored, template, "param", str(path), CheckpointError, fill)
    return params, cfg, norm, meta
