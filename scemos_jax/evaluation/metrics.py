"""Tokenizer reconstruction and physical-plausibility metrics (NumPy, batched over windows).

Joint positions are ``[..., T, J, 3]`` arrays in metres (y up, 20 fps), usually ``[B, T, J, 3]`` for B windows;
``mask`` [B] drops padding windows. Results are Python floats.

* :func:`mpjpe` — mean per-joint position error, mm: mean over windows, frames and joints of ``||p - p'||``.
* :func:`mpjve` — mean per-frame per-joint velocity error (the paper's MPJVE, after ReMoS): mean over windows,
  frames t = 1..T-1 and joints of ``||(p_t - p_{t-1}) - (p'_t - p'_{t-1})||``, in mm *per frame* (20 fps data:
  multiply by 20 for mm/s, or pass ``fps``).
* :func:`foot_contact_score` — the contact score (after DIMOS): the fraction of frames whose lowest foot is on
  the supporting surface. Per frame, each of the 4 foot joints (ankles, foot balls) gives its sole height
  ``y_j - h_j`` (``h_j`` = the joint's rest height above the sole, ``skeleton.ANKLE_HEIGHT`` / ``FOOT_HEIGHT``)
  above the scene's top surface under it; the frame is in contact when the smallest of those gaps is within
  ``tol`` (default 5 cm) of 0, ``|min_j gap_j| <= tol``. Needs world positions.
* :func:`contact_accuracy` — the fraction of (frame, channel) contact labels that match after thresholding.
* :func:`penetration` — mean and max penetration depth, mm, with a capsule-like body model: points along each
  bone (``samples_per_bone`` evenly spaced, both joints included) with per-bone radii (:data:`BONE_RADIUS`).
  A point at (x, y, z) with radius r penetrates by ``max(0, s(x, z) - (y - r))`` where s is the scene's top
  surface height (the height raster). A frame's depth is the largest over its points; the mean is over all
  frames (frames without penetration count as 0), the max over all frames. This is exact for 2.5D scenes
  (every surface is a top surface, as for floors, steps, boxes, seats); under overhangs (table tops, shelves)
  a body part *below* the top counts as penetrating by the whole height difference: pass ``max_depth`` to
  treat depths beyond it as free space under an overhang (an approximation either way). The walls are tall
  columns of the raster, so one window that drifts into a wall reads ~2.5 m: pass ``walls`` (each scene's
  walkable floor rectangle, :func:`in_walls`) to report the floor and furniture apart from the walls.
* :func:`codebook_usage` — fraction of codes used at least once, and the perplexity of their usage.

Scene surfaces (``surface``): None (the floor, y = 0), a :class:`~scemos_jax.scene.raster.HeightRaster`, a
function ``xz [..., 2] -> heights [...]``, or a sequence of those with ``scene`` [B] choosing one per window.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from scemos_jax.skeleton import ANKLE_HEIGHT, FOOT_HEIGHT, FOOT_JOINTS, JOINT_NAMES, NUM_JOINTS, PARENTS

# Radius (metres) of the bone from PARENTS[j] to joint j, by the child joint's name; a rough SMPL-X body.
BONE_RADIUS_BY_NAME = {
    "left_hip": 0.07, "right_hip": 0.07, "spine1": 0.07, "left_knee": 0.07, "right_knee": 0.07,
    "spine2": 0.09, "left_ankle": 0.05, "right_ankle": 0.05, "spine3": 0.09, "left_foot": 0.03,
    "right_foot": 0.03, "neck": 0.06, "left_collar": 0.06, "right_collar": 0.06, "head": 0.09,
    "left_shoulder": 0.05, "right_shoulder": 0.05, "left_elbow": 0.045, "right_elbow": 0.045,
    "left_wrist": 0.035, "right_wrist": 0.035,
}  # fmt: skip
BONE_RADIUS = np.array([BONE_RADIUS_BY_NAME[JOINT_NAMES[j]] for j in range(1, NUM_JOINTS)], np.float64)  # [J-1]
SOLE_OFFSET = np.array([ANKLE_HEIGHT, ANKLE_HEIGHT, FOOT_HEIGHT, FOOT_HEIGHT], np.float64)  # FOOT_JOINTS order

Surface = None | Callable | Sequence
WALL_MARGIN = 0.02  # metres: one height-raster cell, where interpolation between a wall and the floor begins


def _check_positions(name: str, p) -> np.ndarray:
    p = np.asarray(p, np.float64)
    if p.ndim < 3 or p.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"{name}: expected joint positions [..., T, {NUM_JOINTS}, 3], got shape {p.shape}")
    return p


def _window_weights(mask, shape: tuple[int, ...]) -> np.ndarray:
    """Per-window weights broadcast over ``shape`` (leading axis = windows)."""
    if mask is None:
        return np.ones(shape)
    m = np.asarray(mask, np.float64).reshape(-1)
    if len(shape) < 1 or m.shape[0] != shape[0]:
        raise ValueError(f"mask of {m.shape[0]} windows does not match arrays of shape {shape}")
    return np.broadcast_to(m.reshape((-1,) + (1,) * (len(shape) - 1)), shape)


def _wmean(x: np.ndarray, mask) -> float:
    w = _window_weights(mask, x.shape)
    total = w.sum()
    if total == 0:
        raise ValueError("no valid windows to average over (mask is all False)")
    return float((x * w).sum() / total)


def mpjpe(pred, gt, mask=None) -> float:
    """Mean per-joint position error in millimetres of positions [..., T, J, 3] (metres)."""
    p, g = _check_positions("mpjpe", pred), _check_positions("mpjpe", gt)
    if p.shape != g.shape:
        raise ValueError(f"mpjpe: shapes differ, {p.shape} vs {g.shape}")
    return 1000.0 * _wmean(np.linalg.norm(p - g, axis=-1), mask)


def mpjve(pred, gt, mask=None, fps: float | None = None) -> float:
    """Mean per-frame per-joint velocity error: mm per frame (``fps=None``) or mm/s (``fps`` given)."""
    p, g = _check_positions("mpjve", pred), _check_positions("mpjve", gt)
    if p.shape != g.shape or p.shape[-3] < 2:
        raise ValueError(f"mpjve: needs equal shapes with >= 2 frames, got {p.shape} vs {g.shape}")
    dv = np.diff(p, axis=-3) - np.diff(g, axis=-3)
    err = 1000.0 * _wmean(np.linalg.norm(dv, axis=-1), mask)
    return err if fps is None else err * fps


def _surface_fn(surface) -> Callable:
    if surface is None:
        return lambda xz: np.zeros(np.shape(xz)[:-1])
    if hasattr(surface, "height_at"):
        return surface.height_at
    if callable(surface):
        return surface
    raise TypeError(f"surface must be None, a HeightRaster or a function xz -> height, got {type(surface).__name__}")


def surface_heights(xz, surface: Surface = None, scene=None) -> np.ndarray:
    """Top-surface heights [B, ...] (metres) under world points ``xz [B, ..., 2]`` (see the module docstring)."""
    xz = np.asarray(xz, np.float64)
    if isinstance(surface, (list, tuple)):
        if scene is None:
            raise ValueError("a sequence of surfaces needs `scene` [B] (one index per window)")
        scene = np.asarray(scene).reshape(-1)
        if scene.shape[0] != xz.shape[0]:
            raise ValueError(f"scene has {scene.shape[0]} entries for {xz.shape[0]} windows")
        out = np.empty(xz.shape[:-1])
        for s in np.unique(scene):
            if not 0 <= s < len(surface):
                raise ValueError(f"scene index {s} out of range for {len(surface)} surfaces")
            sel = scene == s
            out[sel] = _surface_fn(surface[int(s)])(xz[sel])
        return out
    return np.asarray(_surface_fn(surface)(xz), np.float64).reshape(xz.shape[:-1])


def foot_contact_score(positions, surface: Surface = None, scene=None, mask=None, tol: float = 0.05) -> float:
    """Fraction of frames whose lowest foot sole is within ``tol`` metres of the surface (module docstring).

    positions [B, T, J, 3] (or [T, J, 3]) world metres."""
    p = _check_positions("foot_contact_score", positions)
    feet = p[..., list(FOOT_JOINTS), :]  # [..., T, 4, 3]
    ground = surface_heights(feet[..., [0, 2]], surface, scene)  # [..., T, 4]
    gap = (feet[..., 1] - SOLE_OFFSET - ground).min(axis=-1)  # [..., T]
    return _wmean((np.abs(gap) <= tol).astype(np.float64), mask)


def contact_accuracy(pred, gt, mask=None, threshold: float = 0.5) -> float:
    """Fraction of contact labels [..., T, 4] that agree after thresholding both at ``threshold``."""
    p, g = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if p.shape != g.shape or p.shape[-1] != 4:
        raise ValueError(f"contact_accuracy: expected equal [..., T, 4] shapes, got {p.shape} vs {g.shape}")
    return _wmean(((p >= threshold) == (g >= threshold)).astype(np.float64), mask)


def body_points(positions, samples_per_bone: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Body model of :func:`penetration`: points [..., (J-1) * S, 3] along every bone (S evenly spaced points
    from the parent joint to the child, both included) and their radii [(J-1) * S] (metres)."""
    p = _check_positions("body_points", positions)
    if samples_per_bone < 2:
        raise ValueError(f"samples_per_bone must be >= 2 (both joints), got {samples_per_bone}")
    f = np.linspace(0.0, 1.0, samples_per_bone)  # [S]
    child = p[..., 1:, :]  # [..., J-1, 3]
    parent = p[..., list(PARENTS[1:]), :]
    pts = parent[..., :, None, :] + f[:, None] * (child - parent)[..., :, None, :]  # [..., J-1, S, 3]
    radii = np.repeat(BONE_RADIUS, samples_per_bone)
    return pts.reshape(*p.shape[:-2], -1, 3), radii


