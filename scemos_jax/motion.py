"""Motion representation: global motion <-> canonical window <-> 268-d features per frame.

Units are metres and seconds, y up, 20 fps. A *window* is expressed in its canonical frame: translated in x/z
so that the first frame's pelvis is at the origin and rotated about +y so that it faces +Z; heights are never
shifted (the floor stays at y = 0). The window's *start pose* ``(x0, z0, heading0)`` maps it back to the world:
``world = rotate_y(local, heading0) + (x0, 0, z0)``.

Per-frame features, D = 3 + 6J + 3(J-1) + 3J + 4 = 268 for J = 22, in this order:

====================  =======  ===========================================================================
slice                 size     meaning (window frame)
====================  =======  ===========================================================================
``ROOT``  [0:3]       3        (dx, y, dz): pelvis ground-plane displacement since the previous frame, and
                               the pelvis' absolute height (does not drift when sitting or climbing)
``ROT``   [3:135]     6J       6D rotations: joint 0 = pelvis orientation in the window frame, the others
                               relative to their parent
``POS``   [135:198]   3(J-1)   joint positions minus the pelvis position, joints 1..J-1
``VEL``   [198:264]   3J       joint velocities (m/s), backward difference
``CONTACT`` [264:268] 4        foot contacts, order left ankle, right ankle, left foot, right foot
====================  =======  ===========================================================================

Decoding needs no body model: the pelvis path is the cumulative sum of (dx, dz) from the origin (the first
frame's displacement refers to the frame before the window and is not integrated) with height y, and every
other joint is the pelvis plus its ``POS`` offset.

All functions accept NumPy or JAX arrays and are batched over any leading axes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from scemos_jax.rotations import (
    heading_of,
    rot6d_to_matrix,
    rotate_y,
    trailing,
    xp_of,
)
from scemos_jax.skeleton import ANKLE_HEIGHT, FOOT_HEIGHT, FOOT_JOINTS, NUM_JOINTS

FPS = 20
J = NUM_JOINTS
FEATURE_DIM = 3 + 6 * J + 3 * (J - 1) + 3 * J + 4
ROOT = slice(0, 3)
ROT = slice(3, 3 + 6 * J)
POS = slice(ROT.stop, ROT.stop + 3 * (J - 1))
VEL = slice(POS.stop, POS.stop + 3 * J)
CONTACT = slice(VEL.stop, VEL.stop + 4)
LOCAL = slice(ROT.start, CONTACT.stop)  # everything but the root trajectory (the refiner's input)
assert CONTACT.stop == FEATURE_DIM == 268

# Foot contact rule: a foot joint is in contact when its speed is below CONTACT_SPEED (m/s) and its height above
# the supporting surface is below its rest height above the sole plus CONTACT_HEIGHT_MARGIN (m).
CONTACT_SPEED = 0.35
CONTACT_HEIGHT_MARGIN = 0.05
CONTACT_HEIGHT = np.array([ANKLE_HEIGHT, ANKLE_HEIGHT, FOOT_HEIGHT, FOOT_HEIGHT], np.float32) + CONTACT_HEIGHT_MARGIN


def joint_velocities(positions, prev=None, fps: float = FPS):
    """Backward-difference velocities (m/s) of positions [..., T, J, 3]; ``prev`` [..., J, 3] is the frame
    before the first (None: the first frame's velocity is zero)."""
    xp = xp_of(positions)
    prev = positions[..., :1, :, :] if prev is None else prev[..., None, :, :]
    shifted = xp.concatenate([prev, positions[..., :-1, :, :]], axis=-3)
    return (positions - shifted) * fps


def foot_contacts(positions, surface_height=None, prev=None, fps: float = FPS):
    """Binary foot contacts [..., T, 4] (left ankle, right ankle, left foot, right foot) as float.

    Args:
      positions: [..., T, J, 3] world joint positions (metres).
      surface_height: [..., T, 4] height of the supporting surface under each foot joint (world y); None means
        the floor y = 0.
      prev: [..., J, 3] positions of the frame before the first, for its velocity (None: forward difference).
    """
    xp = xp_of(positions)
    feet = positions[..., np.asarray(FOOT_JOINTS), :]  # [..., T, 4, 3]
    if prev is None:
        # forward difference for frame 0 so a swinging foot is not marked planted at the start.
        first = feet[..., 1:2, :, :] - feet[..., 0:1, :, :]
        rest = feet[..., 1:, :, :] - feet[..., :-1, :, :]
        disp = xp.concatenate([first, rest], axis=-3)
    else:
        pf = prev[..., np.asarray(FOOT_JOINTS), :][..., None, :, :]
        disp = feet - xp.concatenate([pf, feet[..., :-1, :, :]], axis=-3)
    speed = xp.linalg.norm(disp, axis=-1) * fps
    surface = 0.0 if surface_height is None else surface_height
    height = feet[..., 1] - surface
    on = (speed < CONTACT_SPEED) & (height < trailing(CONTACT_HEIGHT, height))
    return on.astype(positions.dtype)


def heading_of_rot6d(rot6d):
    """Heading [...] (yaw of local +Z about +y) of 6D rotations [..., 6]."""
    return heading_of(rot6d_to_matrix(rot6d))


def rotate_rot6d_y(rot6d, yaw):
    """6D of ``yaw_matrix(yaw) @ R`` for 6D ``rot6d`` [..., 6] of R and ``yaw`` [...]: rotates both columns."""
    xp = xp_of(rot6d, yaw)
    return xp.concatenate([rotate_y(rot6d[..., :3], yaw), rotate_y(rot6d[..., 3:], yaw)], axis=-1)


def start_pose(positions, rot6d):
    """Start pose (x0, z0, heading0) [..., 3] of a window from its first frame.

    positions [..., T, J, 3] world, rot6d [..., T, J, 6] local rotations (joint 0 global)."""
    xp = xp_of(positions, rot6d)
    root = positions[..., 0, 0, :]
    h = heading_of_rot6d(rot6d[..., 0, 0, :])
    return xp.stack([root[..., 0], root[..., 2], h], axis=-1)


def world_to_window(points, start):
    """World points [..., 3] -> window frame of start poses [..., 3] (leading axes of ``start`` broadcast
    against the leading axes of ``points``; add singleton axes for time/joints)."""
    xp = xp_of(points, start)
    origin = xp.stack([start[..., 0], xp.zeros_like(start[..., 0]), start[..., 1]], axis=-1)
    return rotate_y(points - origin, -start[..., 2])


def window_to_world(points, start):
    """Inverse of :func:`world_to_window`."""
    xp = xp_of(points, start)
    origin = xp.stack([start[..., 0], xp.zeros_like(start[..., 0]), start[..., 1]], axis=-1)
    return rotate_y(points, start[..., 2]) + origin


def encode(positions, rot6d, contacts, prev_positions=None, fps: float = FPS):
    """Global motion -> canonical features.

    Args:
      positions: [..., T, J, 3] world joint positions (metres, y up).
      rot6d: [..., T, J, 6] local joint rotations in 6D (joint 0: global pelvis orientation); use
        ``rotations.matrix_to_rot6d`` or ``rotations.quat_to_rot6d`` to convert.
      contacts: [..., T, 4] foot contacts.
      prev_positions: [..., J, 3] world positions of the frame before the window (None: the window starts a
        sequence; its first displacement and velocities are zero).
    Returns:
      features [..., T, 268] (not normalised) and start pose [..., 3] = (x0, z0, heading0).
    """
    xp = xp_of(positions, rot6d, contacts)
    start = start_pose(positions, rot6d)
    s = start[..., None, None, :]  # broadcast over T and J
    local = world_to_window(positions, s)  # [..., T, J, 3]
    prev = local[..., 0, :, :] if prev_positions is None else world_to_window(prev_positions, start[..., None, :])

    root = local[..., 0, :]  # [..., T, 3]
    prev_root = xp.concatenate([prev[..., None, 0, :], root[..., :-1, :]], axis=-2)
    d = root - prev_root
    root_feat = xp.stack([d[..., 0], root[..., 1], d[..., 2]], axis=-1)

    root_rot = rotate_rot6d_y(rot6d[..., 0, :], -start[..., 2:3])  # [..., T, 6]
    rot6 = xp.concatenate([root_rot[..., None, :], rot6d[..., 1:, :]], axis=-2)

    rel = local[..., 1:, :] - local[..., :1, :]
    vel = joint_velocities(local, prev, fps)
    lead = positions.shape[:-2]
    feats = xp.concatenate(
        [
            root_feat,
            rot6.reshape(*lead, 6 * J),
            rel.reshape(*lead, 3 * (J - 1)),
            vel.reshape(*lead, 3 * J),
            contacts.astype(positions.dtype),
        ],
        axis=-1,
    )
    return feats, start


def decode_root(features):
    """Pelvis path [..., T, 3] and headings [..., T] in the window frame from features [..., T, D]."""
    xp = xp_of(features)
    d = features[..., ROOT]
    dxz = d[..., 1:, :] * trailing([1.0, 0.0, 1.0], d)
    path = xp.cumsum(dxz, axis=-2)
    path = xp.concatenate([xp.zeros_like(path[..., :1, :]), path], axis=-2)
    root = path + d * trailing([0.0, 1.0, 0.0], d)
    root_rot = rot6d_to_matrix(features[..., ROT.start : ROT.start + 6])
    return root, heading_of(root_rot)


def decode_positions(features):
    """Joint positions [..., T, J, 3] in the window frame from features [..., T, D] (no body model)."""
    xp = xp_of(features)
    root, _ = decode_root(features)
    rel = features[..., POS].reshape(*features.shape[:-1], J - 1, 3)
    return xp.concatenate([root[..., None, :], root[..., None, :] + rel], axis=-2)


def decode_rotations(features):
    """Rotation matrices [..., T, J, 3, 3] (joint 0 in the window frame, others local) from features."""
    return rot6d_to_matrix(features[..., ROT].reshape(*features.shape[:-1], J, 6))


def decode_world_positions(features, start):
    """World joint positions [..., T, J, 3] from features [..., T, D] and start poses [..., 3]."""
    return window_to_world(decode_positions(features), start[..., None, None, :])


@dataclasses.dataclass(frozen=True)
class Normalizer:
    """Per-dimension Z-normalisation of features with train-split statistics."""

    mean: np.ndarray  # [D]
    std: np.ndarray  # [D], floored at MIN_STD

    MIN_STD = 1e-3

    @classmethod
    def from_moments(cls, total: np.ndarray, total_sq: np.ndarray, count: int) -> Normalizer:
        mean = total / max(count, 1)
        var = np.maximum(total_sq / max(count, 1) - mean**2, 0.0)
        return cls(mean.astype(np.float32), np.maximum(np.sqrt(var), cls.MIN_STD).astype(np.float32))

    def normalize(self, x):
        return (x - trailing(self.mean, x)) / trailing(self.std, x)

    def denormalize(self, x):
        return x * trailing(self.std, x) + trailing(self.mean, x)
