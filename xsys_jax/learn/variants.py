"""The paper's ablations (section IV-B) and peers, as changes to :class:`~xsys_jax.config.LearnConfig`."""

from __future__ import annotations

import dataclasses
from typing import Any

from xsys_jax.config import Config, ConfigError

__all__ = ["VARIANTS", "variant_config"]

VARIANTS: dict[str, dict[str, Any]] = {
    "cppo": {},
    "w2b": {"two_branch": False},
    "wjm": {"use_jacobian": False},
    "wcvar": {"constraint": "mean"},
    "wdk": {"two_branch": False, "use_jacobian": False, "constraint": "mean"},
    "ppo_lagrangian": {"algorithm": "lagrangian"},
    "ppo": {"algorithm": "ppo"},
    "cppo_logit": {"send_head": "logit", "calibrate_episodes": 0},
    "cppo_paper": {"send_state": False, "send_head": "logit", "calibrate_episodes": 0},
}
"""C-PPO; W2B (one fully connected network), WJM (no Jacobian in the state), WCVaR (the mean of Q_c
constrained instead of its CVaR), WDK (all three); the peers PPO-Lagrangian and unconstrained PPO; C-PPO
with the paper's send head (the branch's output is the logit, not a threshold on the pose-error share);
and the paper's policy exactly: that head on the paper's state alone (angles and Jacobian, without the
send state every other variant has). The logit head has no threshold, so those two leave the output
uncalibrated (``calibrate_episodes = 0``)."""


def variant_config(cfg: Config, name: str) -> Config:
    """``cfg`` with the learner changes of variant ``name`` (one of :data:`VARIANTS`)."""
    if name not in VARIANTS:
        raise ConfigError(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    return cfg.replace(learn=dataclasses.replace(cfg.learn, **VARIANTS[name]))
