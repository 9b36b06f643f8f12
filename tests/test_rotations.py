"""Rotation conversions against scipy's independent implementation, on NumPy and under jit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scemos_jax import rotations as R


@pytest.fixture
def rotvecs():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(4, 5, 3)) * rng.uniform(0, 3.0, size=(4, 5, 1))
    v[0, 0] = 0.0  # identity
    v[0, 1] = [1e-7, 0, 0]  # tiny angle
    v[0, 2] = [np.pi, 0, 0]  # half turn
    return v.astype(np.float32)


def _sp(v):
    return Rotation.from_rotvec(v.reshape(-1, 3).astype(np.float64))


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_axis_angle_matrix_quat_against_scipy(rotvecs, xp):
    a = xp.asarray(rotvecs)
    ref_m = _sp(rotvecs).as_matrix().reshape(4, 5, 3, 3)
    np.testing.assert_allclose(np.asarray(R.axis_angle_to_matrix(a)), ref_m, atol=2e-6)
    ref_q = _sp(rotvecs).as_quat(scalar_first=True).reshape(4, 5, 4)
    q = np.asarray(R.matrix_to_quat(xp.asarray(ref_m.astype(np.float32))))
    # same rotation up to the quaternion sign
    dots = np.abs(np.sum(q * ref_q, axis=-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-5)
    aa = np.asarray(R.quat_to_axis_angle(xp.asarray(ref_q.astype(np.float32))))
    np.testing.assert_allclose(_sp(aa).as_matrix(), _sp(rotvecs).as_matrix(), atol=2e-6)


def test_quat_mul_matches_matrix_product(rotvecs):
    q1 = R.axis_angle_to_quat(rotvecs)
    q2 = R.axis_angle_to_quat(rotvecs[::-1])
    m = R.quat_to_matrix(R.quat_mul(q1, q2))
    np.testing.assert_allclose(m, R.quat_to_matrix(q1) @ R.quat_to_matrix(q2), atol=2e-6)
    ident = R.quat_mul(q1, R.quat_conj(q1))
    np.testing.assert_allclose(ident, np.broadcast_to([1, 0, 0, 0], ident.shape), atol=1e-6)


def test_rot6d_round_trip_and_gram_schmidt(rotvecs):
    m = R.axis_angle_to_matrix(rotvecs)
    d6 = R.matrix_to_rot6d(m)
    assert d6.shape == (4, 5, 6)
    np.testing.assert_allclose(d6[..., :3], m[..., :, 0], atol=0)  # first column
    np.testing.assert_allclose(R.rot6d_to_matrix(d6), m, atol=2e-6)
    # Gram-Schmidt of a perturbed 6D gives a proper rotation whose first column is the normalised input.
    rng = np.random.default_rng(1)
    noisy = (d6 * 2.5 + rng.normal(scale=0.2, size=d6.shape)).astype(np.float32)
    mm = R.rot6d_to_matrix(noisy)
    np.testing.assert_allclose(mm @ np.swapaxes(mm, -1, -2), np.broadcast_to(np.eye(3), mm.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(mm), 1.0, atol=1e-5)
    a1 = noisy[..., :3] / np.linalg.norm(noisy[..., :3], axis=-1, keepdims=True)
    np.testing.assert_allclose(mm[..., :, 0], a1, atol=1e-6)
    # second column stays in the plane of the two input vectors
    n = np.cross(noisy[..., :3], noisy[..., 3:])
    np.testing.assert_allclose(np.sum(mm[..., :, 1] * n, -1) / np.linalg.norm(n, axis=-1), 0.0, atol=1e-5)


def test_jit_matches_numpy(rotvecs):
    f = jax.jit(lambda v: R.rot6d_to_matrix(R.matrix_to_rot6d(R.quat_to_matrix(R.axis_angle_to_quat(v)))))
    np.testing.assert_allclose(np.asarray(f(jnp.asarray(rotvecs))), R.axis_angle_to_matrix(rotvecs), atol=2e-6)


def test_axis_angle_gradient_finite_at_zero():
    g = jax.grad(lambda v: jnp.sum(R.axis_angle_to_matrix(v)))(jnp.zeros(3, jnp.float32))
    assert np.isfinite(np.asarray(g)).all()


def test_yaw_and_heading():
    yaw = np.array([0.0, np.pi / 2, -2.0, 3.0], np.float32)
    m = R.yaw_matrix(yaw)
    np.testing.assert_allclose(m, Rotation.from_euler("y", yaw[:, None]).as_matrix(), atol=1e-6)
    # +Z turns to (sin h, 0, cos h); heading_of recovers the yaw even with pitch/roll added
    np.testing.assert_allclose(m[1, :, 2], [1, 0, 0], atol=1e-6)
    tilt = R.axis_angle_to_matrix(np.array([[0.3, 0, 0.2]] * 4, np.float32))
    np.testing.assert_allclose(R.heading_of(m @ tilt), yaw, atol=0.2)  # projection of a tilted forward axis
    np.testing.assert_allclose(R.heading_of(m), yaw, atol=1e-6)
    v = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    np.testing.assert_allclose(R.rotate_y(v, yaw), np.einsum("bij,bj->bi", m, v), atol=1e-6)
