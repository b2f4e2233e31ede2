"""`experiments/bench.py` with `segment_kernel.MAX_CHUNK_BYTES` set to argv[1] GiB, the compilation and
program caches off (the programs' cache key does not see the constant). Run from the repository root:
    python results/bench/gumbel-in-kernel/chunk-budget/chunkbytes.py 8 --only scaling ..."""
import os, runpy, sys
os.environ["XSYS_JAX_CACHE"] = "off"
sys.path.insert(0, os.getcwd())
from xsys_jax.learn import segment_kernel
segment_kernel.MAX_CHUNK_BYTES = int(float(sys.argv[1]) * (1 << 30))
print("MAX_CHUNK_BYTES", segment_kernel.MAX_CHUNK_BYTES, flush=True)
sys.argv = ["experiments/bench.py"] + sys.argv[2:]
runpy.run_path("experiments/bench.py", run_name="__main__")
