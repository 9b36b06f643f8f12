"""Motion features: round trips, canonical frame, invariance, contacts, normalisation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import gait

from scemos_jax import motion as M
from scemos_jax import rotations as R
from scemos_jax.skeleton import FOOT_JOINTS, JOINT


@pytest.fixture
def walk():
    pos, q = gait(81, heading=0.7, start=(1.5, -2.0), speed=1.2, seed=3)
    # lift part of the walk onto a 0.3 m step so heights are not constant
    pos = pos.copy()
    pos[40:] += np.array([0.0, 0.3, 0.0], np.float32)
    return pos, R.quat_to_rot6d(q).astype(np.float32), M.foot_contacts(pos)


def test_layout():
    assert M.FEATURE_DIM == 268
    assert (M.ROOT.stop, M.ROT.stop, M.POS.stop, M.VEL.stop) == (3, 135, 198, 264)


def test_round_trip_to_world_positions_below_1mm(walk):
    pos, rot6, con = walk
    feats, start = M.encode(pos[1:], rot6[1:], con[1:], prev_positions=pos[0])
    assert feats.shape == (80, 268)
    # the full round trip the model sees: normalise -> (model) -> denormalise -> decode
    norm = M.Normalizer(feats.mean(0), np.maximum(feats.std(0), 1e-3))
    back = norm.denormalize(norm.normalize(feats))
    err = np.abs(M.decode_world_positions(back, start) - pos[1:]).max()
    assert err < 1e-3
    np.testing.assert_allclose(M.decode_rotations(feats)[:, 1:], R.rot6d_to_matrix(rot6[1:, 1:]), atol=1e-6)


def test_canonical_window_origin_facing_z_floor_kept(walk):
    pos, rot6, con = walk
    feats, start = M.encode(pos, rot6, con)
    np.testing.assert_allclose(start, [pos[0, 0, 0], pos[0, 0, 2], M.heading_of_rot6d(rot6[0, 0])], atol=1e-6)
    assert abs(start[2] - 0.7) < 0.06  # the walk's heading, plus its small sway
    local = M.decode_positions(feats)
    np.testing.assert_allclose(local[0, 0, [0, 2]], [0.0, 0.0], atol=1e-6)
    _root, heading = M.decode_root(feats)
    assert abs(heading[0]) < 1e-5  # faces +Z
    # heights are never shifted: every joint keeps its world height
    np.testing.assert_allclose(local[..., 1], pos[..., 1], atol=1e-5)
    # left is +X: the left hip is on the +X side of the pelvis in the first frame
    assert local[0, JOINT["left_hip"], 0] > local[0, 0, 0]
    # no previous frame: zero first displacement and velocity
    np.testing.assert_allclose(feats[0, [0, 2]], 0.0)
    np.testing.assert_allclose(feats[0, M.VEL], 0.0)


def test_features_invariant_to_world_yaw_and_translation(walk):
    pos, rot6, con = walk
    feats, start = M.encode(pos[1:], rot6[1:], con[1:], prev_positions=pos[0])
    yaw, shift = np.float32(2.1), np.array([3.0, 0.0, -1.25], np.float32)
    pos2 = R.rotate_y(pos, np.full(pos.shape[:-1], yaw, np.float32)) + shift
    rot2 = rot6.copy()
    rot2[:, 0] = M.rotate_rot6d_y(rot6[:, 0], np.full(rot6.shape[0], yaw, np.float32))
    feats2, start2 = M.encode(pos2[1:], rot2[1:], con[1:], prev_positions=pos2[0])
    np.testing.assert_allclose(feats2, feats, atol=1e-4)  # float32 velocities (m/s) after a 3 m shift
    assert np.isclose(np.angle(np.exp(1j * (start2[2] - start[2] - yaw))), 0.0, atol=1e-5)
    np.testing.assert_allclose(M.decode_world_positions(feats2, start2), pos2[1:], atol=1e-4)


def test_jit_jax_matches_numpy(walk):
    pos, rot6, con = walk
    feats, _start = M.encode(pos[1:], rot6[1:], con[1:], prev_positions=pos[0])
    f = jax.jit(lambda p, r, c, q: M.encode(p, r, c, q))
    fj, sj = f(
        jnp.asarray(pos[None, 1:]), jnp.asarray(rot6[None, 1:]), jnp.asarray(con[None, 1:]), jnp.asarray(pos[None, 0])
    )
    np.testing.assert_allclose(np.asarray(fj)[0], feats, atol=5e-5)  # float32, different op order
    dec = jax.jit(M.decode_world_positions)(fj, sj)
    np.testing.assert_allclose(np.asarray(dec)[0], pos[1:], atol=1e-4)


def test_contacts_planted_vs_swinging():
    t = 20
    pos = np.zeros((t, 22, 3), np.float32)
    la, ra, lf, rf = FOOT_JOINTS
    pos[:, la] = [0.1, 0.085, 0.0]  # planted left foot, at rest height above the sole
    pos[:, lf] = [0.1, 0.03, 0.12]
    swing = np.linspace(0, 1.0, t)[:, None] * np.array([0, 0, 1.0])  # 1 m in 1 s: 1 m/s
    pos[:, ra] = np.array([-0.1, 0.15, 0.0]) + swing
    pos[:, rf] = np.array([-0.1, 0.12, 0.12]) + swing
    c = M.foot_contacts(pos)
    np.testing.assert_array_equal(c[:, 0], 1.0)
    np.testing.assert_array_equal(c[:, 2], 1.0)
    np.testing.assert_array_equal(c[:, 1], 0.0)
    np.testing.assert_array_equal(c[:, 3], 0.0)
    # a still foot high above the floor is not in contact, unless the surface under it is that high
    high = pos.copy()
    high[:, [la, lf], 1] += 0.4
    assert M.foot_contacts(high)[:, 0].max() == 0.0
    surface = np.zeros((t, 4), np.float32)
    surface[:, [0, 2]] = 0.4
    np.testing.assert_array_equal(M.foot_contacts(high, surface_height=surface)[:, 0], 1.0)


def test_normalizer_from_moments():
    rng = np.random.default_rng(0)
    x = rng.normal(loc=3.0, scale=2.0, size=(1000, 268))
    x[:, 5] = 1.0  # constant dimension: std floored
    n = M.Normalizer.from_moments(x.sum(0), (x * x).sum(0), 1000)
    np.testing.assert_allclose(n.mean, x.mean(0), rtol=1e-5)
    np.testing.assert_allclose(n.std[:5], x.std(0)[:5], rtol=1e-4)
    assert n.std[5] == np.float32(M.Normalizer.MIN_STD)
    z = n.normalize(x.astype(np.float32))
    np.testing.assert_allclose(n.denormalize(z), x, atol=1e-4)
    zj = n.normalize(jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(np.asarray(zj), z, atol=1e-5)
