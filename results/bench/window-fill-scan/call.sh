# The block means' parts on one GPU in one call, from the repository root (wheels installed):
#   OUT=... DEADLINE=S bash results/bench/window-fill-scan/call.sh
# 1. hlo_profile.py: the optimised HLO, per-kernel profiles, and the window order and forward fill
#    variants side by side;
# 2. pipe_variants.py: the same variants in the attention pipeline, 880 episodes of 2,500 slots;
# 3. if a variant's pipeline beats the package's and DEADLINE allows, the attention pipeline at 4,096
#    episodes, the tree and then the tree with that variant's patch.
W=results/bench/window-fill-scan; mkdir -p $OUT
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH
XSYS_JAX_CACHE=off timeout 200 python3 $W/hlo_profile.py --out $OUT 2>&1 | grep -v "^WARNING\|^E0000\|^I0000" | tail -45
echo "[$SECONDS s] hlo_profile done"
XSYS_JAX_CACHE=off timeout 150 python3 $W/pipe_variants.py --episodes 880 --slots 2500 --calls 5 \
  --out $OUT/pipe-variants-gpu-880.json 2>&1 | tail -6
winner=$(python3 -c "
import json;r=json.load(open('$OUT/pipe-variants-gpu-880.json'))['rows']
print(min(r,key=lambda x:x['median_s'])['variant'])" 2>/dev/null || echo gather)
echo "[$SECONDS s] winner: $winner"
[ "$winner" = gather ] && exit 0
for tree in tree $winner; do
  left=$(( ${DEADLINE:-560} - SECONDS )); [ $left -lt 70 ] && exit 0
  [ $tree = $winner ] && patch -p1 < $W/$winner.patch
  timeout $left python3 experiments/bench.py --only scaling --batches 4096 --slots 2500 --predictors attention:10 \
    --attention-max-batch 4096 --out /tmp/scaling-$tree 2>&1 | tail -1
  cp /tmp/scaling-$tree/pipeline-scaling-gpu.json $OUT/pipeline-scaling-gpu-attention-4096-$tree.json
  echo "[$SECONDS s] scaling $tree done"
done