def in_walls(xz, walls, scene=None, margin: float = WALL_MARGIN) -> np.ndarray:
    """bool [B, ...]: world points ``xz [B, ..., 2]`` in the walls, i.e. outside the walkable floor rectangle
    shrunk by ``margin`` metres. ``walls``: a sequence of ``(floor_min, floor_max)`` pairs ([2] each), one per
    scene, with ``scene`` [B] choosing one per window (None: ``walls`` holds one rectangle for every window)."""
    xz = np.asarray(xz, np.float64)
    rects = np.asarray(walls, np.float64)
    if rects.ndim != 3 or rects.shape[1:] != (2, 2):
        raise ValueError(f"walls: expected (floor_min, floor_max) pairs [S, 2, 2], got shape {rects.shape}")
    if scene is None:
        if len(rects) != 1:
            raise ValueError(f"{len(rects)} wall rectangles need `scene` [B] (one index per window)")
        idx = np.zeros(xz.shape[0], int)
    else:
        idx = np.asarray(scene).reshape(-1)
        if idx.shape[0] != xz.shape[0] or idx.min() < 0 or idx.max() >= len(rects):
            raise ValueError(f"scene must hold one index in [0, {len(rects)}) per window ({xz.shape[0]})")
    r = rects[idx].reshape((xz.shape[0],) + (1,) * (xz.ndim - 2) + (2, 2))
    return np.any((xz < r[..., 0, :] + margin) | (xz > r[..., 1, :] - margin), axis=-1)


