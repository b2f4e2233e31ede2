# The horizon head's pieces in a rolled loop (rolled.patch, each piece's picks for all joints at once)
# against the unrolled pieces (pieces.patch), on a GPU, one call, from the repository root of a clean
# tree (pieces.patch is applied to this copy):
#   OUT=/tmp/spills bash results/bench/segment-kernel/spills/call-rolled.sh
OUT=${OUT:-/tmp/spills}; D=results/bench/segment-kernel/spills
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH
mkdir -p $OUT
patch -p1 < $D/pieces.patch || exit 1
cp xsys_jax/learn/segment_kernel.py /tmp/rolled_segment_kernel.py
patch -s /tmp/rolled_segment_kernel.py < $D/rolled.patch || exit 1
for n in 16384 10x80; do
  python3 $D/kernel_ab.py $OUT/rolled-ab-$n.json $n unrolled=32 rolled=/tmp/rolled_segment_kernel.py || exit 1
done
