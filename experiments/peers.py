"""The peers of the speed benchmark, in samples per second: the plain NumPy reference loop and
Stable-Baselines3 PPO on a Gymnasium wrapper of it, stepped from Python as the paper's scheduler was trained.

    python experiments/peers.py                                   # 20480 PPO timesteps, 50 s episodes
    python experiments/peers.py --timesteps 4096 --episode-ms 10000 --out /tmp/peers

Needs the optional extra: ``pip install torch==2.13.0`` (a CPU build), then ``pip install '.[peers]'``.
Without it the command says so in one line on stderr and exits with code 2.

Three rows, timed in one process on the CPU, each on episodes of ``--episode-ms`` of synthetic
teleoperation (:func:`xsys_jax.trajectories.synthetic.generate`) under the default system config:

* ``reference_loop``: :func:`xsys_jax.system.reference.reference_episode` on one episode with the linear
  predictor and the predictive deadband (``deadband_linear``, 2 mrad, horizon 10 slots); slots per second,
  the set-up of the episode (the real poses, the refresh schedule) included.
* ``env_random_actions``: :class:`ReferenceEnv` stepped with uniformly random actions, no learning; env
  steps per second (a reset at the end of an episode included, the first reset not).
* ``sb3_ppo_learn``: ``PPO("MlpPolicy", env, n_steps=2048, batch_size=256, n_epochs=2, device="cpu")``
  ``.learn(total_timesteps=--timesteps)``; timesteps over the wall-clock of ``learn`` (rollouts,
  updates and the env's resets together). torch runs one intra-op thread (``--torch-threads``): the
  networks are two layers of 64 fed one observation at a time during a rollout; on a 2-core machine
  beside another busy process, two threads ran PPO 3 times slower than one.

The env (:class:`ReferenceEnv`) is one decision slot per step of :class:`xsys_jax.system.reference.Stepper`:

* observation, ``float32 [10 I]`` (50 for the paper's I = 5 scheduled joints), the learner's state
  (:func:`xsys_jax.learn.policy.state_features` with ``use_jacobian`` and ``send_state``), computed in
  NumPy: the angles of joints 1..I and the columns of those joints of the flange's geometric Jacobian
  (:func:`xsys_jax.system.model.dh_jacobian`, ``6 x I`` row-major), min-max normalised to [0, 1] with
  bounds fitted on the env's trajectories; then per joint the slots since its last packet over H (1 when
  none, clipped), ``log10(|d| / deviation_scale_rad)`` with ``d`` the joint's deviation from the line
  through its last two sent values (the last value with one sent, the initial pose with none), and
  ``log10(w |d| / init_threshold)`` with ``w`` its first-order weight in the pose error
  (:func:`xsys_jax.system.scheduling.pose_weights`); the learner's default scales;
* action, ``MultiDiscrete([2] * I + [NB] * I)``: per joint a send bit, then per joint a horizon bin
  (:func:`xsys_jax.learn.rl.bin_to_horizon`, NB = ``learn.horizon_bins``); as with the learner a joint's
  horizon travels with its packet, so a joint that does not send keeps the horizon it last sent (1
  before its first packet);
* reward, ``-(packets sent this slot) - lam * e(t)``: a scalarised stand-in for the paper's constrained
  objective (minimise packets subject to a CVaR bound on the cost ``e``). This peer measures speed, not
  the constraint: the number that matters is samples per second, whatever the policy learns.

Writes ``OUT/peers-cpu.json``: benchmark, command, device (CPU model and cores), date, the versions of
torch, stable-baselines3, gymnasium and numpy, torch's thread count, the load average before and after
(a rate measured beside another busy process on the same cores is low), and rows of op, samples_per_s,
seconds, timesteps (and the setup timed).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
if __name__ == "__main__":
    # Run as a script, its folder heads the path, where a script may shadow a standard module that torch
    # imports (a profile.py shadows `profile`); this one imports nothing from there.
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import numpy as np  # noqa: E402

from xsys_jax.errors import ArgumentParser  # noqa: E402
from xsys_jax.config import Config, SystemConfig  # noqa: E402
from xsys_jax.errors import UsageError  # noqa: E402
from xsys_jax.system import reference  # noqa: E402
from xsys_jax.system.model import dh_jacobian  # noqa: E402

try:
    from gymnasium import Env as _GymEnv, spaces
except ImportError:  # the extra is not installed: main() says what to install
    _GymEnv, spaces = object, None

EXTRA = ("gymnasium", "stable_baselines3", "torch")
INSTALL_HINT = "pip install torch==2.13.0 && pip install '.[peers]'"
PPO_SETTINGS = dict(n_steps=2048, batch_size=256, n_epochs=2)
REFERENCE_SETUP = dict(predictor="linear", scheduler="deadband_linear", horizon=10, threshold=0.002)
_DEVIATION_FLOOR = 1e-6  # rad, as the learner's state
_SHARE_FLOOR = 1e-7  # units of e(t), as the learner's state
POSE_TRIGGER_SHARE = 0.5  # as xsys_jax.system.scheduling.POSE_TRIGGER_SHARE


def missing_extra() -> list[str]:
    """The packages of the ``peers`` extra that are not installed."""
    return [name for name in EXTRA if importlib.util.find_spec(name) is None]


# ---------------------------------------------------------------------------------------------------
# The observation (NumPy, pure functions)
# ---------------------------------------------------------------------------------------------------


def raw_base(q: np.ndarray, jac: np.ndarray, num_joints: int) -> np.ndarray:
    """``[..., 7 I]``: joints 1..I of ``q [..., 7]``, then the Jacobian's columns of those joints
    ``jac [..., 6, 7]`` row-major (``6 x I``), as :func:`xsys_jax.learn.policy.raw_state`."""
    cols = jac[..., :, :num_joints].reshape(jac.shape[:-2] + (6 * num_joints,))
    return np.concatenate([q[..., :num_joints], cols], axis=-1)


def fit_minmax(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` per feature of ``x [..., D]``, as :func:`xsys_jax.learn.rl.minmax_fit` (no margin):
    a constant feature gets width 1 centred on its value."""
    flat = x.reshape(-1, x.shape[-1])
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    centre, flat_feature = 0.5 * (lo + hi), hi - lo <= 0
    return np.where(flat_feature, centre - 0.5, lo), np.where(flat_feature, centre + 0.5, hi)


