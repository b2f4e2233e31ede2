"""Kinematics: both JAX backends against MuJoCo's C functions, the paper's D-H chain and finite differences.

Tolerances (float32 JAX against float64 references): position 1e-5 m, quaternion 1e-5, Jacobian 1e-5.
Measured when written: at most 6e-7 for every backend and quantity.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from xsys_jax.system import kinematics as K
from xsys_jax.system import model as M

TOL = 1e-5
N_CONFIGS = 200


def random_configs(n, seed=0):
    lim = M.limits()
    return np.random.default_rng(seed).uniform(lim.q_min, lim.q_max, size=(n, 7))


def mujoco_reference(q):
    """Flange position, quaternion (w >= 0) and 6x7 Jacobian from MuJoCo's C library, float64."""
    m = M.mj_model()
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    pos, quat, jac = [], [], []
    for qi in q:
        d.qpos[:] = qi
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jacSite(m, d, jacp, jacr, site)
        qt = np.zeros(4)
        mujoco.mju_mat2Quat(qt, d.site_xmat[site])
        qt *= 1.0 if qt[0] >= 0 else -1.0
        pos.append(d.site_xpos[site].copy())
        quat.append(qt)
        jac.append(np.vstack([jacp, jacr]))
    return np.array(pos), np.array(quat), np.array(jac)


def rotmat_to_quat(r):
    """Shepperd's method in NumPy, w >= 0 (an independent check of the quaternions)."""
    out = []
    for m in r.reshape(-1, 3, 3):
        tr = np.trace(m)
        if tr > 0:
            s = 2.0 * np.sqrt(1.0 + tr)
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        else:
            i = int(np.argmax(np.diag(m)))
            j, k = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
            q = np.zeros(4)
            q[0] = (m[k, j] - m[j, k]) / s
            q[1 + i] = 0.25 * s
            q[1 + j] = (m[j, i] + m[i, j]) / s
            q[1 + k] = (m[k, i] + m[i, k]) / s
        q = np.asarray(q)
        out.append(q if q[0] >= 0 else -q)
    return np.array(out).reshape(r.shape[:-2] + (4,))


@pytest.fixture(scope="module")
def configs():
    """Random configurations within the limits, the first replaced by q = 0 (the hand-worked pose)."""
    c = random_configs(N_CONFIGS)
    c[0] = 0.0
    return c


@pytest.fixture(scope="module")
def reference(configs):
    return mujoco_reference(configs)


@pytest.fixture(scope="module", params=K.BACKENDS)
def computed(request, configs):
    fn = jax.jit(lambda q: K.ee_pose_and_jacobian(q, backend=request.param))
    pose, jac = fn(jnp.asarray(configs, jnp.float32))
    return request.param, np.asarray(pose.pos), np.asarray(pose.quat), np.asarray(jac)


def test_dh_chain_matches_mujoco(configs, reference):
    """The MJCF encodes the paper's Table III: its C kinematics equal the plain D-H product (float64)."""
    pos, quat, jac = reference
    dh_pos, dh_rot = M.dh_forward(configs)
    np.testing.assert_allclose(dh_pos, pos, atol=1e-12)
    np.testing.assert_allclose(rotmat_to_quat(dh_rot), quat, atol=1e-12)
    np.testing.assert_allclose(M.dh_jacobian(configs), jac, atol=1e-12)


def test_zero_pose_by_hand(computed, configs):
    """At q = 0 the D-H chain gives x = a4 + a5... worked out: x = 0.0825 - 0.0825 + 0.088 = 0.088,
    z = 0.333 + 0.316 + 0.384 - 0.107 = 0.926 (the flange points down), orientation RotX(pi); every
    backend gives it (the first of the fixture's configurations, in its compiled program)."""
    pos, rot = M.dh_forward(np.zeros(7))
    np.testing.assert_allclose(pos, [0.088, 0.0, 0.926], atol=1e-12)
    np.testing.assert_allclose(rot, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    backend, p, q, _ = computed
    assert not configs[0].any()
    np.testing.assert_allclose(p[0], [0.088, 0.0, 0.926], atol=TOL, err_msg=backend)
    np.testing.assert_allclose(q[0], [0.0, 1.0, 0.0, 0.0], atol=TOL, err_msg=backend)


def test_pose_matches_mujoco(computed, reference):
    backend, pos, quat, _ = computed
    ref_pos, ref_quat, _ = reference
    assert np.abs(pos - ref_pos).max() < TOL, backend
    # q and -q are the same rotation; both sides are canonicalised to w >= 0, but guard w ~ 0.
    dist = np.minimum(np.abs(quat - ref_quat).max(-1), np.abs(quat + ref_quat).max(-1))
    assert dist.max() < TOL, backend
    np.testing.assert_allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-6)
    assert np.all(quat[:, 0] >= 0)


