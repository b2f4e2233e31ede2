"""Forward kinematics and the geometric Jacobian of the Panda's flange (paper eq. 7 and appendix A).

Two JAX backends read the same MJCF (``xsys_jax/assets/panda.xml``):

* ``"mjx"`` -- MuJoCo MJX: ``mjx.kinematics`` + ``mjx.com_pos`` + ``mjx.jac``. Fast on a GPU, slow on
  XLA:CPU (milliseconds per call).
* ``"brax"`` -- ``brax.io.mjcf.load`` + ``brax.kinematics.forward``; the Jacobian is assembled from the
  link frames, column i = [a_i x (p - o_i); a_i] with a_i, o_i the world axis and anchor of joint i.
  Fast on the CPU.

``backend=None`` picks MJX when JAX's default backend is a GPU and brax otherwise. Both are tested
against MuJoCo's C ``mj_kinematics`` / ``mj_jacSite`` and the paper's D-H chain (:mod:`xsys_jax.system.model`).

Conventions: positions in metres in the world (base) frame; unit quaternions in MuJoCo's order
(w, x, y, z) with w >= 0; Jacobians ``[..., 6, 7]``, linear rows over angular rows, world frame.
All functions accept any batch shape ``[..., 7]`` and are un-jitted, so they compose with jit and vmap.
"""

from __future__ import annotations

import contextlib
import functools
import io
import re
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from xsys_jax.system import model as panda

__all__ = [
    "BACKENDS",
    "Pose",
    "default_backend",
    "ee_pose",
    "jacobian",
    "ee_pose_and_jacobian",
    "quat_mul",
    "quat_rotate",
    "canonical_quat",
    "ArmKinematics",
    "along_trajectory",
    "single_pose_fn",
]

BACKENDS = ("mjx", "brax")


class Pose(NamedTuple):
    """An end-effector pose.

    Attributes:
      pos: position ``[..., 3]`` (m), world frame.
      quat: unit quaternion ``[..., 4]`` (w, x, y, z), w >= 0.
    """

    pos: jax.Array
    quat: jax.Array


def default_backend() -> str:
    """MJX on a GPU, brax elsewhere (MJX on XLA:CPU is about 100x slower than brax)."""
    return "mjx" if jax.default_backend() in ("gpu", "cuda", "rocm") else "brax"


def _resolve(backend: str | None) -> str:
    if backend in (None, "auto"):
        return default_backend()
    if backend not in BACKENDS:
        raise ValueError(f"kinematics backend {backend!r}: choose one of {', '.join(BACKENDS)} or None")
    return backend


# --- quaternion helpers (w, x, y, z) -------------------------------------------------------------


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product ``a * b`` of quaternions ``[..., 4]``."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]``."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def canonical_quat(q: jax.Array) -> jax.Array:
    """Normalise and pick the sign with w >= 0 (q and -q are the same rotation)."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


# --- backends: one configuration q [7] -> (pos [3], quat [4], jac [6, 7]) ------------------------


def quiet_import_mjx():
    """``mujoco.mjx``, imported without the notice its optional NVIDIA Warp backend prints to stdout when
    Warp is not installed (any other output is passed on)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx
    rest = [ln for ln in buf.getvalue().splitlines() if not re.match(r"Failed to import (mujoco_)?warp\b", ln)]
    if rest:
        print("\n".join(rest))
    return mjx


class _Backend(NamedTuple):
    pose: Callable[[jax.Array], Pose]
    pose_and_jac: Callable[[jax.Array], tuple[Pose, jax.Array]]


