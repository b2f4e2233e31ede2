"""The frozen config: defaults of the paper's Table II, validation, overrides and TOML files."""

import dataclasses

import pytest

from xsys_jax.config import Config, ConfigError, LearnConfig, SystemConfig, apply_overrides, load_config, to_dict


def test_defaults_are_table_ii():
    s, l = SystemConfig(), LearnConfig()
    assert (s.slot_ms, s.num_joints, s.episode_slots, s.w_l, s.w_p, s.h, s.n_c) == (1.0, 5, 50_000, 2000, 2000, 500, 2)
    assert (s.render_hz, s.delay_mean_ms, s.delay_std_ms, s.omega_pos, s.omega_rot) == (60.0, 10.0, 1.0, 0.5, 0.5)
    assert (l.gamma, l.lr_actor, l.lr_reward_critic, l.lr_cost_critic) == (0.99, 3e-4, 3e-4, 3e-4)
    assert (l.minibatch, l.clip_eps, l.cvar_steps, l.cvar_step_size, l.cvar_level) == (256, 0.2, 500, 2e-3, 0.95)
    assert l.cvar_tail == pytest.approx(0.05)
    assert s.packets_per_second_all == 5000.0


def test_frozen_and_hashable():
    cfg = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3
    assert hash(cfg) == hash(Config())
    assert cfg.replace(system=dict(n_c_ms=4)) != cfg


@pytest.mark.parametrize(
    "changes, field",
    [
        (dict(n_c_ms=0), "system.n_c_ms"),
        (dict(h_ms=2500.0), "system.h_ms"),
        (dict(delay_std_ms=-1.0), "system.delay_std_ms"),
        (dict(num_joints=8), "system.num_joints"),
        (dict(loss_prob=1.0), "system.loss_prob"),
        (dict(n_c_ms=2.5), "system.n_c_ms"),  # not a whole number of 1 ms slots
        (dict(render_hz=2000.0), "system.render_hz"),
        (dict(w_l_ms=60_000.0), "system.w_l_ms"),
        (dict(kp=0.0), "system.kp"),
        (dict(num_joints=5.0), "system.num_joints"),  # a float where an int is required
    ],
)
def test_impossible_system_values_are_rejected_by_name(changes, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        Config().replace(system=changes)


def test_impossible_learn_and_trajectory_values():
    with pytest.raises(ConfigError, match=r"learn\.gamma"):
        Config().replace(learn=dict(gamma=1.0))
    with pytest.raises(ConfigError, match=r"learn\.cvar_level"):
        LearnConfig(cvar_level=1.5)
    with pytest.raises(ConfigError, match=r"learn\.constraint = 'worst'"):
        LearnConfig(constraint="worst")
    with pytest.raises(ConfigError, match=r"learn\.constraint_margin"):
        LearnConfig(constraint_margin=1.0)
    with pytest.raises(ConfigError, match=r"learn\.entropy_coef"):
        LearnConfig(entropy_coef=-1e-3)
    with pytest.raises(ConfigError, match=r"learn\.target_kl"):
        LearnConfig(target_kl=-0.01)
    with pytest.raises(ConfigError, match=r"trajectory\.path"):
        Config().replace(trajectory=dict(source="file"))
    with pytest.raises(ConfigError, match=r"trajectory\.synthetic\.move_max_s"):
        Config().replace(trajectory=dict(synthetic=dict(move_min_s=3.0, move_max_s=1.0)))
    with pytest.raises(ConfigError, match="no field system.nc"):
        Config().replace(system=dict(nc=2))


def test_overrides_parse_types_and_reject_unknown_keys():
    cfg = apply_overrides(Config(), ["system.n_c_ms=4", "learn.gamma=0.995", "seed=7", "trajectory.source=human"])
    assert cfg.system.n_c == 4 and cfg.learn.gamma == 0.995 and cfg.seed == 7 and cfg.trajectory.source == "human"
    assert cfg.system.delay_mean_ms == 10.0  # untouched
    with pytest.raises(ConfigError, match="no such config field"):
        apply_overrides(Config(), ["system.bogus=1"])
    with pytest.raises(ConfigError, match="expected an integer"):
        apply_overrides(Config(), ["system.num_joints=five"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(Config(), ["system.num_joints"])


def test_toml_file_round_trip(tmp_path):
    path = tmp_path / "exp.toml"
    path.write_text('seed = 3\n[system]\ndelay_std_ms = 2.0\nnum_joints = 7\n[trajectory.synthetic]\ntremor_rad = 0.0\n')
    cfg = load_config(path, ["system.delay_mean_ms=20"])
    assert cfg.seed == 3 and cfg.system.delay_std_ms == 2.0 and cfg.system.num_joints == 7
    assert cfg.system.delay_mean_ms == 20.0 and cfg.trajectory.synthetic.tremor_rad == 0.0
    assert to_dict(cfg)["system"]["num_joints"] == 7
    bad = tmp_path / "bad.toml"
    bad.write_text("[system]\nn_c_ms = -2\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*system\.n_c_ms"):
        load_config(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[system\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)
