"""Free space on the floor and collision-free walking paths for a round body of radius ``body_radius``.

World frame as in DESIGN.md: metres, y up, the floor is the x/z plane. Obstacles are the x/z footprints
(axis-aligned rectangles) of every object whose box rises above ``step_over`` — walls included, the floor
excluded — plus the floor rectangle's border. Platforms and stairs are obstacles for general paths too (the
walker steps onto them from their approach side only); :attr:`FreeSpace.climbable` lists them with their heights.

Distances to obstacles are exact (point/segment to rectangle), so the guarantee of :func:`plan_path` is
continuous: every point of the returned polyline is at least ``body_radius`` from every obstacle. The planning
grid (cell ``cell``, default 5 cm) only steers the search:

- a grid cell is *plannable* when its centre's clearance is at least ``sqrt(r_p^2 + cell^2 / 2)`` with
  ``r_p = sqrt(r^2 + spacing^2 / 4)``. For a convex obstacle, a segment of length L whose end points have
  clearance >= c keeps clearance >= sqrt(c^2 - L^2 / 4) along its length, so any move between 8-adjacent
  plannable cells keeps clearance >= r_p, and any chord of length <= spacing between points with clearance >= r_p
  keeps clearance >= r;
- A* (8-connected, octile heuristic) runs on plannable cells; the start and goal attach to the nearest
  plannable cell they see; the cell path is shortcut (farthest visible waypoint), its corners are cut
  (Chaikin-style, kept only where the cut is clear), and it is resampled every ``spacing`` metres of arc length.

Grids are indexed ``[ix, iz]``; cell (ix, iz) has its centre at ``floor_min + (ix + 0.5, iz + 0.5) * cell``.
"""

from __future__ import annotations

import dataclasses
import heapq
import math

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from scemos_jax.scene.meta import SceneMeta
from scemos_jax.synth.furniture import scene_boxes

_SQRT2 = math.sqrt(2.0)
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


class NoPathError(ValueError):
    """No collision-free path: the start or goal is blocked, outside the floor, or the two are not connected."""


@dataclasses.dataclass(frozen=True)
class Climbable:
    """A platform or stairs: walk-on surface of height ``height`` (m) over ``rect`` (x0, z0, x1, z1)."""

    name: str
    label: str
    rect: tuple[float, float, float, float]
    height: float


