"""The segment kernel's Triton IR, lowered for CUDA on a CPU machine (tests/test_segment_kernel.py's
setup with the shipped network's shape: 64 hidden units, 50 horizon bins), written to OUT.ttir for
informer-kernel/compile_offline.py's ``compile`` step.

    python results/bench/segment-kernel/spills/dump.py OUT.ttir
"""
import os
import sys

import jax

sys.path.insert(0, "tests")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "informer-kernel"))
import test_segment_kernel as T  # noqa: E402
from compile_offline import triton_modules  # noqa: E402
from xsys_jax.learn import segment_kernel  # noqa: E402

cfg, learner, ep, q, policy, other = T._setup(T.KERNEL + ["learn.horizon_bins=50", "learn.hidden=64"])
acts, which, q0s, carry, inputs = T._slots(learner, ep, q, (policy, other), (False, True))
f = jax.jit(lambda c, x: segment_kernel.scan(learner, ep, acts, which, q0s, c, x, interpret=False))
modules = triton_modules(lambda: f.trace(carry, inputs[0]).lower(lowering_platforms=("cuda",)))
with open(sys.argv[1], "w") as out:
    out.write(modules[-1])
print(f"{sys.argv[1]}: {len(modules)} modules, the last {len(modules[-1])} characters")
