"""The furniture catalogue's geometry: the boxes of every object (local frame: front faces local +Z, footprint
centred on the origin) and its interaction targets, placed in the world from the object's metadata alone (label,
bounds, yaw in multiples of 90 degrees, top height).

Used by the procedural rooms (scemos_jax/synth/rooms.py: their meshes are built from these parts) and by the
navigation's surface heights (scemos_jax/synth/navigation.py), so a scene read back from its JSON has exactly
the surface its mesh has. The catalogue itself is described in scemos_jax/synth/rooms.py.
"""

from __future__ import annotations

import math

import numpy as np

from scemos_jax.scene.meta import SceneMeta, SceneObject, Target

FURNITURE_LABELS = ("chair", "sofa", "bed", "table", "stool", "platform", "stairs")
STAIR_NOMINAL_RUN = 0.30  # m per stair tread: a flight of depth d has round(d / 0.30) steps

# Proportions that are functions of the overall size, so the parts can be rebuilt from the metadata alone.
_CHAIR_BACK_FRAC, _CHAIR_ARMS_MIN_WIDTH, _CHAIR_ARM_W, _CHAIR_ARM_H = 0.15, 0.54, 0.05, 0.20
_SOFA_BACK_FRAC, _SOFA_ARM_W, _SOFA_FOOT, _SOFA_SEAT_W = 0.22, 0.15, 0.08, 0.60
_BED_HEADBOARD_T, _BED_LEG_H, _BED_MATTRESS, _BED_PELVIS_FROM_HEAD = 0.08, 0.12, 0.18, 0.85
_SEAT_T, _LEG = 0.05, 0.04
_QUARTER = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))  # (cos, sin) of k * 90 degrees, exact


def _quarter_turns(yaw: float, what: str) -> int:
    k = round(yaw / (math.pi / 2))
    if abs(yaw - k * math.pi / 2) > 1e-6:
        raise ValueError(
            f"{what}: yaw {yaw:.6f} is not a multiple of 90 degrees; catalogue parts must stay axis-aligned"
        )
    return k % 4


def _to_world(k: int, cx: float, cz: float, x: float, z: float) -> tuple[float, float]:
    c, s = _QUARTER[k]  # rotate_y: local +Z -> (sin yaw, 0, cos yaw)
    return cx + c * x + s * z, cz - s * x + c * z


def rect_to_world(k, cx, cz, x0, z0, x1, z1) -> tuple[float, float, float, float]:
    ax, az = _to_world(k, cx, cz, x0, z0)
    bx, bz = _to_world(k, cx, cz, x1, z1)
    return min(ax, bx), min(az, bz), max(ax, bx), max(az, bz)


def _stairs_steps(d: float) -> int:
    return max(1, round(d / STAIR_NOMINAL_RUN))


def _sofa_seats(w: float) -> int:
    return int(np.clip(math.floor((w - 2 * _SOFA_ARM_W) / _SOFA_SEAT_W), 1, 3))


def _corners(x0, x1, z0, z1, size):
    """Four size x size squares (x0, z0, x1, z1) in the corners of a rectangle."""
    xs, zs = ((x0, x0 + size), (x1 - size, x1)), ((z0, z0 + size), (z1 - size, z1))
    return [(a, b, c, d) for a, b in xs for c, d in zs]


def _local_parts(label: str, w: float, d: float, h: float, top: float) -> list[tuple[float, ...]]:
    """Boxes (x0, y0, z0, x1, y1, z1) of a catalogue piece in its local frame (front +Z, y from its base)."""
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2, d / 2
    if label == "chair":
        bt = _CHAIR_BACK_FRAC * d
        legs = [(a, 0.0, c, b, top - _SEAT_T, e) for a, b, c, e in _corners(x0, x1, z0, z1, _LEG)]
        parts = [(x0, top - _SEAT_T, z0 + bt, x1, top, z1), (x0, top - _SEAT_T, z0, x1, h, z0 + bt), *legs]
        if w >= _CHAIR_ARMS_MIN_WIDTH:
            a = _CHAIR_ARM_W
            parts += [
                (x0, top, z0 + bt, x0 + a, top + _CHAIR_ARM_H, z1),
                (x1 - a, top, z0 + bt, x1, top + _CHAIR_ARM_H, z1),
            ]
        return parts
    if label == "stool":
        legs = [(a, 0.0, c, b, top - _SEAT_T, e) for a, b, c, e in _corners(x0, x1, z0, z1, _LEG)]
        return [(x0, top - _SEAT_T, z0, x1, top, z1), *legs]
    if label == "sofa":
        bt, aw, f = _SOFA_BACK_FRAC * d, _SOFA_ARM_W, _SOFA_FOOT
        ah = float(np.clip(0.5 * (h - top), 0.15, 0.25))
        feet = [(a, 0.0, c, b, f, e) for a, b, c, e in _corners(x0, x1, z0, z1, 0.06)]
        return [
            (x0 + aw, f, z0 + bt, x1 - aw, top, z1),
            (x0, f, z0, x1, h, z0 + bt),
            (x0, f, z0 + bt, x0 + aw, top + ah, z1),
            (x1 - aw, f, z0 + bt, x1, top + ah, z1),
            *feet,
        ]
    if label == "bed":
        hb, lh, m = _BED_HEADBOARD_T, _BED_LEG_H, _BED_MATTRESS
        legs = [(a, 0.0, c, b, lh, e) for a, b, c, e in _corners(x0 + hb, x1, z0, z1, 0.06)]
        return [
            (x0, 0.0, z0, x0 + hb, h, z1),
            (x0 + hb, lh, z0, x1, top - m, z1),
            (x0 + hb, top - m, z0, x1, top, z1),
            *legs,
        ]
    if label == "table":
        legs = [
            (a, 0.0, c, b, top - 0.04, e) for a, b, c, e in _corners(x0 + 0.03, x1 - 0.03, z0 + 0.03, z1 - 0.03, 0.05)
        ]
        return [(x0, top - 0.04, z0, x1, top, z1), *legs]
    if label == "platform":
        return [(x0, 0.0, z0, x1, top, z1)]
    if label == "stairs":
        n = _stairs_steps(d)
        u = d / n
        return [(x0, 0.0, z1 - (i + 1) * u, x1, top * (i + 1) / n, z1 - i * u) for i in range(n)]
    raise ValueError(f"no catalogue geometry for label {label!r}")


