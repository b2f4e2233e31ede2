# The chain's entries in XLA's fusions (xla), through an optimization barrier before they are stacked
# (barrier) and in a Pallas kernel (kernel), on one GPU in one call. Ran at 4a75dac with modes.patch
# applied (its switch KIN_MODE), from the repository root:  OUT=/tmp/kin bash results/bench/around-kernel/call-modes.sh
OUT=${OUT:-/tmp/kin}; D=results/bench/around-kernel; mkdir -p $OUT
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH
for e in 16384 4096; do
  PROGRAMS=kinematics python3 $D/kin_ab.py $OUT/modes-$e-gpu.json $e xla=package:xla barrier=package:barrier kernel=package:kernel 2>&1 | grep -v "^timed"
done
best=$(python3 -c "
import json; m=json.load(open('$OUT/modes-16384-gpu.json'))['median_s']; print(min(['barrier','kernel'], key=lambda k: m[k+' kinematics']))")
echo "best: $best"
for v in xla $best; do
  KIN_MODE=$v XSYS_JAX_CACHE=off python3 experiments/bench.py --only scaling --batches 4096 16384 --slots 2500 \
    --predictors linear:1 --out /tmp/scaling-$v 2>&1 | grep "slots/s"
  cp /tmp/scaling-$v/pipeline-scaling-gpu.json $OUT/pipeline-scaling-gpu-$v.json
done
