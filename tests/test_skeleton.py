"""Kinematic tree and forward kinematics."""

import jax
import jax.numpy as jnp
import numpy as np

from scemos_jax import rotations as R
from scemos_jax import skeleton as S


def test_tree_is_smplx_body():
    assert S.NUM_JOINTS == 22 and len(S.PARENTS) == 22
    assert S.PARENTS[0] == -1 and all(S.PARENTS[j] < j for j in range(1, 22))
    assert S.JOINT_NAMES[S.FOOT_JOINTS[0]] == "left_ankle" and S.JOINT_NAMES[S.FOOT_JOINTS[3]] == "right_foot"
    rest = S.rest_positions()
    # left joints on +X, the body about 1.6-1.75 m tall with the head joint ~0.1 m below the crown
    assert rest[S.JOINT["left_hip"], 0] > 0 > rest[S.JOINT["right_hip"], 0]
    assert rest[S.JOINT["left_wrist"], 0] > 0.5
    stature = rest[S.JOINT["head"], 1] - rest[S.JOINT["left_foot"], 1] + S.FOOT_HEIGHT + 0.12
    assert 1.6 < stature < 1.75
    assert 0.88 < S.standing_pelvis_height() < 0.98
    # feet point forward (+Z)
    assert rest[S.JOINT["left_foot"], 2] > rest[S.JOINT["left_ankle"], 2]


def test_fk_rest_pose_and_hand_computed_chain():
    ident = np.broadcast_to(np.eye(3, dtype=np.float32), (22, 3, 3))
    root = np.array([1.0, 0.9, -2.0], np.float32)
    pos, rot = S.forward_kinematics(ident, root)
    np.testing.assert_allclose(pos, S.rest_positions() + root, atol=1e-6)
    # bend the left hip 90 degrees forward (about +X): the knee offset (mostly -y) turns towards +z
    aa = np.zeros((22, 3), np.float32)
    aa[S.JOINT["left_hip"]] = [-np.pi / 2, 0, 0]
    pos, rot = S.forward_kinematics(R.axis_angle_to_matrix(aa), root)
    hip, knee = pos[S.JOINT["left_hip"]], pos[S.JOINT["left_knee"]]
    off = S.REST_OFFSETS[S.JOINT["left_knee"]]
    np.testing.assert_allclose(knee - hip, [off[0], off[2], -off[1]], atol=1e-6)
    # children of the knee inherit the hip rotation
    np.testing.assert_allclose(rot[S.JOINT["left_ankle"]], R.axis_angle_to_matrix(aa[S.JOINT["left_hip"]]), atol=1e-6)


def test_fk_batched_jit_preserves_bone_lengths():
    rng = np.random.default_rng(0)
    aa = rng.normal(size=(3, 7, 22, 3)).astype(np.float32)
    root = rng.normal(size=(3, 7, 3)).astype(np.float32)
    f = jax.jit(lambda a, r: S.forward_kinematics(R.axis_angle_to_matrix(a), r)[0])
    pos = np.asarray(f(jnp.asarray(aa), jnp.asarray(root)))
    assert pos.shape == (3, 7, 22, 3)
    lengths = S.bone_lengths(pos)
    np.testing.assert_allclose(
        lengths, np.broadcast_to(np.linalg.norm(S.REST_OFFSETS[1:], axis=-1), lengths.shape), atol=1e-5
    )
    np.testing.assert_allclose(pos, S.forward_kinematics(R.axis_angle_to_matrix(aa), root)[0], atol=1e-5)
