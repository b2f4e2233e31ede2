# Profiles of the linear rollout (the scaling benchmark's program) at 4,096 and 16,384 episodes with the
# optimised HLO of each program, so that the profile's kernels can be named by the code they came from.
# One GPU call, from the repository root:  OUT=/tmp/around bash results/bench/around-kernel/call-profile.sh
OUT=${OUT:-/tmp/around}; mkdir -p $OUT
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:$PYTHONPATH XSYS_JAX_CACHE=off
for e in ${EPISODES:-4096 16384}; do
  rm -rf /tmp/hlo-$e /tmp/prof-$e
  XLA_FLAGS="--xla_dump_to=/tmp/hlo-$e --xla_dump_hlo_as_text --xla_dump_hlo_module_re=jit_eval_round" python3 experiments/profile_round.py \
    learn.seeds=1 learn.parallel_episodes=$e learn.episodes=$e --out /tmp/prof-$e --programs rollout 2>&1 \
    | grep -v "^|" | tail -5
  cp /tmp/prof-$e/profile.json $OUT/profile-$e-gpu.json; cp /tmp/prof-$e/profile.md $OUT/profile-$e-gpu.md
  f=$(ls /tmp/hlo-$e/*jit_eval_round*after_optimizations.txt | head -1)
  echo "rollout module: $f"; gzip -c $f > $OUT/rollout-$e-after-optimizations.txt.gz
done
