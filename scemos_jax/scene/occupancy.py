"""3D occupancy grids of scenes and local occupancy around the body (ablation A3 of the paper).

An :class:`OccupancyGrid` marks the cubic voxels (default 5 cm) of a scene that hold geometry::

    occ[r, c, l]   voxel centred at world x = origin[0] + c * cell, y = origin[1] + l * cell,
                   z = origin[2] + r * cell; rows r along world +z, columns c along world +x (as in
                   :mod:`scemos_jax.scene.raster`), layers l along world +y (up)

Voxel faces lie on multiples of ``cell`` in world coordinates (the floor y = 0 is a voxel boundary). A voxel
is occupied when (a) it contains a point of the mesh surface (a barycentric lattice on every triangle with
spacing <= cell / 2, nudged against the face normal so a surface on a voxel boundary marks the voxel of the
solid behind it; thin plates and open surfaces are kept), or (b) its centre lies inside a
closed, outward-oriented connected component of the mesh (boxes, closed furniture: their insides are filled).
Components (connected through shared vertex indices as stored; see :func:`_closed_parts`) that are not
watertight, or whose signed volume is negative (inward-facing, e.g. a room shell seen from inside), contribute
their surface only. So a scene whose walls, floor and ceiling form one closed
outward-facing shell would be filled solid: build rooms from separate slabs (as the project's scenes are).

:func:`sample_occupancy` reads a local ``g x g x L`` grid around the root, turned with the heading, inside jit:
cell (i, j, l) lies at local (x, z) = (t_j, t_i) (exactly the heightmap layout of
:mod:`scemos_jax.scene.heightmap`: row i along the body's local +Z, column j along its local +X) and at world
height ``y_l = (l + 0.5) * height / L`` (absolute heights, like the heightmaps; layer 0 is at the floor). Values
are nearest-voxel reads: 1.0 occupied, 0.0 free. Outside the grid's x/z footprint and below its bottom read
1.0 (an obstacle, as off-raster heightmap cells read the scene's top height); above its top read 0.0.
"""

from __future__ import annotations

import math
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from flax import struct
from tqdm.auto import tqdm

from scemos_jax import fileio
from scemos_jax.scene.heightmap import heightmap_points
from scemos_jax.scene.mesh import SceneMeshError, check_finite, load_scene_mesh, mesh_bounds
from scemos_jax.scene.raster import file_digest

OCCUPANCY_VERSION = 1
DEFAULT_CELL = 0.05  # metres
MIN_CELL, MAX_CELL = 0.01, 0.25
MAX_VOXELS = 1 << 28  # per scene; bounds memory (uint8) and keeps flat indices of a stack in int32 range
GRID, LAYERS, HEIGHT = 32, 16, 2.0  # local grid defaults: cells per side, layers, covered height (metres)


