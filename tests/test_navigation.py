"""Free space, path planning and surface heights, checked against brute force and mesh ray casting."""

import itertools
import math

import numpy as np
import pytest

from scemos_jax.scene.meta import SceneMeta, SceneObject
from scemos_jax.synth import navigation as nav
from scemos_jax.synth.furniture import scene_boxes
from scemos_jax.synth.rooms import build_mesh, generate_room

R = 0.25


def _meta(boxes, lo=(-2.0, -2.0), hi=(2.0, 2.0), labels=None):
    """A floor-only scene with axis-aligned boxes ((x0, y0, z0), (x1, y1, z1)) labelled 'box' (solid)."""
    objs = [SceneObject("floor", "floor", (0.5, 0.5, 0.5), "grey", (lo[0], -0.05, lo[1]), (hi[0], 0.0, hi[1]),
                        0.0, (0, 0), 0.0)]  # fmt: skip
    for i, (a, b) in enumerate(boxes):
        label = labels[i] if labels else "box"
        objs.append(SceneObject(f"box_{i}", label, (0.8, 0.1, 0.1), "red", a, b, 0.0, (0, 0), b[1]))
    return SceneMeta("test", "test.ply", lo, hi, 2.5, tuple(objs))


def _rects(meta, step_over=0.05):
    return np.array(
        [(o.box_min[0], o.box_min[2], o.box_max[0], o.box_max[2]) for o in meta.objects if o.box_max[1] > step_over]
    ).reshape(-1, 4)


def _brute_clearance(meta, pts):
    """Distance of points [N, 2] to the boxes' footprints and to the floor border, by the textbook formula."""
    rects = _rects(meta)
    (x0, z0), (x1, z1) = meta.floor_min, meta.floor_max
    d = np.minimum.reduce([pts[:, 0] - x0, x1 - pts[:, 0], pts[:, 1] - z0, z1 - pts[:, 1]])
    for a, b, c, e in rects:
        dx = np.maximum.reduce([a - pts[:, 0], np.zeros(len(pts)), pts[:, 0] - c])
        dz = np.maximum.reduce([b - pts[:, 1], np.zeros(len(pts)), pts[:, 1] - e])
        d = np.minimum(d, np.sqrt(dx**2 + dz**2))
    return d


def _dense(path, step=0.004):
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(1, math.ceil(np.linalg.norm(b - a) / step))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def _length(path):
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


BOX = _meta([((-0.5, 0.0, -0.5), (0.5, 1.0, 0.5))])


def test_grid_clearance_is_exact_and_free_follows_the_radius():
    free = nav.FreeSpace.from_meta(BOX, cell=0.05, body_radius=R)
    assert free.shape == (80, 80)
    ix, iz = np.meshgrid(np.arange(80), np.arange(80), indexing="ij")
    c = free.cell_centres(ix, iz)
    assert np.allclose(c[0, 0], (-1.975, -1.975)) and np.allclose(c[79, 0], (1.975, -1.975))
    brute = _brute_clearance(BOX, c.reshape(-1, 2)).reshape(80, 80)
    assert np.allclose(free.clearance, brute, atol=1e-12)
    assert np.array_equal(free.free, brute >= R)
    # spot values: 0.3 m right of the box is free, 0.2 m is not, the box itself is blocked
    assert nav.clearance(free, [0.8, 0.0]) == pytest.approx(0.3)
    assert nav.clearance(free, [[0.7, 0.0], [0.0, 0.0]]).tolist() == pytest.approx([0.2, 0.0])
    assert nav.clearance(free, [2.1, 0.0]) == pytest.approx(-0.1)  # outside the floor: negative


def test_low_objects_are_walked_over_and_platforms_are_climbable_obstacles():
    meta = _meta(
        [((-1.0, 0.0, -1.0), (-0.5, 0.03, -0.5)), ((0.5, 0.0, 0.5), (1.2, 0.2, 1.1))], labels=["box", "platform"]
    )
    free = nav.FreeSpace.from_meta(meta, step_over=0.05)
    assert free.obstacle_names == ("box_1",)
    assert nav.clearance(free, [-0.75, -0.75]) > R  # the 3 cm mat is not an obstacle
    assert nav.clearance(free, [0.8, 0.8]) == 0.0
    (c,) = free.climbable
    assert (c.name, c.label, c.rect, c.height) == ("box_1", "platform", (0.5, 0.5, 1.2, 1.1), 0.2)


