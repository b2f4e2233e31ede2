"""Neural-network building blocks shared by the project: the C-PPO policy and critics (MLPs) and the
Informer-style attention predictor (attention, layer norm, positions, encoder layers).

Every block is a pair of pure, un-jitted functions in the manner of ``jax.example_libraries.stax``:

* ``*_init(key, ...) -> params``: params are plain dict / list pytrees of jnp arrays (no ints, no
  strings, no config inside), so ``jax.grad``, ``jax.vmap`` and the optimiser in :mod:`xsys_jax.optim`
  see every leaf;
* ``*_apply(params, x, ...) -> y``: any leading batch shape ``[...]`` is carried through.

Everything broadcasts explicitly (the tests run with ``jax_numpy_rank_promotion="raise"``).

The number of attention heads is *not* stored as an int in the params: the query / key / value kernels
are kept as ``[d_model, num_heads, d_head]`` (and the output kernel as ``[num_heads, d_head, d_model]``),
so the head count is read from a shape, which is static under ``jit``. Reshaped to ``[d_model, d_model]``
these are exactly the usual ``d_model -> d_model`` projections with head ``h`` owning columns
``h * d_head : (h + 1) * d_head`` ("heads split from d_model").

Initialisers have the signature ``init(key, shape, dtype=jnp.float32) -> array``. For a kernel
``[..., fan_in, fan_out]`` the fans follow ``jax.nn.initializers``: ``fan_in = shape[-2] * receptive``,
``fan_out = shape[-1] * receptive``, ``receptive = prod(shape[:-2])``.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp

__all__ = [
    "Initializer",
    "glorot_uniform",
    "lecun_normal",
    "orthogonal",
    "qr",
    "zeros",
    "ones",
    "dense_init",
    "dense_apply",
    "mlp_init",
    "mlp_apply",
    "layer_norm_init",
    "layer_norm_apply",
    "multi_head_attention_init",
    "attention_weights",
    "multi_head_attention_apply",
    "sinusoidal_positions",
    "feed_forward_init",
    "feed_forward_apply",
    "encoder_layer_init",
    "encoder_layer_apply",
    "count_params",
]

Params = Any
Initializer = Callable[..., jax.Array]  # (key, shape, dtype=jnp.float32) -> array of `shape`


# --------------------------------------------------------------------------------------- initialisers


def _fans(shape: Sequence[int]) -> tuple[int, int]:
    """``(fan_in, fan_out)`` of a kernel ``[..., n_in, n_out]`` (a vector counts as ``[1, n]``)."""
    shape = tuple(shape)
    if len(shape) < 1:
        raise ValueError("an initialiser needs a shape of rank >= 1")
    if len(shape) == 1:
        return shape[0], shape[0]
    receptive = math.prod(shape[:-2])
    return shape[-2] * receptive, shape[-1] * receptive


def glorot_uniform(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
    """Glorot & Bengio (2010): ``U(-a, a)``, ``a = sqrt(6 / (fan_in + fan_out))``."""
    fan_in, fan_out = _fans(shape)
    limit = math.sqrt(6.0 / (fan_in + fan_out))
    return jax.random.uniform(key, tuple(shape), dtype, minval=-limit, maxval=limit)


def lecun_normal(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
    """LeCun normal, as ``jax.nn.initializers.lecun_normal``: a normal truncated at +-2 standard
    deviations, rescaled so that its variance is exactly ``1 / fan_in``."""
    fan_in, _ = _fans(shape)
    # 0.8796...: the standard deviation of a unit normal truncated to [-2, 2].
    std = math.sqrt(1.0 / fan_in) / 0.87962566103423978
    return std * jax.random.truncated_normal(key, -2.0, 2.0, tuple(shape), dtype)


@jax.custom_batching.custom_vmap
def qr(a: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``jnp.linalg.qr(a)`` (reduced) of one matrix ``a [m, n]``; under ``jax.vmap`` a loop of single
    decompositions (``lax.map``), giving the same numbers as the batched one.

    On XLA:CPU a batched QR is a LAPACK kernel that splits its batch into tasks on XLA's intra-op thread
    pool and blocks its pool thread until they are done. When as many such kernels run at once as the
    pool has threads (two independent layers' initialisers on a 2-core machine), no thread is left to
    run their tasks and the program never finishes. A kernel with one matrix runs in its own thread.
    """
    q, r = jnp.linalg.qr(a)
    return q, r


