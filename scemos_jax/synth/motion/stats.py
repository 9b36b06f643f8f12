"""Quality figures of a synthesised sequence (:func:`motion_stats`), to screen generated data."""

from __future__ import annotations

import numpy as np

from scemos_jax import rotations as R
from scemos_jax.skeleton import FOOT_JOINTS, bone_lengths, forward_kinematics
from scemos_jax.synth.motion.actions import SurfaceFn, SynthMotion


def motion_stats(motion: SynthMotion, surface_height: SurfaceFn, *, max_support: float = 1.5) -> dict[str, float]:
    """Quality figures of a synthesised sequence, to screen generated data (e.g. for paths that pass too close
    to furniture):

    - ``fk_error``: largest |FK(rotations, offsets) - positions| (m);
    - ``penetration``: deepest joint below the surface under it (m; negative: every joint is above it), surfaces
      higher than ``max_support`` (walls) ignored;
    - ``contact_speed``: mean speed (m/s) of the foot joints over the frames flagged in contact;
    - ``max_step``: largest joint displacement between consecutive frames (m);
    - ``bone_drift``: largest change of a bone length over the sequence (m).
    """
    pos = motion.positions.astype(np.float64)
    fk, _ = forward_kinematics(R.quat_to_matrix(motion.rotations.astype(np.float64)), pos[:, 0], motion.offsets)
    x, z = pos[..., 0], pos[..., 2]
    top = np.asarray(surface_height(x.reshape(-1), z.reshape(-1)), np.float64).reshape(x.shape)
    top = np.where(top > max_support, -np.inf, top)
    feet = pos[:, list(FOOT_JOINTS)]
    disp = np.concatenate([feet[1:2] - feet[:1], np.diff(feet, axis=0)], axis=0)
    speed = np.linalg.norm(disp, axis=-1) * motion.fps
    on = motion.contacts > 0.5
    bl = bone_lengths(pos)
    return {
        "fk_error": float(np.abs(fk - pos).max()),
        "penetration": float((top - pos[..., 1]).max()),
        "contact_speed": float(speed[on].mean()) if on.any() else 0.0,
        "max_step": float(np.linalg.norm(np.diff(pos, axis=0), axis=-1).max()) if len(pos) > 1 else 0.0,
        "bone_drift": float(np.abs(bl - bl[:1]).max()),
    }