def test_path_around_a_box_is_collision_free_evenly_spaced_and_near_shortest():
    free = nav.FreeSpace.from_meta(BOX, body_radius=R, spacing=0.1)
    start, goal = np.array([-1.5, 0.0]), np.array([1.5, 0.0])
    path = nav.plan_path(free, start, goal)
    assert np.array_equal(path[0], start) and np.array_equal(path[-1], goal)
    assert _brute_clearance(BOX, _dense(path)).min() >= R - 1e-9
    gaps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert np.all(gaps <= 0.1 + 1e-9) and np.mean(np.abs(gaps[:-1] - 0.1) < 1e-9) > 0.9
    # shortest path around the box inflated by R: tangents to the rounded corners plus the top side
    pc = math.hypot(1.0, 0.5)
    tangent = math.sqrt(pc**2 - R**2)
    arc = R * (math.atan2(0.5, 1.0) + math.asin(R / pc))
    shortest = 2 * (tangent + arc) + 1.0
    assert shortest - 1e-6 <= _length(path) <= shortest + 0.06


def test_unobstructed_path_is_straight():
    free = nav.FreeSpace.from_meta(BOX)
    path = nav.plan_path(free, [-1.5, -1.5], [-1.5, 1.3])
    assert np.allclose(path[:, 0], -1.5) and np.allclose(np.diff(path[:-1, 1]), 0.1)
    assert path[-1].tolist() == [-1.5, 1.3] and len(path) == 29
    same = nav.plan_path(free, [1.0, 1.0], [1.0, 1.0])
    assert same.shape == (2, 2) and np.all(same == 1.0)


def test_corridor_wide_enough_passes_narrow_blocks():
    wide = _meta([((-2.0, 0.0, -0.1), (-0.3, 1.0, 0.1)), ((0.3, 0.0, -0.1), (2.0, 1.0, 0.1))])
    free = nav.FreeSpace.from_meta(wide, body_radius=R)
    path = nav.plan_path(free, [-1.0, -1.2], [1.0, 1.2])
    assert _brute_clearance(wide, _dense(path)).min() >= R - 1e-9
    crossing = path[np.argmin(np.abs(path[:, 1]))]
    assert abs(crossing[0]) <= 0.3 - R + 0.01
    narrow = _meta([((-2.0, 0.0, -0.1), (-0.225, 1.0, 0.1)), ((0.225, 0.0, -0.1), (2.0, 1.0, 0.1))])
    free = nav.FreeSpace.from_meta(narrow, body_radius=R)
    assert not nav.reachable(free, [-1.0, -1.2], [1.0, 1.2])
    with pytest.raises(nav.NoPathError, match="separate free regions"):
        nav.plan_path(free, [-1.0, -1.2], [1.0, 1.2])
    assert nav.reachable(free, [-1.0, -1.2], [1.0, -1.2])


def test_no_path_errors_name_the_problem():
    # a closed pen of four boxes around (1.2, 1.2)
    pen = _meta(
        [
            ((0.3, 0.0, 0.3), (2.0, 1.0, 0.4)),
            ((0.3, 0.0, 0.4), (0.4, 1.0, 2.0)),
            ((0.4, 0.0, 1.9), (2.0, 1.0, 2.0)),
            ((1.9, 0.0, 0.4), (2.0, 1.0, 1.9)),
        ]
    )
    free = nav.FreeSpace.from_meta(pen)
    assert nav.clearance(free, [1.15, 1.15]) >= R  # the goal itself is free, but enclosed
    assert not nav.reachable(free, [-1.0, -1.0], [1.15, 1.15])
    with pytest.raises(nav.NoPathError, match="enclosed"):
        nav.plan_path(free, [-1.0, -1.0], [1.15, 1.15])
    with pytest.raises(nav.NoPathError, match=r"goal \(0\.350, 1\.000\).*obstacle 'box_1'"):
        nav.plan_path(free, [-1.0, -1.0], [0.35, 1.0])
    with pytest.raises(nav.NoPathError, match=r"start .* outside the floor"):
        nav.plan_path(free, [-2.5, 0.0], [-1.0, -1.0])
    with pytest.raises(nav.NoPathError, match="floor border"):
        nav.plan_path(free, [-1.0, -1.0], [-1.95, -1.0])


