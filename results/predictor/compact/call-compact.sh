# The compact checkpoint on one GPU in one call, from the repository root (wheels installed):
#   git show d37c697:xsys_jax/data/predictor.npz > results/predictor/compact/previous.npz
#   python results/predictor/compact/train_compact.py t20-d32 /tmp/t20 && cp /tmp/t20/predictor.npz results/predictor/compact/t20-d32.npz
#   OUT=/tmp/compact bash results/predictor/compact/call-compact.sh   (DEADLINE=S: seconds it may take; APPLY_WINDOWS)
# 1. informer.apply by XLA for the previous, t20-d32 and the shipped checkpoint, side by side;
# 2. paper-scale C-PPO with attention at predict_every 10 (the shipped checkpoint), all rounds, with an
#    empty compilation cache, then again with the cache it filled (as far as the call allows);
# 3. if time is left, the pipeline with attention at predict_every 10 at 4,096 episodes.
OUT=${OUT:-/tmp/compact}; D=results/predictor/compact; mkdir -p $OUT
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH XSYS_JAX_CACHE=/tmp/xc
python3 $D/apply_gpu.py --out $OUT/apply-gpu.json $D/previous.npz $D/t20-d32.npz xsys_jax/data/predictor.npz --windows ${APPLY_WINDOWS:-800 4096}
for run in cold warm; do
  left=$(( ${DEADLINE:-560} - SECONDS )); [ $left -lt 150 ] && break
  timeout $left python3 experiments/bench.py learn.calibrate_episodes=0 learn.select_confirm=0 --only training \
    --scale paper --predictors attention:10 --time-limit $(( left - 90 )) --out /tmp/train-$run 2>&1 \
    | grep -v "^training \|it/s\]" | tail -12
  cp /tmp/train-$run/training-gpu.json $OUT/training-gpu-$run.json
  echo "[$SECONDS s] training $run done"
done
left=$(( ${DEADLINE:-560} - SECONDS ))
[ $left -ge 100 ] && timeout $left python3 experiments/bench.py --only scaling --batches 4096 --slots 2500 \
  --predictors attention:10 --attention-max-batch 4096 --out $OUT/scaling 2>&1 | tail -4
echo "[$SECONDS s] end"
