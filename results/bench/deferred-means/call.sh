# The attention predictor's forward pass deferred to one batch per chunk of slots, on one GPU, in two calls on
# one machine, from the repository root (wheels installed):
#   OUT=... bash results/bench/deferred-means/call.sh first    # applies deferred.patch; the rollout off and on;
#                                                              # paper-scale training with it, cold then cache-filled
#   OUT=... bash results/bench/deferred-means/call.sh second   # the same training slot by slot (the baseline),
#                                                              # cold then cache-filled; the rollout's profile with it
# Each step is given what is left of DEADLINE (default 560 s) and skipped when too little is.
D=results/bench/deferred-means; mkdir -p $OUT
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH
grep -q DEFER_PREDICTIONS xsys_jax/system/pipeline.py || git apply $D/deferred.patch || patch -p1 < $D/deferred.patch || exit 2
left() { echo $(( ${DEADLINE:-560} - SECONDS )); }
rollout() {  # $1: on|off
  [ $(left) -lt 90 ] && { echo "no time for the rollout $1"; return; }
  XSYS_JAX_CACHE=off timeout $(left) python3 $D/defer.py $1 experiments/profile_round.py --out /tmp/roll-$1 --no-trace \
    --programs rollout --repeats 5 learn.predictor=attention system.predict_every=10 2>&1 | grep "first call\|timed"
  cp /tmp/roll-$1/timing.json $OUT/rollout-gpu-$1.json 2>/dev/null; echo "[$SECONDS s] rollout $1"
}
train() {  # $1: on|off, $2: cold|warm
  [ $(left) -lt 150 ] && { echo "no time for training $1 $2"; return; }
  XSYS_JAX_CACHE=/tmp/xc-$1 timeout $(left) python3 $D/defer.py $1 experiments/bench.py learn.calibrate_episodes=0 \
    learn.select_confirm=0 --only training --scale paper --predictors attention:10 --time-limit $(( $(left) - 90 )) \
    --out /tmp/train-$1-$2 2>&1 | grep -v "^training \|it/s\]" | tail -4
  cp /tmp/train-$1-$2/training-gpu.json $OUT/training-gpu-$1-$2.json 2>/dev/null; echo "[$SECONDS s] training $1 $2"
}
if [ "$1" = first ]; then
  python3 -m pytest -q -x tests/test_deferred.py -p no:cacheprovider 2>&1 | tail -1  # the deferral equals the scan here too
  rollout off; rollout on; train on cold; train on warm
else
  train off cold; train off warm
  [ $(left) -ge 120 ] && XSYS_JAX_CACHE=off timeout $(left) python3 $D/defer.py on experiments/profile_round.py \
    --out /tmp/profile learn.predictor=attention system.predict_every=10 --programs rollout 2>&1 | tail -2
  cp /tmp/profile/profile.md $OUT/rollout-profile-gpu-deferred.md 2>/dev/null
  cp /tmp/profile/profile.json $OUT/rollout-profile-gpu-deferred.json 2>/dev/null
fi
echo "[$SECONDS s] end"
