"""Forward kinematics and the geometric Jacobian of the Panda's flange (paper eq. 7 and appendix A).

Three JAX backends read the same MJCF (``xsys_jax/assets/panda.xml``):

* ``"mjx"`` -- MuJoCo MJX: ``mjx.kinematics`` + ``mjx.com_pos`` + ``mjx.jac``. Fast on a GPU, slow on
  XLA:CPU (milliseconds per call).
* ``"brax"`` -- ``brax.io.mjcf.load`` + ``brax.kinematics.forward``; the Jacobian is assembled from the
  link frames, column i = [a_i x (p - o_i); a_i] with a_i, o_i the world axis and anchor of joint i.
* ``"chain"`` -- the serial chain from the world to the flange as a product of 4 x 4 homogeneous
  transforms, each body's fixed offset and each hinge's rotation about its anchor (MuJoCo's compiled
  model of the MJCF gives the constants), each small matrix product written out as a sum of outer
  products, elementwise work that XLA fuses; the Jacobian as brax's. XLA compiles it faster than the
  other two, whose optimised programs are larger, on a GPU as on the CPU, where it also runs faster.

``backend=None`` is the chain (:data:`DEFAULT_BACKEND`). All three are tested against MuJoCo's C ``mj_kinematics`` / ``mj_jacSite`` and the paper's D-H chain
(:mod:`xsys_jax.system.model`).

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
import numpy as np

from xsys_jax.system import model as panda

__all__ = [
    "BACKENDS",
    "Pose",
    "DEFAULT_BACKEND",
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

BACKENDS = ("mjx", "brax", "chain")


class Pose(NamedTuple):
    """An end-effector pose.

    Attributes:
      pos: position ``[..., 3]`` (m), world frame.
      quat: unit quaternion ``[..., 4]`` (w, x, y, z), w >= 0.
    """

    pos: jax.Array
    quat: jax.Array


DEFAULT_BACKEND = "chain"
"""The backend of ``backend=None``, on every platform (the measurements are in results/bench/NOTES.md)."""


def _resolve(backend: str | None) -> str:
    if backend is None:
        return DEFAULT_BACKEND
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


def _quat_matrix(quat) -> np.ndarray:
    """The rotation matrix ``[3, 3]`` of a unit quaternion (w, x, y, z) (NumPy, for model constants)."""
    w, x, y, z = (float(v) for v in quat)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _transform(rot, pos) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, pos
    return t


def _matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a @ b`` for small matrices as a sum of outer products, elementwise work that XLA fuses. Not a dot
    nor a multiply and a sum: XLA:CPU hands those to a library call per product (slower here), and one
    such call crashed on a vmapped sweep's program (``tests/test_front.py``'s family statistic)."""
    out = a[..., :, 0:1] * b[..., 0:1, :]
    for k in range(1, a.shape[-1]):
        out = out + a[..., :, k:k + 1] * b[..., k:k + 1, :]
    return out


def _times(m: jax.Array, v: np.ndarray) -> jax.Array:
    """``m @ v`` for a matrix ``[3, 3]`` and a constant vector ``[3]``, elementwise as :func:`_matmul`."""
    return sum(m[..., :, k] * float(v[k]) for k in range(len(v)))


def _hinge(axis: np.ndarray, anchor: np.ndarray, c: jax.Array, s: jax.Array) -> jax.Array:
    """The transform ``[4, 4]`` of a turn by the angle of cosine ``c`` and sine ``s`` about the unit
    ``axis`` through ``anchor`` (both in the body's frame): Rodrigues' rotation, then the anchor kept."""
    x, y, z = (float(v) for v in axis)
    k = 1.0 - c
    rot = jnp.stack([jnp.stack([c + x * x * k, x * y * k - z * s, x * z * k + y * s]),
                     jnp.stack([y * x * k + z * s, c + y * y * k, y * z * k - x * s]),
                     jnp.stack([z * x * k - y * s, z * y * k + x * s, c + z * z * k])])
    p = jnp.asarray(anchor, c.dtype)
    top = jnp.concatenate([rot, (p - _times(rot, anchor))[:, None]], axis=1)
    return jnp.concatenate([top, jnp.asarray([[0.0, 0.0, 0.0, 1.0]], c.dtype)], axis=0)