def apply_minmax(lo: np.ndarray, hi: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``clip((x - lo) / (hi - lo), 0, 1)``."""
    return np.clip((x - lo) / (hi - lo), 0.0, 1.0)


def pose_weights(jac: np.ndarray, num_joints: int, omega_pos: float, omega_rot: float) -> np.ndarray:
    """``[..., I]``: e(t) per radian of each joint's deviation to first order,
    ``omega_pos ||J_v[:, i]|| + omega_rot ||J_w[:, i]|| / 2`` (:func:`xsys_jax.system.scheduling.pose_weights`)."""
    j = jac[..., :, :num_joints]
    return omega_pos * np.linalg.norm(j[..., :3, :], axis=-2) + 0.5 * omega_rot * np.linalg.norm(j[..., 3:, :], axis=-2)


def new_memory(q0: np.ndarray, num_joints: int) -> dict[str, np.ndarray]:
    """The sender's memory before any packet: per joint the slot and value of its last and second last
    packet (-1 and the initial pose when none) and the horizon in force (1)."""
    none = np.full(num_joints, -1, dtype=np.int64)
    value = np.asarray(q0[:num_joints], dtype=np.float64)
    return dict(last_slot=none, last_value=value, prev_slot=none.copy(), prev_value=value.copy(),
                horizon=np.ones(num_joints, dtype=np.int64))


def remember(mem: dict, send: np.ndarray, t: int, q: np.ndarray, horizon: np.ndarray) -> dict:
    """The memory after a decision at slot ``t``: the joints that sent move their last packet to the
    second last and record ``(t, q_i)``; ``horizon [I]`` is the one in force after the decision."""
    n_j = send.shape[0]
    return dict(last_slot=np.where(send, t, mem["last_slot"]), last_value=np.where(send, q[:n_j], mem["last_value"]),
                prev_slot=np.where(send, mem["last_slot"], mem["prev_slot"]),
                prev_value=np.where(send, mem["last_value"], mem["prev_value"]), horizon=horizon.copy())


def sent_extrapolation(mem: dict, t: int) -> np.ndarray:
    """``[I]``: the line through each joint's last two sent values at slot ``t`` (the last value with one
    sent, the initial pose with none), as :func:`xsys_jax.learn.policy.sent_extrapolation`."""
    has2 = mem["prev_slot"] >= 0
    gap = np.maximum(mem["last_slot"] - mem["prev_slot"], 1)
    slope = np.where(has2, (mem["last_value"] - mem["prev_value"]) / gap, 0.0)
    return mem["last_value"] + slope * (t - np.maximum(mem["last_slot"], 0))


def pose_error_estimate(jac: np.ndarray, d: np.ndarray, omega_pos: float, omega_rot: float) -> float:
    """The first-order pose error of the joints' deviations ``d [I]`` together,
    ``omega_pos ||J_v d|| + omega_rot ||J_w d|| / 2`` (:func:`xsys_jax.system.scheduling.pose_error_estimate`)."""
    dx = jac[:, : d.shape[0]] @ d
    return float(omega_pos * np.linalg.norm(dx[:3]) + 0.5 * omega_rot * np.linalg.norm(dx[3:]))


def observation(base: np.ndarray, jac: np.ndarray, q: np.ndarray, t: int, mem: dict, h: int,
                deviation_scale: float, init_threshold: float, omega_pos: float, omega_rot: float) -> np.ndarray:
    """The env's observation ``float32 [10 I]`` at decision slot ``t``: ``base [7 I]`` (the normalised
    angles and Jacobian columns), then the slots since each joint's last packet over ``h`` (1 when none,
    clipped to [0, 1]), ``log10(|d| / deviation_scale)`` and ``log10(min(e, w |d| / POSE_TRIGGER_SHARE) /
    init_threshold)``, ``d`` the deviation of ``q [7]`` from :func:`sent_extrapolation`, ``w`` the
    :func:`pose_weights` and ``e`` the :func:`pose_error_estimate` at the Jacobian ``jac [6, >= I]``."""
    n_j = mem["last_slot"].shape[0]
    age = np.where(mem["last_slot"] < 0, 1.0, np.clip((t - mem["last_slot"]) / float(h), 0.0, 1.0))
    d = q[:n_j] - sent_extrapolation(mem, t)
    dev = np.abs(d)
    share = pose_weights(jac, n_j, omega_pos, omega_rot) * dev
    u = np.minimum(pose_error_estimate(jac, d, omega_pos, omega_rot), share / POSE_TRIGGER_SHARE)
    return np.concatenate([base, age, np.log10((dev + _DEVIATION_FLOOR) / deviation_scale),
                           np.log10((u + _SHARE_FLOOR) / init_threshold)]).astype(np.float32)


def decode_action(action: np.ndarray, grid: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(send [I] bool, horizon [I])`` from a ``MultiDiscrete([2] * I + [NB] * I)`` action: the joints that
    send take the horizon of their bin (``grid [NB]``, slots), the others keep ``held [I]``."""
    n_j = held.shape[0]
    action = np.asarray(action, dtype=np.int64)
    send = action[:n_j] == 1
    return send, np.where(send, grid[action[n_j:]], held)


