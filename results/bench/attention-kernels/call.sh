# The attention pipeline's two kernels on one GPU, in two calls on one machine, from the repository root
# (wheels installed, and the kernels put back: git apply results/bench/attention-kernels/attention-kernels.patch):
#   OUT=... bash results/bench/attention-kernels/call.sh first    # A/Bs; cold training with the winner
#   OUT=... bash results/bench/attention-kernels/call.sh second   # training with the cache filled, the scaling row,
#                                                                 # the rollout's profile with the kernels
# first: kernels_ab.py (each kernel alone at 880 windows against XLA, 1-8 warps; each kernel's fastest warp
# count is kept in /tmp/warps-* and written into this copy of its module) and pipe_ab.py (the attention
# pipeline at 880 episodes x 2,500 slots: xla, forecast, means, both); /tmp/kernels-winner keeps
# the fastest pipeline variant, and unless it is xla, paper-scale training at predict_every 10 runs with
# those kernels on (experiments/bench.py --kernel) and an empty compilation cache (/tmp/xc).
A=results/bench/attention-kernels
[ -f xsys_jax/system/window_kernel.py ] || { echo "the kernels are not in this tree: git apply $A/attention-kernels.patch" >&2; exit 2; }
mkdir -p $OUT
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH
warps() {  # each kernel's warp count from the first call's kernels_ab.py, in this copy of the tree
  sed -i "s/^_WARPS = 4 /_WARPS = $(cat /tmp/warps-means 2>/dev/null || echo 4) /" xsys_jax/system/window_kernel.py
  sed -i "s/^_WARPS = 4 /_WARPS = $(cat /tmp/warps-forecast 2>/dev/null || echo 4) /" xsys_jax/predictor/forecast_kernel.py
  grep -h "^_WARPS" xsys_jax/system/window_kernel.py xsys_jax/predictor/forecast_kernel.py
}
flags() {  # the winner's kernels as experiments/bench.py flags
  case "$(cat /tmp/kernels-winner)" in forecast) echo --kernel forecast=on;; means) echo --kernel means=on;;
    both) echo --kernel forecast=on --kernel means=on;; esac
}
train() {
  left=$(( ${DEADLINE:-560} - SECONDS )); [ $left -lt 150 ] && { echo "no time for training $1"; return; }
  XSYS_JAX_CACHE=/tmp/xc timeout $left python3 experiments/bench.py $(flags) learn.calibrate_episodes=0 learn.select_confirm=0 \
    --only training --scale paper --predictors attention:10 --time-limit $(( left - 90 )) --out /tmp/train-$1 2>&1 \
    | grep -v "^training \|it/s\]" | tail -12
  cp /tmp/train-$1/training-gpu.json $OUT/training-gpu-$(cat /tmp/kernels-winner)-$1.json
  echo "[$SECONDS s] training $1 done"
}
if [ "$1" = first ]; then
  XSYS_JAX_CACHE=off timeout 150 python3 $A/kernels_ab.py --out $OUT/kernels-ab-gpu-880.json 2>&1 | grep -v "^W\|^I0\|^E0" | tail -16
  echo "[$SECONDS s] kernels_ab done"
  for k in means forecast; do  # each kernel's fastest warp count, kept for the second call
    python3 -c "import json;r=[x for x in json.load(open('$OUT/kernels-ab-gpu-880.json'))['$k'] if x['variant']!='xla']
print(min(r,key=lambda x:x['median_ms'])['variant'].split('-w')[1])" > /tmp/warps-$k 2>/dev/null || echo 4 > /tmp/warps-$k
  done
  warps
  XSYS_JAX_CACHE=off timeout 260 python3 $A/pipe_ab.py --episodes 880 --slots 2500 --calls 5 \
    --out $OUT/pipe-ab-gpu-880.json 2>&1 | grep -v "^W\|^I0\|^E0" | tail -10
  python3 -c "import json;r=json.load(open('$OUT/pipe-ab-gpu-880.json'))['rows'];print(min(r,key=lambda x:x['median_s'])['variant'])" > /tmp/kernels-winner 2>/dev/null || echo xla > /tmp/kernels-winner
  echo "[$SECONDS s] winner: $(cat /tmp/kernels-winner)"
  [ "$(cat /tmp/kernels-winner)" = xla ] || train cold
else
  [ "$(cat /tmp/kernels-winner 2>/dev/null)" = xla ] && { echo "no kernel won the first call"; exit 0; }
  [ -f /tmp/kernels-winner ] || { echo "run 'first' on this machine before"; exit 0; }
  warps
  train warm
  left=$(( ${DEADLINE:-560} - SECONDS ))
  [ $left -ge 100 ] && XSYS_JAX_CACHE=off timeout $left python3 experiments/bench.py $(flags) --only scaling --batches 4096 --slots 2500 \
    --predictors attention:10 --attention-max-batch 4096 --out /tmp/scaling 2>&1 | tail -4
  cp /tmp/scaling/pipeline-scaling-gpu.json $OUT/pipeline-scaling-gpu-attention-4096-$(cat /tmp/kernels-winner).json 2>/dev/null
  left=$(( ${DEADLINE:-560} - SECONDS ))
  [ $left -ge 120 ] && timeout $left python3 experiments/profile_round.py $(flags) system.episode_ms=4000 \
    learn.predictor=attention system.predict_every=10 --programs rollout --out /tmp/profile 2>&1 | tail -4
  cp /tmp/profile/profile.md $OUT/rollout-profile-gpu-kernels.md 2>/dev/null
  cp /tmp/profile/profile.json $OUT/rollout-profile-gpu-kernels.json 2>/dev/null
fi
echo "[$SECONDS s] end"
