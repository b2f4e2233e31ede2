"""Both kernels compiled for an H100 (sm_90a) without a GPU: registers, spills, shared memory and PTX
instruction counts per program, at 1, 2, 4 and 8 warps.

    python results/bench/attention-kernels/ptxas_stats.py --out FILE

Needs JAX >= 0.11 (an abstract GPU device stands in for the card while the kernels are lowered) and the
``triton`` package (its compiler and ``ptxas``), neither a dependency of the project: a Python 3.12
virtual environment with ``jax==0.11.2 jaxlib==0.11.2 numpy pytest triton`` and the repository on the
path. Each kernel is lowered as the pipeline batches it (7 episodes; the shipped model's layout), its
Triton IR is taken from Pallas's lowering, compiled by ``triton.compile`` for ``cuda`` capability 90, and
its PTX assembled by ``ptxas -v`` (the PTX version lowered to what the bundled ``ptxas`` reads). This is
PyPI's Triton, not the one inside jaxlib that a GPU run uses (``../informer-kernel/compile_offline.py``
does the same for that folder's kernel).
Instruction counts are of the PTX's lines, by opcode: per thread, straight-line, so a proxy for work.
"""

import argparse
import collections
import datetime
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "results" / "bench" / "informer-kernel"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import triton  # noqa: E402
from jax.sharding import AbstractDevice, AbstractMesh  # noqa: E402
from triton.backends.compiler import GPUTarget  # noqa: E402

import compile_offline  # noqa: E402  (the Triton IR of a lowering)
from test_pipeline import _random_rings  # noqa: E402
from xsys_jax.predictor import forecast_kernel as fk, informer, load  # noqa: E402
from xsys_jax.system import window_kernel as wk  # noqa: E402

H100 = AbstractDevice(device_kind="NVIDIA H100 80GB HBM3", num_cores=132, platform="gpu")


def triton_ir() -> dict[str, str]:
    """The two kernels' Triton IR (text), lowered for the abstract H100."""
    params, cfg, norm, _ = informer.load(str(ROOT / "xsys_jax" / load.DEFAULT_CHECKPOINT))
    hist, rec, init = _random_rings(np.random.default_rng(0), 7, cfg.num_joints, cfg.w_p, 2 * cfg.w_p)
    points = informer.input_points(cfg)
    means = jax.jit(jax.vmap(lambda h, r, q: wk.window_means(h, r, jnp.int32(2 * cfg.w_p), cfg.w_p, q,
                                                              cfg.token_slots, points, interpret=False)))
    ops = fk.operands(params, cfg, norm)
    forecast = jax.jit(lambda m, v: fk.forecast(ops, cfg, m, v, interpret=False))
    mesh = AbstractMesh((1,), ("x",), axis_types=(jax.sharding.AxisType.Auto,), abstract_device=H100)

    def lower():
        with jax.sharding.use_abstract_mesh(mesh):
            means.trace(hist, rec, init).lower(lowering_platforms=("cuda",))
            forecast.trace(jnp.zeros((7, cfg.input_tokens, cfg.num_joints)),
                           jnp.zeros((7, len(points), cfg.num_joints))).lower(lowering_platforms=("cuda",))

    return dict(zip(("means", "forecast"), compile_offline.triton_modules(lower), strict=True))


def stats(ir: str, warps: int, tmp: Path) -> dict:
    (tmp / "k.ttir").write_text(ir)
    kernel = triton.compile(str(tmp / "k.ttir"), target=GPUTarget("cuda", 90, 32), options={"num_warps": warps})
    ptx = re.sub(r"^\.version \d+\.\d+", ".version 8.8", kernel.asm["ptx"], flags=re.M)
    (tmp / "k.ptx").write_text(ptx)
    ptxas = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "ptxas"
    out = subprocess.run([str(ptxas), "-v", "--gpu-name=sm_90a", str(tmp / "k.ptx"), "-o", str(tmp / "k.cubin")],
                         capture_output=True, text=True, check=True).stderr
    number = lambda pattern: int(m.group(1)) if (m := re.search(pattern, out)) else 0  # noqa: E731
    ops = collections.Counter()
    for line in ptx.splitlines():
        line = line.strip()
        if not line or line.startswith(("//", ".", "{", "}", "$")) or line.endswith(":"):
            continue
        ops[re.split(r"[\s;.]", re.sub(r"^@!?%p\d+\s+", "", line))[0]] += 1
    return dict(warps=warps, registers=number(r"Used (\d+) registers"), spill_stores_bytes=number(r"(\d+) bytes spill stores"),
                spill_loads_bytes=number(r"(\d+) bytes spill loads"), shared_bytes=kernel.metadata.shared,
                ptx_instructions=sum(ops.values()), top_opcodes=dict(ops.most_common(12)))


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, ir in triton_ir().items():
            for warps in (1, 2, 4, 8):
                rows.append(dict(kernel=name, **stats(ir, warps, Path(tmp))))
                r = rows[-1]
                print(f"{name:>8} {warps} warps: {r['registers']} registers, spills {r['spill_stores_bytes']} B, "
                      f"shared {r['shared_bytes']} B, {r['ptx_instructions']} PTX instructions", flush=True)
    doc = dict(command="python results/bench/attention-kernels/ptxas_stats.py " + " ".join(argv),
               device="none: compiled for sm_90a (H100) on the CPU", jax_version=jax.__version__,
               triton_version=triton.__version__, matmul_precision=jax.config.jax_default_matmul_precision,
               date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), rows=rows)
    Path(a.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
