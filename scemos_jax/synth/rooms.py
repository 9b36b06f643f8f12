"""Procedural rooms of the built-in synthetic world: a floor, four walls and box-built furniture.

``generate_room(seed, room_id)`` gives a :class:`Room`: a triangle mesh (metres, world y up, floor top at y = 0)
and its :class:`~scemos_jax.scene.meta.SceneMeta` (objects with labels, named colours, bounds, yaw, triangle
ranges, top heights and interaction targets). Everything is drawn from ``numpy.random.default_rng(seed)``, so a
seed always gives the same room, byte for byte.

Geometry is a pure function of the metadata: :func:`~scemos_jax.synth.furniture.object_parts` (the catalogue's
geometry has its own module, scemos_jax/synth/furniture.py) rebuilds each object's boxes from its label,
bounds, yaw and top height, and the room mesh is built from those parts (:func:`build_mesh`). A scene read back
from its JSON therefore has the exact surface the mesh has (:func:`scemos_jax.synth.navigation.surface_height`
uses the same parts). The catalogue (local frame: front faces local +Z, footprint centred on the origin; yaws
are multiples of 90 degrees so every part stays axis-aligned in the world):

- chair: seat, backrest at the back (local -Z, depth 15 % of the chair's), four legs; armrests when at least
  0.54 m wide. stool: seat slab and four legs. sofa: seat block between two armrests, backrest, feet;
  1-3 seats of 0.6 m.
- bed: the length runs along local X with the headboard at local -X; the front (+Z) is the long side one sits
  on. base, mattress (top = top_height), headboard, legs.
- table: top slab and four legs. platform: one solid block. stairs: 2-3 solid steps rising towards local -Z
  (the first step at the front); the step count is ``round(depth / 0.30 m)`` (treads are 0.27-0.33 m).

Targets (positions in world metres, headings as in DESIGN.md: yaw of the body's forward axis about +y):

- ``sit``: pelvis when seated, ``pelvis_above_seat`` above the seat, in front of the backrest, heading = the
  object's front (the way a seated person faces). ``lie`` (beds): pelvis on the mattress, heading from the feet
  towards the headboard.
- ``step``: a standing spot (feet level, y = surface height) on a platform top or the middle of each stair
  tread, lowest first, heading = the way up (away from the approach side).
- ``stand``: a standing spot on the floor (y = 0), ``stand_distance`` in front of the object's front edge,
  facing the object. Each object lists its ``sit``/``lie``/``step`` targets first, then its ``stand`` targets;
  a sofa's k-th stand target is in front of its k-th seat. Every stand target is on free floor and all of them
  are mutually reachable for a body of radius ``body_radius`` (checked on the navigation grid; layouts that fail
  are re-drawn).
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import trimesh

from scemos_jax.fileio import write_bytes, write_json
from scemos_jax.scene.meta import SceneMeta, SceneObject
from scemos_jax.synth import navigation
from scemos_jax.synth.furniture import (
    FURNITURE_LABELS,
    catalogue_targets,
    local_targets,
    object_parts,
    rect_to_world,
)

PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.80, 0.12, 0.12),
    "blue": (0.15, 0.30, 0.80),
    "green": (0.15, 0.60, 0.20),
    "yellow": (0.92, 0.82, 0.15),
    "white": (0.92, 0.92, 0.90),
    "black": (0.08, 0.08, 0.08),
    "grey": (0.50, 0.50, 0.50),
    "brown": (0.45, 0.28, 0.12),
    "orange": (0.95, 0.50, 0.10),
    "purple": (0.50, 0.20, 0.65),
    "pink": (0.95, 0.55, 0.70),
    "beige": (0.86, 0.78, 0.62),
}
FLOOR_COLORS = ("grey", "brown", "beige", "white")
WALL_COLORS = ("white", "beige", "grey")

SEAT_LABELS = ("chair", "sofa", "stool")
CLIMB_LABELS = ("platform", "stairs")
SHELL_LABELS = ("floor", "wall")
DEFAULT_WEIGHTS = {"chair": 3.0, "sofa": 1.5, "bed": 1.0, "table": 1.5, "stool": 1.5, "platform": 1.5, "stairs": 1.5}

# Footprint ranges (local x = width, local z = depth; metres) of the catalogue; heights come from RoomConfig.
CHAIR_WIDTH, CHAIR_DEPTH, CHAIR_BACK = (0.42, 0.60), (0.42, 0.58), (0.35, 0.55)
STOOL_WIDTH = (0.32, 0.45)
SOFA_WIDTH, SOFA_DEPTH, SOFA_BACK = (1.30, 2.20), (0.80, 1.00), (0.30, 0.50)
BED_LENGTH, BED_WIDTH, BED_HEADBOARD = (1.90, 2.15), (0.90, 1.60), (0.30, 0.60)
TABLE_WIDTH, TABLE_DEPTH = (0.80, 1.60), (0.60, 1.00)
PLATFORM_SIZE = (0.60, 1.20)
STAIR_WIDTH, STAIR_RUN, STAIR_MAX_STEPS = (0.60, 1.00), (0.27, 0.33), 4


_YAWS = (0.0, math.pi / 2, math.pi, -math.pi / 2)
_ROOM_ID = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclasses.dataclass(frozen=True)
class RoomConfig:
    """Parameters of the room generator (metres, radians). Ranges are (low, high), inclusive."""

    size_x: tuple[float, float] = (4.0, 8.0)  # inner floor extent along world x
    size_z: tuple[float, float] = (4.0, 8.0)
    wall_height: float = 2.5
    wall_thickness: float = 0.10
    floor_thickness: float = 0.05
    num_objects: tuple[int, int] = (3, 7)  # furniture pieces (floor and walls not counted)
    labels: tuple[str, ...] = FURNITURE_LABELS  # catalogue entries to draw from
    label_weights: tuple[float, ...] | None = None  # per entry of ``labels``; None: DEFAULT_WEIGHTS
    require_seat: bool = True  # at least one chair, sofa or stool
    require_climbable: bool = True  # at least one platform or stairs
    seat_height: tuple[float, float] = (0.35, 0.65)  # chairs, sofas, stools
    step_rise: tuple[float, float] = (0.10, 0.35)  # per stair step
    stair_steps: tuple[int, int] = (2, 3)
    table_height: tuple[float, float] = (0.65, 0.80)
    bed_height: tuple[float, float] = (0.40, 0.60)
    platform_height: tuple[float, float] = (0.10, 0.35)
    clearance: float = 0.6  # minimum gap between furniture footprints, and free-standing furniture and walls
    against_wall: float = 0.5  # probability that a piece is placed with its back to a wall
    stand_distance: float = 0.45  # stand targets: distance in front of the object's front edge
    pelvis_above_seat: float = 0.10
    body_radius: float = 0.25  # navigation: the walker's radius
    cell: float = 0.05  # navigation grid cell
    step_over: float = 0.05  # navigation: objects lower than this are walked over
    max_layouts: int = 200  # layouts tried before giving up
    max_tries: int = 60  # positions tried per piece

    def __post_init__(self):
        def bad(field, why):
            raise ValueError(f"RoomConfig.{field}: {why}")

        for f in ("size_x", "size_z", "seat_height", "step_rise", "table_height", "bed_height", "platform_height"):
            lo, hi = getattr(self, f)
            if not 0 < lo <= hi:
                bad(f, f"must be (low, high) with 0 < low <= high, got {(lo, hi)}")
        for f in ("wall_height", "wall_thickness", "floor_thickness", "clearance", "stand_distance", "cell"):
            if not getattr(self, f) > 0:
                bad(f, f"must be positive, got {getattr(self, f)}")
        if not 0 <= self.num_objects[0] <= self.num_objects[1]:
            bad("num_objects", f"must be (low, high) with 0 <= low <= high, got {self.num_objects}")
        if not 1 <= self.stair_steps[0] <= self.stair_steps[1] <= STAIR_MAX_STEPS:
            bad("stair_steps", f"must be (low, high) with 1 <= low <= high <= {STAIR_MAX_STEPS}")
        if not 0 <= self.against_wall <= 1:
            bad("against_wall", f"is a probability, got {self.against_wall}")
        unknown = [lab for lab in self.labels if lab not in FURNITURE_LABELS]
        if unknown or not self.labels:
            bad("labels", f"must be a non-empty subset of {FURNITURE_LABELS}, got {self.labels}")
        if self.label_weights is not None and (
            len(self.label_weights) != len(self.labels) or min(self.label_weights) < 0 or sum(self.label_weights) <= 0
        ):
            bad("label_weights", "needs one non-negative weight per label, with a positive sum")
        if self.require_seat and not set(self.labels) & set(SEAT_LABELS):
            bad("require_seat", f"is set but labels {self.labels} hold no seat ({SEAT_LABELS})")
        if self.require_climbable and not set(self.labels) & set(CLIMB_LABELS):
            bad("require_climbable", f"is set but labels {self.labels} hold no platform or stairs")
        if self.require_seat + self.require_climbable > self.num_objects[1]:
            bad("num_objects", f"high {self.num_objects[1]} cannot hold the required seat and climbable")
        if self.seat_height[1] + self.pelvis_above_seat >= self.wall_height:
            bad("wall_height", "must be above the seats")


@dataclasses.dataclass(frozen=True, eq=False)
class Room:
    """A generated room: ``mesh`` (world metres, y up) and its metadata (``meta.objects[i].faces`` index
    ``mesh.faces``)."""

    mesh: trimesh.Trimesh
    meta: SceneMeta

    def ply_bytes(self) -> bytes:
        """The mesh as binary PLY with per-vertex RGBA colours (float32 positions)."""
        return self.mesh.export(file_type="ply")

    def save(self, folder: str | Path) -> tuple[Path, Path]:
        """Writes ``<id>.ply`` and ``<id>.json`` into ``folder`` (atomically); returns their paths."""
        folder = Path(folder)
        mesh_path, meta_path = folder / self.meta.mesh, folder / f"{self.meta.id}.json"
        write_bytes(mesh_path, self.ply_bytes())
        write_json(meta_path, self.meta.to_json())
        return mesh_path, meta_path


# ----------------------------------------------------------------------------------------------------------
# Mesh


def _box_template() -> tuple[np.ndarray, np.ndarray]:
    """24 unit-cube vertices (4 per side, unshared, so vertex normals equal face normals) and 12 triangles,
    wound counter-clockwise seen from outside."""
    verts, faces = [], []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for side in (0.0, 1.0):
            quad = [(0, 0), (1, 0), (1, 1), (0, 1)]
            if side == 0.0:
                quad = quad[::-1]  # outward normal -e_a
            base = len(verts)
            for u, v in quad:
                p = [0.0, 0.0, 0.0]
                p[a], p[b], p[c] = side, u, v
                verts.append(p)
            faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return np.asarray(verts), np.asarray(faces, dtype=np.int64)


_BOX_VERTS, _BOX_FACES = _box_template()


def build_mesh(meta: SceneMeta) -> tuple[trimesh.Trimesh, list[tuple[int, int]]]:
    """The scene mesh from the metadata's boxes, with each object's colour, and each object's triangle range
    [start, stop) in object order (generate_room stores these as ``faces``)."""
    verts, faces, colors, ranges = [], [], [], []
    nv = nf = 0
    for o in meta.objects:
        boxes = object_parts(o)  # [P, 2, 3]
        lo, hi = boxes[:, None, 0], boxes[:, None, 1]
        v = (lo + _BOX_VERTS[None] * (hi - lo)).reshape(-1, 3)  # [P * 24, 3]
        f = (_BOX_FACES[None] + 24 * np.arange(len(boxes))[:, None, None]).reshape(-1, 3) + nv
        rgba = np.array([*np.round(np.asarray(o.color) * 255), 255], dtype=np.uint8)
        verts.append(v)
        faces.append(f)
        colors.append(np.tile(rgba, (len(v), 1)))
        ranges.append((nf, nf + len(f)))
        nv, nf = nv + len(v), nf + len(f)
    mesh = trimesh.Trimesh(
        np.concatenate(verts),
        np.concatenate(faces),
        vertex_colors=np.concatenate(colors),
        process=False,
        validate=False,
    )
    return mesh, ranges


# ----------------------------------------------------------------------------------------------------------
# Layout


@dataclasses.dataclass
class _Piece:
    label: str
    w: float
    d: float
    h: float
    top: float
    k: int = 0
    rect: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # world footprint (x0, z0, x1, z1)
    apron: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # world approach area in front


def _mm(x: float) -> float:
    return round(float(x), 3)


def _uniform_mm(rng, lo_hi) -> float:
    lo, hi = lo_hi
    return float(np.clip(_mm(rng.uniform(lo, hi)), lo, hi))


def _sample_piece(label: str, rng: np.random.Generator, cfg: RoomConfig) -> _Piece:
    u = lambda r: _uniform_mm(rng, r)  # noqa: E731
    if label == "chair":
        w, d, top = u(CHAIR_WIDTH), u(CHAIR_DEPTH), u(cfg.seat_height)
        return _Piece(label, w, d, _mm(top + u(CHAIR_BACK)), top)
    if label == "stool":
        w, top = u(STOOL_WIDTH), u(cfg.seat_height)
        return _Piece(label, w, w, top, top)
    if label == "sofa":
        w, d, top = u(SOFA_WIDTH), u(SOFA_DEPTH), u(cfg.seat_height)
        return _Piece(label, w, d, _mm(top + u(SOFA_BACK)), top)
    if label == "bed":
        w, d, top = u(BED_LENGTH), u(BED_WIDTH), u(cfg.bed_height)
        return _Piece(label, w, d, _mm(top + u(BED_HEADBOARD)), top)
    if label == "table":
        w, d, top = u(TABLE_WIDTH), u(TABLE_DEPTH), u(cfg.table_height)
        return _Piece(label, w, d, top, top)
    if label == "platform":
        w, d, top = u(PLATFORM_SIZE), u(PLATFORM_SIZE), u(cfg.platform_height)
        return _Piece(label, w, d, top, top)
    if label == "stairs":
        n = int(rng.integers(cfg.stair_steps[0], cfg.stair_steps[1] + 1))
        rise, run, w = u(cfg.step_rise), u(STAIR_RUN), u(STAIR_WIDTH)
        top = n * rise
        return _Piece(label, w, _mm(n * run), top, top)
    raise ValueError(f"unknown catalogue label {label!r}")


def _gap(a, b) -> float:
    """Axis-aligned gap between rectangles (x0, z0, x1, z1); negative when they overlap."""
    return max(a[0] - b[2], b[0] - a[2], a[1] - b[3], b[1] - a[3])


def _inside(r, lo, hi) -> bool:
    return r[0] >= lo[0] - 1e-9 and r[1] >= lo[1] - 1e-9 and r[2] <= hi[0] + 1e-9 and r[3] <= hi[1] + 1e-9


def _apron_local(p: _Piece, cfg: RoomConfig) -> tuple[float, float, float, float]:
    """The floor in front of a piece that must stay clear so its stand targets are free: stand spots plus the
    body radius and a 0.1 m pad, in the local frame."""
    stands = [t for t in local_targets(p.label, p.w, p.d, p.h, p.top, cfg.stand_distance, 0.0) if t[0] == "stand"]
    a = cfg.body_radius + 0.1
    xs = [t[1] for t in stands]
    return min(xs) - a, p.d / 2, max(xs) + a, p.d / 2 + cfg.stand_distance + a


def _try_place(p: _Piece, placed: list[_Piece], rng, cfg: RoomConfig, lo, hi) -> bool:
    flush = 0.02  # against a wall: a small gap so back faces do not coincide with the wall's
    for _ in range(cfg.max_tries):
        if rng.random() < cfg.against_wall:
            side = int(rng.integers(4))  # 0: wall at -z, 1: at -x, 2: at +z, 3: at +x; the back faces it
            k = side  # yaw k * 90 degrees turns the front (+Z) away from that wall
        else:
            side, k = -1, int(rng.integers(4))
        ex, ez = (p.w, p.d) if k % 2 == 0 else (p.d, p.w)
        g = cfg.clearance
        if side < 0:
            x_rng, z_rng = (lo[0] + g, hi[0] - g - ex), (lo[1] + g, hi[1] - g - ez)
        else:
            x_rng, z_rng = (lo[0] + flush, hi[0] - flush - ex), (lo[1] + flush, hi[1] - flush - ez)
            if side == 0:
                z_rng = (z_rng[0], z_rng[0])
            elif side == 2:
                z_rng = (z_rng[1], z_rng[1])
            elif side == 1:
                x_rng = (x_rng[0], x_rng[0])
            else:
                x_rng = (x_rng[1], x_rng[1])
        if x_rng[0] > x_rng[1] or z_rng[0] > z_rng[1]:
            continue
        x0 = _mm(rng.uniform(*x_rng)) if x_rng[0] < x_rng[1] else _mm(x_rng[0])
        z0 = _mm(rng.uniform(*z_rng)) if z_rng[0] < z_rng[1] else _mm(z_rng[0])
        rect = (x0, z0, _mm(x0 + ex), _mm(z0 + ez))
        if not _inside(rect, lo, hi):
            continue
        cx, cz = (rect[0] + rect[2]) / 2, (rect[1] + rect[3]) / 2
        apron = rect_to_world(k, cx, cz, *_apron_local(p, cfg))
        if not _inside(apron, lo, hi):
            continue
        if any(_gap(rect, q.rect) < g or _gap(rect, q.apron) < 0 or _gap(apron, q.rect) < 0 for q in placed):
            continue
        p.k, p.rect, p.apron = k, rect, apron
        return True
    return False


def _choose_labels(rng, cfg: RoomConfig) -> list[str]:
    n = int(rng.integers(cfg.num_objects[0], cfg.num_objects[1] + 1))
    weights = np.asarray(
        cfg.label_weights if cfg.label_weights is not None else [DEFAULT_WEIGHTS[lab] for lab in cfg.labels], float
    )

    def pick(allowed):
        wts = np.where(np.isin(np.asarray(cfg.labels), allowed), weights, 0.0)
        if wts.sum() <= 0:  # the required kind has zero weight: draw it uniformly
            wts = np.isin(np.asarray(cfg.labels), allowed).astype(float)
        return cfg.labels[int(rng.choice(len(cfg.labels), p=wts / wts.sum()))]

    labels = []
    if cfg.require_seat:
        labels.append(pick(SEAT_LABELS))
    if cfg.require_climbable:
        labels.append(pick(CLIMB_LABELS))
    while len(labels) < n:
        labels.append(pick(cfg.labels))
    return labels


def _shell(lo, hi, cfg: RoomConfig, floor_color: str, wall_color: str) -> list[SceneObject]:
    t, ft, wh = cfg.wall_thickness, cfg.floor_thickness, cfg.wall_height
    (x0, z0), (x1, z1) = lo, hi

    def obj(name, label, color, bmin, bmax, top):
        return SceneObject(name, label, PALETTE[color], color, bmin, bmax, 0.0, (0, 0), top, ())

    # The -z/+z walls span the corners, the -x/+x walls fit between them: the ring is closed and nothing overlaps.
    return [
        obj("floor", "floor", floor_color, (x0 - t, -ft, z0 - t), (x1 + t, 0.0, z1 + t), 0.0),
        obj("wall_0", "wall", wall_color, (x0 - t, 0.0, z0 - t), (x1 + t, wh, z0), wh),
        obj("wall_1", "wall", wall_color, (x0 - t, 0.0, z1), (x1 + t, wh, z1 + t), wh),
        obj("wall_2", "wall", wall_color, (x0 - t, 0.0, z0), (x0, wh, z1), wh),
        obj("wall_3", "wall", wall_color, (x1, 0.0, z0), (x1 + t, wh, z1), wh),
    ]


def _layout_ok(meta: SceneMeta, cfg: RoomConfig) -> bool:
    """All stand targets free and mutually reachable, in the grid's main free region."""
    free = navigation.FreeSpace.from_meta(meta, cell=cfg.cell, body_radius=cfg.body_radius, step_over=cfg.step_over)
    stands = [t.position for o in meta.objects for t in o.targets if t.kind == "stand"]
    if not stands:
        return True
    pts = np.asarray([[p[0], p[2]] for p in stands])
    if np.any(navigation.clearance(free, pts) < cfg.body_radius):
        return False
    return all(navigation.region_of(free, p) == free.main_component for p in pts)