def reward(packets: int, e: np.ndarray, lam: float) -> float:
    """``-packets - lam * sum(e)`` over the slots one decision covers (one slot with ``decide_every = 1``)."""
    return float(-packets - lam * np.sum(e))


# ---------------------------------------------------------------------------------------------------
# The env
# ---------------------------------------------------------------------------------------------------


class ReferenceEnv(_GymEnv):
    """A Gymnasium env over :class:`xsys_jax.system.reference.Stepper` (the module docstring says what
    the observation, the action and the reward are). Each episode is one of ``trajectories [N, T, 7]``
    (drawn with the env's generator) with fresh network draws; it ends (``terminated``) after its ``T``
    slots, with an all-zero final observation.

    Args:
      cfg: the system config; trajectories: ``[N, T, 7]`` real arm angles (rad); lam: the weight of
      ``e`` in the reward; num_bins, deviation_scale, init_threshold: as the learner's
      ``learn.horizon_bins``, ``learn.deviation_scale_rad`` and ``learn.init_threshold``; predictor: the
      reference's ("hold" or "linear").
    """

    metadata = {"render_modes": []}

    def __init__(self, cfg: SystemConfig, trajectories: np.ndarray, lam: float, num_bins: int,
                 deviation_scale: float, init_threshold: float, predictor: str = "linear"):
        if spaces is None:
            raise ImportError(f"ReferenceEnv needs gymnasium: {INSTALL_HINT}")
        from xsys_jax.learn import rl

        self.cfg, self.lam, self.predictor = cfg, float(lam), predictor
        self.trajectories = np.asarray(trajectories, dtype=np.float64)
        n_j = cfg.num_joints
        jac = dh_jacobian(self.trajectories)
        raw = raw_base(self.trajectories, jac, n_j)
        self.lo, self.hi = fit_minmax(raw[:, ::10])
        self.base = apply_minmax(self.lo, self.hi, raw).astype(np.float32)  # [N, T, 7 I]
        self.jac = jac[..., :n_j].astype(np.float32)  # [N, T, 6, I]
        self.grid = np.asarray(rl.bin_to_horizon(np.arange(num_bins), num_bins, cfg.h), dtype=np.int64)
        self.scales = (float(deviation_scale), float(init_threshold))
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(10 * n_j,), dtype=np.float32)
        self.action_space = spaces.MultiDiscrete([2] * n_j + [num_bins] * n_j)
        self.stepper = None

    def _observe(self) -> np.ndarray:
        obs, k = self.stepper.observation, self.trajectory
        return observation(self.base[k, obs.t], self.jac[k, obs.t], obs.q, obs.t, self.memory, self.cfg.h,
                           *self.scales, self.cfg.omega_pos, self.cfg.omega_rot)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        n_j, T = self.cfg.num_joints, self.trajectories.shape[1]
        self.trajectory = int(self.np_random.integers(len(self.trajectories)))  # its index
        q = self.trajectories[self.trajectory]
        zeta, u = self.np_random.standard_normal((T, n_j)), self.np_random.uniform(size=(T, n_j))
        self.stepper = reference.Stepper(self.cfg, q, zeta, u, self.predictor)
        self.memory = new_memory(q[0], n_j)
        return self._observe(), {}

    def step(self, action):
        obs = self.stepper.observation
        send, horizon = decode_action(action, self.grid, self.memory["horizon"])
        report = self.stepper.step(send, horizon)
        self.memory = remember(self.memory, send, obs.t, obs.q, horizon)
        r = reward(report.packets, report.e, self.lam)
        if self.stepper.done:
            return np.zeros(self.observation_space.shape, np.float32), r, True, False, {}
        return self._observe(), r, False, False, {}


