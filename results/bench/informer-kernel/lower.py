"""The kernel lowered for CUDA on this machine (no GPU needed), and the products it and XLA's forward
pass compute, counted from their shapes.

    python results/bench/informer-kernel/lower.py [N]      # default 800 windows

Prints, for ``informer.forward_tokens``'s program and for the kernel as one kernel and as a kernel a
layer (float32, TF32 and bfloat16 products), per window the multiply-add FLOPs (2 per multiply-add) of
every ``dot_general`` (in the kernels' bodies, and beside them in XLA's program), and the time they take for ``N`` windows of the shipped
model at an H100's dense rate for their format; for the kernels, the count of Triton custom calls
(``__gpu$xla.gpu.triton``) in the module that ``jax.jit(kernel.forward_tokens)`` lowers to for CUDA.
"""

import math
import os
import sys

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import kernel as K  # noqa: E402

from xsys_jax.predictor import informer  # noqa: E402

CHECKPOINT = os.path.join(os.path.dirname(informer.__file__), "..", "data", "predictor.npz")
F32_FLOPS = 67e12  # an H100 SXM's float32 rate without tensor cores


def dot_flops(jaxpr, trips=None) -> int:
    """``2 * prod(result) * prod(contracted)`` summed over the ``dot_general`` equations of ``jaxpr`` and
    of the jaxprs inside it (a loop's body once per trip: ``scan`` by its length, ``while`` by
    ``trips[id]`` or 1)."""
    total = 0
    for e in jaxpr.eqns:
        if e.primitive.name == "dot_general":
            lhs = e.invars[0].aval.shape
            (contract, _), _ = e.params["dimension_numbers"]
            total += 2 * math.prod(e.outvars[0].aval.shape) * math.prod(lhs[d] for d in contract)
        times = e.params["length"] if e.primitive.name == "scan" else 1
        for p in e.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    total += times * dot_flops(inner, trips)
    return total


PEAKS = {"float32": F32_FLOPS, "tf32": 495e12, "bf16": 990e12}  # an H100 SXM's dense rates
VARIANTS = {"one kernel, float32": dict(), "a kernel a layer, float32": dict(stages=True),
            "a kernel a layer, tf32": dict(stages=True, products="tf32"),
            "a kernel a layer, bf16": dict(stages=True, products="bf16")}


def main(argv) -> int:
    n = int(argv[0]) if argv else 800
    params, cfg, _, _ = informer.load(CHECKPOINT)
    k_e = len(informer.EXPERTS) if cfg.baseline == "mixture" else 0
    tok = jax.ShapeDtypeStruct((n, cfg.input_tokens, cfg.num_joints), jnp.float32)
    ex = jax.ShapeDtypeStruct((n, cfg.output_tokens, cfg.num_joints * k_e), jnp.float32) if k_e else None
    one_tok = jax.ShapeDtypeStruct((1,) + tok.shape[1:], jnp.float32)
    one_ex = jax.ShapeDtypeStruct((1,) + ex.shape[1:], jnp.float32) if ex is not None else None
    model = jax.make_jaxpr(lambda p, t, e: informer.forward_tokens(p, cfg, t, e))(params, one_tok, one_ex).jaxpr
    model_flops = dot_flops(model)
    print(f"informer.forward_tokens: {model_flops / 1e6:.1f} MFLOP a window in products; for {n} windows "
          f"{model_flops * n / 1e9:.1f} GFLOP, {model_flops * n / F32_FLOPS * 1e3:.3f} ms at 67 TFLOP/s")
    for label, kw in VARIANTS.items():
        f = jax.jit(lambda p, t, e, kw=kw: K.forward_tokens(p, cfg, t, e, **kw))
        text = f.trace(params, tok, ex).lower(lowering_platforms=("cuda",)).as_text()
        outer = jax.make_jaxpr(lambda p, t, e, kw=kw: K.forward_tokens(p, cfg, t, e, **kw))(params, one_tok, one_ex).jaxpr
        bodies = [e.params["jaxpr"] for e in outer.eqns if e.primitive.name == "pallas_call"]
        flops = sum(dot_flops(b) for b in bodies)
        xla = dot_flops(outer) - flops  # the products outside the kernels (the distilling layer's, by XLA)
        products = sum(1 for b in bodies for e in b.eqns if e.primitive.name == "dot_general")
        peak = PEAKS[kw.get("products", "float32")]
        print(f"{label}: {text.count('__gpu$xla.gpu.triton')} Triton custom call(s) for {n} windows; "
              f"{sum(len(b.eqns) for b in bodies)} equations at the bodies' top level, {products} products there; "
              f"{flops / 1e6:.1f} MFLOP a window in the kernels' products (padding and one-hot products included), "
              f"{flops * n / peak * 1e3:.3f} ms for {n} windows at {peak / 1e12:.0f} TFLOP/s; "
              f"{xla / 1e6:.1f} MFLOP a window in XLA's (in the same format), {xla * n / peak * 1e3:.3f} ms; "
              f"in all {(flops + xla) / 1e6:.1f} MFLOP, {(flops + xla) * n / peak * 1e3:.3f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
