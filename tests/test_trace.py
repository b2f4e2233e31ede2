"""Traced evaluation episodes: one compiled program serves every episode of the same pipeline and shapes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.config import SystemConfig
from xsys_jax.system import kinematics as K, model, pipeline as P, reference, scheduling as S, trace
from xsys_jax.trajectories import synthetic

CFG = SystemConfig(episode_ms=600.0, w_l_ms=200.0, w_p_ms=200.0, h_ms=100.0)


def _counting(scheduler: S.Scheduler, traces: list) -> S.Scheduler:
    """``scheduler`` whose ``init`` appends to ``traces`` each time it runs: once per trace of an episode."""

    def init(params, q0):
        traces.append(q0.shape)
        return scheduler.init(params, q0)

    return S.Scheduler(scheduler.name, init, scheduler.act)


def _arm(seed: int):
    """A 600-slot trajectory and its flange poses (NumPy forward kinematics: no program to compile)."""
    q = synthetic.generate(jax.random.key(seed), 600).q
    pos, rot = model.dh_forward(np.asarray(q, np.float64))
    kin = K.ArmKinematics(jnp.asarray(pos, jnp.float32), jnp.asarray(reference.rotmat_to_quat(rot), jnp.float32), None)
    return q, kin


def test_run_traced_compiles_once_per_pipeline_and_shapes():
    traces = []
    pipe = P.Pipeline.build(CFG, "linear", _counting(S.deadband_linear(CFG.num_joints), traces), num_slots=600)
    ep = P.EpisodeParams(P.system_params(CFG), S.deadband_params(0.003, 10))
    (q1, kin1), (q2, kin2) = _arm(1), _arm(2)

    s1, t1 = trace.run_traced(pipe, ep, jax.random.key(3), q1, kin1)
    assert len(traces) == 1
    # another key, trajectory and delay law, of the same shapes: the same program
    ep2 = ep._replace(system=ep.system._replace(delay_mean=ep.system.delay_mean + 5.0))
    s2, t2 = trace.run_traced(pipe, ep2, jax.random.key(4), q2, kin2)
    assert len(traces) == 1

    # ... which really takes them as arguments: the second episode is that of its own inputs
    assert isinstance(t2.e, np.ndarray) and t2.e.shape == (600,)
    want_s, want_t = jax.jit(functools.partial(P.episode, pipe, trace=True))(ep2, jax.random.key(4), q2, kin2)
    assert len(traces) == 2  # (the check's own program)
    np.testing.assert_array_equal(t2.e, np.asarray(want_t.e))
    np.testing.assert_array_equal(t2.send, np.asarray(want_t.send))
    assert int(s2.packets) == int(want_s.packets)
    assert not np.array_equal(t1.e, t2.e)
