"""The segment kernel's rollout lowered for CUDA on a CPU machine (tests/test_segment_kernel.py's setup):
prints the Triton calls and the transposes left in the StableHLO, alone and under a seed vmap, and each
transpose.  python results/bench/segment-kernel/layout/lower_cuda.py"""
import sys, jax, jax.numpy as jnp
sys.path.insert(0, "tests")
import test_segment_kernel as T
from xsys_jax.learn import segment_kernel, cppo, policy as pol
cfg, learner, ep, q, policy, other = T._setup()
acts, which, q0s, carry, inputs = T._slots(learner, ep, q, (policy, other), (False, True))
x = inputs[0]
f = jax.jit(lambda c, x: segment_kernel.scan(learner, ep, acts, which, q0s, c, x, interpret=False))
# and under a seed vmap, as training runs it
g = jax.jit(jax.vmap(lambda c, x: segment_kernel.scan(learner, ep, acts, which, q0s, c, x, interpret=False)))
for name, fn, args in (("plain", f, (carry, x)), ("seeds", g, jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), (carry, x)))):
    text = fn.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    print(name, "triton calls:", text.count("__gpu$xla.gpu.triton"), "transposes:", text.count("stablehlo.transpose"))
import re
text = f.trace(carry, x).lower(lowering_platforms=("cuda",)).as_text()
for line in text.splitlines():
    if "stablehlo.transpose" in line:
        print(line.strip()[:200])