def test_nearest_free_and_random_free_point():
    free = nav.FreeSpace.from_meta(BOX)
    q = nav.nearest_free(free, [[0.1, 0.0], [-1.2, 1.3]])
    assert q.shape == (2, 2)
    assert q[1].tolist() == [-1.2, 1.3]  # already free: unchanged
    assert nav.clearance(free, q[0]) >= R and nav.reachable(free, q[0], [-1.5, -1.5])
    # the box's right side at 0.5 + R is the nearest free floor from (0.1, 0): 0.65 m, plus grid snapping
    assert 0.65 - 1e-9 <= np.linalg.norm(q[0] - [0.1, 0.0]) <= 0.65 + 0.06
    a = nav.random_free_point(free, np.random.default_rng(4), 200)
    b = nav.random_free_point(free, np.random.default_rng(4), 200)
    assert a.shape == (200, 2) and np.array_equal(a, b)
    assert _brute_clearance(BOX, a).min() >= R
    assert all(nav.reachable(free, p, [-1.5, -1.5]) for p in a[:20])
    assert (a[:, 0] < 0).mean() == pytest.approx(0.5, abs=0.15)  # spread over the room
    assert nav.random_free_point(free, np.random.default_rng(0)).shape == (2,)


def test_surface_height_of_boxes():
    meta = _meta([((-0.5, 0.0, -0.5), (0.5, 0.4, 0.5)), ((0.0, 0.0, 0.0), (0.3, 0.9, 0.3))])
    h = nav.surface_height(meta, np.array([0.0, -0.2, 0.1, 1.0, 3.0]), np.array([-0.2, 0.2, 0.1, 1.0, 3.0]))
    assert h.tolist() == [0.4, 0.4, 0.9, 0.0, 0.0]
    grid = nav.surface_height(meta, np.linspace(-1, 1, 4)[:, None], np.linspace(-1, 1, 3)[None, :])
    assert grid.shape == (4, 3)
    assert nav.surface_height(meta, 0.1, 0.1).shape == ()


def _raycast_top(mesh, x, z):
    origins = np.stack([x, np.full_like(x, 10.0), z], -1)
    dirs = np.tile([0.0, -1.0, 0.0], (len(x), 1))
    loc, idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    out = np.full(len(x), np.nan)
    out[idx] = loc[:, 1]
    return out


@pytest.mark.parametrize("seed", [0, 9, 23])
def test_surface_height_matches_ray_casting_on_rooms(seed):
    room = generate_room(seed, "r")
    m = room.meta
    rng = np.random.default_rng(seed)
    x = rng.uniform(m.floor_min[0] - 0.1, m.floor_max[0] + 0.1, 4000)
    z = rng.uniform(m.floor_min[1] - 0.1, m.floor_max[1] + 0.1, 4000)
    boxes = scene_boxes(m)
    # away from box edges (by 1 mm) the answer is unambiguous
    ex = np.concatenate([boxes[:, 0, 0], boxes[:, 1, 0]])
    ez = np.concatenate([boxes[:, 0, 2], boxes[:, 1, 2]])
    away = (np.abs(x[:, None] - ex[None]).min(1) > 1e-3) & (np.abs(z[:, None] - ez[None]).min(1) > 1e-3)
    ray = _raycast_top(room.mesh, x, z)
    ours = nav.surface_height(m, x, z, boxes=boxes)
    assert np.all(np.isfinite(ray[away]))
    assert np.abs(ray[away] - ours[away]).max() < 1e-3
    assert np.allclose(ours, nav.surface_height(m, x, z))
    heights = np.unique(np.round(ours[away], 3))
    assert len(heights) > 5  # floor, walls and several furniture surfaces were hit
    # also on the PLY as written (float32 vertices)
    import io

    import trimesh

    ply = trimesh.load(io.BytesIO(room.ply_bytes()), file_type="ply", process=False)
    assert np.abs(_raycast_top(ply, x, z)[away] - ours[away]).max() < 1e-3
    assert build_mesh(m)[0].faces.shape == room.mesh.faces.shape


def test_paths_in_generated_rooms_are_collision_free():
    for seed in (3, 14):
        room = generate_room(seed, "r")
        free = nav.FreeSpace.from_meta(room.meta)
        rng = np.random.default_rng(seed)
        rects = _rects(room.meta)
        for _ in range(6):
            a, b = nav.random_free_point(free, rng), nav.random_free_point(free, rng)
            path = nav.plan_path(free, a, b)
            assert np.array_equal(path[0], a) and np.array_equal(path[-1], b)
            assert _brute_clearance(room.meta, _dense(path)).min() >= R - 1e-9
            assert len(rects) >= 5
            assert _length(path) >= np.linalg.norm(b - a) - 1e-9