def test_jacobian_matches_mujoco_and_dh(computed, reference, configs):
    backend, _, _, jac = computed
    assert jac.shape == (N_CONFIGS, 6, 7)
    assert np.abs(jac - reference[2]).max() < TOL, backend
    assert np.abs(jac - M.dh_jacobian(configs)).max() < TOL, backend


def test_jacobian_matches_finite_differences(computed, configs):
    """Linear rows = d pos / d q; angular rows = the angular velocity implied by d R / d q,
    skew(omega) = dR/dq R^T. Central differences (step 1e-5, error O(h^2) ~ 1e-9) of the float64 D-H
    chain check the float32 backends."""
    backend, _, _, jac = computed
    h = 1e-5
    for n in range(20):
        q = configs[n]
        _, r0 = M.dh_forward(q)
        fd = np.zeros((6, 7))
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            p_plus, r_plus = M.dh_forward(q + dq)
            p_minus, r_minus = M.dh_forward(q - dq)
            fd[:3, i] = (p_plus - p_minus) / (2 * h)
            w = (r_plus - r_minus) / (2 * h) @ r0.T
            fd[3:, i] = [w[2, 1], w[0, 2], w[1, 0]]
        np.testing.assert_allclose(jac[n], fd, atol=TOL, err_msg=backend)


def test_any_batch_shape(configs):
    """Batch handling is shared by the backends: check it on the chain (cheapest to compile)."""
    q = jnp.asarray(configs[:24].reshape(2, 3, 4, 7), jnp.float32)
    pose = K.ee_pose(q, backend="chain")
    jac = K.jacobian(q, backend="chain")
    assert pose.pos.shape == (2, 3, 4, 3) and pose.quat.shape == (2, 3, 4, 4) and jac.shape == (2, 3, 4, 6, 7)
    flat = K.ee_pose(q.reshape(-1, 7), backend="chain")
    np.testing.assert_allclose(pose.pos.reshape(-1, 3), flat.pos, atol=1e-6)
    single = K.ee_pose(q[1, 2, 3], backend="chain")
    assert single.pos.shape == (3,)
    np.testing.assert_allclose(single.pos, pose.pos[1, 2, 3], atol=1e-6)


def test_default_backend_is_the_chain():
    assert K.DEFAULT_BACKEND == "chain"
    q = jnp.asarray(M.NOMINAL_POSE, jnp.float32) + 0.1
    np.testing.assert_array_equal(K.ee_pose(q).pos, K.ee_pose(q, backend="chain").pos)
    with pytest.raises(ValueError, match="backend"):
        K.ee_pose(jnp.zeros(7), backend="pinocchio")
    with pytest.raises(ValueError, match=r"\[\.\.\., 7\]"):
        K.ee_pose(jnp.zeros((3, 6)))


def test_along_trajectory_chunks_match_direct(configs):
    """The chunked precompute equals one vmap, including the padded last chunk."""
    q = jnp.asarray(configs[:150].reshape(3, 50, 7), jnp.float32)
    chunked = K.along_trajectory(q, backend="chain", chunk=64)  # 150 = 2 full chunks + a padded one
    pose, jac = K.ee_pose_and_jacobian(q, backend="chain")
    assert chunked.pos.shape == (3, 50, 3) and chunked.jac.shape == (3, 50, 6, 7)
    np.testing.assert_allclose(chunked.pos, pose.pos, atol=1e-6)
    np.testing.assert_allclose(chunked.quat, pose.quat, atol=1e-6)
    np.testing.assert_allclose(chunked.jac, jac, atol=1e-6)


