"""The policy's fused forward kernel (xsys_jax.learn.policy_kernel) against rl.policy_apply, through
Pallas's interpreter on the CPU."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xsys_jax.learn import policy_kernel, rl

# the held preset's network (state 50, 5 joints, 50 bins, the trigger head) and an odd-sized logit head
_TRIGGER = rl.PolicyConfig(state_dim=50, num_joints=5, num_bins=50, trigger_index=45, sharpness=100.0)
_LOGIT = rl.PolicyConfig(state_dim=13, num_joints=3, num_bins=7, hidden=(24, 40), branch_hidden=20)


def _perturbed(cfg, seed, scale=0.3):
    """Fresh params with every leaf moved, so that biases and the near-zero output layers matter."""
    params = rl.policy_init(jax.random.key(seed), cfg)
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(100 + seed), len(leaves))
    return jax.tree_util.tree_unflatten(tree, [a + scale * jax.random.normal(k, a.shape) for a, k in zip(leaves, keys)])


@pytest.mark.parametrize("cfg", [_TRIGGER, _LOGIT], ids=["trigger", "logit"])
def test_fused_logits_equal_policy_apply_over_seeds_and_episodes(cfg):
    seeds, episodes = 2, 3
    params = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[_perturbed(cfg, s) for s in range(seeds)])
    states = jax.random.uniform(jax.random.key(7), (seeds, episodes, cfg.state_dim))
    per_episode = lambda f: jax.jit(jax.vmap(jax.vmap(f, (None, 0)), (0, 0)))  # noqa: E731  as the rollout vmaps
    send_k, horizon_k = per_episode(lambda n, s: policy_kernel.fused_logits(n, cfg, s, interpret=True))(params, states)
    send_x, horizon_x = per_episode(lambda n, s: rl.policy_apply(n, cfg, s))(params, states)
    assert send_k.shape == (seeds, episodes, cfg.num_joints)
    assert horizon_k.shape == (seeds, episodes, cfg.num_joints, cfg.num_bins)
    scale = max(cfg.sharpness, 1.0)  # the trigger head multiplies the send output by its sharpness
    np.testing.assert_allclose(send_k, send_x, atol=2e-6 * scale, rtol=1e-5)
    np.testing.assert_allclose(horizon_k, horizon_x, atol=2e-6, rtol=1e-5)
    assert float(jnp.std(horizon_x)) > 0.1  # the comparison is not between near-constant outputs
    assert float(jnp.max(jnp.abs(horizon_x[0] - horizon_x[1]))) > 1e-2  # each seed its own weights


def test_policy_logits_falls_back_off_the_gpu_and_refuses_other_networks():
    cfg = _LOGIT
    params = _perturbed(cfg, 0)
    state = jax.random.uniform(jax.random.key(3), (cfg.state_dim,))
    if not policy_kernel.enabled():  # on the CPU the rollout keeps XLA's products
        for a, b in zip(policy_kernel.policy_logits(params, cfg, state), rl.policy_apply(params, cfg, state)):
            np.testing.assert_array_equal(a, b)
    w2b = rl.PolicyConfig(state_dim=13, num_joints=3, num_bins=7, two_branch=False)
    three = rl.PolicyConfig(state_dim=13, num_joints=3, num_bins=7, hidden=(16, 16, 16))
    assert policy_kernel.fits(cfg) and not policy_kernel.fits(w2b) and not policy_kernel.fits(three)
    with pytest.raises(ValueError, match="two-branch"):
        policy_kernel.fused_logits(rl.policy_init(jax.random.key(0), w2b), w2b, state, interpret=True)
    with pytest.raises(ValueError, match="one state"):
        policy_kernel.fused_logits(params, cfg, state[None], interpret=True)



def test_the_kernel_lowers_for_a_gpu_as_one_triton_call_per_forward():
    """Lowered for CUDA (from any machine): Pallas's Triton backend (Mosaic GPU, JAX's other GPU backend,
    refuses a vmapped kernel), one call for all episodes and seeds, its grid one program per episode."""
    import re

    cfg = _TRIGGER
    params = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[_perturbed(cfg, s) for s in range(2)])
    states = jnp.zeros((2, 3, cfg.state_dim))
    f = jax.vmap(jax.vmap(lambda n, s: policy_kernel.fused_logits(n, cfg, s), (None, 0)), (0, 0))
    text = jax.jit(f).trace(params, states).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("xla.gpu.triton") == 1
    assert re.findall(r"grid_x = (\d+) : i32, grid_y = (\d+) : i32", text) == [("3", "2")]


@pytest.mark.slow  # two rollouts to compile; off a GPU the kernel is off unless forced (policy_kernel.ENABLED)
def test_a_rollout_with_the_kernel_acts_as_without(monkeypatch):
    """The policy scheduler with the kernel on (through the interpreter) samples the same sends and bins
    over a segment of a tiny learner's rollout, vmapped over its episodes, as with XLA's products; lowered
    for a GPU, the rollout holds the kernel once per slot of its scan's body."""
    import functools

    from xsys_jax.config import load_config
    from xsys_jax.learn import cppo, policy as pol
    from xsys_jax.learn.selection import trajectories
    from xsys_jax.system import pipeline as P

    cfg = load_config(None, ["system.episode_ms=2500", "learn.segment_ms=500", "learn.parallel_episodes=2",
                             "learn.seeds=1", "learn.predictor=linear", "learn.horizon_bins=10", "learn.hidden=16",
                             "learn.init_send_prob=0.3"])
    learner, pred = cppo.make_learner(cfg)
    q = trajectories(cfg, jax.random.key(3), 2)
    st = cppo.init_state(learner, jax.random.key(4), pol.fit_bounds(learner.program, cfg.system, learner.backend, q))
    st = st._replace(policy=st.policy._replace(net=_perturbed(learner.pcfg, 5, scale=0.2)))
    ep = P.EpisodeParams(P.system_params(cfg.system), pol.acting(st.policy), pred)
    keys = jax.random.split(jax.random.key(5), 2)
    carry = jax.vmap(lambda qe: P.init_carry(learner.pipe, ep, qe[0]))(q)
    fused = policy_kernel.fused_logits
    monkeypatch.setattr(policy_kernel, "fused_logits", functools.partial(fused, interpret=True))
    segs = []
    for on in (False, True):
        monkeypatch.setattr(policy_kernel, "ENABLED", on)
        # a fresh function each time, so that the rollout is traced with the kernel on and off
        _, seg, _ = jax.jit(lambda c: cppo.collect(learner, st.policy, ep, keys, q, c, jnp.int32(0)))(carry)
        segs.append(seg)
    off, on = segs
    # and the same rollout with the kernel compiled for a GPU lowers to one Triton call in the slot step
    monkeypatch.setattr(policy_kernel, "fused_logits", fused)
    text = jax.jit(lambda c: cppo.collect(learner, st.policy, ep, keys, q, c, jnp.int32(0))).trace(carry).lower(
        lowering_platforms=("cuda",)).as_text()
    assert text.count("xla.gpu.triton") == learner.pipe.unroll
    sent = np.asarray(off.send)
    assert sent.any() and not sent.all()
    np.testing.assert_array_equal(np.asarray(on.send), sent)
    np.testing.assert_array_equal(np.asarray(on.bins)[sent], np.asarray(off.bins)[sent])


def test_the_kernels_default_to_a_gpu_with_one_device(monkeypatch):
    """With ENABLED None the kernels run on a GPU where one device is visible; over several devices
    (which jit would partition, replicating a Pallas call) and off a GPU they do not."""
    from xsys_jax.learn import segment_kernel

    monkeypatch.setattr(policy_kernel, "ENABLED", None)
    monkeypatch.setattr(segment_kernel, "ENABLED", None)
    for backend, count, want in (("gpu", 1, True), ("gpu", 2, False), ("cpu", 1, False)):
        monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
        monkeypatch.setattr(jax, "device_count", lambda c=count: c)
        assert policy_kernel.enabled() is want and segment_kernel.enabled() is want
    monkeypatch.setattr(policy_kernel, "ENABLED", False)
    monkeypatch.setattr(segment_kernel, "ENABLED", True)
    assert not policy_kernel.enabled() and segment_kernel.enabled()  # forced, whatever the platform