class OccupancyError(ValueError):
    """An occupancy grid that cannot be used or read; the message names the file and the field."""


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """Voxel occupancy of one scene (layout in the module docstring).

    occ     [nz, nx, ny] bool; rows along world +z, columns along +x, layers along +y
    origin  world (x, y, z) of the centre of voxel (0, 0, 0), metres
    cell    voxel edge, metres
    source  what it was computed from (e.g. "sha256:<mesh file digest>"), for cache checks
    """

    occ: np.ndarray
    origin: tuple[float, float, float]
    cell: float
    source: str = ""

    def __post_init__(self):
        _validate(self.occ, self.origin, self.cell, "<OccupancyGrid>")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.occ.shape)

    def occupied_at(self, points) -> np.ndarray:
        """Nearest-voxel occupancy (bool) at world points ``[..., 3]`` (x, y, z); the NumPy twin of the rule in
        :func:`sample_occupancy` (outside x/z or below: True, above: False)."""
        p = np.asarray(points, np.float64)
        nz, nx, ny = self.occ.shape
        u = (p[..., 0] - self.origin[0]) / self.cell
        w = (p[..., 1] - self.origin[1]) / self.cell
        v = (p[..., 2] - self.origin[2]) / self.cell
        inside = (u >= -0.5) & (u < nx - 0.5) & (v >= -0.5) & (v < nz - 0.5)
        c = np.clip(np.floor(u + 0.5), 0, nx - 1).astype(np.int64)
        r = np.clip(np.floor(v + 0.5), 0, nz - 1).astype(np.int64)
        l = np.clip(np.floor(w + 0.5), 0, ny - 1).astype(np.int64)
        val = self.occ[r, c, l]
        val = np.where(w < -0.5, True, np.where(w >= ny - 0.5, False, val))
        return np.where(inside, val, True)

    def save(self, path: str | os.PathLike) -> None:
        """Writes the grid to ``path`` (.npz, bit-packed) atomically."""
        fileio.write_npz(
            path,
            version=np.asarray(OCCUPANCY_VERSION, np.int64),
            shape=np.asarray(self.occ.shape, np.int64),
            bits=np.packbits(self.occ.reshape(-1)),
            origin=np.asarray(self.origin, np.float64),
            cell=np.asarray(self.cell, np.float64),
            source=np.asarray(self.source),
        )

    @classmethod
    def load(cls, path: str | os.PathLike) -> OccupancyGrid:
        """Reads and validates a grid written by :meth:`save`; errors name the file and the field."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                f = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise OccupancyError(f"{path}: occupancy grid file not found") from None
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
            raise OccupancyError(f"{path}: not a readable .npz file ({e})") from None
        for k in ("version", "shape", "bits", "origin", "cell"):
            if k not in f:
                raise OccupancyError(f"{path}: missing field {k!r}")
        if f["version"].shape != () or int(f["version"]) != OCCUPANCY_VERSION:
            raise OccupancyError(f"{path}: field 'version' is {f['version']}, this code reads {OCCUPANCY_VERSION}")
        shape = tuple(int(s) for s in f["shape"])
        if len(shape) != 3 or min(shape) < 1:
            raise OccupancyError(f"{path}: field 'shape' must be 3 positive sizes, got {shape}")
        n = math.prod(shape)
        bits = f["bits"]
        if bits.dtype != np.uint8 or bits.shape != ((n + 7) // 8,):
            raise OccupancyError(f"{path}: field 'bits' must be {(n + 7) // 8} uint8 bytes for shape {shape}")
        occ = np.unpackbits(bits, count=n).astype(bool).reshape(shape)
        origin, cell = f["origin"], f["cell"]
        if origin.shape != (3,) or cell.shape != ():
            raise OccupancyError(f"{path}: fields 'origin' [3] and 'cell' (scalar) have wrong shapes")
        _validate(occ, origin, float(cell), str(path))
        source = str(f["source"]) if "source" in f else ""
        return cls(occ, (float(origin[0]), float(origin[1]), float(origin[2])), float(cell), source)


def _validate(occ, origin, cell, src: str) -> None:
    if not isinstance(occ, np.ndarray) or occ.ndim != 3 or min(occ.shape) < 1 or occ.dtype != np.bool_:
        raise OccupancyError(f"{src}: field 'occ' must be a non-empty bool [nz, nx, ny] array, got {np.shape(occ)}")
    if occ.size > MAX_VOXELS:
        raise OccupancyError(f"{src}: {occ.size} voxels exceed the limit of {MAX_VOXELS}; use a larger cell")
    if len(origin) != 3 or not all(math.isfinite(float(o)) for o in origin):
        raise OccupancyError(f"{src}: field 'origin' must be 3 finite numbers, got {origin}")
    if not (math.isfinite(cell) and cell > 0):
        raise OccupancyError(f"{src}: field 'cell' must be a positive size in metres, got {cell}")


def _lattice(n: int) -> np.ndarray:
    """Barycentric weights [P, 3] of the points (i/n, j/n) with i + j <= n on a triangle."""
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = i + j <= n
    a, b = i[keep] / n, j[keep] / n
    return np.stack([1.0 - a - b, a, b], axis=-1)


def surface_points(mesh: trimesh.Trimesh, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points [P, 3] on every triangle of ``mesh`` (a barycentric lattice whose step along each edge is at most
    ``spacing`` metres, vertices included, each moved towards the triangle's centroid by 1e-4 of the distance so
    that no point sits exactly on an edge) and the unit normal [P, 3] of the triangle each lies on."""
    tri = np.asarray(mesh.triangles, np.float64)  # [F, 3, 3]
    if len(tri) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1).max(axis=-1)  # [F]
    steps = np.maximum(1, np.ceil(edges / spacing)).astype(np.int64)
    pts, nrm = [], []
    for n in np.unique(steps):
        w = (1.0 - 1e-4) * _lattice(int(n)) + 1e-4 / 3.0  # [P, 3]; off the edges, into the triangle
        sel = steps == n
        group, gn = tri[sel], normals[sel]  # [T, 3, 3], [T, 3]
        chunk = max(1, (1 << 22) // len(w))  # triangles per einsum: bounds the [T, P, 3] temporary
        for a in range(0, len(group), chunk):
            p = np.einsum("pk,tkd->tpd", w, group[a : a + chunk])
            pts.append(p.reshape(-1, 3))
            nrm.append(np.broadcast_to(gn[a : a + chunk, None, :], p.shape).reshape(-1, 3))
    return np.concatenate(pts), np.concatenate(nrm)


def _closed_parts(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh]:
    """Watertight, outward-oriented connected components of ``mesh``.

    Components are found on the vertex indices as stored (boxes concatenated into one file keep their own
    vertices, so touching boxes stay separate). A component that is not watertight as stored (e.g. a file with
    one vertex copy per face) is retried with coincident vertices merged."""
    out = []
    for part in mesh.split(only_watertight=False):
        if not part.is_watertight:
            part = part.copy()
            part.merge_vertices()
            if not part.is_watertight:
                pieces = part.split(only_watertight=True)
                out.extend(p for p in pieces if p.volume > 0)
                continue
        if part.volume > 0:
            out.append(part)
    return out


def compute_occupancy(
    mesh: trimesh.Trimesh,
    cell: float = DEFAULT_CELL,
    *,
    bounds: tuple[Sequence[float], Sequence[float]] | None = None,
    source: str = "",
) -> OccupancyGrid:
    """Occupancy grid of a scene mesh (rules in the module docstring).

    cell    voxel edge in metres (``MIN_CELL`` .. ``MAX_CELL``)
    bounds  ``((x_min, y_min, z_min), (x_max, y_max, z_max))`` to cover, metres; default the mesh's bounds
            with y_min lowered to 0 when the mesh lies above the floor. The grid starts at the minimum corner.
    """
    if not MIN_CELL <= cell <= MAX_CELL:
        raise ValueError(f"cell must be between {MIN_CELL} and {MAX_CELL} m, got {cell}")
    check_finite(mesh)
    if bounds is None:
        lo, hi = mesh_bounds(mesh)
        lo = np.array([lo[0], min(lo[1], 0.0), lo[2]])
    else:
        lo, hi = np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64)
    if not (hi > lo).all():
        raise ValueError(f"occupancy bounds must have positive volume, got {lo.tolist()}..{hi.tolist()}")
    # Voxel faces on multiples of the cell in world coordinates, so the floor (y = 0) is a voxel boundary.
    lo = np.floor(lo / cell + 1e-6) * cell
    # Order (x, y, z) -> counts; a tiny tolerance keeps an exact multiple of the cell from gaining a voxel.
    nx, ny, nz = (max(1, math.ceil((hi[a] - lo[a]) / cell - 1e-6)) for a in range(3))
    if nx * ny * nz > MAX_VOXELS:
        raise ValueError(f"{nx}x{ny}x{nz} voxels exceed the limit of {MAX_VOXELS}; use a larger cell than {cell}")
    origin = lo + 0.5 * cell
    occ = np.zeros((nz, nx, ny), bool)

    def mark(points):
        idx = np.floor((points - lo) / cell).astype(np.int64)  # (x, y, z) voxel indices
        ok = (idx >= 0).all(axis=1) & (idx[:, 0] < nx) & (idx[:, 1] < ny) & (idx[:, 2] < nz)
        idx = idx[ok]
        occ[idx[:, 2], idx[:, 0], idx[:, 1]] = True

    # A surface on a voxel boundary belongs to the solid behind it: nudge the points against their normals.
    pts, nrm = surface_points(mesh, 0.5 * cell)
    mark(pts - (1e-4 * cell) * nrm)

    xs, ys, zs = (origin[a] + cell * np.arange(n) for a, n in enumerate((nx, ny, nz)))
    for part in _closed_parts(mesh):
        plo, phi = part.bounds
        ci = np.flatnonzero((xs >= plo[0]) & (xs <= phi[0]))
        li = np.flatnonzero((ys >= plo[1]) & (ys <= phi[1]))
        ri = np.flatnonzero((zs >= plo[2]) & (zs <= phi[2]))
        if not (len(ci) and len(li) and len(ri)):
            continue
        r, c, l = np.meshgrid(ri, ci, li, indexing="ij")
        centres = np.stack([xs[c], ys[l], zs[r]], axis=-1).reshape(-1, 3)
        inside = part.contains(centres).reshape(r.shape)
        occ[r[inside], c[inside], l[inside]] = True
    return OccupancyGrid(occ, (float(origin[0]), float(origin[1]), float(origin[2])), float(cell), source)