# ---------------------------------------------------------------------------------------------------
# The benchmark
# ---------------------------------------------------------------------------------------------------


def synthetic_trajectories(count: int, num_slots: int, seed: int) -> np.ndarray:
    """``[count, num_slots, 7]`` float64 synthetic teleoperation, one key per trajectory."""
    import jax

    from xsys_jax.trajectories import synthetic

    return np.asarray(synthetic.generate_batch(jax.random.key(seed), count, num_slots).q, np.float64)


def time_reference(cfg: SystemConfig, q: np.ndarray, seed: int) -> dict:
    """The ``reference_loop`` row: one :func:`reference_episode` of ``q [T, 7]``."""
    rng = np.random.default_rng(seed)
    zeta, u = rng.standard_normal((len(q), cfg.num_joints)), rng.uniform(size=(len(q), cfg.num_joints))
    t0 = time.perf_counter()
    reference.reference_episode(cfg, q, zeta, u, **REFERENCE_SETUP)
    seconds = time.perf_counter() - t0
    return row("reference_loop", len(q), seconds,
               "numpy reference_episode, one episode, " + ", ".join(f"{k}={v}" for k, v in REFERENCE_SETUP.items())
               + "; samples are slots")


def time_random(env: ReferenceEnv, steps: int, seed: int) -> dict:
    """The ``env_random_actions`` row: ``steps`` env steps with uniformly random actions."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        if env.step(env.action_space.sample())[2]:
            env.reset()
    seconds = time.perf_counter() - t0
    return row("env_random_actions", steps, seconds, "ReferenceEnv.step with action_space.sample(), no learning; "
               "resets at episode ends included, the first not")


def time_ppo(env: ReferenceEnv, timesteps: int, seed: int) -> dict:
    """The ``sb3_ppo_learn`` row: the wall-clock of ``PPO(...).learn(total_timesteps=timesteps)``."""
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", env, device="cpu", seed=seed, verbose=0, **PPO_SETTINGS)
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    seconds = time.perf_counter() - t0
    settings = ", ".join(f"{k}={v}" for k, v in PPO_SETTINGS.items())
    return row("sb3_ppo_learn", int(model.num_timesteps), seconds,
               f'PPO("MlpPolicy", env, {settings}, device="cpu").learn(total_timesteps={timesteps}): '
               "rollouts, updates and resets")


def row(op: str, timesteps: int, seconds: float, setup: str) -> dict:
    """One row of the result: ``samples_per_s = timesteps / seconds``."""
    return dict(op=op, samples_per_s=timesteps / seconds, seconds=seconds, timesteps=int(timesteps), setup=setup)


def show(r: dict) -> dict:
    """Prints the row ``r`` in one line; returns it."""
    print(f"{r['op']:20s}: {r['samples_per_s']:10.4g} samples/s ({r['timesteps']} in {r['seconds']:.2f} s)", flush=True)
    return r


def cpu_name() -> str:
    """``"<model name> (<n> cores)"`` from /proc/cpuinfo, else the platform's processor name."""
    name = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):  # no /proc/cpuinfo (not Linux): the platform's name stays
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    return f"{name} ({os.cpu_count()} cores)"


