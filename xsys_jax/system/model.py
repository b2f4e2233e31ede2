"""The Panda model: the project's MJCF file, its joint limits, and the paper's D-H table.

The MJCF (``assets/panda.xml``) is written from the modified Denavit-Hartenberg table of the paper's
Table III; :data:`DH_TABLE` below is the same table, used by :func:`dh_forward` as an independent
reference chain (plain NumPy, the paper's appendix eq. for ``T^{i-1}_i``).
"""

from __future__ import annotations

import functools
from importlib import resources
from typing import NamedTuple

import numpy as np

__all__ = [
    "MJCF_PATH",
    "JOINT_NAMES",
    "NUM_JOINTS",
    "DH_TABLE",
    "FLANGE_OFFSET",
    "NOMINAL_POSE",
    "Limits",
    "limits",
    "mj_model",
    "dh_forward",
    "dh_jacobian",
]

NUM_JOINTS = 7
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, NUM_JOINTS + 1))
FLANGE_SITE = "flange"

# Modified D-H (Craig): rows (a_{i-1} [m], d_i [m], alpha_{i-1} [rad]) for joints 1..7 (paper Table III).
DH_TABLE = np.array(
    [
        [0.0, 0.333, 0.0],
        [0.0, 0.0, -np.pi / 2],
        [0.0, 0.316, np.pi / 2],
        [0.0825, 0.0, np.pi / 2],
        [-0.0825, 0.384, -np.pi / 2],
        [0.0, 0.0, np.pi / 2],
        [0.088, 0.0, np.pi / 2],
    ]
)
FLANGE_OFFSET = 0.107  # m along z of frame 7 (Franka's flange frame F).

# Franka's "ready" pose; joints that are not scheduled stay here in synthetic trajectories.
NOMINAL_POSE = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])


def _asset_path() -> str:
    return str(resources.files("xsys_jax").joinpath("assets/panda.xml"))


MJCF_PATH = _asset_path()


@functools.lru_cache(maxsize=None)
def mj_model():
    """The compiled MuJoCo model of the Panda (cached)."""
    import mujoco

    return mujoco.MjModel.from_xml_path(MJCF_PATH)


class Limits(NamedTuple):
    """Franka's published joint limits, read from the MJCF.

    Attributes:
      q_min, q_max: position limits [7] (rad).
      qd_max: velocity limits [7] (rad/s).
      qdd_max: acceleration limits [7] (rad/s^2).
      qddd_max: jerk limits [7] (rad/s^3).
    """

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray
    qddd_max: np.ndarray


@functools.lru_cache(maxsize=None)
def limits() -> Limits:
    m = mj_model()

    def numeric(name: str) -> np.ndarray:
        import mujoco

        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, name)
        adr, size = m.numeric_adr[i], m.numeric_size[i]
        return np.array(m.numeric_data[adr : adr + size], dtype=np.float64)

    rng = np.array(m.jnt_range, dtype=np.float64)
    out = Limits(
        rng[:, 0].copy(),
        rng[:, 1].copy(),
        numeric("joint_velocity_limit"),
        numeric("joint_acceleration_limit"),
        numeric("joint_jerk_limit"),
    )
    for arr in out:
        arr.setflags(write=False)
    return out


def _dh_transform(a: float, d: float, alpha: float, theta: np.ndarray) -> np.ndarray:
    """Modified D-H link transform T^{i-1}_i (paper appendix), batched over ``theta [...]``."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    z, o = np.zeros_like(theta), np.ones_like(theta)
    rows = [
        [ct, -st, z, a * o],
        [st * ca, ct * ca, -sa * o, -sa * d * o],
        [st * sa, ct * sa, ca * o, ca * d * o],
        [z, z, z, o],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def dh_frames(q: np.ndarray) -> np.ndarray:
    """World transforms of frames {1}..{7} and the flange, ``[..., 8, 4, 4]``, for ``q [..., 7]``."""
    q = np.asarray(q, dtype=np.float64)
    t = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4))
    frames = []
    for i, (a, d, alpha) in enumerate(DH_TABLE):
        t = t @ _dh_transform(a, d, alpha, q[..., i])
        frames.append(t)
    flange = np.eye(4)
    flange[2, 3] = FLANGE_OFFSET
    frames.append(t @ flange)
    return np.stack(frames, axis=-3)


def dh_forward(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flange position ``[..., 3]`` and rotation matrix ``[..., 3, 3]`` from the D-H chain."""
    flange = dh_frames(q)[..., -1, :, :]
    return flange[..., :3, 3], flange[..., :3, :3]


def dh_jacobian(q: np.ndarray) -> np.ndarray:
    """Geometric Jacobian ``[..., 6, 7]`` of the flange (linear over angular, world frame), paper eq. (A1).

    Column i is ``[z_i x (p_ee - o_i); z_i]`` with ``z_i``, ``o_i`` the axis and origin of frame {i}:
    in the modified convention joint i turns about z of its own frame {i}.
    """
    frames = dh_frames(q)
    p_ee = frames[..., -1, :3, 3]
    z = frames[..., :7, :3, 2]
    o = frames[..., :7, :3, 3]
    lin = np.cross(z, p_ee[..., None, :] - o)
    return np.concatenate([np.swapaxes(lin, -1, -2), np.swapaxes(z, -1, -2)], axis=-2)