def scene_occupancy(
    mesh_path: str | os.PathLike, cell: float = DEFAULT_CELL, *, cache: str | os.PathLike | None = None
) -> OccupancyGrid:
    """Occupancy of the mesh file ``mesh_path``; with ``cache`` (a .npz path) reused while computed from the
    same file bytes at the same cell size, else recomputed and rewritten."""
    digest = file_digest(mesh_path)
    if cache is not None and Path(cache).exists():
        try:
            g = OccupancyGrid.load(cache)
            if g.source == digest and abs(g.cell - cell) < 1e-9:
                return g
        except OccupancyError:
            pass  # a stale or broken cache entry is rebuilt below
    g = compute_occupancy(load_scene_mesh(mesh_path), cell, source=digest)
    if cache is not None:
        g.save(cache)
    return g


def dataset_occupancy(ds, cell: float = DEFAULT_CELL, *, cache_dir=None, progress: bool = False):
    """Occupancy grids of all scenes of a dataset, in ``ds.scene_ids`` order (cached like the rasters, as
    ``<cache_dir>/<scene id>.occupancy-<cell in mm>mm.npz``)."""
    out = []
    for sid in tqdm(ds.scene_ids, desc="occupancy grids", disable=not progress):
        cache = None if cache_dir is None else Path(cache_dir) / f"{sid}.occupancy-{cell * 1000:g}mm.npz"
        try:
            out.append(scene_occupancy(ds.scene_mesh_path(sid), cell, cache=cache))
        except SceneMeshError as e:
            raise SceneMeshError(f"scene {sid!r}: {e}") from None
    return out


