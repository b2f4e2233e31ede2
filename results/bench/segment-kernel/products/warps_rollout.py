"""experiments/profile_round.py with the segment kernel's warps a program set from SEG_WARPS (caches off)."""
import os, runpy, sys
os.environ["XSYS_JAX_CACHE"] = "off"
sys.path.insert(0, os.getcwd())
from xsys_jax.learn import segment_kernel
segment_kernel._WARPS = int(os.environ["SEG_WARPS"])
print("warps", segment_kernel._WARPS, flush=True)
sys.argv = ["experiments/profile_round.py"] + sys.argv[1:]
runpy.run_path("experiments/profile_round.py", run_name="__main__")
