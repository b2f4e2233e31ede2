# Paper-scale linear training with the tree's kernel (before adc8c60) and the kept one, each with an empty
# compilation-cache folder and then filled, on one GPU in one call, from the repository root:
#   git show adc8c60~1:xsys_jax/learn/segment_kernel.py > tree_segment_kernel.py
#   OUT=/tmp/spills RUNS="cold warm" bash results/bench/segment-kernel/spills/call-cold.sh
OUT=${OUT:-/tmp/spills}
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH
T="--only training --scale paper --predictors linear:1"
cp xsys_jax/learn/segment_kernel.py /tmp/kept_segment_kernel.py
cp tree_segment_kernel.py /tmp/tree_segment_kernel.py || exit 1
for v in tree kept; do
  cp /tmp/${v}_segment_kernel.py xsys_jax/learn/segment_kernel.py
  for r in ${RUNS:-cold warm}; do
    XSYS_JAX_CACHE=/tmp/cache-$v python3 experiments/bench.py $T --out $OUT/training-$v-$r 2>&1 | grep "^training"
  done
done
cp /tmp/kept_segment_kernel.py xsys_jax/learn/segment_kernel.py
