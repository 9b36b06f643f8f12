"""Procedural rooms: determinism, layout rules, catalogue ranges, targets, mesh/metadata consistency."""

import itertools
import json
import math

import numpy as np
import pytest

from scemos_jax.scene.meta import load_scene_meta, parse_scene_meta
from scemos_jax.synth import navigation as nav
from scemos_jax.synth.rooms import (
    CLIMB_LABELS,
    PALETTE,
    SEAT_LABELS,
    RoomConfig,
    build_mesh,
    generate_room,
    object_parts,
)

SEEDS = range(40)
CFG = RoomConfig()


@pytest.fixture(scope="module")
def rooms():
    return [generate_room(s, f"room_{s:04d}") for s in SEEDS]


def _furniture(room):
    return [o for o in room.meta.objects if o.label not in ("floor", "wall")]


def _gap(a, b):
    """Axis-aligned gap between the x/z footprints of two objects (negative: overlap)."""
    return max(
        a.box_min[0] - b.box_max[0],
        b.box_min[0] - a.box_max[0],
        a.box_min[2] - b.box_max[2],
        b.box_min[2] - a.box_max[2],
    )


def test_same_seed_same_bytes_and_json_different_seed_differs():
    a, b = generate_room(7, "room_a"), generate_room(7, "room_a")
    assert a.ply_bytes() == b.ply_bytes()
    assert json.dumps(a.meta.to_json()) == json.dumps(b.meta.to_json())
    c = generate_room(8, "room_a")
    assert c.ply_bytes() != a.ply_bytes()
    assert json.dumps(c.meta.to_json()) != json.dumps(a.meta.to_json())
    # The id only names the room.
    assert generate_room(7, "other").ply_bytes() == a.ply_bytes()


def test_global_rng_is_untouched():
    # the legacy global generator is what must stay untouched
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    generate_room(3, "r")
    assert np.array_equal(np.random.get_state()[1], before)  # noqa: NPY002


def test_meta_json_round_trip_rebuilds_the_same_mesh(tmp_path):
    room = generate_room(11, "room_0011")
    mesh_path, meta_path = room.save(tmp_path)
    assert mesh_path.read_bytes() == room.ply_bytes()
    meta = load_scene_meta(meta_path)
    assert meta == room.meta
    assert meta.mesh == "room_0011.ply"
    mesh, ranges = build_mesh(meta)  # geometry is a function of the metadata alone
    assert mesh.export(file_type="ply") == room.ply_bytes()
    assert ranges == [o.faces for o in meta.objects]


def test_face_ranges_cover_the_mesh_once_and_each_lies_in_its_box(rooms):
    for room in rooms[:10]:
        objs = room.meta.objects
        ranges = sorted(o.faces for o in objs)
        assert ranges[0][0] == 0 and ranges[-1][1] == len(room.mesh.faces)
        assert all(r[1] == s[0] for r, s in itertools.pairwise(ranges))  # contiguous, no overlap, no hole
        assert all(r[1] > r[0] for r in ranges)
        for o in objs:
            v = room.mesh.vertices[room.mesh.faces[o.faces[0] : o.faces[1]].ravel()]
            assert np.all(v >= np.asarray(o.box_min) - 1e-9) and np.all(v <= np.asarray(o.box_max) + 1e-9), o.name
            # the object's parts reach its bounds (the box is tight)
            assert np.allclose(v.min(0), o.box_min, atol=1e-9) and np.allclose(v.max(0), o.box_max, atol=1e-9)


def test_box_faces_point_outwards_and_colours_follow_the_meta():
    room = generate_room(2, "r")
    tri = room.mesh.triangles.reshape(-1, 12, 3, 3)  # 12 triangles per box
    centre = tri.reshape(len(tri), -1, 3).mean(1)
    n = room.mesh.face_normals.reshape(-1, 12, 3)
    out = ((tri.mean(2) - centre[:, None]) * n).sum(-1)
    assert np.all(out > 0)
    for o in room.meta.objects:
        rgb = room.mesh.visual.vertex_colors[room.mesh.faces[o.faces[0]][0], :3]
        assert np.array_equal(rgb, np.round(np.asarray(PALETTE[o.color_name]) * 255))


