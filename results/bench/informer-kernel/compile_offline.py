"""The kernel's Triton IR compiled for an H100 (``sm_90a``) without a GPU: its shared memory, registers and
spills. Two steps, each in its own Python:

    python results/bench/informer-kernel/compile_offline.py dump OUT.ttir [BLOCK_ROWS] [stages] [tf32|bf16]  # this project's JAX
    TRITON_PY compile_offline.py compile IN.ttir WARPS OUT_PREFIX                       # Python with `triton`
    TRITON_PY compile_offline.py ptxas OUT_PREFIX.ptx                                   # ptxas alone, twice

``dump`` writes the Triton IR that Pallas emits for ``kernel.forward_tokens`` on 800 windows of the
shipped model (the module of the Triton custom call, without locations); with ``stages``, the kernel per
layer (``stages=True``): one module a stage, ``OUT-1.ttir``, ``OUT-2.ttir``...; ``tf32`` or ``bf16``: the
products in that format (``products=``). ``compile`` compiles it with
the ``triton`` package (``num_stages=1``), writes ``OUT_PREFIX.ptx`` and ``.cubin`` and prints the shared
memory and the registers and stack a thread (``cuobjdump --dump-resource-usage``, bundled with
``triton``). ``ptxas`` assembles that PTX again with the bundled ``ptxas`` for ``sm_90a``, at its default
options and with the ``--regAllocOptLevel=2`` that Triton adds, and prints ``ptxas -v``'s registers, stack
frame and spill bytes for each. This is PyPI's Triton and its ``ptxas``, not the Triton inside jaxlib
that a GPU run uses.
"""

import os
import subprocess
import sys
import time


def triton_modules(lower_for_cuda) -> list[str]:
    """The Triton IR of each Pallas call that ``lower_for_cuda()`` lowers, as text without locations."""
    from jax._src.pallas.triton import pallas_call_registration as registration

    modules = []
    lower = registration.lowering.lower_jaxpr_to_triton_module

    def keep(*args, **kwargs):
        result = lower(*args, **kwargs)
        modules.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    registration.lowering.lower_jaxpr_to_triton_module = keep
    try:
        lower_for_cuda()
    finally:
        registration.lowering.lower_jaxpr_to_triton_module = lower
    return modules


def dump(path: str, block_rows: int, stages: bool = False, products: str = "float32") -> None:
    import jax
    import jax.numpy as jnp

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import kernel as K
    from xsys_jax.predictor import informer

    params, cfg, _, _ = informer.load(os.path.join(os.path.dirname(informer.__file__), "..", "data", "predictor.npz"))
    tok = jax.ShapeDtypeStruct((800, cfg.input_tokens, cfg.num_joints), jnp.float32)
    ex = jax.ShapeDtypeStruct((800, cfg.output_tokens, cfg.num_joints * len(informer.EXPERTS)), jnp.float32)
    f = jax.jit(lambda p, t, e: K.forward_tokens(p, cfg, t, e, block_rows=block_rows, stages=stages,
                                                         products=products))
    modules = triton_modules(lambda: f.trace(params, tok, ex).lower(lowering_platforms=("cuda",)))
    stem, ext = os.path.splitext(path)
    for k, module in enumerate(modules):
        name = f"{stem}-{k + 1}{ext}" if stages else path
        with open(name, "w") as out:
            out.write(module)
        print(f"{name}: {len(module)} characters")


def compile_(path: str, warps: int, prefix: str) -> None:
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import compile as triton_compile

    t0 = time.perf_counter()
    k = triton_compile(path, target=GPUTarget("cuda", 90, 32), options=dict(num_warps=warps, num_stages=1))
    seconds = time.perf_counter() - t0
    with open(prefix + ".ptx", "w") as f:
        f.write(k.asm["ptx"])
    with open(prefix + ".cubin", "wb") as f:
        f.write(k.asm["cubin"])
    tool = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "cuobjdump")
    usage = subprocess.run([tool, "--dump-resource-usage", prefix + ".cubin"], capture_output=True, text=True).stdout
    line = next((u.strip() for u in usage.splitlines() if "REG:" in u), usage.strip())
    print(f"triton {triton.__version__}, {warps} warps: shared memory {k.metadata.shared} B, compiled in "
          f"{seconds:.0f} s; {line}")


def ptxas(path: str) -> None:
    import triton

    tool = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "ptxas-blackwell")
    for extra in ([], ["--regAllocOptLevel=2"]):
        t0 = time.perf_counter()
        log = subprocess.run([tool, "-arch=sm_90a", "-v", *extra, path, "-o", os.devnull],
                             capture_output=True, text=True).stderr
        lines = [u.strip() for u in log.splitlines() if "spill" in u or "registers" in u]
        print(f"ptxas {' '.join(extra) or '(default options)'}, {time.perf_counter() - t0:.0f} s: " + "; ".join(lines))


if __name__ == "__main__":
    if sys.argv[1] == "dump":
        dump(sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 64, "stages" in sys.argv[4:],
             next((a for a in sys.argv[4:] if a in ("tf32", "bf16")), "float32"))
    elif sys.argv[1] == "ptxas":
        ptxas(sys.argv[2])
    else:
        compile_(sys.argv[2], int(sys.argv[3]), sys.argv[4])