def generate_room(seed: int, room_id: str, config: RoomConfig = RoomConfig()) -> Room:
    """A random furnished room, fully determined by ``seed`` (``room_id`` only names it).

    The floor's walkable rectangle is centred on the origin (``meta.floor_min`` / ``floor_max``), its top at
    y = 0; objects are the floor, four walls (``wall_0`` at -z, ``wall_1`` at +z, ``wall_2`` at -x, ``wall_3``
    at +x), then the furniture. Stand targets are checked reachable on
    ``navigation.FreeSpace.from_meta(meta, cell=config.cell, body_radius=config.body_radius,
    step_over=config.step_over)`` (default path spacing); plan on a grid built the same way. Raises
    RuntimeError when no valid layout is found in ``config.max_layouts`` tries (a room too small for the
    requirements).
    """
    if not isinstance(room_id, str) or not _ROOM_ID.match(room_id):
        raise ValueError(f"room id {room_id!r}: use letters, digits, '_', '-' and '.' only (it names files)")
    cfg = config
    rng = np.random.default_rng(seed)
    sx = round(float(rng.uniform(*cfg.size_x)), 2)
    sz = round(float(rng.uniform(*cfg.size_z)), 2)
    lo, hi = (-sx / 2, -sz / 2), (sx / 2, sz / 2)
    floor_color = FLOOR_COLORS[int(rng.integers(len(FLOOR_COLORS)))]
    wall_color = WALL_COLORS[int(rng.integers(len(WALL_COLORS)))]
    furniture_colors = [c for c in PALETTE if c != floor_color]
    shell = _shell(lo, hi, cfg, floor_color, wall_color)
    required = int(cfg.require_seat) + int(cfg.require_climbable)

    for _ in range(cfg.max_layouts):
        labels = _choose_labels(rng, cfg)
        pieces = [_sample_piece(lab, rng, cfg) for lab in labels]
        # Required pieces first, then the rest largest first: big pieces are the hard ones to fit.
        order = list(range(required)) + sorted(range(required, len(pieces)), key=lambda i: -pieces[i].w * pieces[i].d)
        placed, ok = [], True
        for i in order:
            if _try_place(pieces[i], placed, rng, cfg, lo, hi):
                placed.append(pieces[i])
            elif i < required:
                ok = False
                break
        if not ok or len(placed) < cfg.num_objects[0]:
            continue
        counts: dict[str, int] = {}
        objects = list(shell)
        for p in placed:
            name = f"{p.label}_{counts.setdefault(p.label, 0)}"
            counts[p.label] += 1
            color = furniture_colors[int(rng.integers(len(furniture_colors)))]
            obj = SceneObject(
                name, p.label, PALETTE[color], color, (p.rect[0], 0.0, p.rect[1]), (p.rect[2], p.h, p.rect[3]),
                _YAWS[p.k], (0, 0), p.top, (),
            )  # fmt: skip
            objects.append(
                dataclasses.replace(obj, targets=catalogue_targets(obj, cfg.stand_distance, cfg.pelvis_above_seat))
            )
        meta = SceneMeta(room_id, f"{room_id}.ply", lo, hi, cfg.wall_height, tuple(objects))
        if not _layout_ok(meta, cfg):
            continue
        mesh, ranges = build_mesh(meta)
        objects = [dataclasses.replace(o, faces=r) for o, r in zip(meta.objects, ranges)]
        return Room(mesh, dataclasses.replace(meta, objects=tuple(objects)))
    raise RuntimeError(
        f"room {room_id!r} (seed {seed}): no valid layout in {cfg.max_layouts} tries; "
        f"the room size {cfg.size_x} x {cfg.size_z} m may be too small for the required furniture"
    )