def versions() -> dict:
    import gymnasium
    import stable_baselines3
    import torch

    return dict(python=platform.python_version(), numpy=np.__version__, torch=torch.__version__,
                stable_baselines3=stable_baselines3.__version__, gymnasium=gymnasium.__version__)


def parse_args(argv):
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/bench", help="output folder (default results/bench)")
    parser.add_argument("--timesteps", type=int, default=20480, help="PPO timesteps (default 20480)")
    parser.add_argument("--random-steps", type=int, default=None, help="random-action env steps (default: --timesteps)")
    parser.add_argument("--episode-ms", type=float, default=50_000.0, help="episode length (default 50 s, the paper's)")
    parser.add_argument("--trajectories", type=int, default=2, help="synthetic trajectories the env draws from")
    parser.add_argument("--lam", type=float, default=100.0, help="weight of e(t) in the reward (default 100)")
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="torch's intra-op threads (default 1; 0: torch's own default, one per core)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.torch_threads < 0:
        raise UsageError(f"--torch-threads must be 0 (torch's default) or more, got {args.torch_threads}")
    for name in ("timesteps", "trajectories"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.random_steps is not None and args.random_steps < 1:
        raise UsageError(f"--random-steps must be at least 1, got {args.random_steps}")
    return args


def _main(argv=None) -> int:
    args = parse_args(argv)
    missing = missing_extra()
    if missing:
        print(f"error: experiments/peers.py needs {', '.join(missing)} (the peers extra): {INSTALL_HINT}",
              file=sys.stderr)
        return 2
    import torch

    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    base = Config().replace(system=dict(episode_ms=args.episode_ms))
    cfg = base.system
    prog = base.learn.program()
    load_before = os.getloadavg()
    trajectories = synthetic_trajectories(args.trajectories, cfg.episode_slots, args.seed)
    env = ReferenceEnv(cfg, trajectories, args.lam, prog.horizon_bins, prog.deviation_scale_rad, prog.init_threshold)
    rows = [show(time_reference(cfg, trajectories[0], args.seed)),
            show(time_random(env, args.random_steps or args.timesteps, args.seed)),
            show(time_ppo(env, args.timesteps, args.seed))]
    command = " ".join(["python", "experiments/peers.py"] + (list(argv) if argv is not None else sys.argv[1:]))
    result = dict(benchmark="peers", command=command, device=cpu_name(),
                  date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  versions=versions(), torch_threads=torch.get_num_threads(),
                  load_average_1_5_15min=dict(before=list(load_before), after=list(os.getloadavg())),
                  episode_ms=args.episode_ms,
                  scheduled_joints=cfg.num_joints, observation_dim=int(env.observation_space.shape[0]),
                  horizon_bins=prog.horizon_bins, lam=args.lam,
                  reward="-(packets sent this slot) - lam * e(t): a scalarised stand-in for the constrained "
                         "objective; this peer measures speed, not the constraint",
                  rows=rows)
    from xsys_jax.fileio import write_text_atomic

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = write_text_atomic(out / "peers-cpu.json", json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}", flush=True)
    return 0


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
