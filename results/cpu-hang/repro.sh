#!/usr/bin/env bash
# Cold `demo` runs, two at a time, each with a cache of its own. A run whose process uses under 1 s of CPU
# in 60 s (every thread idle) is hung: its stacks are dumped (gdb: Python and native frames of every
# thread) into /tmp/rp-LABEL-P-K.stacks and it is killed.
#   bash results/cpu-hang/repro.sh LABEL PAIRS        # e.g. XLA_FLAGS=... bash results/cpu-hang/repro.sh eigen 4
# CACHE=DIR shares one cache, CACHE=off runs with the caches off. Prints one line a run: rc and seconds, or HUNG.
label=$1; pairs=$2
cd "$(dirname "$0")/../.."
cpu() { awk '{print $14 + $15}' /proc/$1/stat 2>/dev/null || echo 0; }  # user + system time, in ticks
one() {
  d=/tmp/rp-$label-$1; rm -rf $d
  s=$(date +%s)
  XSYS_JAX_CACHE=${CACHE:-$d/cache} .venv/bin/python -m xsys_jax demo --out $d/out > /dev/null 2> $d.err &
  pid=$!
  last=$(cpu $pid); since=$s
  while kill -0 $pid 2>/dev/null; do
    sleep 5
    now=$(date +%s); c=$(cpu $pid)
    if [ $(( c - last )) -ge $(getconf CLK_TCK) ]; then last=$c; since=$now; fi
    if [ $(( now - since )) -ge 60 ]; then
      timeout 90 gdb -p $pid -batch -iex "add-auto-load-safe-path /" -ex "thread apply all py-bt" \
        -ex "thread apply all bt 40" > $d.stacks 2>&1
      kill -9 $pid; echo "$label $1 HUNG $(( now - s )) s"; return
    fi
  done
  wait $pid; echo "$label $1 rc=$? $(( $(date +%s) - s )) s"
}
for p in $(seq $pairs); do one $p-1 & one $p-2 & wait; done
