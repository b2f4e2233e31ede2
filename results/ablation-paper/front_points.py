"""Run from the repository root: python results/ablation-paper/front_points.py FRONT_IN FRONT_OUT [VALUES ...]

The pose trigger at more thresholds (default 0.024, 0.034, 0.048) on the evaluation episodes of the
paper-scale WCVaR and WDK runs (the held preset, constraint = "mean", 10 seeds x 16 episodes of 50 s), one
seed's episode set at a time, appended to a copy of FRONT_IN (the run's front.mcap). The first value is
also in FRONT_IN: its statistic here against there checks that this backend sees the same episodes."""
import sys
from pathlib import Path

sys.path.insert(0, "experiments")
import jax
import numpy as np

import scheduler as S
from xsys_jax import front, logs
from xsys_jax.config import load_config, to_dict
from xsys_jax.learn.cppo import hyper_of, make_learner
from xsys_jax.learn.selection import Runs, Stream, episode_keys
from xsys_jax.learn.train import run_keys
from xsys_jax.learn.variants import variant_config
from xsys_jax.system import pipeline as P

src, dst = Path(sys.argv[1]), Path(sys.argv[2])
values = tuple(float(v) for v in sys.argv[3:]) or (0.024, 0.034, 0.048)
cfg = variant_config(load_config(str(S.HELD), S.SCALES["paper"]), "wcvar")
S.check_front(src, cfg)
learner, pred = make_learner(cfg)
seeds, n = cfg.learn.seeds, cfg.learn.eval_episodes
hyper = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (seeds,)), hyper_of(cfg.learn))
runs = Runs(learner, cfg, P.EpisodeParams(P.system_params(cfg.system), (), pred), hyper,
            run_keys(cfg, list(range(seeds))), np.full(seeds, 2.0))
q, noise = runs.episodes(Stream.EVALUATE, 0, n)
keys = episode_keys(noise, n)
fam = front.FAMILIES["pose_trigger"]
front.FAMILIES["pose_trigger"] = fam._replace(values=values)
got = []
for s in range(seeds):
    got.append(front.sweep(cfg, "pose_trigger", q[s:s + 1], keys[s:s + 1], chunk=1))
    print(f"seed {s}: statistic {np.round(got[-1].statistic[0].min(axis=1), 3)}, "
          f"{np.round(got[-1].packet_rate_hz[0, :, 0], 2)} packets/s", flush=True)
old = logs.read_run(src)
with logs.RunWriter(dst, config=old.config) as log:
    for m in old.messages["/point"]:
        if not (m["family"] == "pose_trigger" and tuple(m["value"]) in {(v,) for v in values[1:]}):
            log.write("/point", m)
    for s, pts in enumerate(got):
        for i, v in enumerate(values[1:], start=1):
            for j, z in enumerate(pts.horizons):
                log.write("/point", dict(family="pose_trigger", seed=s, value=[v], horizon=int(z), param="threshold",
                                         packet_rate_hz=float(pts.packet_rate_hz[0, i, j]),
                                         mean_error=float(pts.mean_error[0, i, j]),
                                         error_cvar=float(pts.error_cvar[0, i, j]),
                                         cvar_qc=float(pts.statistic[0, i, j]),
                                         joint_rate_hz=pts.joint_rate_hz[0, i, j].tolist()))
    log.write("/timing", old.messages["/timing"][0])
ref = S.read_front(src)["pose_trigger"]
k = list(np.round(ref.values, 6)).index(round(values[0], 6))
for s, pts in enumerate(got):
    print(f"seed {s}: value {values[0]} statistic here {pts.statistic[0, 0]} there {ref.statistic[s, k]}; "
          f"rate here {pts.packet_rate_hz[0, 0, 0]:.4f} there {ref.packet_rate_hz[s, k, 0]:.4f}")
print(f"wrote {dst}")
