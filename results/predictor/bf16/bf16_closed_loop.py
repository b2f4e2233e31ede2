"""The closed loop with the attention predictor's network in bfloat16 against float32: the predictive
deadband (delta 5 mrad, z = 20) on the same synthetic episodes, network delays and losses.

    python results/predictor/bf16/bf16_closed_loop.py [EPISODES] [SECONDS]   # writes bf16-closed-loop.json

The predictor runs every 10 slots (the block scan), as in paper-scale training. Each episode is run in
both precisions with the same key; the differences are paired.
"""

from __future__ import annotations

import datetime
import json
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

from xsys_jax.config import SystemConfig
from xsys_jax.predictor.load import load_predictor
from xsys_jax.system import kinematics as K, pipeline as P, scheduling as S
from xsys_jax.trajectories import synthetic

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bf16_accuracy import network_in  # noqa: E402

HERE = Path(__file__).resolve().parent


def _ci95(d: np.ndarray) -> list[float]:
    half = 1.96 * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
    return [float(d.mean() - half), float(d.mean() + half)]


def main(argv: list[str]) -> int:
    episodes = int(argv[0]) if argv else 8
    seconds = float(argv[1]) if len(argv) > 1 else 5.0
    slots = int(seconds * 1000)
    cfg = SystemConfig(episode_ms=float(slots), predict_every=10)
    predictor, pparams = load_predictor()
    traj = synthetic.generate_batch(jax.random.key(7), episodes, slots)
    kin = K.along_trajectory(traj.q, with_jacobian=False)
    keys = jax.random.split(jax.random.key(8), episodes)
    ep = P.EpisodeParams(P.system_params(cfg), S.deadband_params(0.005, 20), pparams)
    out = {}
    for name, dtype in (("float32", "float32"), ("bfloat16", "bfloat16")):
        with network_in(dtype):
            pipe = P.Pipeline.build(cfg, predictor, "deadband_linear", num_slots=slots)
            run = jax.jit(jax.vmap(lambda k, q, pos, quat: P.episode(pipe, ep, k, q, K.ArmKinematics(pos, quat, None))[0]))
            t0 = time.perf_counter()
            s = jax.block_until_ready(run(keys, traj.q, kin.pos, kin.quat))
        out[name] = dict(packet_rate_hz=np.asarray(s.packet_rate_hz, np.float64),
                         mean_error=np.asarray(s.mean_error, np.float64))
        print(f"{name}: {time.perf_counter() - t0:.0f} s; packets/s {out[name]['packet_rate_hz'].mean():.2f}, "
              f"mean error {out[name]['mean_error'].mean():.6f}", flush=True)
    summary = {}
    for field in ("packet_rate_hz", "mean_error"):
        a, b = out["float32"][field], out["bfloat16"][field]
        summary[field] = dict(float32=a.tolist(), bfloat16=b.tolist(), mean_float32=float(a.mean()),
                              mean_bfloat16=float(b.mean()), paired_difference_mean=float((b - a).mean()),
                              paired_difference_ci95=_ci95(b - a))
        print(f"{field}: bfloat16 - float32 = {(b - a).mean():+.4g}, 95 % CI {_ci95(b - a)}", flush=True)
    result = dict(command="python " + " ".join(["results/predictor/bf16/bf16_closed_loop.py"] + argv),
                  device=f"cpu ({platform.machine()})", jax_version=jax.__version__,
                  date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  checkpoint="xsys_jax/data/predictor.npz", episodes=episodes, episode_s=seconds,
                  predict_every=10, scheduler="deadband_linear (delta 0.005 rad, z 20)", trajectory_seed=7,
                  network_seed=8, **summary)
    (HERE / "bf16-closed-loop.json").write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {HERE / 'bf16-closed-loop.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
