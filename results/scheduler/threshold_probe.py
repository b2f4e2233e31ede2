"""Run from the repository root: python results/scheduler/threshold_probe.py results/scheduler/cppo/seed4_policy.npz

A saved output's threshold theta_i(s) against its trigger input u_i along two synthetic 4 s episodes (the
policy's own config otherwise): theta_i = u_i - logit_i / kappa at every decision, the sends per joint,
theta's range and its correlation with u_i per joint."""
import sys, dataclasses
import jax, jax.numpy as jnp, numpy as np
from xsys_jax.learn import cppo, rl, policy as pol
from xsys_jax.learn.selection import trajectories
from xsys_jax.system import pipeline as P
np.set_printoptions(precision=3, suppress=True, linewidth=200)
path = sys.argv[1]
policy, cfg = pol.load_policy(path)
cfg = cfg.replace(system=dict(episode_ms=4000), learn=dict(segment_ms=4000, parallel_episodes=2))
learner, pred = cppo.make_learner(cfg)
q = trajectories(cfg, jax.random.key(3), 2)
ep = P.EpisodeParams(P.system_params(cfg.system), pol.acting(policy), pred)
keys = jax.random.split(jax.random.key(5), 2)
carry = jax.vmap(lambda qe: P.init_carry(learner.pipe, ep, qe[0]))(q)
carry, seg, out = jax.jit(lambda c: cppo.collect(learner, policy, ep, keys, q, c, jnp.int32(0)))(carry)
s = np.asarray(seg.states)  # [E, L, D]
logits, _ = rl.policy_apply(policy.net, learner.pcfg, jnp.asarray(s))
k = learner.pcfg.trigger_index; kap = learner.pcfg.sharpness
u = s[..., k:k + 5]; theta = u - np.asarray(logits) / kap
send = np.asarray(seg.send)
print("D", s.shape, "trigger index", k, "kappa", kap)
for e in range(1):
    for t in [0, 200, 500, 1000, 2000, 3000, 3999]:
        print(f"t={t:5d} u={u[e,t]} theta={theta[e,t]} logdev={s[e,t,k-5:k]}")
print("sends per joint", send.sum(axis=(0, 1)))
print("theta range per joint", theta.min(axis=(0,1)), theta.max(axis=(0,1)))
print("corr(theta, u) per joint", [round(float(np.corrcoef(theta[...,j].ravel(), u[...,j].ravel())[0,1]),3) for j in range(5)])