@struct.dataclass
class OccupancyStack:
    """All occupancy grids of a dataset padded to one array, as a pytree of device arrays (a jit argument).

    occ     [S, Zmax, Xmax, Ymax] uint8   grid s in ``occ[s, :nz_s, :nx_s, :ny_s]`` (padding 0, never read)
    origin  [S, 3] float32                world (x, y, z) of voxel (0, 0, 0) of each scene, metres
    cell    [S] float32                   voxel edge, metres
    shape   [S, 3] int32                  valid (nz, nx, ny) of each scene
    ids     scene ids (static): ``ids[s]`` is the scene of index s
    """

    occ: jax.Array
    origin: jax.Array
    cell: jax.Array
    shape: jax.Array
    ids: tuple[str, ...] = struct.field(pytree_node=False, default=())

    @property
    def num_scenes(self) -> int:
        return int(self.occ.shape[0])

    @classmethod
    def from_grids(cls, grids: Sequence[OccupancyGrid], ids: Sequence[str] | None = None) -> OccupancyStack:
        if not grids:
            raise ValueError("an occupancy stack needs at least one grid")
        ids = tuple(ids) if ids is not None else tuple(str(i) for i in range(len(grids)))
        if len(ids) != len(grids):
            raise ValueError(f"{len(ids)} ids for {len(grids)} occupancy grids")
        mz, mx, my = (max(g.shape[a] for g in grids) for a in range(3))
        if len(grids) * mz * mx * my >= 2**31:
            raise ValueError(f"{len(grids)} padded grids of {mz}x{mx}x{my} voxels exceed int32 indexing")
        occ = np.zeros((len(grids), mz, mx, my), np.uint8)
        for s, g in enumerate(grids):
            occ[s, : g.shape[0], : g.shape[1], : g.shape[2]] = g.occ
        return cls(
            occ=jnp.asarray(occ),
            origin=jnp.asarray(np.array([g.origin for g in grids], np.float32)),
            cell=jnp.asarray(np.array([g.cell for g in grids], np.float32)),
            shape=jnp.asarray(np.array([g.shape for g in grids], np.int32)),
            ids=ids,
        )


