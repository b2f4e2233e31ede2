"""The two-branch policy's forward pass as one Pallas kernel, for the slot scan on a GPU.

In a rollout the policy runs once per slot on every episode's state, and a slot step is bound by the
count of kernels it launches in sequence, not by their arithmetic (``results/bench/NOTES.md``). XLA
launches :func:`xsys_jax.learn.rl.policy_apply`'s matrix products as kernels of their own;
:func:`policy_logits` runs the whole network as one. It computes the same function: per episode, each
dense layer is a broadcast product summed over the input axis, in float32, with the layer widths padded
by zeros to powers of two (Triton's block shapes), so the padding adds exact zeros.

Under ``vmap`` (episodes, then seeds) Pallas turns each batch axis into an axis of the kernel's grid: one
program per episode, each reading its seed's weights.

:data:`ENABLED` is None: the kernel runs on a GPU where one device is visible, XLA's products elsewhere
(:func:`enabled`); True or False forces one or the other (``results/bench/policy-kernel/README.md`` has
its timings). On the CPU the kernel runs only through Pallas's interpreter (``interpret=True``), which
the tests use to check it. Gradients are not defined through the kernel: the update recomputes the
logits with :func:`rl.policy_apply`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from xsys_jax.learn import rl

__all__ = ["ENABLED", "on_one_gpu", "enabled", "fits", "padded_weights", "fused_logits", "policy_logits"]

ENABLED: bool | None = None  # None: the kernel on one GPU (enabled); read when the rollout is traced


def on_one_gpu() -> bool:
    """Whether the default backend is a GPU and one device is visible: the kernels' default. Over several
    devices ``jit`` partitions the runs by XLA's own rules, which replicate a Pallas call (it has none),
    so every device would run every run's kernel."""
    return jax.default_backend() == "gpu" and jax.device_count() == 1


def enabled() -> bool:
    """Whether :func:`policy_logits` runs the kernel: :data:`ENABLED`, or where it is None,
    :func:`on_one_gpu`."""
    return on_one_gpu() if ENABLED is None else bool(ENABLED)


def _pow2(n: int) -> int:
    return 1 << (int(n) - 1).bit_length()


def _pad(a: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    return jnp.pad(a, [(0, s - d) for d, s in zip(a.shape, shape)])


def fits(cfg: rl.PolicyConfig) -> bool:
    """Whether the kernel computes this network: the two-branch policy with two trunk layers."""
    return cfg.two_branch and len(cfg.hidden) == 2


def _kernel(x_ref, w1, b1, w2, b2, ws1, bs1, wh1, bh1, ws2, bs2, wh2, bh2, send_ref, horizon_ref):
    def dense(x, w, b):
        return jnp.sum(x[:, None] * w[...], axis=0) + b[...]

    f = jnp.tanh(dense(x_ref[...], w1, b1))
    f = jnp.tanh(dense(f, w2, b2))
    send_ref[...] = dense(jnp.tanh(dense(f, ws1, bs1)), ws2, bs2)
    horizon_ref[...] = dense(jnp.tanh(dense(f, wh1, bh1)), wh2, bh2)


def padded_weights(params, cfg: rl.PolicyConfig, lead: int = 0) -> list[jax.Array]:
    """The network's twelve leaves in the kernel's order (trunk, then each branch's layers, weights
    before biases), each padded with zeros to powers of two; ``lead`` leading (stacking) axes kept."""
    trunk, send, horizon = params["trunk"], params["send"], params["horizon"]
    d, w_trunk, w_branch = _pow2(cfg.state_dim), _pow2(cfg.hidden[0]), _pow2(cfg.hidden[1])
    w_hidden = _pow2(cfg.branch_hidden)
    n_send, n_horizon = _pow2(cfg.num_joints), _pow2(cfg.num_joints * cfg.num_bins)
    shapes = [(d, w_trunk), (w_trunk,), (w_trunk, w_branch), (w_branch,), (w_branch, w_hidden), (w_hidden,),
              (w_branch, w_hidden), (w_hidden,), (w_hidden, n_send), (n_send,), (w_hidden, n_horizon), (n_horizon,)]
    leaves = [trunk[0]["w"], trunk[0]["b"], trunk[1]["w"], trunk[1]["b"], send[0]["w"], send[0]["b"],
              horizon[0]["w"], horizon[0]["b"], send[1]["w"], send[1]["b"], horizon[1]["w"], horizon[1]["b"]]
    return [_pad(a, a.shape[:lead] + s) for a, s in zip(leaves, shapes)]


def fused_logits(params, cfg: rl.PolicyConfig, state: jax.Array, interpret: bool = False):
    """One episode's ``state [state_dim]`` -> ``(send_logits [I], horizon_logits [I, NB])`` by the kernel;
    the same values as :func:`rl.policy_apply` (to float32 rounding). ``vmap`` it for a batch."""
    if not fits(cfg):
        raise ValueError(f"policy_kernel: needs the two-branch policy with two trunk layers, not {cfg}")
    if state.shape != (cfg.state_dim,):
        raise ValueError(f"policy_kernel: one state [{cfg.state_dim}] per call (vmap for more), got {state.shape}")
    d, n_send, n_horizon = _pow2(cfg.state_dim), _pow2(cfg.num_joints), _pow2(cfg.num_joints * cfg.num_bins)
    args = [_pad(state.astype(jnp.float32), (d,))] + padded_weights(params, cfg)
    out_shape = (jax.ShapeDtypeStruct((n_send,), jnp.float32), jax.ShapeDtypeStruct((n_horizon,), jnp.float32))
    # Triton's compiler params pick Pallas's Triton backend: Mosaic GPU, the default, refuses a vmapped kernel
    send_out, horizon_out = pl.pallas_call(_kernel, out_shape=out_shape, interpret=interpret,
                                           compiler_params=pl_triton.CompilerParams())(*args)
    send_logits = send_out[: cfg.num_joints]
    if cfg.trigger_index >= 0:
        u = state[cfg.trigger_index: cfg.trigger_index + cfg.num_joints]
        send_logits = cfg.sharpness * (u - send_logits)
    return send_logits, horizon_out[: cfg.num_joints * cfg.num_bins].reshape(cfg.num_joints, cfg.num_bins)


def policy_logits(params, cfg: rl.PolicyConfig, state: jax.Array):
    """The rollout's forward pass of one episode's ``state [state_dim]``: the kernel where it is
    :func:`enabled` and the network :func:`fits`, else :func:`rl.policy_apply`."""
    if enabled() and fits(cfg) and state.ndim == 1:
        return fused_logits(params, cfg, state)
    return rl.policy_apply(params, cfg, state)
