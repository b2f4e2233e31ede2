"""Where a paper-scale training round's time goes on the host: a timeline of the training loop.

Two measurements, in one process:

1. ``gil``: does a program's call hold the Python interpreter? A jitted loop of many small steps is called
   while a second thread counts in pure Python; the count's rate during the call against its rate alone.
2. ``training``: the held preset (``experiments/cppo-held.toml``, linear predictor), trained with the
   loop's parts wrapped in timers: each round program's call (from its start to its return), the host
   copies (``selection.host``), the validation (``Selection.validate``), the checkpoint
   (``checkpoint.save``) and the log writes (``RunWriter.write``), each with its thread.

    python results/bench/round-timeline/timeline.py --out DIR [--episodes 800] [key=value ...]

Matrix products in float32 (``JAX_DEFAULT_MATMUL_PRECISION=highest``) unless the variable is set, as in
``python -m xsys_jax`` and ``experiments/bench.py``, so that its programs are theirs.

Writes ``DIR/timeline.json`` (every event, and per round the summary printed).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

EVENTS: list[tuple[str, str, float, float]] = []  # (what, thread, start, end)


def timed(what, fn):
    def wrapper(*a, **k):
        t = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            EVENTS.append((what, threading.current_thread().name, t, time.perf_counter()))
    return wrapper


def gil_test(steps: int = 20000) -> dict:
    """The Python count rate alone, and while the main thread is inside a call of a jitted loop."""
    f = jax.jit(lambda x: jax.lax.fori_loop(0, steps, lambda i, y: jnp.sin(y) * 1.0001, x))
    x = jnp.ones((64,))
    jax.block_until_ready(f(x))
    counts, stop = [0], threading.Event()

    def count():
        while not stop.is_set():
            counts[0] += 1

    th = threading.Thread(target=count, daemon=True)
    th.start()
    time.sleep(0.5)
    c0, t0 = counts[0], time.perf_counter()
    time.sleep(1.0)
    alone = (counts[0] - c0) / (time.perf_counter() - t0)
    c0, t0 = counts[0], time.perf_counter()
    out = f(x)
    t_ret = time.perf_counter()
    c_ret = counts[0]
    jax.block_until_ready(out)
    t_done = time.perf_counter()
    during = (c_ret - c0) / max(t_ret - t0, 1e-9)
    stop.set()
    th.join()
    row = dict(steps=steps, call_returned_s=t_ret - t0, done_s=t_done - t0, count_rate_alone=alone,
               count_rate_during_call=during, ratio=during / alone)
    print(f"gil: call returned after {row['call_returned_s']:.3f} s, done after {row['done_s']:.3f} s; "
          f"a Python thread counted at {row['ratio']:.2f}x its rate alone during the call", flush=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=800)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from xsys_jax import compile_cache, logs
    from xsys_jax.config import load_config
    from xsys_jax.learn import checkpoint, selection, train

    compile_cache.enable()
    gil = gil_test()
    cfg = load_config(ROOT / "experiments" / "cppo-held.toml",
                      ["learn.predictor=linear", "system.predict_every=1", f"learn.episodes={args.episodes}",
                       *args.overrides])
    make_round = train._validating_round_program
    train._validating_round_program = lambda learner: timed("round call", make_round(learner))
    train.host = timed("host copy", train.host)
    checkpoint.save = timed("checkpoint", checkpoint.save)
    selection.Selection.validate = timed("validate", selection.Selection.validate)
    logs.RunWriter.write = timed("log write", logs.RunWriter.write)
    t0 = time.perf_counter()
    res = train.train(cfg, out=out / "run", progress=True, command="timeline")
    whole = time.perf_counter() - t0
    ev = sorted(EVENTS, key=lambda e: e[2])
    calls = [e for e in ev if e[0] == "round call"]
    rounds = []
    for i, c in enumerate(calls):
        nxt = calls[i + 1][2] if i + 1 < len(calls) else c[3]
        parts = collections.defaultdict(float)
        for w, th, s, e in ev:
            if c[2] <= s < nxt and w != "round call":
                parts[f"{w} ({'main' if th == 'MainThread' else 'worker'})"] += e - s
        rounds.append(dict(round=i, call_s=c[3] - c[2], start_to_next_start_s=nxt - c[2] if i + 1 < len(calls) else None,
                           **{k: round(v, 4) for k, v in sorted(parts.items())}))
        print(json.dumps(rounds[-1]), flush=True)
    doc = dict(command=" ".join(["python", *sys.argv]), device=f"{jax.default_backend()} ({jax.devices()[0].device_kind})",
               jax_version=jax.__version__, date=datetime.now(timezone.utc).isoformat(timespec="seconds"),
               matmul_precision=jax.config.jax_default_matmul_precision, gil=gil, train_wall_s=res.get("train_wall_s"), whole_s=whole, rounds=rounds,
               events=[dict(what=w, thread=th, start=s - t0, end=e - t0) for w, th, s, e in ev])
    (out / "timeline.json").write_text(json.dumps(doc, indent=1))
    print(f"wrote {out / 'timeline.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
