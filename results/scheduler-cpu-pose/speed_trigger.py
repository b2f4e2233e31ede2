"""Run from the repository root: python results/scheduler-cpu-pose/speed_trigger.py 2.8e-4

Headroom check: the pose trigger with a speed-scaled threshold, threshold * (v / v_ref) ** alpha,
v the first-order pose-error speed of the server's extrapolation slope, on the scheduler CPU protocol's
evaluation episodes (8 seeds x 8 episodes of 10 s). alpha = 0 is the pose trigger."""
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
    alpha: jax.Array
    vref: jax.Array
    omega_pos: jax.Array
    omega_rot: jax.Array

N = 5
def speed_pose_trigger():
    def act(params, st, obs, key):
        q = obs.q[:N]
        d = q - S._sent_guess(st, obs.t)
        has2 = st.s2 >= 0
        slope = jnp.where(has2, (st.v1 - st.v2) / jnp.maximum(st.s1 - st.s2, 1).astype(st.v1.dtype), 0.0)
        v = S.pose_error_estimate(obs.jac, slope, params.omega_pos, params.omega_rot)  # e-units per slot
        g = jnp.clip((jnp.maximum(v, 1e-9) / params.vref) ** params.alpha, 0.25, 4.0)
        thr = params.threshold * g
        share = S.pose_weights(obs.jac, N, params.omega_pos, params.omega_rot) * jnp.abs(d)
        e = S.pose_error_estimate(obs.jac, d, params.omega_pos, params.omega_rot)
        send = (e >= thr) & (share >= S.POSE_TRIGGER_SHARE * thr)
        return S.Action(send, jnp.full((N,), params.horizon, jnp.int32)), S._sent_advance(st, send, obs.t, q)
    return S.Scheduler("speed_pose_trigger", functools.partial(S._sent_init, num_joints=N), act)

def compare(scheduler, vref, alphas, label="alpha", seeds=8):
    """Packets/s at the budget per seed for each ``alphas`` value of ``scheduler`` (params :class:`AP`),
    thresholds swept; then each value against the first (the pose trigger)."""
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
    pipe = P.Pipeline.build(cfg.system, "linear", scheduler, backend=kinematics.DEFAULT_BACKEND)
    sysp = P.system_params(cfg.system)
    lcfg = cfg.learn
    drop = front.eval_drop(cfg, pipe.num_slots)
    def episode(thr, alpha, key, qq):
        kin = kinematics.along_trajectory(qq, backend=kinematics.DEFAULT_BACKEND, with_jacobian=True)
        ep = P.EpisodeParams(sysp, AP(jnp.int32(10), thr, alpha, jnp.float32(vref), sysp.omega_pos, sysp.omega_rot), ())
        carry = P.init_carry(pipe, ep, qq[0])
        inputs = P.slot_inputs(pipe, qq, kin, key)
        body = lambda c, x, p: P.step(pipe, ep, qq[0], c, x, p)  # noqa: E731
        carry, e = P.scan_observed(pipe, ep, body, carry, inputs, True, lambda out: out.e)
        return jnp.sum(carry.packets.astype(jnp.float32)) / (pipe.num_slots * pipe.slot_s), e
    def one_set(thr, alpha, k, qq):
        rate, e = jax.vmap(episode, in_axes=(None, None, 0, 0))(thr, alpha, k, qq)
        q_c = cost_returns(e, lcfg.gamma, cfg.system.decide_every, drop)
        return jnp.mean(rate), rl.cvar_sorted(q_c, lcfg.cvar_tail)
    prog = jax.jit(jax.vmap(jax.vmap(one_set, in_axes=(None, None, 0, 0)), in_axes=(0, 0, None, None)))
    thresholds = np.array([2e-3, 2.8e-3, 4e-3, 5.6e-3, 8e-3, 1.1e-2, 1.6e-2, 2.4e-2], np.float32)
    res = {}
    t0 = time.time()
    for a in alphas:
        r, c = jax.device_get(prog(jnp.asarray(thresholds), jnp.full(len(thresholds), a, jnp.float32), keys, q))
        r, c = np.asarray(r).T, np.asarray(c).T  # [S, V]
        at = [front.rate_at(r[s], c[s], 2.0) for s in range(seeds)]
        res[a] = np.array(at)
        print(f"{label}={a:+.2f} rate at budget per seed {np.round(at, 2)} mean {np.nanmean(at):.2f}  ({time.time()-t0:.0f} s)", flush=True)
    for a in alphas[1:]:
        ratio = res[a] / res[alphas[0]]
        print(f"{label}={a:+.2f} / pose trigger: mean {np.nanmean(ratio):.3f} per seed {np.round(ratio, 3)}")


if __name__ == "__main__":
    compare(speed_pose_trigger(), float(sys.argv[1]) if len(sys.argv) > 1 else 1e-5, [0.0, -0.5, -0.25, 0.25, 0.5])
