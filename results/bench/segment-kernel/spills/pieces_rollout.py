"""The A/B of ``ab-16384-gpu.json`` and ``ab-800-gpu.json`` (made before adc8c60, the tree's kernel against
the pieces of ``pieces.patch``), now by ``kernel_ab.py``:

    git show HEAD:xsys_jax/learn/segment_kernel.py > /tmp/tree_segment_kernel.py
    patch -p1 < results/bench/segment-kernel/spills/pieces.patch
    python results/bench/segment-kernel/spills/pieces_rollout.py OUT.json /tmp/tree_segment_kernel.py 16384 32

is ``kernel_ab.py OUT.json 16384 tree=/tmp/tree_segment_kernel.py pieces32=32`` (its JSON's
``same_outputs_as_first`` was then ``same_outputs_as_tree``).
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from kernel_ab import main  # noqa: E402

main(sys.argv[1], sys.argv[3], {"tree": sys.argv[2], **{f"pieces{p}": p for p in sys.argv[4:]}})