@functools.lru_cache(maxsize=None)
def _mjx_backend() -> _Backend:
    import mujoco

    mjx = quiet_import_mjx()
    mj = panda.mj_model()
    mx = mjx.put_model(mj)
    site = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, panda.FLANGE_SITE)
    body = int(mj.site_bodyid[site])
    site_quat = jnp.asarray(mj.site_quat[site], dtype=jnp.float32)
    data0 = mjx.make_data(mx)

    def _forward(q):
        d = data0.replace(qpos=q.astype(data0.qpos.dtype))
        d = mjx.kinematics(mx, d)
        return d

    def _pose(d) -> Pose:
        quat = canonical_quat(quat_mul(d.xquat[body], site_quat.astype(d.xquat.dtype)))
        return Pose(d.site_xpos[site], quat)

    # MJX's own code relies on implicit rank promotion; allow it inside, whatever the caller's setting.
    def pose(q):
        with jax.numpy_rank_promotion("allow"):
            return _pose(_forward(q))

    def pose_and_jac(q):
        with jax.numpy_rank_promotion("allow"):
            d = mjx.com_pos(mx, _forward(q))
            p = _pose(d)
            jacp, jacr = mjx.jac(mx, d, p.pos, body)
            return p, jnp.concatenate([jacp.T, jacr.T], axis=0)

    return _Backend(pose, pose_and_jac)


@functools.lru_cache(maxsize=None)
def _brax_backend() -> _Backend:
    import warnings

    import mujoco

    quiet_import_mjx()  # brax imports it
    from brax import kinematics as brax_kinematics
    from brax.io import mjcf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        # mjcf.load (not load_model) fuses the jointless base body into the world, as brax needs.
        sys = mjcf.load(panda.MJCF_PATH)
    mj = panda.mj_model()
    site = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, panda.FLANGE_SITE)
    # brax drops the fixed base body: its links are MuJoCo's link1..link7, one hinge each.
    link_names = list(sys.link_names)
    site_body_name = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, int(mj.site_bodyid[site]))
    link = link_names.index(site_body_name)
    if sys.q_size() != panda.NUM_JOINTS or len(link_names) != panda.NUM_JOINTS:
        raise RuntimeError(f"expected 7 hinge joints on 7 links in {panda.MJCF_PATH}")
    site_pos = jnp.asarray(mj.site_pos[site], dtype=jnp.float32)
    site_quat = jnp.asarray(mj.site_quat[site], dtype=jnp.float32)
    jnt_axis = jnp.asarray(sys.jnt_axis, dtype=jnp.float32)  # [7, 3], in each link's frame
    jnt_pos = jnp.asarray(sys.jnt_pos, dtype=jnp.float32)  # [7, 3]
    zeros = jnp.zeros((sys.qd_size(),), jnp.float32)

    def _links(q):
        x, _ = brax_kinematics.forward(sys, q, zeros.astype(q.dtype))
        return x

    def _pose(x) -> Pose:
        rot = x.rot[link]
        pos = x.pos[link] + quat_rotate(rot, site_pos.astype(rot.dtype))
        return Pose(pos, canonical_quat(quat_mul(rot, site_quat.astype(rot.dtype))))

    def pose(q):
        return _pose(_links(q))

    def pose_and_jac(q):
        x = _links(q)
        p = _pose(x)
        axes = quat_rotate(x.rot, jnt_axis.astype(x.rot.dtype))  # [7, 3] world axes
        anchors = x.pos + quat_rotate(x.rot, jnt_pos.astype(x.rot.dtype))  # [7, 3]
        # Only joints on the chain from the base to the site's link move it (all 7 here).
        lin = jnp.cross(axes, p.pos[None, :] - anchors)
        return p, jnp.concatenate([lin.T, axes.T], axis=0)

    return _Backend(pose, pose_and_jac)


def _backend(name: str) -> _Backend:
    # The first call may happen while a caller's jit is tracing: build the (cached) model constants
    # eagerly, so no tracer is stored in the cache.
    with jax.ensure_compile_time_eval():
        return _mjx_backend() if name == "mjx" else _brax_backend()


@functools.lru_cache(maxsize=None)
def _vmapped(name: str, what: str):
    # jit here only caches the compiled program for eager callers (op-by-op MJX is very slow);
    # inside a caller's jit it is inlined like any other function.
    return jax.jit(jax.vmap(getattr(_backend(name), what)))