def local_targets(label, w, d, h, top, stand_distance, pelvis) -> list[tuple[str, float, float, float, float]]:
    """(kind, x, y, z, heading offset from the object's yaw) in the local frame; stand targets last."""
    back = math.pi  # facing the object from its front
    if label == "chair":
        bt = _CHAIR_BACK_FRAC * d
        zs = -d / 2 + bt + min(0.15, (d - bt) / 2)
        return [("sit", 0.0, top + pelvis, zs, 0.0), ("stand", 0.0, 0.0, d / 2 + stand_distance, back)]
    if label == "stool":
        return [("sit", 0.0, top + pelvis, 0.0, 0.0), ("stand", 0.0, 0.0, d / 2 + stand_distance, back)]
    if label == "sofa":
        bt, n = _SOFA_BACK_FRAC * d, _sofa_seats(w)
        inner = w - 2 * _SOFA_ARM_W
        xs = [-inner / 2 + inner * (j + 0.5) / n for j in range(n)]
        zs = -d / 2 + bt + min(0.2, (d - bt) / 2)
        return [("sit", x, top + pelvis, zs, 0.0) for x in xs] + [
            ("stand", x, 0.0, d / 2 + stand_distance, back) for x in xs
        ]
    if label == "bed":
        lie_x = -w / 2 + _BED_HEADBOARD_T + _BED_PELVIS_FROM_HEAD
        return [
            ("sit", 0.0, top + pelvis, d / 2 - 0.25, 0.0),
            ("lie", lie_x, top + pelvis, 0.0, -math.pi / 2),  # head towards the headboard at local -X
            ("stand", 0.0, 0.0, d / 2 + stand_distance, back),
        ]
    if label == "table":
        return [("stand", 0.0, 0.0, d / 2 + stand_distance, back)]
    if label == "platform":
        return [("step", 0.0, top, 0.0, back), ("stand", 0.0, 0.0, d / 2 + stand_distance, back)]
    if label == "stairs":
        n = _stairs_steps(d)
        u = d / n
        steps = [("step", 0.0, top * (i + 1) / n, d / 2 - (i + 0.5) * u, back) for i in range(n)]
        return [*steps, ("stand", 0.0, 0.0, d / 2 + stand_distance, back)]
    return []


def _frame(obj: SceneObject) -> tuple[int, float, float, float, float, float, float]:
    """(quarter turns, centre x, centre z, base y, local width, local depth, height) of a catalogue object."""
    k = _quarter_turns(obj.yaw, f"object {obj.name!r}")
    (ax, ay, az), (bx, by, bz) = obj.box_min, obj.box_max
    ex, ez = bx - ax, bz - az
    w, d = (ex, ez) if k % 2 == 0 else (ez, ex)
    return k, (ax + bx) / 2, (az + bz) / 2, ay, w, d, by - ay


def object_parts(obj: SceneObject) -> np.ndarray:
    """World boxes [P, 2, 3] (min, max corners; metres) of an object, rebuilt from its metadata alone.

    Catalogue labels get their parts (see the module docstring); floor, walls and unknown labels are one solid
    box, their bounds. Raises ValueError for a catalogue object whose yaw is not a multiple of 90 degrees.
    """
    if obj.label not in FURNITURE_LABELS:
        return np.array([[obj.box_min, obj.box_max]], dtype=np.float64)
    k, cx, cz, base, w, d, h = _frame(obj)
    out = []
    for x0, y0, z0, x1, y1, z1 in _local_parts(obj.label, w, d, h, obj.top_height):
        wx0, wz0, wx1, wz1 = rect_to_world(k, cx, cz, x0, z0, x1, z1)
        out.append([[wx0, base + y0, wz0], [wx1, base + y1, wz1]])
    return np.asarray(out, dtype=np.float64)


def scene_boxes(meta: SceneMeta) -> np.ndarray:
    """All boxes [B, 2, 3] of the scene (every object's :func:`object_parts`, in object order)."""
    return np.concatenate([object_parts(o) for o in meta.objects], axis=0)


def catalogue_targets(obj: SceneObject, stand_distance: float = 0.45, pelvis_above_seat: float = 0.10):
    """The interaction targets (tuple of Target, world frame) of a catalogue object, from its metadata."""
    if obj.label not in FURNITURE_LABELS:
        return ()
    k, cx, cz, base, w, d, h = _frame(obj)
    out = []
    for kind, x, y, z, off in local_targets(obj.label, w, d, h, obj.top_height, stand_distance, pelvis_above_seat):
        wx, wz = _to_world(k, cx, cz, x, z)
        out.append(
            Target(kind, (float(wx), float(base + y), float(wz)), float(math.remainder(obj.yaw + off, 2 * math.pi)))
        )
    return tuple(out)