def test_quaternion_helpers_by_hand():
    # 90 degrees about z, then rotate x -> y.
    qz = jnp.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(K.quat_rotate(qz, jnp.array([1.0, 0.0, 0.0])), [0.0, 1.0, 0.0], atol=1e-7)
    # two 90-degree turns about z make 180 degrees about z: (0, 0, 0, 1).
    np.testing.assert_allclose(K.quat_mul(qz, qz), [0.0, 0.0, 0.0, 1.0], atol=1e-7)
    np.testing.assert_allclose(K.canonical_quat(jnp.array([-2.0, 0.0, 0.0, 0.0])), [1.0, 0.0, 0.0, 0.0])


def test_chain_rotation_to_quaternion_by_hand():
    """Shepperd's method takes each of its four branches on a rotation that picks it: the identity (the
    trace largest) and half turns about x, y and z (that axis's diagonal entry largest)."""
    half = np.sqrt(0.5)
    cases = [
        (np.eye(3), [1.0, 0.0, 0.0, 0.0]),
        (np.diag([1.0, -1.0, -1.0]), [0.0, 1.0, 0.0, 0.0]),
        (np.diag([-1.0, 1.0, -1.0]), [0.0, 0.0, 1.0, 0.0]),
        (np.diag([-1.0, -1.0, 1.0]), [0.0, 0.0, 0.0, 1.0]),
        (np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [half, 0.0, 0.0, half]),  # 90 deg about z
    ]
    for r, quat in cases:
        np.testing.assert_allclose(K._matrix_quat(jnp.asarray(r, jnp.float32)), quat, atol=1e-7)


def test_the_kinematics_kernel_is_the_chain_and_mujoco(configs, reference, monkeypatch):
    """``along_trajectory`` through the Pallas kernel (forced: its interpreter off a GPU) against the
    chain's XLA fusions to 1e-6 and MuJoCo's C functions to TOL: under vmap, as each episode's segment is
    run (100 configurations a trajectory, part of one program's block), through the chunked path,
    without the Jacobian, and on no configurations at all."""
    from xsys_jax.system import kinematics_kernel

    q = jnp.asarray(configs.reshape(2, 100, 7), jnp.float32)

    def kin(**kw):
        return jax.jit(jax.vmap(lambda e: K.along_trajectory(e, backend="chain", **kw)))(q)

    monkeypatch.setattr(kinematics_kernel, "ENABLED", False)
    assert not kinematics_kernel.enabled()
    xla, xla_pose = kin(), kin(with_jacobian=False)
    monkeypatch.setattr(kinematics_kernel, "ENABLED", True)
    assert "pallas_call" in str(jax.make_jaxpr(lambda e: K.along_trajectory(e, backend="chain"))(q[0]))
    kernel, pose = kin(), kin(with_jacobian=False)
    chunked = K.along_trajectory(q.reshape(-1, 7), backend="chain", chunk=64)  # 4 chunks, the last padded
    assert pose.jac is None and kernel.jac.shape == (2, 100, 6, 7)
    empty = K.along_trajectory(jnp.zeros((0, 7)), backend="chain")  # no configurations, one program
    assert empty.pos.shape == (0, 3) and empty.quat.shape == (0, 4) and empty.jac.shape == (0, 6, 7)
    pos, quat, jac = (a.reshape(configs.shape[:1] + a.shape[2:]) for a in (kernel.pos, kernel.quat, kernel.jac))
    for got, want in ((pos, reference[0]), (quat, reference[1]), (jac, reference[2])):
        assert np.abs(np.asarray(got) - want).max() < TOL
    for a, b in ((kernel.pos, xla.pos), (kernel.quat, xla.quat), (kernel.jac, xla.jac), (pose.pos, xla_pose.pos),
                 (pose.quat, xla_pose.quat), (chunked.jac, xla.jac.reshape(-1, 6, 7)),
                 (chunked.quat, xla.quat.reshape(-1, 4))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
