# The segment kernel reading its inputs and writing its outputs in the slot scan's [L, E, ...] layout
# (the working tree, with layout.patch applied) against the chunks transposed to [E, L, ...] (HEAD):
# the kernel's GPU tests, then the linear pipeline. From the repository root, on a GPU:
#   patch -p1 < results/bench/segment-kernel/layout/layout.patch && bash results/bench/segment-kernel/layout/call.sh
export PYTHONPATH=$PWD; OUT=${OUT:-/tmp/layout}
export PYTHONUNBUFFERED=1 XSYS_JAX_CACHE=off JAX_DEFAULT_MATMUL_PRECISION=highest
timeout 150 python3 -m pytest -q -p no:cacheprovider tests/test_segment_kernel.py -k "equals_the_slot_scan or segments_equal or in_chunks" 2>&1 | tail -3
echo "tests $SECONDS s"
unset JAX_DEFAULT_MATMUL_PRECISION
mkdir -p /tmp/old && git archive HEAD | tar -x -C /tmp/old
S="--only scaling --batches 4096 16384 --slots 2500 --predictors linear:1"
keep() { grep -E "scaling .*slots/s|rror" | sed "s/^/$1: /"; }
timeout 130 python3 experiments/bench.py $S --out $OUT/new 2>&1 | keep new
echo "new $SECONDS s"
(cd /tmp/old && PYTHONPATH=/tmp/old timeout 130 python3 experiments/bench.py $S --out $OUT/old 2>&1 | keep old)
echo "old $SECONDS s"
