"""The twin model as a plug-in: chosen once, in ``Pipeline.build``, from ``system.twin_model`` or ``twin=``;
the slot loop runs whichever twin the pipeline holds and never reads the config's name."""

import jax
import jax.numpy as jnp
import pytest

from xsys_jax.config import SystemConfig
from xsys_jax.system import kinematics as K, pipeline as P, prediction, scheduling as S, twin

CFG = SystemConfig(episode_ms=600.0, w_l_ms=200.0, w_p_ms=200.0, h_ms=100.0)


def test_twins_by_name():
    assert twin.get("double_integrator") == twin.double_integrator()
    assert twin.get("mjx") == twin.rigid_body()
    assert twin.double_integrator() != twin.rigid_body()
    assert twin.double_integrator().name == "double_integrator" and twin.rigid_body().name == "mjx"
    with pytest.raises(ValueError, match="unknown twin model 'rigid'"):
        twin.get("rigid")


def test_build_takes_the_config_twin_unless_given_one():
    pred, sched = prediction.linear(), S.deadband_linear(CFG.num_joints)
    for name, plug in (("double_integrator", twin.double_integrator()), ("mjx", twin.rigid_body())):
        cfg = CFG.replace(twin_model=name)
        default = P.Pipeline.build(cfg, pred, sched)
        assert default.twin == plug
        for given in (plug, name):
            pipe = P.Pipeline.build(cfg, pred, sched, twin=given)
            assert pipe == default and hash(pipe) == hash(default)
    with pytest.raises(ValueError, match="unknown twin model 'rigid'"):
        P.Pipeline.build(CFG, pred, sched, twin="rigid")


def _program(pipe: P.Pipeline) -> str:
    """The episode's jaxpr, as text (traced, not compiled: the inputs' values do not matter)."""
    t = pipe.num_slots
    q, kin = jnp.zeros((t, 7)), K.ArmKinematics(jnp.zeros((t, 3)), jnp.zeros((t, 4)), None)
    ep = P.EpisodeParams(P.system_params(pipe.cfg), S.deadband_params(0.003, 10))
    return str(jax.make_jaxpr(lambda k: P.episode(pipe, ep, k, q, kin, trace=True))(jax.random.key(2)))


def test_the_episode_runs_the_pipelines_twin_not_the_configs():
    """A pipeline given the double integrator under ``twin_model = "mjx"`` traces to the very program of the
    double-integrator config (so its results are bit-identical); the config's own choice does not."""
    pred, sched = prediction.linear(), S.deadband_linear(CFG.num_joints)
    mjx_cfg = CFG.replace(twin_model="mjx")
    di = _program(P.Pipeline.build(CFG, pred, sched))
    assert _program(P.Pipeline.build(mjx_cfg, pred, sched, twin=twin.double_integrator())) == di
    assert _program(P.Pipeline.build(mjx_cfg, pred, sched)) != di
