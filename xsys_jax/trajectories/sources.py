"""One entry point from the config to a batch of episodes of the real arm."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.config import Config
from xsys_jax.trajectories import files, human, synthetic
from xsys_jax.trajectories.types import Trajectory

__all__ = ["episodes"]


def episodes(cfg: Config, key: jax.Array, batch: int) -> Trajectory:
    """``batch`` episodes ``q [batch, episode_slots, 7]`` from the configured source.

    * synthetic: fresh trajectories drawn with ``key`` (joints 1..num_joints move).
    * human: windows of the retargeted recordings, picked with ``key`` among all participants'
      non-overlapping windows (with replacement when ``batch`` exceeds them).
    * file: the user's recording, cut into consecutive windows (tiled back and forth if shorter).
    """
    n = cfg.system.episode_slots
    source = cfg.trajectory.source
    if source == "synthetic":
        return synthetic.generate_batch(key, batch, n, cfg.trajectory.synthetic, cfg.system.num_joints)
    if source == "human":
        pool = human.human_episodes(n)
        pick = jax.random.choice(key, pool.q.shape[0], (batch,), replace=batch > pool.q.shape[0])
        return Trajectory(q=pool.q[pick], source="human", name=pool.name)
    traj = files.load_trajectory(cfg.trajectory.path, units=cfg.trajectory.units)
    q = np.asarray(traj.q)
    total = max(n * batch, n)
    q = human.tile_back_and_forth(q, total) if len(q) < total else q[:total]
    return Trajectory(q=jnp.asarray(q.reshape(batch, n, 7)), source=traj.source, name=traj.name)
