# The segment kernel's layers as products of at most SEG_PIECE columns (pieces.patch; 0: whole
# [64, 64] products, the tree's way). From the repository root with pieces.patch applied, on a GPU:
#   patch -p1 < results/bench/segment-kernel/products/pieces.patch && bash results/bench/segment-kernel/products/call-pieces.sh
OUT=${OUT:-/tmp/products}; D=results/bench/segment-kernel/products
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD
keep() { grep -E "first call|timed|rror" | sed "s/^/$1: /"; }
O="learn.seeds=1 learn.parallel_episodes=16384 learn.episodes=16384"
for cfg in "0 1" "16 1" "32 1" "16 2" "8 1"; do
  set -- $cfg
  SEG_PIECE=$1 SEG_WARPS=$2 python3 $D/warps_rollout.py --out $OUT/p$1-w$2 --no-trace --repeats 5 --programs rollout -- $O 2>&1 | keep p$1-w$2-16384
done
for p in 0 16 32; do
  SEG_PIECE=$p SEG_WARPS=1 python3 $D/warps_rollout.py --out $OUT/p$p-800 --no-trace --repeats 5 --programs rollout 2>&1 | keep p$p-w1-800
done