def test_shell_floor_and_walls(rooms):
    for room in rooms:
        m = room.meta
        floor = m.object("floor")
        assert floor.box_max[1] == 0.0 and floor.box_min[1] < 0
        walls = [o for o in m.objects if o.label == "wall"]
        assert len(walls) == 4 and all(w.box_max[1] == CFG.wall_height for w in walls)
        sx, sz = m.floor_max[0] - m.floor_min[0], m.floor_max[1] - m.floor_min[1]
        assert CFG.size_x[0] <= sx <= CFG.size_x[1] and CFG.size_z[0] <= sz <= CFG.size_z[1]
        # the walls close the floor rectangle: just outside it, the surface is wall-high all around
        xs = np.linspace(m.floor_min[0], m.floor_max[0], 50)
        zs = np.linspace(m.floor_min[1], m.floor_max[1], 50)
        ring_x = np.concatenate([xs, xs, np.full(50, m.floor_min[0] - 0.05), np.full(50, m.floor_max[0] + 0.05)])
        ring_z = np.concatenate([np.full(50, m.floor_min[1] - 0.05), np.full(50, m.floor_max[1] + 0.05), zs, zs])
        assert np.all(nav.surface_height(m, ring_x, ring_z) == CFG.wall_height)


def test_layout_rules_over_many_seeds(rooms):
    sizes = set()
    for room in rooms:
        m, furn = room.meta, _furniture(room)
        assert CFG.num_objects[0] <= len(furn) <= CFG.num_objects[1]
        labels = {o.label for o in furn}
        assert labels & set(SEAT_LABELS) and labels & set(CLIMB_LABELS)
        for i, a in enumerate(furn):
            assert m.floor_min[0] <= a.box_min[0] and a.box_max[0] <= m.floor_max[0], a.name
            assert m.floor_min[1] <= a.box_min[2] and a.box_max[2] <= m.floor_max[1], a.name
            assert a.box_min[1] == 0.0
            assert a.color == PALETTE[a.color_name] and a.color_name != m.object("floor").color_name
            assert any(abs(a.yaw - k * math.pi / 2) < 1e-12 for k in (-1, 0, 1, 2))
            for b in furn[i + 1 :]:
                assert _gap(a, b) >= CFG.clearance - 1e-9, (room.meta.id, a.name, b.name)
        sizes.add(len(furn))
    assert len(sizes) >= 3  # the object count varies


def test_catalogue_heights_in_range(rooms):
    ranges = {
        "chair": CFG.seat_height,
        "sofa": CFG.seat_height,
        "stool": CFG.seat_height,
        "table": CFG.table_height,
        "bed": CFG.bed_height,
        "platform": CFG.platform_height,
    }
    seen = {}
    for room in rooms:
        for o in _furniture(room):
            seen.setdefault(o.label, []).append(o.top_height)
            if o.label == "stairs":
                steps = [t.position[1] for t in o.targets if t.kind == "step"]
                n = len(steps)
                assert CFG.stair_steps[0] <= n <= CFG.stair_steps[1]
                rise = o.top_height / n
                assert CFG.step_rise[0] - 1e-9 <= rise <= CFG.step_rise[1] + 1e-9
                assert np.allclose(steps, rise * np.arange(1, n + 1))
                assert math.isclose(o.box_max[1], o.top_height)
            else:
                lo, hi = ranges[o.label]
                assert lo <= o.top_height <= hi, (o.name, o.top_height)
                assert o.box_max[1] >= o.top_height
    assert set(seen) == {"chair", "sofa", "stool", "table", "bed", "platform", "stairs"}
    # the heights vary within their ranges
    assert np.ptp(seen["chair"]) > 0.1 and np.ptp(seen["platform"]) > 0.1


