"""One entry point from the config to a batch of episodes of the real arm."""

from __future__ import annotations

import re
import sys
from pathlib import Path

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
    * file: the user's recording (for an MCAP file, the topics :func:`file_topics` chooses, end to end),
      cut into consecutive windows; shorter than ``batch`` episodes, it is tiled back and forth, with a
      warning on stderr that says so.
    """
    n = cfg.system.episode_slots
    source = cfg.trajectory.source
    if source == "synthetic":
        return synthetic.generate_batch(key, batch, n, cfg.trajectory.synthetic, cfg.system.num_joints)
    if source == "human":
        pool = human.human_episodes(n)
        pick = jax.random.choice(key, pool.q.shape[0], (batch,), replace=batch > pool.q.shape[0])
        return Trajectory(q=pool.q[pick], source="human", name=pool.name)
    tc = cfg.trajectory
    if Path(tc.path).suffix.lower() == ".mcap":
        parts = [files.load_mcap(tc.path, topic=t, units=tc.units) for t in file_topics(tc.path, tc.topic, tc.episode)]
        traj = Trajectory(q=jnp.concatenate([p.q for p in parts]), source="mcap", name=parts[0].name)
    else:
        traj = files.load_trajectory(tc.path, units=tc.units)
    q = np.asarray(traj.q)
    total = max(n * batch, n)
    if len(q) < total:
        _warn_once(f"warning: {tc.path} holds {len(q) / 1000:g} s of trajectory, {batch} episode(s) of {n / 1000:g} s "
                   f"need {total / 1000:g} s: it is tiled back and forth (played forwards, then backwards, ...)")
        q = human.tile_back_and_forth(q, total)
    return Trajectory(q=jnp.asarray(q[:total].reshape(batch, n, 7)), source=traj.source, name=traj.name)


def file_topics(path, topic: str = "", episode: int = -1) -> list[str]:
    """The JointState topics of an MCAP file to read, in order: ``topic`` if given; else
    ``/episode_<episode>/joint_states`` if ``episode >= 0``; else ``/joint_states``, or every
    ``/episode_<k>/joint_states`` (a file written by ``generate --episodes N``), or the only JointState
    topic. Raises :class:`~xsys_jax.trajectories.files.TrajectoryFileError` listing the topics otherwise."""
    topics = files.joint_state_topics(path)
    if topic:
        return [topic]
    numbered = sorted((int(m.group(1)), t) for t in topics if (m := re.fullmatch(r"/episode_(\d+)/joint_states", t)))
    if episode >= 0:
        if episode not in {k for k, _ in numbered}:
            raise files.TrajectoryFileError(path, f"trajectory.episode={episode}: no topic /episode_{episode}/joint_states; "
                                                  f"JointState topics in the file: {topics}")
        return [f"/episode_{episode}/joint_states"]
    if "/joint_states" in topics or not topics:
        return ["/joint_states"]
    if numbered:
        return [t for _, t in numbered]
    if len(topics) == 1:
        return topics
    raise files.TrajectoryFileError(path, f"{len(topics)} JointState topics and none is /joint_states: choose one "
                                          f"with trajectory.topic=...; topics: {topics}")


_WARNED: set[str] = set()


def _warn_once(text: str) -> None:
    if text not in _WARNED:
        _WARNED.add(text)
        print(text, file=sys.stderr)
