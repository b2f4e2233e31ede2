S0=$SECONDS
W=results/bench/window-tokens
timeout 110 python3 $W/bench_tokens.py --out $OUT/window-tokens-gpu.json 2>&1 | tail -8
timeout 120 python3 $W/pipe_ab.py --episodes 880 --slots 2500 --calls 5 --out $OUT/pipe-ab-gpu-880.json 2>&1 | tail -5
winner=$(python3 -c "import json;r=json.load(open('$OUT/pipe-ab-gpu-880.json'))['rows'];print(min(r,key=lambda x:x['median_s'])['variant'])" 2>/dev/null || echo window)
if [ "$winner" = window ]; then git apply -R $W/means-load.patch 2>/dev/null || patch -R -p1 < $W/means-load.patch; fi
echo "[$((SECONDS-S0)) s] training with the $winner path"
APPLY_WINDOWS=800 DEADLINE=$((550-SECONDS+S0)) bash results/predictor/compact/call-compact.sh
