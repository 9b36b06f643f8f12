"""A small box room with metadata, shared by the scene-cue tests (raster, heightmap, BEV)."""

from __future__ import annotations

import numpy as np
import trimesh

from scemos_jax.scene.meta import SceneMeta, SceneObject


def _box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    b = trimesh.creation.box(extents=hi - lo)
    b.apply_translation((lo + hi) / 2)
    return b


def box_room(objects=None, size=(4.0, 5.0), wall_height=2.5, wall=0.1):
    """Floor (top at y = 0) over x in [-sx/2, sx/2], z in [-sz/2, sz/2], four walls outside that rectangle,
    and boxes ``objects``: list of (name, label, color, box_min, box_max). Returns (mesh, meta)."""
    sx, sz = size
    hx, hz = sx / 2, sz / 2
    if objects is None:
        objects = [
            ("chair_0", "chair", (0.8, 0.1, 0.1), (0.8, 0.0, 1.0), (1.3, 0.45, 1.5)),
            ("table_0", "table", (0.1, 0.2, 0.8), (-1.4, 0.0, -1.6), (-0.6, 0.75, -0.8)),
        ]
    parts = [
        _box((-hx - wall, -0.02, -hz - wall), (hx + wall, 0.0, hz + wall)),  # floor
        _box((-hx - wall, 0.0, -hz - wall), (-hx, wall_height, hz + wall)),  # walls
        _box((hx, 0.0, -hz - wall), (hx + wall, wall_height, hz + wall)),
        _box((-hx, 0.0, -hz - wall), (hx, wall_height, -hz)),
        _box((-hx, 0.0, hz), (hx, wall_height, hz + wall)),
    ]
    meta_objects = []
    start = sum(len(p.faces) for p in parts)
    for name, label, color, lo, hi in objects:
        b = _box(lo, hi)
        parts.append(b)
        meta_objects.append(
            SceneObject(
                name=name,
                label=label,
                color=tuple(color),
                color_name=name,
                box_min=tuple(lo),
                box_max=tuple(hi),
                yaw=0.0,
                faces=(start, start + len(b.faces)),
                top_height=float(hi[1]),
            )
        )
        start += len(b.faces)
    mesh = trimesh.util.concatenate(parts)
    meta = SceneMeta(
        id="room",
        mesh="room.ply",
        floor_min=(-hx, -hz),
        floor_max=(hx, hz),
        wall_height=wall_height,
        objects=tuple(meta_objects),
    )
    return mesh, meta