def _batched(name: str, what: str, q: jax.Array):
    q = jnp.asarray(q)
    if q.shape[-1:] != (panda.NUM_JOINTS,):
        raise ValueError(f"joint angles must have shape [..., 7], got {q.shape}")
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.float32)
    batch = q.shape[:-1]
    flat = q.reshape((-1, panda.NUM_JOINTS))
    out = _vmapped(name, what)(flat)
    return jax.tree_util.tree_map(lambda a: a.reshape(batch + a.shape[1:]), out)


def ee_pose(q: jax.Array, backend: str | None = None) -> Pose:
    """Flange pose for joint angles ``q [..., 7]`` (rad): ``Pose(pos [..., 3], quat [..., 4])``."""
    return _batched(_resolve(backend), "pose", q)


def jacobian(q: jax.Array, backend: str | None = None) -> jax.Array:
    """Geometric Jacobian ``[..., 6, 7]`` of the flange (linear over angular rows, world frame)."""
    return ee_pose_and_jacobian(q, backend)[1]


def ee_pose_and_jacobian(q: jax.Array, backend: str | None = None) -> tuple[Pose, jax.Array]:
    """Pose and Jacobian in one pass (they share the forward kinematics)."""
    return _batched(_resolve(backend), "pose_and_jac", q)


class ArmKinematics(NamedTuple):
    """The real arm's end-effector pose and Jacobian along a trajectory (computed once, outside the slot loop).

    Attributes:
      pos: position ``[..., T, 3]`` (m).
      quat: unit quaternion ``[..., T, 4]`` (w, x, y, z), w >= 0.
      jac: geometric Jacobian ``[..., T, 6, 7]``.
    """

    pos: jax.Array
    quat: jax.Array
    jac: jax.Array


def along_trajectory(q: jax.Array, backend: str | None = None, chunk: int = 8192,
                     with_jacobian: bool = True) -> ArmKinematics:
    """Pose and Jacobian at every sample of ``q [..., T, 7]``, in chunks of ``chunk`` configurations so
    that memory stays bounded for long batches (``lax.map`` over chunks, ``vmap`` inside). With
    ``with_jacobian=False`` the Jacobian is not computed (``jac`` is None): a batch of 4096 episodes of
    50 s would need 34 GB for it."""
    q = jnp.asarray(q)
    if q.shape[-1:] != (panda.NUM_JOINTS,):
        raise ValueError(f"joint angles must have shape [..., 7], got {q.shape}")
    batch = q.shape[:-1]
    out = _along(_resolve(backend), int(chunk), bool(with_jacobian))(q.reshape((-1, panda.NUM_JOINTS)).astype(jnp.float32))
    return jax.tree_util.tree_map(lambda a: a.reshape(batch + a.shape[1:]), out)


@functools.lru_cache(maxsize=None)
def _along(name: str, chunk: int, with_jacobian: bool):
    be = _backend(name)
    if with_jacobian:
        fn = jax.vmap(be.pose_and_jac)
    else:
        fn = jax.vmap(lambda q: (be.pose(q), None))

    def run(flat: jax.Array) -> ArmKinematics:
        n = flat.shape[0]
        if n <= chunk:
            pose, jac = fn(flat)
        else:
            pad = (-n) % chunk
            padded = jnp.concatenate([flat, jnp.broadcast_to(flat[-1:], (pad, panda.NUM_JOINTS))], axis=0)
            pose, jac = jax.lax.map(fn, padded.reshape((-1, chunk, panda.NUM_JOINTS)))
            pose, jac = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:])[:n], (pose, jac))
        return ArmKinematics(pose.pos, pose.quat, jac)

    return jax.jit(run)


def single_pose_fn(backend: str | None = None) -> Callable[[jax.Array], Pose]:
    """The un-batched pose function ``q [7] -> Pose(pos [3], quat [4])`` of a backend, for use inside
    scanned code (no reshapes, no vmap)."""
    return _backend(_resolve(backend)).pose