def penetration(
    positions,
    surface: Surface = None,
    scene=None,
    mask=None,
    samples_per_bone: int = 5,
    max_depth: float | None = None,
    walls=None,
    wall_margin: float = WALL_MARGIN,
) -> dict[str, float]:
    """Penetration of the body into the scene: ``{"mean_mm", "max_mm"}`` (definitions in the module docstring).

    positions [B, T, J, 3] (or [T, J, 3]) world metres; ``max_depth`` (metres) treats deeper points as under an
    overhang (not penetrating); None keeps the exact 2.5D rule. With ``walls`` (see :func:`in_walls`) the points
    in the walls are reported apart: ``scene_mean_mm`` / ``scene_max_mm`` count only the points over the walkable
    floor (floor and furniture), ``wall_mean_mm`` / ``wall_max_mm`` only the others, and ``wall_frames`` is the
    fraction of frames with a point inside a wall; ``mean_mm`` / ``max_mm`` stay the whole body's."""
    pts, radii = body_points(positions, samples_per_bone)  # [..., T, P, 3], [P]
    ground = surface_heights(pts[..., [0, 2]], surface, scene)  # [..., T, P]
    depth = np.maximum(ground - (pts[..., 1] - radii), 0.0)
    if max_depth is not None:
        depth = np.where(depth > max_depth, 0.0, depth)
    frame = depth.max(axis=-1)  # [..., T]
    valid = _window_weights(mask, frame.shape) > 0
    if not valid.any():
        raise ValueError("penetration: no valid windows (mask is all False)")
    out = {"mean_mm": 1000.0 * _wmean(frame, mask), "max_mm": 1000.0 * float(frame[valid].max())}
    if walls is not None:
        wall = in_walls(pts[..., [0, 2]], walls, scene, wall_margin)  # [..., T, P]
        in_scene = np.where(wall, 0.0, depth).max(axis=-1)
        in_wall = np.where(wall, depth, 0.0).max(axis=-1)
        out.update({
            "scene_mean_mm": 1000.0 * _wmean(in_scene, mask), "scene_max_mm": 1000.0 * float(in_scene[valid].max()),
            "wall_mean_mm": 1000.0 * _wmean(in_wall, mask), "wall_max_mm": 1000.0 * float(in_wall[valid].max()),
            "wall_frames": _wmean((in_wall > 0).astype(np.float64), mask),
        })  # fmt: skip
    return out


def codebook_usage(indices, codebook_size: int) -> dict[str, float]:
    """``{"usage": fraction of the K codes used at least once, "perplexity": exp(entropy of usage)}`` of token
    indices (any shape, ints in [0, K))."""
    idx = np.asarray(indices).reshape(-1)
    if idx.size == 0:
        raise ValueError("codebook_usage: no indices")
    if not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() >= codebook_size:
        raise ValueError(f"codebook_usage: indices must be integers in [0, {codebook_size})")
    counts = np.bincount(idx, minlength=codebook_size).astype(np.float64)
    p = counts / counts.sum()
    nz = p[p > 0]
    return {"usage": float((counts > 0).mean()), "perplexity": float(np.exp(-(nz * np.log(nz)).sum()))}