def _matrix_quat(r: jax.Array) -> jax.Array:
    """A unit quaternion (w >= 0) of the rotation matrix ``r [3, 3]``: Shepperd's method, from the largest
    of the trace and the diagonal, so that no candidate divides by a small number."""
    m00, m11, m22 = r[0, 0], r[1, 1], r[2, 2]
    tr = m00 + m11 + m22
    cands = [
        jnp.stack([1.0 + tr, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
        jnp.stack([r[2, 1] - r[1, 2], 1.0 + m00 - m11 - m22, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]),
        jnp.stack([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1.0 - m00 + m11 - m22, r[1, 2] + r[2, 1]]),
        jnp.stack([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1.0 - m00 - m11 + m22]),
    ]
    k = jnp.argmax(jnp.stack([tr, m00, m11, m22]))
    quat = jnp.where(k == 0, cands[0], jnp.where(k == 1, cands[1], jnp.where(k == 2, cands[2], cands[3])))
    return canonical_quat(quat)


@functools.lru_cache(maxsize=None)
def _chain_backend() -> _Backend:
    import mujoco

    mj = panda.mj_model()
    site = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, panda.FLANGE_SITE)
    bodies, b = [], int(mj.site_bodyid[site])
    while b != 0:  # the site's body up to the world
        bodies.append(b)
        b = int(mj.body_parentid[b])
    links = []  # per body from the base: its fixed transform in its parent, then its hinge (or None)
    for b in reversed(bodies):
        offset = _transform(_quat_matrix(mj.body_quat[b]), mj.body_pos[b])
        if mj.body_jntnum[b] == 0:
            links.append((offset, None))
            continue
        j = int(mj.body_jntadr[b])
        if mj.body_jntnum[b] != 1 or mj.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise RuntimeError(f"{panda.MJCF_PATH}: the chain backend needs one hinge per moving body")
        adr = int(mj.jnt_qposadr[j])
        links.append((offset, (adr, np.asarray(mj.jnt_axis[j]), np.asarray(mj.jnt_pos[j]))))
    if sum(h is not None for _, h in links) != panda.NUM_JOINTS:
        raise RuntimeError(f"expected {panda.NUM_JOINTS} hinge joints from the base to the flange in {panda.MJCF_PATH}")
    site_t = _transform(_quat_matrix(mj.site_quat[site]), mj.site_pos[site])
    qpos0 = np.asarray(mj.qpos0, float)  # a hinge turns by its angle from the model's reference configuration

    def _frames(q):
        """The flange's world transform ``[4, 4]`` and, in the order of ``q``, each joint's body frame
        ``[4, 4]`` before its turn, with its axis and anchor there."""
        angle = q - jnp.asarray(qpos0, q.dtype)
        c, s = jnp.cos(angle), jnp.sin(angle)
        t, joints = None, []
        for offset, h in links:
            off = jnp.asarray(offset, q.dtype)
            t = off if t is None else _matmul(t, off)
            if h is not None:
                adr, axis, anchor = h
                joints.append((adr, t, axis, anchor))
                t = _matmul(t, _hinge(axis, anchor, c[adr], s[adr]))
        return _matmul(t, jnp.asarray(site_t, q.dtype)), [j[1:] for j in sorted(joints, key=lambda j: j[0])]

    def pose(q):
        flange, _ = _frames(q)
        return Pose(flange[:3, 3], _matrix_quat(flange[:3, :3]))

    def pose_and_jac(q):
        flange, joints = _frames(q)
        p = Pose(flange[:3, 3], _matrix_quat(flange[:3, :3]))
        axes = jnp.stack([_times(t[:3, :3], a) for t, a, _ in joints])  # [7, 3]
        anchors = jnp.stack([t[:3, 3] + _times(t[:3, :3], o) for t, _, o in joints])
        lin = jnp.cross(axes, p.pos[None, :] - anchors)
        return p, jnp.concatenate([lin.T, axes.T], axis=0)

    return _Backend(pose, pose_and_jac)


_BUILDERS = {"mjx": _mjx_backend, "brax": _brax_backend, "chain": _chain_backend}


def _backend(name: str) -> _Backend:
    # The first call may happen while a caller's jit is tracing: build the (cached) model constants
    # eagerly, so no tracer is stored in the cache.
    with jax.ensure_compile_time_eval():
        return _BUILDERS[name]()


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
