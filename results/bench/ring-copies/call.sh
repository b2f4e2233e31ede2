# The ring's copies on one GPU, as run on 75d73ef's tree (record-barrier.patch is in reconstruction.record since), in two calls on one machine:
#   OUT=... bash results/bench/ring-copies/call.sh first    # A/Bs, the winner applied, profile, cold training
#   OUT=... bash results/bench/ring-copies/call.sh second   # training with the cache filled, the scaling row
# first: ring_ab.py (record as it is, `barrier`, `after`), window-fill-scan/fill_ab.py; if `after` is the
# fastest, record-barrier.patch is applied (the barrier in reconstruction.record) and /tmp/ring-winner
# says so for the second call; then the attention rollout's profile and paper-scale training at
# predict_every 10 with an empty compilation cache (/tmp/xc).
R=results/bench/ring-copies; mkdir -p $OUT
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH
train() {
  left=$(( ${DEADLINE:-560} - SECONDS )); [ $left -lt 150 ] && { echo "no time for training $1"; return; }
  XSYS_JAX_CACHE=/tmp/xc timeout $left python3 experiments/bench.py learn.calibrate_episodes=0 learn.select_confirm=0 \
    --only training --scale paper --predictors attention:10 --time-limit $(( left - 90 )) --out /tmp/train-$1 2>&1 \
    | grep -v "^training \|it/s\]" | tail -12
  cp /tmp/train-$1/training-gpu.json $OUT/training-gpu-$1.json
  echo "[$SECONDS s] training $1 done"
}
if [ "$1" = first ]; then
  XSYS_JAX_CACHE=off timeout 200 python3 $R/ring_ab.py --out $OUT/ring-ab-gpu.json 2>&1 | tail -8
  echo "[$SECONDS s] ring_ab done"
  timeout 120 python3 results/bench/window-fill-scan/fill_ab.py --out $OUT/fill-ab-gpu.json 2>&1 | tail -10
  echo "[$SECONDS s] fill_ab done"
  python3 -c "import json;r=json.load(open('$OUT/ring-ab-gpu.json'))['rows'];print(min(r,key=lambda x:x['median_s'])['variant'])" > /tmp/ring-winner 2>/dev/null || echo record > /tmp/ring-winner
  echo "winner: $(cat /tmp/ring-winner)"
  [ "$(cat /tmp/ring-winner)" = after ] && patch -p1 < $R/record-barrier.patch
  timeout 150 python3 experiments/profile_round.py system.episode_ms=4000 learn.predictor=attention system.predict_every=10 \
    --programs rollout --out /tmp/profile 2>&1 | tail -4
  cp /tmp/profile/profile.md $OUT/rollout-profile-gpu.md; cp /tmp/profile/profile.json $OUT/rollout-profile-gpu.json
  echo "[$SECONDS s] profile done"
  train cold
else
  [ "$(cat /tmp/ring-winner 2>/dev/null)" = after ] && patch -p1 < $R/record-barrier.patch
  train warm
  left=$(( ${DEADLINE:-560} - SECONDS ))
  [ $left -ge 100 ] && timeout $left python3 experiments/bench.py --only scaling --batches 4096 --slots 2500 \
    --predictors attention:10 --attention-max-batch 4096 --out /tmp/scaling 2>&1 | tail -4
  cp /tmp/scaling/*.json $OUT/ 2>/dev/null
fi
echo "[$SECONDS s] end"
