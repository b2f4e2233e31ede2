# The chain's kinematics entry by entry (the package, entries.patch applied) against the tree before it
# (its 4 x 4 products, made here by reversing the patch), on one GPU in one call, from the repository root:
#   OUT=/tmp/kin bash results/bench/around-kernel/call-kin.sh   (ran at 4a75dac^ with entries.patch applied, i.e. 4a75dac)
OUT=${OUT:-/tmp/kin}; D=results/bench/around-kernel; mkdir -p $OUT
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH
patch -R -p1 -o /tmp/kinematics_tree.py xsys_jax/system/kinematics.py < $D/entries.patch || exit 1
for e in ${EPISODES:-16384 4096 10x80}; do
  python3 $D/kin_ab.py $OUT/kin-ab-$e-gpu.json $e tree=/tmp/kinematics_tree.py entries=package 2>&1 | grep -v "^timed"
done
cp xsys_jax/system/kinematics.py /tmp/entries_kinematics.py
for v in tree entries; do
  [ $v = tree ] && cp /tmp/kinematics_tree.py xsys_jax/system/kinematics.py || cp /tmp/entries_kinematics.py xsys_jax/system/kinematics.py
  XSYS_JAX_CACHE=off python3 experiments/bench.py --only scaling --batches 4096 16384 --slots 2500 \
    --predictors linear:1 --out /tmp/scaling-$v 2>&1 | grep "slots/s"
  cp /tmp/scaling-$v/pipeline-scaling-gpu.json $OUT/pipeline-scaling-gpu-$v.json
done
cp /tmp/entries_kinematics.py xsys_jax/system/kinematics.py
