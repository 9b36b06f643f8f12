"""Planner inputs: the image features of the bird's-eye view plus where the body stands in it.

The planner predicts motion tokens of a *canonical* window (the body at the origin facing +Z). The BEV image
shows the scene from a room corner looking at the character, so the planner must also know which way the body
faces relative to that camera, which the image alone does not say (the marker is a disc). Every patch feature
is therefore extended by ``POSE_CHANNELS`` numbers describing the start pose in the camera's frame:

    sin(h - yaw_cam), cos(h - yaw_cam), dx, dz

where h is the window's start heading, yaw_cam the heading (yaw about +y) of the camera's forward axis, and
(dx, dz) the start position minus the view's render point, rotated into the camera's yaw frame (metres; zero
at generation time, when the view is rendered exactly where the body stands; up to half a view cell in
training, where views are rendered per cell, see scemos_jax/features/cache.py). The image input of the planner
is ``[B, 49, C + 4]``.
"""

from __future__ import annotations

import numpy as np

from scemos_jax.rotations import rotate_y

POSE_CHANNELS = 4


def pose_channels(start: np.ndarray, view_xz: np.ndarray, camera_yaw: np.ndarray) -> np.ndarray:
    """[B, 4] float32 pose channels from start poses [B, 3] (x0, z0, heading0), render points [B, 2], camera
    yaws [B] (radians)."""
    start = np.asarray(start, np.float64)
    rel = start[:, 2] - np.asarray(camera_yaw, np.float64)
    d = np.stack([start[:, 0] - view_xz[:, 0], np.zeros(len(start)), start[:, 1] - view_xz[:, 1]], axis=-1)
    d = rotate_y(d, -np.asarray(camera_yaw, np.float64))
    return np.stack([np.sin(rel), np.cos(rel), d[:, 0], d[:, 2]], axis=-1).astype(np.float32)


def image_input(view_features: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Planner image input [B, P, C + 4]: patch features [B, P, C] with the pose channels [B, 4] on each."""
    b, p, _ = view_features.shape
    tiled = np.broadcast_to(pose[:, None, :], (b, p, pose.shape[-1]))
    return np.concatenate([np.asarray(view_features, np.float32), tiled], axis=-1)