@dataclasses.dataclass(frozen=True, eq=False)
class FreeSpace:
    """Occupancy of the floor for a body of radius ``body_radius`` (see the module docstring).

    ``clearance`` [nx, nz]: exact distance (m) from each cell centre to the nearest obstacle or the floor border;
    ``free`` [nx, nz]: clearance >= body_radius; ``components`` [nx, nz] int32: 8-connected regions of
    plannable cells (0: not plannable); ``main_component``: the largest region's label (0 if there is none).
    """

    floor_min: tuple[float, float]
    floor_max: tuple[float, float]
    cell: float
    body_radius: float
    spacing: float
    obstacles: np.ndarray  # [R, 4] (x0, z0, x1, z1)
    obstacle_names: tuple[str, ...]
    climbable: tuple[Climbable, ...]
    clearance: np.ndarray
    free: np.ndarray
    components: np.ndarray
    main_component: int

    @classmethod
    def from_meta(
        cls,
        meta: SceneMeta,
        *,
        cell: float = 0.05,
        body_radius: float = 0.25,
        step_over: float = 0.05,
        spacing: float = 0.10,
    ) -> FreeSpace:
        """Builds the grid over ``meta``'s floor rectangle. ``spacing`` is the resampling step of plan_path."""
        if not (cell > 0 and body_radius > 0 and spacing > 0):
            raise ValueError(f"scene {meta.id}: cell, body_radius and spacing must be positive")
        rects, names, climb = [], [], []
        for o in meta.objects:
            if o.label == "floor" or o.box_max[1] <= step_over:
                continue
            r = (o.box_min[0], o.box_min[2], o.box_max[0], o.box_max[2])
            rects.append(r)
            names.append(o.name)
            if o.label in ("platform", "stairs"):
                climb.append(Climbable(o.name, o.label, r, float(o.top_height)))
        (x0, z0), (x1, z1) = meta.floor_min, meta.floor_max
        nx, nz = math.ceil((x1 - x0) / cell - 1e-9), math.ceil((z1 - z0) / cell - 1e-9)
        xs, zs = x0 + (np.arange(nx) + 0.5) * cell, z0 + (np.arange(nz) + 0.5) * cell
        gx, gz = np.meshgrid(xs, zs, indexing="ij")
        obstacles = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
        clear = _clearance(np.stack([gx, gz], -1).reshape(-1, 2), obstacles, (x0, z0, x1, z1)).reshape(nx, nz)
        r_plan = _plan_radius(body_radius, spacing, cell)
        comps, n = ndimage.label(clear >= r_plan, structure=np.ones((3, 3), dtype=bool))
        main = 0
        if n:
            sizes = np.bincount(comps.ravel(), minlength=n + 1)
            sizes[0] = 0
            main = int(np.argmax(sizes))
        comps = comps.astype(np.int32)
        free = clear >= body_radius
        for a in (obstacles, clear, comps, free):
            a.setflags(write=False)  # shared by every query on this scene
        return cls(
            floor_min=(float(x0), float(z0)),
            floor_max=(float(x1), float(z1)),
            cell=float(cell),
            body_radius=float(body_radius),
            spacing=float(spacing),
            obstacles=obstacles,
            obstacle_names=tuple(names),
            climbable=tuple(climb),
            clearance=clear,
            free=free,
            components=comps,
            main_component=main,
        )

    @property
    def shape(self) -> tuple[int, int]:
        return self.clearance.shape

    def cell_centres(self, ix, iz) -> np.ndarray:
        """World (x, z) [..., 2] of cell indices."""
        ix, iz = np.asarray(ix), np.asarray(iz)
        return np.stack(
            [self.floor_min[0] + (ix + 0.5) * self.cell, self.floor_min[1] + (iz + 0.5) * self.cell], axis=-1
        )


def _plan_radius(body_radius: float, spacing: float, cell: float) -> float:
    r_path = math.sqrt(body_radius**2 + spacing**2 / 4)
    # + 1e-6: the bound is exact in real numbers; keep float rounding on the safe side.
    return math.sqrt(r_path**2 + cell**2 / 2) + 1e-6


def _path_radius(free: FreeSpace) -> float:
    return math.sqrt(free.body_radius**2 + free.spacing**2 / 4) + 1e-9


# ----------------------------------------------------------------------------------------------------------
# Exact distances


