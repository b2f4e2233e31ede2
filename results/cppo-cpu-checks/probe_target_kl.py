"""The probe problem of tests/test_cppo.py with target_kl 0, 0.001, 0.003 (3 seeds each): final reward and
CVaR of Q_c (budget 1.0), mean approx. KL of reward and cost steps. Output: probe_target_kl.txt."""
import sys, dataclasses, jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2] / "tests"))
import test_cppo as T
from xsys_jax import cppo, rl
from xsys_jax.config import LearnConfig
def run(tkl, seed, updates=300):
    lcfg = LearnConfig(gamma=0.9, gamma_c=0.1, cvar_steps=100, cvar_step_size=0.01, init_send_prob=0.99, constraint_margin=0.1,
                       lr_actor=3e-3, lr_reward_critic=3e-3, lr_cost_critic=3e-3, target_kl=tkl,
                       update_epochs=2, entropy_coef=0.0, horizon_bins=2, hidden=16, max_grad_norm=1.0)
    pcfg = rl.PolicyConfig(state_dim=1, num_joints=1, num_bins=2, hidden=(16, 16), branch_hidden=16)
    bounds = rl.MinMax(jnp.zeros(1), jnp.ones(1)); hyper = cppo.Hyper.of(lcfg); key = jax.random.key(seed)
    st = cppo.TrainState(cppo.init_policy(key, pcfg, bounds, lcfg.init_send_prob),
                         *[cppo._small_head(rl.value_init(k, 1, (16, 16))) for k in jax.random.split(key, 2)],
                         None, None, None, jnp.zeros(()), jnp.zeros(()), key, jnp.zeros((), jnp.int32), jnp.zeros(()))
    opt = cppo._adam(1.0, 1.0)
    st = st._replace(opt_policy=opt.init(st.policy.net), opt_r=opt.init(st.critic_r), opt_c=opt.init(st.critic_c))
    @jax.jit
    def step(st, k):
        seg = T._probe_segment(pcfg, st.policy, k)
        st, m = cppo.update_step(lcfg, pcfg, hyper, st, seg)
        return st, m
    oks, kls = [], []
    for k in jax.random.split(jax.random.key(seed + 1), updates):
        st, m = step(st, k); oks.append(float(m.constraint_ok)); kls.append(float(m.approx_kl))
    seg = T._probe_segment(pcfg, st.policy, jax.random.key(100), e=256, l=200)
    q_c = cppo.cost_returns(seg.cost, lcfg.gamma, 1, drop_tail=50)
    oks, kls = np.array(oks), np.array(kls)
    return float(jnp.mean(seg.reward)), float(rl.cvar_sorted(q_c, lcfg.cvar_tail)), kls[oks > 0].mean() if oks.any() else np.nan, kls[oks == 0].mean() if (oks == 0).any() else np.nan
print("budget", 0.1 / 0.1)
for tkl in (0.0, 0.001, 0.003):
    for seed in (0, 1, 2):
        print(tkl, seed, ["%.4g" % x for x in run(tkl, seed)], flush=True)
