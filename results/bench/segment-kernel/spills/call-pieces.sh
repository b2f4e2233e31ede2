# The horizon head's logits in 32-column products (pieces.patch) against the tree, on a GPU, one call.
# From the repository root of a clean tree (the patch is applied here, to this copy):
#   OUT=/tmp/spills bash results/bench/segment-kernel/spills/call-pieces.sh
# 1. the rollout A/B in one process at 1 x 16,384 and 10 x 80 episodes (pieces_rollout.py);
# 2. only if the pieces are faster at both: the linear pipeline's scaling rows for the tree and for the
#    pieces, then paper-scale linear training with the pieces, cache folder empty and then filled.
OUT=${OUT:-/tmp/spills}; D=results/bench/segment-kernel/spills
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH
mkdir -p $OUT
git show HEAD:xsys_jax/learn/segment_kernel.py > /tmp/tree_segment_kernel.py
patch -p1 < $D/pieces.patch || exit 1
python3 $D/pieces_rollout.py $OUT/ab-16384.json /tmp/tree_segment_kernel.py 16384 32 || exit 1
python3 $D/pieces_rollout.py $OUT/ab-800.json /tmp/tree_segment_kernel.py 10x80 32 || exit 1
python3 - $OUT <<'PY' || { echo "the pieces are not faster at both sizes: nothing more to run"; exit 0; }
import json, sys
m = [json.load(open(f"{sys.argv[1]}/ab-{n}.json"))["median_s"] for n in (16384, 800)]
print("pieces / tree:", [round(x["pieces32"] / x["tree"], 3) for x in m])
sys.exit(0 if all(x["pieces32"] < x["tree"] for x in m) else 1)
PY
S="--only scaling --batches 4096 16384 --slots 2500 --predictors linear:1"
python3 experiments/bench.py $S --out $OUT/scaling-pieces 2>&1 | tail -4
cp /tmp/tree_segment_kernel.py xsys_jax/learn/segment_kernel.py
python3 experiments/bench.py $S --out $OUT/scaling-tree 2>&1 | tail -4
patch -p1 < $D/pieces.patch
T="--only training --scale paper --predictors linear:1"
XSYS_JAX_CACHE=/tmp/xsys-cache python3 experiments/bench.py $T --out $OUT/training-cold 2>&1 | tail -3
XSYS_JAX_CACHE=/tmp/xsys-cache python3 experiments/bench.py $T --out $OUT/training-warm 2>&1 | tail -3
