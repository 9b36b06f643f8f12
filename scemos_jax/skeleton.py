"""The 22-joint SMPL-X body skeleton: joint names, parents, rest offsets, forward kinematics.

Rest pose: y up, the body faces +Z, its left is +X (SMPL-X canonical frame). Offsets are metres, each joint
relative to its parent in the rest pose; they are the SMPL-X neutral template's joint locations rounded to
millimetres, for an adult of about 1.7 m (pelvis about 0.93 m above the floor when standing straight).
"""

from __future__ import annotations

import numpy as np

from scemos_jax.rotations import xp_of

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)  # fmt: skip
NUM_JOINTS = len(JOINT_NAMES)
PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
JOINT = {name: i for i, name in enumerate(JOINT_NAMES)}

# Left ankle, right ankle, left foot (ball), right foot: the order of the 4 contact channels.
FOOT_JOINTS: tuple[int, ...] = (JOINT["left_ankle"], JOINT["right_ankle"], JOINT["left_foot"], JOINT["right_foot"])

REST_OFFSETS = np.array(
    [
        [0.0, 0.0, 0.0],
        [0.070, -0.091, -0.007],  # left_hip
        [-0.068, -0.091, -0.004],  # right_hip
        [-0.003, 0.109, -0.027],  # spine1
        [0.034, -0.375, -0.005],  # left_knee
        [-0.038, -0.383, -0.009],  # right_knee
        [0.006, 0.135, 0.001],  # spine2
        [-0.014, -0.398, -0.044],  # left_ankle
        [0.016, -0.398, -0.042],  # right_ankle
        [0.002, 0.053, 0.025],  # spine3
        [0.026, -0.056, 0.119],  # left_foot
        [-0.025, -0.048, 0.123],  # right_foot
        [-0.003, 0.214, -0.043],  # neck
        [0.079, 0.122, -0.034],  # left_collar
        [-0.082, 0.119, -0.039],  # right_collar
        [0.005, 0.065, 0.051],  # head
        [0.091, 0.031, -0.009],  # left_shoulder
        [-0.096, 0.033, -0.009],  # right_shoulder
        [0.260, -0.013, -0.028],  # left_elbow
        [-0.254, -0.013, -0.022],  # right_elbow
        [0.249, 0.009, -0.001],  # left_wrist
        [-0.255, 0.008, -0.006],  # right_wrist
    ],
    dtype=np.float32,
)

# Height of the ankle and foot joints above the sole in the rest pose (metres); used for contact tests and to
# place a standing body on a surface.
ANKLE_HEIGHT = 0.085
FOOT_HEIGHT = 0.03


def rest_positions(offsets=REST_OFFSETS):
    """Rest-pose joint positions [J, 3] relative to the pelvis."""
    pos = np.zeros_like(np.asarray(offsets))
    for j in range(1, NUM_JOINTS):
        pos[j] = pos[PARENTS[j]] + offsets[j]
    return pos


def standing_pelvis_height(offsets=REST_OFFSETS) -> float:
    """Pelvis height (m) of the straight rest pose standing with its soles on y = 0."""
    rest = rest_positions(offsets)
    return float(-rest[JOINT["left_ankle"], 1] + ANKLE_HEIGHT)


def forward_kinematics(local_rotations, root_position, offsets=REST_OFFSETS):
    """Global joint positions and rotations from local rotations.

    Args:
      local_rotations: [..., J, 3, 3]; joint 0 is the root's global orientation, the others are relative to
        their parent.
      root_position: [..., 3] world position of the pelvis (metres).
      offsets: [J, 3] or [..., J, 3] rest offsets (metres), broadcast against the leading axes.
    Returns:
      positions [..., J, 3] and global rotations [..., J, 3, 3].
    """
    xp = xp_of(local_rotations, root_position)
    offsets = xp.asarray(offsets, dtype=local_rotations.dtype)
    glob_r = [local_rotations[..., 0, :, :]]
    glob_p = [root_position]
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        glob_p.append(glob_p[p] + xp.einsum("...ij,...j->...i", glob_r[p], offsets[..., j, :]))
        glob_r.append(glob_r[p] @ local_rotations[..., j, :, :])
    return xp.stack(glob_p, axis=-2), xp.stack(glob_r, axis=-3)


def bone_lengths(positions):
    """Lengths [..., J-1] of the bones (joint j to its parent, j = 1..J-1) of positions [..., J, 3]."""
    xp = xp_of(positions)
    par = np.asarray(PARENTS[1:])
    return xp.linalg.norm(positions[..., 1:, :] - positions[..., par, :], axis=-1)