def test_targets_lie_on_what_they_name(rooms):
    r, pel, sd = CFG.body_radius, CFG.pelvis_above_seat, CFG.stand_distance
    kinds = set()
    for room in rooms:
        m = room.meta
        free = nav.FreeSpace.from_meta(m)
        for o in _furniture(room):
            for t in o.targets:
                kinds.add(t.kind)
                x, y, z = t.position
                fwd = np.array([math.sin(t.heading), math.cos(t.heading)])

                def h(d, x=x, z=z, fwd=fwd, m=m):  # surface height d metres ahead along the heading
                    return float(nav.surface_height(m, x + d * fwd[0], z + d * fwd[1]))

                inside = o.box_min[0] < x < o.box_max[0] and o.box_min[2] < z < o.box_max[2]
                if t.kind == "stand":
                    assert y == 0.0 and h(0) == 0.0
                    assert nav.clearance(free, [x, z]) >= r
                    assert h(sd + 0.05) > 0.05  # it faces the object, which is sd ahead
                    assert h(sd - 0.05) == 0.0
                elif t.kind in ("sit", "lie"):
                    assert inside and math.isclose(y, o.top_height + pel) and h(0) == o.top_height
                    if t.kind == "sit":
                        assert math.isclose(t.heading, math.remainder(o.yaw, 2 * math.pi))
                        assert h(0.1) == o.top_height  # the seat goes on in front of the pelvis
                        if o.label in ("chair", "sofa"):  # the backrest is right behind it
                            assert max(h(-d) for d in np.arange(0.0, 0.25, 0.01)) > o.top_height + 0.2
                    else:
                        assert max(h(d) for d in np.arange(0.0, 1.0, 0.01)) > o.top_height + 0.2  # head to headboard
                else:
                    assert t.kind == "step" and inside and o.label in CLIMB_LABELS
                    # a flat spot at the named height, at least 0.1 m each way
                    xs, zs = x + np.array([0, -0.1, 0.1, 0, 0]), z + np.array([0, 0, 0, -0.1, 0.1])
                    assert np.all(nav.surface_height(m, xs, zs) == y)
            n_sit = sum(t.kind == "sit" for t in o.targets)
            n_stand = sum(t.kind == "stand" for t in o.targets)
            assert n_stand == max(1, n_sit)
            if o.label in SEAT_LABELS or o.label == "bed":
                assert n_sit >= 1
            if o.label == "sofa":  # stand k is in front of seat k
                sits = [t for t in o.targets if t.kind == "sit"]
                stands = [t for t in o.targets if t.kind == "stand"]
                for s, st in zip(sits, stands):
                    d = np.array(st.position) - np.array(s.position)
                    ahead = d[0] * math.sin(s.heading) + d[2] * math.cos(s.heading)
                    across = -d[0] * math.cos(s.heading) + d[2] * math.sin(s.heading)
                    assert ahead > sd and abs(across) < 1e-9
    assert kinds == {"sit", "stand", "step", "lie"}


def test_stand_targets_are_mutually_reachable(rooms):
    for room in rooms:
        free = nav.FreeSpace.from_meta(room.meta)
        pts = [(t.position[0], t.position[2]) for o in room.meta.objects for t in o.targets if t.kind == "stand"]
        assert all(nav.region_of(free, p) == free.main_component for p in pts)
        assert all(nav.reachable(free, pts[0], p) for p in pts[1:])
    # and paths exist for real, collision-free
    room = rooms[5]
    free = nav.FreeSpace.from_meta(room.meta)
    pts = [(t.position[0], t.position[2]) for o in room.meta.objects for t in o.targets if t.kind == "stand"]
    for a, b in zip(pts, pts[1:] + pts[:1]):
        path = nav.plan_path(free, a, b)
        assert np.allclose(path[0], a) and np.allclose(path[-1], b)
        assert nav.segment_clearance(free, path[:-1], path[1:]).min() >= free.body_radius - 1e-9


def test_object_parts_reject_free_yaw():
    room = generate_room(1, "r")
    chair = next(o for o in room.meta.objects if o.label in SEAT_LABELS)
    import dataclasses

    with pytest.raises(ValueError, match="not a multiple of 90 degrees"):
        object_parts(dataclasses.replace(chair, yaw=0.3))


def test_config_switches_and_validation():
    cfg = RoomConfig(labels=("table",), require_seat=False, require_climbable=False, num_objects=(2, 3))
    for s in range(5):
        furn = _furniture(generate_room(s, "t", cfg))
        assert 2 <= len(furn) <= 3 and {o.label for o in furn} == {"table"}
    cfg = RoomConfig(size_x=(5.0, 5.0), size_z=(4.5, 4.5), seat_height=(0.5, 0.5))
    room = generate_room(0, "t", cfg)
    assert room.meta.floor_max[0] - room.meta.floor_min[0] == 5.0
    assert all(o.top_height == 0.5 for o in _furniture(room) if o.label in SEAT_LABELS)
    with pytest.raises(ValueError, match=r"RoomConfig\.seat_height"):
        RoomConfig(seat_height=(0.6, 0.4))
    with pytest.raises(ValueError, match=r"RoomConfig\.require_climbable"):
        RoomConfig(labels=("chair",))
    with pytest.raises(ValueError, match=r"RoomConfig\.labels"):
        RoomConfig(labels=("piano",))
    with pytest.raises(ValueError, match="room id"):
        generate_room(0, "bad/id")
    tiny = RoomConfig(size_x=(2.0, 2.0), size_z=(2.0, 2.0), num_objects=(7, 7), max_layouts=3)
    with pytest.raises(RuntimeError, match="no valid layout"):
        generate_room(0, "t", tiny)


def test_json_is_valid_scene_meta(rooms):
    for room in rooms[:5]:
        d = json.loads(json.dumps(room.meta.to_json()))
        assert parse_scene_meta(d, "gen") == room.meta
