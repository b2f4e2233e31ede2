"""Run from the repository root: python results/scheduler-cpu-pose/integral_trigger.py LAMBDA [BETA,BETA,...]
(0.99 and 0,0.5,1,2,4; then 0.99 0,-0.25,-0.5 and 0.9 0,0.5,1)

Headroom check: the pose trigger with a threshold lowered by the recent pose error, threshold - beta * m,
m the leaky mean (decay lambda per slot, restarted at each send) of the first-order pose-error estimate
since the last packet, floored at a quarter of the threshold; on the scheduler CPU protocol's evaluation
episodes (8 seeds x 8 episodes of 10 s). beta = 0 is the pose trigger."""
import functools, sys, time
from pathlib import Path
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT)); sys.path.insert(0, str(ROOT / "experiments"))
import scheduler as SCH
import jax, jax.numpy as jnp, numpy as np
from typing import NamedTuple
from xsys_jax import front
from xsys_jax.learn import rl
from xsys_jax.learn.cppo import Stream, hyper_of, make_learner, cost_returns
from xsys_jax.learn.selection import Runs, episode_keys
from xsys_jax.learn.train import run_keys
from xsys_jax.config import load_config
from xsys_jax.learn.variants import variant_config
from xsys_jax.system import pipeline as P, scheduling as S, kinematics

class AP(NamedTuple):
    horizon: jax.Array
    threshold: jax.Array
    alpha: jax.Array  # beta
    vref: jax.Array  # lambda
    omega_pos: jax.Array
    omega_rot: jax.Array

N = 5
class St(NamedTuple):
    sent: S._Sent
    m: jax.Array

def speed_pose_trigger():
    def init(params, q0):
        return St(S._sent_init(params, q0, N), jnp.zeros((), q0.dtype))
    def act(params, st, obs, key):
        q = obs.q[:N]
        d = q - S._sent_guess(st.sent, obs.t)
        share = S.pose_weights(obs.jac, N, params.omega_pos, params.omega_rot) * jnp.abs(d)
        e = S.pose_error_estimate(obs.jac, d, params.omega_pos, params.omega_rot)
        m = params.vref * st.m + (1 - params.vref) * e
        thr = jnp.maximum(params.threshold - params.alpha * m, 0.25 * params.threshold)
        send = (e >= thr) & (share >= S.POSE_TRIGGER_SHARE * thr)
        m = jnp.where(send.any(), 0.0, m)
        return S.Action(send, jnp.full((N,), params.horizon, jnp.int32)), St(S._sent_advance(st.sent, send, obs.t, q), m)
    return S.Scheduler("integral_pose_trigger", init, act)

def main(seeds=8, vref=float(sys.argv[1]) if len(sys.argv) > 1 else 0.99):
    base = load_config(str(SCH.HELD), SCH.SCALES["cpu"] + [f"learn.seeds={seeds}"])
    cfg = variant_config(base, "cppo")
    learner, pred = make_learner(cfg)
    eparams0 = P.EpisodeParams(P.system_params(cfg.system), (), pred)
    hyper = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (seeds,)), hyper_of(cfg.learn))
    budgets = np.asarray(hyper.gamma_c, float) / (1.0 - cfg.learn.gamma)
    runs = Runs(learner, cfg, eparams0, hyper, run_keys(cfg, list(range(seeds))), budgets)
    n = cfg.learn.eval_episodes
    q, noise = runs.episodes(Stream.EVALUATE, 0, n)
    keys = episode_keys(noise, n)
    pipe = P.Pipeline.build(cfg.system, "linear", speed_pose_trigger(), backend=kinematics.default_backend())
    sysp = P.system_params(cfg.system)
    lcfg = cfg.learn
    drop = front.eval_drop(cfg, pipe.num_slots)
    def episode(thr, alpha, key, qq):
        kin = kinematics.along_trajectory(qq, backend=kinematics.default_backend(), with_jacobian=True)
        ep = P.EpisodeParams(sysp, AP(jnp.int32(10), thr, alpha, jnp.float32(vref), sysp.omega_pos, sysp.omega_rot), ())
        carry = P.init_carry(pipe, ep, qq[0])
        inputs = P.slot_inputs(pipe, qq, kin)
        def body(c, x, predict_now):
            c, out = P.step(pipe, ep, key, qq[0], c, x, predict_now)
            return c, out.e
        carry, e = P.scan_slots(pipe, body, carry, inputs, aligned=True)
        return jnp.sum(carry.packets.astype(jnp.float32)) / (pipe.num_slots * pipe.slot_s), e
    def one_set(thr, alpha, k, qq):
        rate, e = jax.vmap(episode, in_axes=(None, None, 0, 0))(thr, alpha, k, qq)
        q_c = cost_returns(e, lcfg.gamma, cfg.system.decide_every, drop)
        return jnp.mean(rate), rl.cvar_sorted(q_c, lcfg.cvar_tail)
    prog = jax.jit(jax.vmap(jax.vmap(one_set, in_axes=(None, None, 0, 0)), in_axes=(0, 0, None, None)))
    thresholds = np.array([2e-3, 2.8e-3, 4e-3, 5.6e-3, 8e-3, 1.1e-2, 1.6e-2, 2.4e-2], np.float32)
    alphas = [float(a) for a in sys.argv[2].split(",")] if len(sys.argv) > 2 else [0.0, 0.5, 1.0, 2.0, 4.0]
    res = {}
    t0 = time.time()
    for a in alphas:
        r, c = jax.device_get(prog(jnp.asarray(thresholds), jnp.full(len(thresholds), a, jnp.float32), keys, q))
        r, c = np.asarray(r).T, np.asarray(c).T  # [S, V]
        at = [front.rate_at(r[s], c[s], 2.0) for s in range(seeds)]
        res[a] = np.array(at)
        print(f"beta={a:.2f} rate at budget per seed {np.round(at, 2)} mean {np.nanmean(at):.2f}  ({time.time()-t0:.0f} s)", flush=True)
    for a in alphas[1:]:
        ratio = res[a] / res[0.0]
        print(f"beta={a:.2f} / pose trigger: mean {np.nanmean(ratio):.3f} per seed {np.round(ratio, 3)}")

main()
