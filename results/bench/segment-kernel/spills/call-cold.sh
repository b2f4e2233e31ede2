# Paper-scale linear training with the package's kernel (the tree) and with pieces.patch, each with an
# empty compilation-cache folder and then (RUNS="cold warm") filled, on one GPU in one call, from the
# repository root of a clean tree:
#   OUT=/tmp/spills RUNS="cold warm" bash results/bench/segment-kernel/spills/call-cold.sh
OUT=${OUT:-/tmp/spills}; D=results/bench/segment-kernel/spills
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH
T="--only training --scale paper --predictors linear:1"
cp xsys_jax/learn/segment_kernel.py /tmp/tree_segment_kernel.py
patch -p1 < $D/pieces.patch || exit 1
cp xsys_jax/learn/segment_kernel.py /tmp/pieces_segment_kernel.py
for v in tree pieces; do
  cp /tmp/${v}_segment_kernel.py xsys_jax/learn/segment_kernel.py
  for r in ${RUNS:-cold warm}; do
    XSYS_JAX_CACHE=/tmp/cache-$v python3 experiments/bench.py $T --out $OUT/training-$v-$r 2>&1 | grep "^training"
  done
done
cp /tmp/tree_segment_kernel.py xsys_jax/learn/segment_kernel.py
