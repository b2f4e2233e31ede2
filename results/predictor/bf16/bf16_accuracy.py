"""The shipped attention checkpoint with its network in bfloat16 against float32: forecast error on the
held-out sets of ``predictor_eval.md``, and XLA's FLOP and byte counts of one batch of forecasts.

    python results/predictor/bf16/bf16_accuracy.py            # writes results/predictor/bf16/bf16.json

Only the network (``informer.forward_tokens``: the embeddings, attention, feed-forward and output layers)
runs in bfloat16, its parameters and inputs cast, its output cast back; the normalisation, the classical
forecasts and the mixture's blend stay float32, since a forecast in radians near 1 has bfloat16's
spacing of 2^-7 = 7.8e-3 rad, far above the model's error.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.config import Config
from xsys_jax.predictor import evaluate as E, informer
from xsys_jax.predictor import train as T

HERE = Path(__file__).resolve().parent
CHECKPOINT = Path(__file__).resolve().parents[3] / "xsys_jax" / "data" / "predictor.npz"


@contextlib.contextmanager
def network_in(dtype):
    """``informer.forward_tokens`` with its parameters and inputs in ``dtype``, its output in float32."""
    full = informer.forward_tokens

    def cast(params, cfg, tokens, expert_tokens=None):
        low = jax.tree.map(lambda a: a.astype(dtype), params)
        ex = None if expert_tokens is None else expert_tokens.astype(dtype)
        return full(low, cfg, tokens.astype(dtype), ex).astype(jnp.float32)

    informer.forward_tokens = cast
    try:
        yield
    finally:
        informer.forward_tokens = full


def costs(params, mcfg, norm, batch: int) -> dict:
    """XLA's counts for ``batch`` forecasts at once, as lowered (before the CPU's own rewrites)."""
    x = jax.ShapeDtypeStruct((batch, mcfg.w_p, mcfg.num_joints), jnp.float32)
    lowered = jax.jit(lambda w: informer.apply(params, mcfg, norm, w)).lower(x)
    ca = lowered.cost_analysis()
    return dict(flops=float(ca["flops"]), bytes_accessed=float(ca["bytes accessed"]))


def main() -> int:
    params, mcfg, norm, meta = informer.load(CHECKPOINT)
    cfg = Config()
    t0 = time.perf_counter()
    _, held_out, info, _ = T.make_data(cfg, T.SCALES["cpu"], jax.random.key(cfg.seed))
    print(f"held-out sets built in {time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    for set_name, per_schedule in held_out.items():
        for sched, sp, win in per_schedule:
            row = dict(set=set_name, schedule=sched, windows=int(win.x.shape[0]))
            preds = {}
            for name, dtype in (("float32", jnp.float32), ("bfloat16", jnp.bfloat16)):
                with network_in(dtype):
                    fn = lambda w: informer.apply(params, mcfg, norm, w)  # noqa: E731
                    preds[name] = E.forecast_all(fn, win.x, batch=128)
                err = E.errors_by_horizon(preds[name], win.y, slot_ms=cfg.system.slot_ms)
                row[f"mse_{name}"] = err["mse"].tolist()
                row[f"ee_error_m_{name}"] = err["ee_error_m"].tolist()
            lin = E.forecast_all(E.CLASSICAL(mcfg.h)["linear"], win.x, batch=128)
            row["mse_linear"] = E.errors_by_horizon(lin, win.y, slot_ms=cfg.system.slot_ms)["mse"].tolist()
            diff = np.asarray(preds["bfloat16"] - preds["float32"])
            row["max_abs_forecast_difference_rad"] = float(np.max(np.abs(diff)))
            rows.append(row)
            ratio = np.asarray(row["mse_bfloat16"]) / np.asarray(row["mse_float32"])
            print(f"{set_name[:34]:34s} {sched:14s} MSE bf16/f32 by horizon "
                  f"{' '.join(f'{r:.3f}' for r in ratio)}; max |diff| {row['max_abs_forecast_difference_rad']:.2e} rad",
                  flush=True)
    cost = {}
    for name, dtype in (("float32", jnp.float32), ("bfloat16", jnp.bfloat16)):
        with network_in(dtype):
            cost[name] = costs(params, mcfg, norm, 800)
    print(f"XLA counts for 800 forecasts: {cost}", flush=True)
    out = dict(command="python " + " ".join(["results/predictor/bf16/bf16_accuracy.py"] + sys.argv[1:]),
               device=f"cpu ({platform.machine()})", jax_version=jax.__version__,
               date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               checkpoint="xsys_jax/data/predictor.npz", horizon_ms=list(E.HORIZONS_MS),
               note="mse_*: rad^2 over joints and windows; ee_error_m_*: mean flange position error (m); "
                    "xla_counts_800: jax.jit(informer.apply).lower(...).cost_analysis() for 800 windows "
                    "(the paper layout's 10 x 80 episodes), before any platform's rewrites",
               xla_counts_800=cost, rows=rows)
    (HERE / "bf16.json").write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {HERE / 'bf16.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
