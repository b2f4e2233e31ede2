# The trunk's weights loaded once before the segment kernel's slot loop (hoist.patch) against loaded
# every slot (the tree), at 1, 4 and 2 warps a program: the linear rollout at 16,384 episodes and at the
# held preset's layout (10 x 80). From the repository root, on a GPU: bash results/bench/segment-kernel/products/call-hoist.sh
OUT=${OUT:-/tmp/products}; D=results/bench/segment-kernel/products
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD
mkdir -p /tmp/hoist && git archive HEAD | tar -x -C /tmp/hoist && (cd /tmp/hoist && patch -p1 < $OLDPWD/$D/hoist.patch)
cp $D/warps_rollout.py /tmp/hoist/
keep() { grep -E "first call|timed|rror" | sed "s/^/$1: /"; }
O="learn.seeds=1 learn.parallel_episodes=16384 learn.episodes=16384"
for w in 1 4 2; do
  SEG_WARPS=$w python3 $D/warps_rollout.py --out $OUT/head-w$w --no-trace --repeats 5 --programs rollout -- $O 2>&1 | keep head-w$w-16384
  (cd /tmp/hoist && SEG_WARPS=$w PYTHONPATH=/tmp/hoist python3 warps_rollout.py --out $OUT/hoist-w$w --no-trace --repeats 5 --programs rollout -- $O 2>&1 | keep hoist-w$w-16384)
  SEG_WARPS=$w python3 $D/warps_rollout.py --out $OUT/head-800-w$w --no-trace --repeats 5 --programs rollout 2>&1 | keep head-w$w-800
  (cd /tmp/hoist && SEG_WARPS=$w PYTHONPATH=/tmp/hoist python3 warps_rollout.py --out $OUT/hoist-800-w$w --no-trace --repeats 5 --programs rollout 2>&1 | keep hoist-w$w-800)
done