def _point_rect(p: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Distance [N, R] from points [N, 2] to rectangles [R, 4] (0 inside)."""
    dx = np.maximum(np.maximum(rects[None, :, 0] - p[:, None, 0], p[:, None, 0] - rects[None, :, 2]), 0.0)
    dz = np.maximum(np.maximum(rects[None, :, 1] - p[:, None, 1], p[:, None, 1] - rects[None, :, 3]), 0.0)
    return np.hypot(dx, dz)


def _border(p: np.ndarray, bounds) -> np.ndarray:
    """Signed distance [N] from points to the floor rectangle's border (negative outside)."""
    x0, z0, x1, z1 = bounds
    return np.minimum(np.minimum(p[:, 0] - x0, x1 - p[:, 0]), np.minimum(p[:, 1] - z0, z1 - p[:, 1]))


def _clearance(p: np.ndarray, rects: np.ndarray, bounds) -> np.ndarray:
    out = _border(p, bounds)
    if len(rects):
        out = np.minimum(out, _point_rect(p, rects).min(axis=1))
    return out


def _segment_rect(a: np.ndarray, b: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Distance [S, R] from segments a->b ([S, 2] each) to rectangles [R, 4] (0 where they cross)."""
    d = np.minimum(_point_rect(a, rects), _point_rect(b, rects))
    v = b - a  # [S, 2]
    vv = np.maximum((v * v).sum(-1), 1e-300)[:, None]  # [S, 1]
    for cx, cz in ((0, 1), (0, 3), (2, 1), (2, 3)):  # rectangle corners to segments
        w = np.stack([rects[None, :, cx] - a[:, None, 0], rects[None, :, cz] - a[:, None, 1]], -1)  # [S, R, 2]
        t = np.clip((w * v[:, None, :]).sum(-1) / vv, 0.0, 1.0)  # [S, R]
        d = np.minimum(d, np.linalg.norm(w - t[..., None] * v[:, None, :], axis=-1))
    # Slab test: does the segment cross the rectangle?
    lo, hi = np.zeros(d.shape), np.ones(d.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, (i0, i1) in enumerate(((0, 2), (1, 3))):
            vk, ak = v[:, None, k], a[:, None, k]
            t0, t1 = (rects[None, :, i0] - ak) / vk, (rects[None, :, i1] - ak) / vk
            still = np.abs(vk) < 1e-15
            inside = (ak >= rects[None, :, i0]) & (ak <= rects[None, :, i1])
            lo = np.where(still, np.where(inside, lo, np.inf), np.maximum(lo, np.minimum(t0, t1)))
            hi = np.where(still, hi, np.minimum(hi, np.maximum(t0, t1)))
    return np.where(lo <= hi, 0.0, d)


def clearance(free: FreeSpace, xz) -> np.ndarray:
    """Exact distance (m) from points [..., 2] (world x, z) to the nearest obstacle or the floor border:
    0 inside an obstacle, negative outside the floor."""
    p = np.asarray(xz, dtype=np.float64)
    bounds = (*free.floor_min, *free.floor_max)
    return _clearance(p.reshape(-1, 2), free.obstacles, bounds).reshape(p.shape[:-1])


def segment_clearance(free: FreeSpace, a, b) -> np.ndarray:
    """Exact smallest clearance (m) along segments a->b ([..., 2] world x, z) against obstacles and border."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    shape = a.shape[:-1]
    a, b = a.reshape(-1, 2), b.reshape(-1, 2)
    bounds = (*free.floor_min, *free.floor_max)
    out = np.minimum(_border(a, bounds), _border(b, bounds))  # the border distance is concave along a segment
    if len(free.obstacles):
        out = np.minimum(out, _segment_rect(a, b, free.obstacles).min(axis=1))
    return out.reshape(shape)


# ----------------------------------------------------------------------------------------------------------
# Grid search


def _cell_of(free: FreeSpace, p) -> tuple[int, int]:
    ix = int(np.floor((p[0] - free.floor_min[0]) / free.cell))
    iz = int(np.floor((p[1] - free.floor_min[1]) / free.cell))
    return ix, iz


def _anchor(free: FreeSpace, p: np.ndarray) -> tuple[int, int] | None:
    """The nearest plannable cell whose centre ``p`` sees with clearance >= body_radius (None if none within
    1 m)."""
    nx, nz = free.shape
    ci, cj = _cell_of(free, p)
    for m in (6, 20):
        i0, i1, j0, j1 = max(ci - m, 0), min(ci + m + 1, nx), max(cj - m, 0), min(cj + m + 1, nz)
        if i0 >= i1 or j0 >= j1:
            return None
        ii, jj = np.nonzero(free.components[i0:i1, j0:j1] > 0)
        if not len(ii):
            continue
        ii, jj = ii + i0, jj + j0
        c = free.cell_centres(ii, jj)
        order = np.argsort(np.hypot(c[:, 0] - p[0], c[:, 1] - p[1]), kind="stable")
        ok = segment_clearance(free, np.broadcast_to(p, c[order].shape), c[order]) >= free.body_radius
        if ok.any():
            k = order[int(np.argmax(ok))]
            return int(ii[k]), int(jj[k])
    return None


def _astar(passable: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """Shortest 8-connected cell path on ``passable`` [nx, nz] (start and goal in one component)."""
    nx, nz = passable.shape
    w = nz + 2  # padded with a blocked border: no bounds checks in the loop
    ok = np.zeros((nx + 2, w), dtype=bool)
    ok[1:-1, 1:-1] = passable
    ok = ok.ravel().tolist()
    s, g = (start[0] + 1) * w + start[1] + 1, (goal[0] + 1) * w + goal[1] + 1
    gi, gj = divmod(g, w)
    steps = [(di * w + dj, _SQRT2 if di and dj else 1.0) for di, dj in _NEIGHBOURS]
    best = {s: 0.0}
    came = {}
    closed = bytearray(len(ok))
    heap = [(0.0, 0.0, s)]
    while heap:
        _, cost, u = heapq.heappop(heap)
        if u == g:
            break
        if closed[u]:
            continue
        closed[u] = 1
        for du, c in steps:
            v = u + du
            if not ok[v] or closed[v]:
                continue
            nc = cost + c
            if nc < best.get(v, math.inf):
                best[v] = nc
                came[v] = u
                vi, vj = divmod(v, w)
                dx, dz = abs(vi - gi), abs(vj - gj)
                heapq.heappush(heap, (nc + dx + dz + (_SQRT2 - 2.0) * min(dx, dz), nc, v))
    else:
        raise NoPathError("internal: A* exhausted a connected component")  # components say it is connected
    path = [g]
    while path[-1] != s:
        path.append(came[path[-1]])
    return [(u // w - 1, u % w - 1) for u in reversed(path)]


def _valid(free: FreeSpace, a: np.ndarray, b: np.ndarray, touches_end: np.ndarray) -> np.ndarray:
    """Segments a->b allowed in a path: clearance >= r_p, or >= body_radius for those touching start/goal."""
    c = segment_clearance(free, a, b)
    return (c >= _path_radius(free)) | (touches_end & (c >= free.body_radius))


def _shortcut(free: FreeSpace, pts: np.ndarray) -> np.ndarray:
    k = len(pts)
    out, i = [0], 0
    while i < k - 1:
        js = np.arange(i + 1, k)
        ok = _valid(free, np.broadcast_to(pts[i], (len(js), 2)), pts[js], (i == 0) | (js == k - 1))
        i = int(js[np.nonzero(ok)[0][-1]]) if ok.any() else i + 1
        out.append(i)
    return pts[out]


def _cut_corners(free: FreeSpace, pts: np.ndarray, rounds: int = 3, max_cut: float = 0.5) -> np.ndarray:
    for _ in range(rounds):
        if len(pts) < 3:
            break
        a, v, c = pts[:-2], pts[1:-1], pts[2:]
        la, lc = np.linalg.norm(a - v, axis=-1), np.linalg.norm(c - v, axis=-1)
        t = np.minimum(np.minimum(0.25 * la, 0.25 * lc), max_cut)[:, None]
        q = v + t * (a - v) / np.maximum(la, 1e-12)[:, None]
        r = v + t * (c - v) / np.maximum(lc, 1e-12)[:, None]
        e, f = v - a, c - v
        turn = np.abs(e[:, 0] * f[:, 1] - e[:, 1] * f[:, 0]) / np.maximum(la * lc, 1e-12)
        ok = (turn > 1e-3) & (t[:, 0] > 1e-4) & _valid(free, q, r, np.zeros(len(q), dtype=bool))
        if not ok.any():
            break
        out = [pts[0]]
        for m in range(len(v)):
            out += [q[m], r[m]] if ok[m] else [v[m]]
        out.append(pts[-1])
        pts = np.asarray(out)
    return pts


def _resample(free: FreeSpace, pts: np.ndarray) -> np.ndarray:
    """Points every ``spacing`` m of arc length, the last at the goal; a corner is kept where the chord across
    it would come closer than body_radius to an obstacle (possible only next to the start or goal)."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
    keep = np.concatenate([[True], seg > 1e-12])
    pts, seg = pts[keep], seg[seg > 1e-12]
    if len(pts) < 2:
        return np.stack([pts[0], pts[0]])
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = math.ceil(s[-1] / free.spacing - 1e-9)
    ts = np.concatenate([np.arange(n) * free.spacing, [s[-1]]])
    out = np.stack([np.interp(ts, s, pts[:, 0]), np.interp(ts, s, pts[:, 1])], axis=-1)
    bad = segment_clearance(free, out[:-1], out[1:]) < free.body_radius
    if bad.any():
        extra = [s[m] for m in range(1, len(s) - 1) if bad[min(np.searchsorted(ts, s[m]) - 1, len(bad) - 1)]]
        ts = np.unique(np.concatenate([ts, extra]))
        out = np.stack([np.interp(ts, s, pts[:, 0]), np.interp(ts, s, pts[:, 1])], axis=-1)
    out[0], out[-1] = pts[0], pts[-1]
    if bad.any() and segment_clearance(free, out[:-1], out[1:]).min() < free.body_radius:
        raise RuntimeError("internal: resampled path leaves the free space")  # every chord now lies on the polyline
    return out


def _check_end(free: FreeSpace, p: np.ndarray, what: str) -> None:
    (x0, z0), (x1, z1) = free.floor_min, free.floor_max
    if not (x0 <= p[0] <= x1 and z0 <= p[1] <= z1):
        raise NoPathError(
            f"{what} ({p[0]:.3f}, {p[1]:.3f}) is outside the floor [{x0:.2f}, {x1:.2f}] x [{z0:.2f}, {z1:.2f}]"
        )
    c = float(clearance(free, p))
    if c < free.body_radius:
        near = "the floor border"
        if len(free.obstacles):
            d = _point_rect(p[None], free.obstacles)[0]
            if d.min() <= c + 1e-12:
                near = f"obstacle {free.obstacle_names[int(np.argmin(d))]!r}"
        raise NoPathError(
            f"{what} ({p[0]:.3f}, {p[1]:.3f}) is {c:.3f} m from {near}, inside the body radius {free.body_radius} m"
        )


def region_of(free: FreeSpace, xz) -> int:
    """The free region (component label of :attr:`FreeSpace.components`) a point (x, z) connects to; 0 when it
    is blocked or sees no plannable cell."""
    p = np.asarray(xz, dtype=np.float64)
    if not _end_ok(free, p):
        return 0
    a = _anchor(free, p)
    return 0 if a is None else int(free.components[a])


def reachable(free: FreeSpace, start_xz, goal_xz) -> bool:
    """Whether :func:`plan_path` finds a path between the two points (without planning it)."""
    a, b = np.asarray(start_xz, dtype=np.float64), np.asarray(goal_xz, dtype=np.float64)
    if not (_end_ok(free, a) and _end_ok(free, b)):
        return False
    if segment_clearance(free, a, b) >= free.body_radius:
        return True
    ra = region_of(free, a)
    return bool(ra) and ra == region_of(free, b)


def _end_ok(free: FreeSpace, p: np.ndarray) -> bool:
    try:
        _check_end(free, p, "point")
    except NoPathError:
        return False
    return True


def plan_path(free: FreeSpace, start_xz, goal_xz) -> np.ndarray:
    """Collision-free walking path [K, 2] (world x, z; K >= 2) from ``start_xz`` to ``goal_xz``.

    Consecutive points are ``free.spacing`` m apart along the path (the last gap may be shorter; a corner near
    the start or goal may add a point), the first is the start and the last the goal, exactly. Every point of
    the polyline keeps at least ``free.body_radius`` from every obstacle. Raises :class:`NoPathError` when the
    start or goal is outside the floor or within the body radius of an obstacle, or when they are not connected.
    """
    a, b = np.asarray(start_xz, dtype=np.float64).reshape(2), np.asarray(goal_xz, dtype=np.float64).reshape(2)
    _check_end(free, a, "start")
    _check_end(free, b, "goal")
    if segment_clearance(free, a, b) >= free.body_radius:
        return _resample(free, np.stack([a, b]))
    sa, sb = _anchor(free, a), _anchor(free, b)
    for anchor, p, what in ((sa, a, "start"), (sb, b, "goal")):
        if anchor is None:
            raise NoPathError(f"{what} ({p[0]:.3f}, {p[1]:.3f}) is boxed in: no open floor is in sight of it")
    ca, cb = int(free.components[sa]), int(free.components[sb])
    if ca != cb:
        raise NoPathError(
            f"no path from start ({a[0]:.3f}, {a[1]:.3f}) to goal ({b[0]:.3f}, {b[1]:.3f}): "
            "they lie in separate free regions (one of them is enclosed)"
        )
    cells = _astar(free.components == ca, sa, sb)
    ix, iz = np.asarray(cells).T
    pts = np.concatenate([a[None], free.cell_centres(ix, iz), b[None]])
    pts = _cut_corners(free, _shortcut(free, pts))
    return _resample(free, pts)


def nearest_free(free: FreeSpace, xz) -> np.ndarray:
    """The nearest point [..., 2] from which paths reach the main free region: a point that already does is
    returned unchanged, any other moves to the nearest plannable cell centre of the main region."""
    p = np.asarray(xz, dtype=np.float64)
    flat = p.reshape(-1, 2).copy()
    ii, jj = np.nonzero(free.components == free.main_component) if free.main_component else ((), ())
    if not len(ii):
        raise NoPathError("the scene has no free floor for this body radius")
    centres = free.cell_centres(ii, jj)
    tree = cKDTree(centres)
    for n, q in enumerate(flat):
        if region_of(free, q) != free.main_component:
            flat[n] = centres[tree.query(q)[1]]
    return flat.reshape(p.shape)


def random_free_point(free: FreeSpace, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniformly random plannable cell centres of the main free region: [2] (or [n, 2]) world (x, z)."""
    ii, jj = np.nonzero(free.components == free.main_component) if free.main_component else ((), ())
    if not len(ii):
        raise NoPathError("the scene has no free floor for this body radius")
    k = rng.integers(len(ii), size=None if n is None else n)
    return free.cell_centres(ii[k], jj[k])


# ----------------------------------------------------------------------------------------------------------
# Surface heights


def surface_height(meta: SceneMeta, x, z, *, boxes: np.ndarray | None = None) -> np.ndarray:
    """Top-surface height (world y, m) of the scene at world points (x, z) (broadcast; any shape): the highest
    box top above each point, as a ray cast straight down onto the mesh sees it (walls count, at their
    height); 0 (the ground plane) where no box is. ``boxes``: :func:`scemos_jax.synth.furniture.scene_boxes`
    of ``meta``, to reuse across calls."""
    if boxes is None:
        boxes = scene_boxes(meta)
    x, z = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(z, dtype=np.float64))
    px, pz = x.reshape(-1), z.reshape(-1)
    lo, hi = boxes[:, 0], boxes[:, 1]
    out = np.empty(px.shape)
    for s in range(0, len(px), 8192):  # [chunk, B] masks stay small
        cx, cz = px[s : s + 8192, None], pz[s : s + 8192, None]
        inside = (cx >= lo[None, :, 0]) & (cx <= hi[None, :, 0]) & (cz >= lo[None, :, 2]) & (cz <= hi[None, :, 2])
        top = np.where(inside, hi[None, :, 1], -np.inf).max(axis=1, initial=-np.inf)
        out[s : s + 8192] = np.where(np.isfinite(top), top, 0.0)
    return out.reshape(x.shape)
