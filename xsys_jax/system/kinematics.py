"""Forward kinematics and the geometric Jacobian of the Panda's flange (paper eq. 7 and appendix A).

Three JAX backends read the same MJCF (``xsys_jax/assets/panda.xml``):

* ``"mjx"`` -- MuJoCo MJX: ``mjx.kinematics`` + ``mjx.com_pos`` + ``mjx.jac``. Fast on a GPU, slow on
  XLA:CPU (milliseconds per call).
* ``"brax"`` -- ``brax.io.mjcf.load`` + ``brax.kinematics.forward``; the Jacobian is assembled from the
  link frames, column i = [a_i x (p - o_i); a_i] with a_i, o_i the world axis and anchor of joint i.
* ``"chain"`` -- the serial chain from the world to the flange as a product of 4 x 4 homogeneous
  transforms, each body's fixed offset and each hinge's rotation about its anchor (MuJoCo's compiled
  model of the MJCF gives the constants), written out entry by entry, so that a batch's kinematics is
  elementwise work on arrays of the batch's shape, which XLA fuses; the Jacobian as brax's. XLA compiles
  it faster than the other two, whose optimised programs are larger, on a GPU as on the CPU, where it
  also runs faster.

``backend=None`` is the chain (:data:`DEFAULT_BACKEND`). :func:`along_trajectory` runs the chain as one
Pallas kernel on a GPU (:mod:`xsys_jax.system.kinematics_kernel`). All three are tested against MuJoCo's C ``mj_kinematics`` / ``mj_jacSite`` and the paper's D-H chain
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

from xsys_jax.system import kinematics_kernel, model as panda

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
    entries: Callable | None = None  # the chain's entries of the angles (kinematics_kernel.along)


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


# The chain's arithmetic is written entry by entry: a matrix is a nested list of entries, each a float32
# constant (np.float32) or an array of any batch shape, so that the whole chain is elementwise work on
# the batch, which XLA fuses. A constant 0 or 1 is not multiplied by: x * 0 and x + 0 drop out, x * 1 is x,
# exactly, in the order the full products would add the other terms.


def _is(a, value: float) -> bool:
    return isinstance(a, np.floating) and a == value


def _mul(a, b):
    if _is(a, 0.0) or _is(b, 0.0):
        return np.float32(0.0)
    if _is(a, 1.0):
        return b
    return a if _is(b, 1.0) else a * b


def _add(a, b):
    if _is(a, 0.0):
        return b
    return a if _is(b, 0.0) else a + b


def _sub(a, b):
    if _is(b, 0.0):
        return a
    return -b if _is(a, 0.0) else a - b


def _dot(terms) -> object:
    """``sum(a * b for a, b in terms)``, left to right, with :func:`_mul` and :func:`_add`."""
    out = np.float32(0.0)
    for a, b in terms:
        out = _add(out, _mul(a, b))
    return out


def _constant(m: np.ndarray) -> list:
    """A constant homogeneous transform ``[4, 4]`` as its top three rows of float32 entries."""
    return [[np.float32(v) for v in row] for row in np.asarray(m)[:3]]


def _compose(a: list, b: list) -> list:
    """``a @ b`` of two homogeneous transforms (each its top three rows; the bottom row is (0, 0, 0, 1))."""
    return [[_dot((a[i][k], b[k][j]) for k in range(3)) if j < 3
             else _add(_dot((a[i][k], b[k][3]) for k in range(3)), a[i][3]) for j in range(4)] for i in range(3)]


def _rotate(r: list, v: np.ndarray) -> list:
    """``r @ v`` for the rotation block of ``r`` and a constant vector ``v [3]``."""
    return [_dot((r[i][k], np.float32(v[k])) for k in range(3)) for i in range(3)]


def _hinge(axis: np.ndarray, anchor: np.ndarray, c, s) -> list:
    """The transform (top three rows) of a turn by the angle of cosine ``c`` and sine ``s`` about the unit
    ``axis`` through ``anchor`` (both in the body's frame): Rodrigues' rotation, then the anchor kept."""
    x, y, z = (float(v) for v in axis)
    k = 1.0 - c
    f = np.float32
    rot = [[_add(c, _mul(f(x * x), k)), _sub(_mul(f(x * y), k), _mul(f(z), s)), _add(_mul(f(x * z), k), _mul(f(y), s))],
           [_add(_mul(f(y * x), k), _mul(f(z), s)), _add(c, _mul(f(y * y), k)), _sub(_mul(f(y * z), k), _mul(f(x), s))],
           [_sub(_mul(f(z * x), k), _mul(f(y), s)), _add(_mul(f(z * y), k), _mul(f(x), s)), _add(c, _mul(f(z * z), k))]]
    moved = _rotate(rot, anchor)
    return [rot[i] + [_sub(f(anchor[i]), moved[i])] for i in range(3)]


def _matrix_quat_entries(r) -> list:
    """A unit quaternion (w >= 0, its four entries) of the rotation ``r`` (``r[i][j]``: an array ``[3, 3]``
    or nested entries): Shepperd's method, from the largest of the trace and the diagonal (the first of
    them where two are equal), so that no candidate divides by a small number."""
    m00, m11, m22 = r[0][0], r[1][1], r[2][2]
    tr = m00 + m11 + m22
    cands = [
        [1.0 + tr, r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]],
        [r[2][1] - r[1][2], 1.0 + m00 - m11 - m22, r[0][1] + r[1][0], r[0][2] + r[2][0]],
        [r[0][2] - r[2][0], r[0][1] + r[1][0], 1.0 - m00 + m11 - m22, r[1][2] + r[2][1]],
        [r[1][0] - r[0][1], r[0][2] + r[2][0], r[1][2] + r[2][1], 1.0 - m00 - m11 + m22],
    ]
    first = (tr >= m00) & (tr >= m11) & (tr >= m22)
    second = (m00 >= m11) & (m00 >= m22)
    third = m11 >= m22
    quat = [jnp.where(first, a, jnp.where(second, b, jnp.where(third, c, d))) for a, b, c, d in zip(*cands)]
    norm = jnp.sqrt(quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3])
    quat = [v / norm for v in quat]
    return [jnp.where(quat[0] < 0, -v, v) for v in quat]


def _matrix_quat(r: jax.Array) -> jax.Array:
    """:func:`_matrix_quat_entries` of a rotation matrix ``r [3, 3]``, as ``[4]``."""
    return jnp.stack(_matrix_quat_entries(r))


def _cross(a: list, b: list) -> list:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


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
        offset = _constant(_transform(_quat_matrix(mj.body_quat[b]), mj.body_pos[b]))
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
    site_t = _constant(_transform(_quat_matrix(mj.site_quat[site]), mj.site_pos[site]))
    qpos0 = np.asarray(mj.qpos0, float)  # a hinge turns by its angle from the model's reference configuration

    def _frames(q):
        """The flange's world transform (top three rows) and, in the order of ``q`` (a list of the seven
        angles' arrays), each joint's body frame before its turn, with its axis and anchor there."""
        t, joints = None, []
        for offset, h in links:
            t = offset if t is None else _compose(t, offset)
            if h is not None:
                adr, axis, anchor = h
                joints.append((adr, t, axis, anchor))
                angle = q[adr] - np.float32(qpos0[adr])
                t = _compose(t, _hinge(axis, anchor, jnp.cos(angle), jnp.sin(angle)))
        return _compose(t, site_t), [j[1:] for j in sorted(joints, key=lambda j: j[0])]

    def entries(q, with_jacobian: bool) -> list:
        """The pose's 7 entries (position, then quaternion) and, ``with_jacobian``, the Jacobian's 42 (row
        by row) of the seven angles' arrays ``q``, each an array of their shape."""
        flange, joints = _frames(q)
        p = [flange[i][3] for i in range(3)]
        out = p + _matrix_quat_entries(flange)
        if with_jacobian:
            lin, ang = [], []
            for t, a, o in joints:
                axis = _rotate(t, a)
                anchor = [_add(t[i][3], v) for i, v in enumerate(_rotate(t, o))]
                lin.append(_cross(axis, [p[i] - anchor[i] for i in range(3)]))
                ang.append(axis)
            out += [col[i] for cols in (lin, ang) for i in range(3) for col in cols]
        shape = jnp.shape(q[0])
        return [jnp.broadcast_to(jnp.asarray(v, jnp.float32), shape) for v in out]

    def _split(q, with_jacobian):
        out = entries([q[..., j] for j in range(q.shape[-1])], with_jacobian)
        pose = Pose(jnp.stack(out[:3], axis=-1), jnp.stack(out[3:7], axis=-1))
        if not with_jacobian:
            return pose
        jac = jnp.stack([jnp.stack(out[7 + 7 * r: 14 + 7 * r], axis=-1) for r in range(6)], axis=-2)
        return pose, jac

    def pose(q):
        return _split(q, False)

    def pose_and_jac(q):
        return _split(q, True)

    return _Backend(pose, pose_and_jac, entries)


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
    that memory stays bounded for long batches (``lax.map`` over chunks, ``vmap`` inside; for the chain,
    the kernel of :mod:`~xsys_jax.system.kinematics_kernel` where it is enabled). With
    ``with_jacobian=False`` the Jacobian is not computed (``jac`` is None): a batch of 4096 episodes of
    50 s would need 34 GB for it."""
    q = jnp.asarray(q)
    if q.shape[-1:] != (panda.NUM_JOINTS,):
        raise ValueError(f"joint angles must have shape [..., 7], got {q.shape}")
    batch = q.shape[:-1]
    run = _along(_resolve(backend), int(chunk), bool(with_jacobian), kinematics_kernel.enabled())
    out = run(q.reshape((-1, panda.NUM_JOINTS)).astype(jnp.float32))
    return jax.tree_util.tree_map(lambda a: a.reshape(batch + a.shape[1:]), out)


@functools.lru_cache(maxsize=None)
def _along(name: str, chunk: int, with_jacobian: bool, kernel: bool):
    be = _backend(name)
    if kernel and be.entries is not None:
        def fn(flat):
            pos, quat, jac = kinematics_kernel.along(be.entries, flat, with_jacobian)
            return Pose(pos, quat), jac
    elif with_jacobian:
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