@qr.def_vmap
def _qr_vmap(axis_size: int, in_batched: list[bool], a: jax.Array):
    del axis_size
    if not in_batched[0]:
        return qr(a), (False, False)
    return jax.lax.map(qr, a), (True, True)


def orthogonal(scale: float = 1.0) -> Initializer:
    """Orthogonal initialiser (Saxe et al. 2014), as used by PPO implementations (``sqrt(2)`` for hidden
    layers, ``0.01`` for the policy head, ``1`` for the value head).

    The returned ``init(key, shape, dtype)`` views ``shape`` as a matrix ``[prod(shape[:-1]), shape[-1]]``
    = ``[rows, cols]``, draws a Gaussian matrix, takes its QR decomposition and fixes the signs with
    ``sign(diag(R))`` (so Q is Haar-distributed). With ``rows >= cols`` the columns are orthonormal,
    ``W^T W = scale^2 I``; with ``rows < cols`` the rows are, ``W W^T = scale^2 I``. Under ``jax.vmap``
    the matrices are decomposed one at a time (:func:`qr`).
    """

    def init(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
        shape = tuple(shape)
        if len(shape) < 2:
            raise ValueError("orthogonal init needs a shape of rank >= 2")
        n_cols = shape[-1]
        n_rows = math.prod(shape) // n_cols
        tall = (n_rows, n_cols) if n_rows >= n_cols else (n_cols, n_rows)
        a = jax.random.normal(key, tall, jnp.float32)
        q, r = qr(a)  # q [tall[0], tall[1]] with orthonormal columns
        q = q * jnp.sign(jnp.diag(r))[None, :]
        if n_rows < n_cols:
            q = q.T
        return (scale * q).reshape(shape).astype(dtype)

    return init


def zeros(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
    """All zeros (``key`` is unused; it is there so every initialiser has one signature)."""
    del key
    return jnp.zeros(tuple(shape), dtype)


def ones(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
    """All ones (``key`` is unused)."""
    del key
    return jnp.ones(tuple(shape), dtype)


def _lead(v: jax.Array, ndim: int) -> jax.Array:
    """``v`` with leading unit axes added up to rank ``ndim`` (explicit broadcasting of a bias)."""
    return v.reshape((1,) * (ndim - v.ndim) + v.shape)


# --------------------------------------------------------------------------------------------- dense


def dense_init(
    key: jax.Array,
    n_in: int,
    n_out: int,
    w_init: Initializer = lecun_normal,
    b_init: Initializer = zeros,
    dtype=jnp.float32,
) -> dict[str, jax.Array]:
    """An affine layer: ``{"w": [n_in, n_out], "b": [n_out]}``."""
    key_w, key_b = jax.random.split(key)
    return {"w": w_init(key_w, (n_in, n_out), dtype), "b": b_init(key_b, (n_out,), dtype)}


def dense_apply(params: dict[str, jax.Array], x: jax.Array) -> jax.Array:
    """``x @ w + b``: ``x [..., n_in] -> [..., n_out]``."""
    y = jnp.einsum("...i,io->...o", x, params["w"])
    return y + _lead(params["b"], y.ndim)


# ----------------------------------------------------------------------------------------------- MLP


def mlp_init(
    key: jax.Array,
    sizes: Sequence[int],
    w_init: Initializer = lecun_normal,
    b_init: Initializer = zeros,
    final_w_init: Initializer | None = None,
    dtype=jnp.float32,
) -> list[dict[str, jax.Array]]:
    """A stack of dense layers ``sizes[0] -> sizes[1] -> ... -> sizes[-1]`` (``len(sizes) - 1`` layers).

    ``final_w_init`` (default: ``w_init``) is the last layer's kernel initialiser, e.g. PPO's
    ``orthogonal(0.01)`` policy head after ``orthogonal(sqrt(2))`` hidden layers.
    """
    sizes = tuple(int(s) for s in sizes)
    if len(sizes) < 2:
        raise ValueError(f"an MLP needs at least an input and an output size, got {sizes}")
    n_layers = len(sizes) - 1
    keys = jax.random.split(key, n_layers)
    layers = []
    for i, (key_layer, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        last = i == n_layers - 1
        w = final_w_init if (last and final_w_init is not None) else w_init
        layers.append(dense_init(key_layer, n_in, n_out, w_init=w, b_init=b_init, dtype=dtype))
    return layers


def mlp_apply(
    params: Sequence[dict[str, jax.Array]],
    x: jax.Array,
    activation: Callable[[jax.Array], jax.Array] = jnp.tanh,
    final_activation: Callable[[jax.Array], jax.Array] | None = None,
) -> jax.Array:
    """``x [..., sizes[0]] -> [..., sizes[-1]]``: ``activation`` after every hidden layer,
    ``final_activation`` (None: identity) after the last."""
    n_layers = len(params)
    for i, layer in enumerate(params):
        x = dense_apply(layer, x)
        if i < n_layers - 1:
            x = activation(x)
        elif final_activation is not None:
            x = final_activation(x)
    return x


# ---------------------------------------------------------------------------------------- layer norm


def layer_norm_init(n: int, dtype=jnp.float32) -> dict[str, jax.Array]:
    """``{"scale": ones [n], "bias": zeros [n]}``."""
    return {"scale": jnp.ones((n,), dtype), "bias": jnp.zeros((n,), dtype)}


def layer_norm_apply(params: dict[str, jax.Array], x: jax.Array, eps: float = 1e-5) -> jax.Array:
    """Ba et al. (2016) over the last axis: ``(x - mean) / sqrt(var + eps) * scale + bias``, with the
    biased variance (``mean((x - mean)^2)``, as PyTorch / flax). ``x [..., n] -> [..., n]``."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    centred = x - mean
    var = jnp.mean(jnp.square(centred), axis=-1, keepdims=True)
    y = centred * jax.lax.rsqrt(var + eps)
    return y * _lead(params["scale"], y.ndim) + _lead(params["bias"], y.ndim)


# --------------------------------------------------------------------------------- multi-head attention


def multi_head_attention_init(
    key: jax.Array,
    d_model: int,
    num_heads: int,
    w_init: Initializer = glorot_uniform,
    b_init: Initializer = zeros,
    dtype=jnp.float32,
) -> dict[str, dict[str, jax.Array]]:
    """Query, key, value and output projections of multi-head attention (Vaswani et al. 2017).

    Returns ``{"query" | "key" | "value": {"w": [d_model, H, d_head], "b": [H, d_head]},
    "output": {"w": [H, d_head, d_model], "b": [d_model]}}`` with ``H = num_heads``,
    ``d_head = d_model // H``. Each kernel is drawn by ``w_init`` as one ``[d_model, d_model]`` matrix
    and reshaped, so its statistics are those of the usual square projection.
    """
    if d_model % num_heads != 0:
        raise ValueError(f"d_model={d_model} is not a multiple of num_heads={num_heads}")
    d_head = d_model // num_heads
    key_q, key_k, key_v, key_o = jax.random.split(key, 4)

    def in_proj(k):
        key_w, key_b = jax.random.split(k)
        return {
            "w": w_init(key_w, (d_model, d_model), dtype).reshape(d_model, num_heads, d_head),
            "b": b_init(key_b, (d_model,), dtype).reshape(num_heads, d_head),
        }

    key_ow, key_ob = jax.random.split(key_o)
    return {
        "query": in_proj(key_q),
        "key": in_proj(key_k),
        "value": in_proj(key_v),
        "output": {
            "w": w_init(key_ow, (d_model, d_model), dtype).reshape(num_heads, d_head, d_model),
            "b": b_init(key_ob, (d_model,), dtype),
        },
    }


def _project_heads(p: dict[str, jax.Array], x: jax.Array) -> jax.Array:
    """``x [..., L, d_model] -> [..., L, H, d_head]``."""
    y = jnp.einsum("...ld,dhk->...lhk", x, p["w"])
    return y + _lead(p["b"], y.ndim)


def _attention_mask(mask, causal: bool, lq: int, lk: int):
    """The combined boolean mask ``[..., Lq, Lk]`` (True = may attend), or None for no mask."""
    if causal:
        tri = jnp.tril(jnp.ones((lq, lk), dtype=bool))  # query i sees keys j <= i
        mask = tri if mask is None else jnp.logical_and(jnp.asarray(mask, bool), _lead(tri, jnp.ndim(mask)))
    elif mask is not None:
        mask = jnp.asarray(mask, bool)
    return mask


def attention_weights(
    params: dict[str, dict[str, jax.Array]],
    q_in: jax.Array,
    kv_in: jax.Array,
    mask: jax.Array | None = None,
    causal: bool = False,
) -> jax.Array:
    """Attention probabilities ``[..., H, Lq, Lk]``:
    ``softmax_k(q_h . k_h / sqrt(d_head))`` over the keys, for ``q_in [..., Lq, d_model]`` and
    ``kv_in [..., Lk, d_model]`` (same leading shape ``[...]``).

    ``mask [..., Lq, Lk]`` (bool, True = may attend; its leading axes may be fewer than the inputs' and
    are broadcast from the left) and ``causal`` (query ``i`` sees keys ``j <= i``, counted from the first
    key) are combined with AND. Masked logits are replaced by ``finfo.min`` before the softmax (no
    ``-inf``, so no ``inf - inf``) and the masked probabilities are then set to exactly 0. A row with
    every key masked therefore has all-zero weights (it attends to nothing) rather than NaN; its
    attention output is just the output-projection bias.
    """
    q = _project_heads(params["query"], q_in)  # [..., Lq, H, dh]
    k = _project_heads(params["key"], kv_in)  # [..., Lk, H, dh]
    d_head = q.shape[-1]
    logits = jnp.einsum("...qhd,...khd->...hqk", q, k) / jnp.sqrt(jnp.asarray(d_head, q.dtype))
    mask = _attention_mask(mask, causal, q.shape[-3], k.shape[-3])
    if mask is None:
        return jax.nn.softmax(logits, axis=-1)
    mask = jnp.broadcast_to(mask[..., None, :, :], logits.shape)  # add the head axis, then batch axes
    logits = jnp.where(mask, logits, jnp.finfo(logits.dtype).min)
    weights = jax.nn.softmax(logits, axis=-1)
    return jnp.where(mask, weights, jnp.zeros_like(weights))


def multi_head_attention_apply(
    params: dict[str, dict[str, jax.Array]],
    q_in: jax.Array,
    kv_in: jax.Array,
    mask: jax.Array | None = None,
    causal: bool = False,
) -> jax.Array:
    """Multi-head scaled dot-product attention: ``q_in [..., Lq, d_model]``, ``kv_in [..., Lk, d_model]``
    -> ``[..., Lq, d_model]``; ``concat_h(weights_h @ v_h) @ W_o + b_o`` with the weights of
    :func:`attention_weights` (see there for ``mask`` and ``causal``). Self-attention is
    ``q_in = kv_in = x``."""
    weights = attention_weights(params, q_in, kv_in, mask=mask, causal=causal)  # [..., H, Lq, Lk]
    v = _project_heads(params["value"], kv_in)  # [..., Lk, H, dh]
    heads = jnp.einsum("...hqk,...khd->...qhd", weights, v)  # [..., Lq, H, dh]
    out = jnp.einsum("...qhd,hdo->...qo", heads, params["output"]["w"])
    return out + _lead(params["output"]["b"], out.ndim)


# ------------------------------------------------------------------------------------------ positions


def sinusoidal_positions(length: int, d_model: int, dtype=jnp.float32) -> jax.Array:
    """Vaswani et al. (2017) positional encoding ``[length, d_model]``:
    ``PE[pos, 2i] = sin(pos / 10000^(2i / d_model))``, ``PE[pos, 2i + 1] = cos(pos / 10000^(2i / d_model))``
    (an odd ``d_model`` drops the last cosine column)."""
    pos = jnp.arange(length, dtype=jnp.float32)[:, None]  # [L, 1]
    two_i = jnp.arange(0, d_model, 2, dtype=jnp.float32)[None, :]  # [1, ceil(d/2)]
    angle = pos / jnp.power(10000.0, two_i / d_model)  # [L, ceil(d/2)]
    pe = jnp.stack([jnp.sin(angle), jnp.cos(angle)], axis=-1).reshape(length, -1)  # interleave
    return pe[:, :d_model].astype(dtype)


# -------------------------------------------------------------------------------------- feed-forward


def feed_forward_init(
    key: jax.Array,
    d_model: int,
    d_ff: int,
    w_init: Initializer = glorot_uniform,
    dtype=jnp.float32,
) -> dict[str, dict[str, jax.Array]]:
    """Position-wise feed-forward: ``{"dense1": d_model -> d_ff, "dense2": d_ff -> d_model}``."""
    key_1, key_2 = jax.random.split(key)
    return {
        "dense1": dense_init(key_1, d_model, d_ff, w_init=w_init, dtype=dtype),
        "dense2": dense_init(key_2, d_ff, d_model, w_init=w_init, dtype=dtype),
    }


def feed_forward_apply(params: dict[str, dict[str, jax.Array]], x: jax.Array) -> jax.Array:
    """``dense2(gelu(dense1(x)))``, ``x [..., d_model] -> [..., d_model]``; the exact (erf) GELU, as
    PyTorch's default and the Informer code use."""
    h = jax.nn.gelu(dense_apply(params["dense1"], x), approximate=False)
    return dense_apply(params["dense2"], h)


# ------------------------------------------------------------------------------------- encoder layer


def encoder_layer_init(
    key: jax.Array,
    d_model: int,
    num_heads: int,
    d_ff: int,
    dtype=jnp.float32,
) -> dict[str, dict]:
    """One Transformer encoder layer: ``{"attention", "norm1", "feed_forward", "norm2"}``."""
    key_attn, key_ff = jax.random.split(key)
    return {
        "attention": multi_head_attention_init(key_attn, d_model, num_heads, dtype=dtype),
        "norm1": layer_norm_init(d_model, dtype),
        "feed_forward": feed_forward_init(key_ff, d_model, d_ff, dtype=dtype),
        "norm2": layer_norm_init(d_model, dtype),
    }


def encoder_layer_apply(
    params: dict[str, dict],
    x: jax.Array,
    mask: jax.Array | None = None,
    causal: bool = False,
    eps: float = 1e-5,
) -> jax.Array:
    """A **post-norm** encoder layer (Vaswani et al. 2017, and Informer's ``EncoderLayer``), without
    dropout: ``y = LN1(x + SelfAttn(x))``, ``out = LN2(y + FF(y))``. ``x [..., L, d_model] ->
    [..., L, d_model]``; ``mask [..., L, L]`` / ``causal`` as in :func:`attention_weights`."""
    attended = multi_head_attention_apply(params["attention"], x, x, mask=mask, causal=causal)
    y = layer_norm_apply(params["norm1"], x + attended, eps)
    return layer_norm_apply(params["norm2"], y + feed_forward_apply(params["feed_forward"], y), eps)


# -------------------------------------------------------------------------------------------- utility


def count_params(params: Params) -> int:
    """The number of scalars in a params pytree (sum of its leaves' sizes)."""
    return int(sum(math.prod(jnp.shape(leaf)) for leaf in jax.tree_util.tree_leaves(params)))
