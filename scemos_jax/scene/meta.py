"""Scene metadata: the JSON that travels with every scene mesh.

A scene is a triangle mesh file (PLY or OBJ, metres, y up, floor at y = 0) plus this metadata. Every field is
validated on read; an error names the file and the field. Layout (``SCENE_META_VERSION`` = 1)::

    {
      "version": 1,
      "id": "room_0003",
      "mesh": "room_0003.ply",              # relative to the JSON file
      "floor_min": [x, z], "floor_max": [x, z],   # walkable rectangle of the room (inside the walls)
      "wall_height": 2.5,
      "objects": [
        {"name": "chair_0", "label": "chair", "color": [0.8, 0.1, 0.1], "color_name": "red",
         "box_min": [x, y, z], "box_max": [x, y, z],  # axis-aligned bounds (world)
         "yaw": 1.57,                                # object's front faces rotate_y(+Z, yaw)
         "faces": [start, stop],                     # its triangles in the mesh, [start, stop)
         "top_height": 0.45,                         # seat / top / step height (m)
         "targets": [{"kind": "sit", "position": [x, y, z], "heading": 3.14}]}
      ]
    }

Labels of the built-in world: floor, wall, chair, sofa, bed, table, stool, platform, stairs. Target kinds:
``sit`` (pelvis position when seated, heading when seated), ``stand`` (a standing spot in front of the object,
heading towards it), ``step`` (a standing spot on top of a platform or stair), ``lie``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

SCENE_META_VERSION = 1


class SceneMetaError(ValueError):
    """Invalid scene metadata; the message names the file and the field."""


@dataclasses.dataclass(frozen=True)
class Target:
    kind: str
    position: tuple[float, float, float]
    heading: float


@dataclasses.dataclass(frozen=True)
class SceneObject:
    name: str
    label: str
    color: tuple[float, float, float]
    color_name: str
    box_min: tuple[float, float, float]
    box_max: tuple[float, float, float]
    yaw: float
    faces: tuple[int, int]
    top_height: float
    targets: tuple[Target, ...] = ()


@dataclasses.dataclass(frozen=True)
class SceneMeta:
    id: str
    mesh: str
    floor_min: tuple[float, float]
    floor_max: tuple[float, float]
    wall_height: float
    objects: tuple[SceneObject, ...] = ()

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        return {"version": SCENE_META_VERSION, **d}

    def object(self, name: str) -> SceneObject:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"scene {self.id}: no object named {name!r}")


def _get(d: dict, key: str, kind, where: str, src: str):
    if not isinstance(d, dict) or key not in d:
        raise SceneMetaError(f"{src}: missing field '{where}{key}'")
    v = d[key]
    if kind is float:
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    elif kind is int:
        ok = isinstance(v, int) and not isinstance(v, bool)
    else:
        ok = isinstance(v, kind)
    if not ok:
        raise SceneMetaError(f"{src}: field '{where}{key}' must be {kind.__name__}, got {type(v).__name__}")
    return v


def _vec(d: dict, key: str, n: int, where: str, src: str) -> tuple[float, ...]:
    v = _get(d, key, list, where, src)
    if len(v) != n or not all(isinstance(x, int | float) and math.isfinite(x) for x in v):
        raise SceneMetaError(f"{src}: field '{where}{key}' must be {n} finite numbers, got {v!r}")
    return tuple(float(x) for x in v)


def parse_scene_meta(d: dict, src: str = "<scene meta>") -> SceneMeta:
    """Validates a metadata dict (as loaded from JSON) into a :class:`SceneMeta`."""
    version = _get(d, "version", int, "", src)
    if version != SCENE_META_VERSION:
        raise SceneMetaError(f"{src}: field 'version' is {version}, this code reads {SCENE_META_VERSION}")
    objects = []
    for i, o in enumerate(_get(d, "objects", list, "", src)):
        w = f"objects[{i}]."
        faces = _get(o, "faces", list, w, src)
        if len(faces) != 2 or not all(isinstance(f, int) for f in faces) or not 0 <= faces[0] <= faces[1]:
            raise SceneMetaError(f"{src}: field '{w}faces' must be [start, stop] with 0 <= start <= stop")
        targets = []
        for k, t in enumerate(_get(o, "targets", list, w, src)):
            tw = f"{w}targets[{k}]."
            targets.append(
                Target(
                    _get(t, "kind", str, tw, src), _vec(t, "position", 3, tw, src), _get(t, "heading", float, tw, src)
                )
            )
        box_min, box_max = _vec(o, "box_min", 3, w, src), _vec(o, "box_max", 3, w, src)
        if any(a > b for a, b in zip(box_min, box_max)):
            raise SceneMetaError(f"{src}: field '{w}box_min' exceeds '{w}box_max'")
        objects.append(
            SceneObject(
                name=_get(o, "name", str, w, src),
                label=_get(o, "label", str, w, src),
                color=_vec(o, "color", 3, w, src),
                color_name=_get(o, "color_name", str, w, src),
                box_min=box_min,
                box_max=box_max,
                yaw=float(_get(o, "yaw", float, w, src)),
                faces=(faces[0], faces[1]),
                top_height=float(_get(o, "top_height", float, w, src)),
                targets=tuple(targets),
            )
        )
    meta = SceneMeta(
        id=_get(d, "id", str, "", src),
        mesh=_get(d, "mesh", str, "", src),
        floor_min=_vec(d, "floor_min", 2, "", src),
        floor_max=_vec(d, "floor_max", 2, "", src),
        wall_height=float(_get(d, "wall_height", float, "", src)),
        objects=tuple(objects),
    )
    if not all(a < b for a, b in zip(meta.floor_min, meta.floor_max)):
        raise SceneMetaError(f"{src}: field 'floor_min' must be below 'floor_max'")
    return meta


def load_scene_meta(path: str | Path) -> SceneMeta:
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise SceneMetaError(f"{path}: scene metadata file not found") from None
    except json.JSONDecodeError as e:
        raise SceneMetaError(f"{path}: not valid JSON ({e})") from None
    return parse_scene_meta(d, str(path))