def layer_heights(layers: int = LAYERS, height: float = HEIGHT) -> np.ndarray:
    """World heights [L] (metres) of the local grid's layer centres: ``(l + 0.5) * height / L``."""
    if layers < 1 or not height > 0:
        raise ValueError(f"layers must be >= 1 and height > 0, got {layers}, {height}")
    return (np.arange(layers) + 0.5) * (height / layers)


def sample_occupancy(
    stack: OccupancyStack,
    scene,
    root_xz,
    heading,
    grid: int = GRID,
    layers: int = LAYERS,
    half_extent: float = 0.6,
    height: float = HEIGHT,
) -> jax.Array:
    """Local occupancy grids, nearest voxel, jittable, batched over any leading axes.

    stack      :class:`OccupancyStack`
    scene      [...] int32 scene index into the stack
    root_xz    [..., 2] world (x, z) of the root, metres
    heading    [...] yaw of the body's forward axis (radians; 0 faces world +Z)
    returns    [..., g, g, L] float32, 1.0 occupied; row i along local +Z, column j along local +X, layer l at
               world height (l + 0.5) * height / L

    ``grid``, ``layers``, ``half_extent`` and ``height`` are static (Python numbers).
    """
    scene = jnp.asarray(scene, jnp.int32)
    root_xz = jnp.asarray(root_xz, jnp.float32)
    heading = jnp.asarray(heading, jnp.float32)
    lead = jnp.broadcast_shapes(scene.shape, root_xz.shape[:-1], heading.shape)
    scene = jnp.broadcast_to(scene, lead)
    pts = heightmap_points(jnp.broadcast_to(root_xz, (*lead, 2)), jnp.broadcast_to(heading, lead), grid, half_extent)
    ys = jnp.asarray(layer_heights(layers, height), jnp.float32)  # [L]

    s4 = scene[..., None, None, None]  # [..., 1, 1, 1]
    origin = stack.origin[scene][..., None, None, None, :]  # [..., 1, 1, 1, 3]
    inv = 1.0 / stack.cell[s4]
    shape = stack.shape[s4]  # [..., 1, 1, 1, 3] (nz, nx, ny)
    nz, nx, ny = (shape[..., a].astype(jnp.float32) for a in range(3))
    u = (pts[..., 0][..., None] - origin[..., 0]) * inv  # [..., g, g, 1] column coordinate
    v = (pts[..., 1][..., None] - origin[..., 2]) * inv  # [..., g, g, 1] row coordinate
    w = (ys.reshape((1,) * (len(lead) + 2) + (layers,)) - origin[..., 1]) * inv  # [..., 1, 1, L] layer
    inside = (u >= -0.5) & (u < nx - 0.5) & (v >= -0.5) & (v < nz - 0.5)
    c = jnp.clip(jnp.floor(u + 0.5), 0.0, nx - 1.0).astype(jnp.int32)
    r = jnp.clip(jnp.floor(v + 0.5), 0.0, nz - 1.0).astype(jnp.int32)
    l = jnp.clip(jnp.floor(w + 0.5), 0.0, ny - 1.0).astype(jnp.int32)
    _, mz, mx, my = stack.occ.shape
    k = ((s4 * mz + r) * mx + c) * my + l  # [..., g, g, L] flat index into the padded stack
    val = stack.occ.reshape(-1).at[k].get(mode="promise_in_bounds").astype(jnp.float32)
    val = jnp.where(w < -0.5, 1.0, jnp.where(w >= ny - 0.5, 0.0, val))
    return jnp.where(inside, val, 1.0)
