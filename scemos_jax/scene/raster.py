"""Height rasters: the top-surface height of a scene on a regular grid over the floor plane.

A :class:`HeightRaster` stores, per grid cell, the world height y (metres) of the highest surface above the
cell centre, found by casting one ray straight down from above the scene (trimesh + embree). Cells where the
ray hits nothing read as the floor, height 0. Walls are part of the scene mesh and therefore appear as tall
columns: that is intended, they are obstacles.

Axes and cell layout (every consumer relies on this)::

    heights[r, c]  is the height at world x = origin_xz[0] + c * cell,  z = origin_xz[1] + r * cell
                   rows r run along world +z, columns c along world +x; (r, c) = (0, 0) is the cell centre
                   with the smallest x and z. The raster's footprint is the union of its cells:
                   x in [origin_x - cell/2, origin_x + (nx - 1/2) cell], likewise z.

Reading a raster at a point (:meth:`HeightRaster.height_at`, :func:`scemos_jax.scene.heightmap.sample_heightmaps`)
interpolates bilinearly between cell centres; between the outermost centres and the footprint's edge the edge
value is held. Points outside the footprint read ``outside``: by default the scene's maximum height, so that
leaving the mapped area looks like a wall to every model that consumes heightmaps.

:class:`RasterStack` pads all rasters of a dataset into one array so that a jitted step can take it as an
argument and index it with a scene id.
"""

from __future__ import annotations

import hashlib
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
from scemos_jax.scene.mesh import SceneMeshError, check_finite, load_scene_mesh, mesh_bounds

RASTER_VERSION = 1
DEFAULT_CELL = 0.02  # metres
MIN_CELL, MAX_CELL = 0.005, 0.10  # metres; finer costs memory quadratically, coarser loses step edges
_RAY_CHUNK = 1 << 20  # rays per embree call: bounds the temporary arrays (~100 MB) on big scenes


class RasterError(ValueError):
    """A height raster that cannot be used or read; the message names the file and the field."""


@dataclass(frozen=True, eq=False)
class HeightRaster:
    """Top-surface heights of one scene (see the module docstring for axes and interpolation).

    heights    [nz, nx] float32, world y in metres; rows along world +z, columns along world +x
    origin_xz  (x, z) world position of the centre of cell (0, 0), metres
    cell       cell size, metres (the same along x and z)
    outside    height read outside the raster's footprint, metres
    source     what the raster was computed from (e.g. "sha256:<mesh file digest>"), for cache checks
    """

    heights: np.ndarray
    origin_xz: tuple[float, float]
    cell: float
    outside: float
    source: str = ""

    def __post_init__(self):
        _validate(self.heights, self.origin_xz, self.cell, self.outside, "<HeightRaster>")

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.heights.shape)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """Footprint ``(x_min, x_max, z_min, z_max)`` in world metres."""
        nz, nx = self.heights.shape
        x0, z0 = self.origin_xz
        h = 0.5 * self.cell
        return (x0 - h, x0 + (nx - 0.5) * self.cell, z0 - h, z0 + (nz - 0.5) * self.cell)

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x of each column [nx] and world z of each row [nz], metres."""
        nz, nx = self.heights.shape
        return (self.origin_xz[0] + self.cell * np.arange(nx), self.origin_xz[1] + self.cell * np.arange(nz))

    def height_at(self, xz) -> np.ndarray:
        """Bilinear height (metres) at world points ``xz [..., 2]`` -> ``[...]``; ``outside`` off the footprint.

        The NumPy twin of :func:`scemos_jax.scene.heightmap.sample_heightmaps` (same formula).
        """
        xz = np.asarray(xz, np.float64)
        nz, nx = self.heights.shape
        u = (xz[..., 0] - self.origin_xz[0]) / self.cell
        v = (xz[..., 1] - self.origin_xz[1]) / self.cell
        inside = (u >= -0.5) & (u <= nx - 0.5) & (v >= -0.5) & (v <= nz - 0.5)
        j0, j1, fx = _taps(np.clip(u, 0, nx - 1), nx, np)
        i0, i1, fz = _taps(np.clip(v, 0, nz - 1), nz, np)
        h = self.heights.astype(np.float64)
        top = (1 - fx) * h[i0, j0] + fx * h[i0, j1]
        bottom = (1 - fx) * h[i1, j0] + fx * h[i1, j1]
        return np.where(inside, (1 - fz) * top + fz * bottom, self.outside)

    def save(self, path: str | os.PathLike) -> None:
        """Writes the raster to ``path`` (.npz) atomically."""
        fileio.write_npz(
            path,
            version=np.asarray(RASTER_VERSION, np.int64),
            heights=np.asarray(self.heights, np.float32),
            origin_xz=np.asarray(self.origin_xz, np.float64),
            cell=np.asarray(self.cell, np.float64),
            outside=np.asarray(self.outside, np.float64),
            source=np.asarray(self.source),
        )

    @classmethod
    def load(cls, path: str | os.PathLike) -> HeightRaster:
        """Reads and validates a raster written by :meth:`save`; errors name the file and the field."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                fields = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise RasterError(f"{path}: height raster file not found") from None
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
            raise RasterError(f"{path}: not a readable .npz file ({e})") from None
        for k in ("version", "heights", "origin_xz", "cell", "outside"):
            if k not in fields:
                raise RasterError(f"{path}: missing field {k!r}")
        version = fields["version"]
        if version.shape != () or int(version) != RASTER_VERSION:
            raise RasterError(f"{path}: field 'version' is {version}, this code reads {RASTER_VERSION}")
        heights = fields["heights"]
        if heights.dtype != np.float32:
            raise RasterError(f"{path}: field 'heights' must be float32, found {heights.dtype}")
        origin, cell, outside = fields["origin_xz"], fields["cell"], fields["outside"]
        if origin.shape != (2,) or cell.shape != () or outside.shape != ():
            raise RasterError(f"{path}: fields 'origin_xz' [2], 'cell' and 'outside' (scalars) have wrong shapes")
        _validate(heights, origin, float(cell), float(outside), str(path))
        source = str(fields["source"]) if "source" in fields else ""
        return cls(heights, (float(origin[0]), float(origin[1])), float(cell), float(outside), source)


def _validate(heights, origin_xz, cell, outside, src: str) -> None:
    if not isinstance(heights, np.ndarray) or heights.ndim != 2 or min(heights.shape) < 1:
        raise RasterError(f"{src}: field 'heights' must be a non-empty [nz, nx] array, got {np.shape(heights)}")
    if not np.isfinite(heights).all():
        raise RasterError(f"{src}: field 'heights' has non-finite values")
    if len(origin_xz) != 2 or not all(math.isfinite(float(o)) for o in origin_xz):
        raise RasterError(f"{src}: field 'origin_xz' must be 2 finite numbers, got {origin_xz}")
    if not (math.isfinite(cell) and cell > 0):
        raise RasterError(f"{src}: field 'cell' must be a positive size in metres, got {cell}")
    if not math.isfinite(outside):
        raise RasterError(f"{src}: field 'outside' must be finite, got {outside}")


def _taps(u, n: int, xp):
    """Lower/upper tap indices and weight for clipped continuous indices ``u`` in [0, n-1]."""
    i0 = xp.clip(xp.floor(u), 0, max(n - 2, 0)).astype(np.int32)
    i1 = xp.minimum(i0 + 1, n - 1)
    f = xp.clip(u - i0, 0.0, 1.0)
    return i0, i1, f


def raycast_down(
    mesh: trimesh.Trimesh, xz: np.ndarray, *, floor: float = 0.0, start: float | None = None
) -> np.ndarray:
    """Height (world y, metres) of the first surface hit by a ray cast straight down at each ``xz [..., 2]``.

    Rays start at height ``start``, by default 1 m above the mesh's highest vertex so that every surface is
    below them. A ray that hits nothing gives ``floor``. Uses embree through trimesh when ``embreex`` is
    installed (about 100x faster).
    """
    xz = np.asarray(xz, np.float64)
    flat = xz.reshape(-1, 2)
    out = np.full(flat.shape[0], floor, np.float64)
    top = float(mesh_bounds(mesh)[1][1]) + 1.0 if start is None else float(start)
    for a in range(0, flat.shape[0], _RAY_CHUNK):
        b = min(a + _RAY_CHUNK, flat.shape[0])
        origins = np.stack([flat[a:b, 0], np.full(b - a, top), flat[a:b, 1]], axis=-1)
        dirs = np.broadcast_to(np.array([0.0, -1.0, 0.0]), origins.shape)
        loc, ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
        if len(ray):
            out[a + ray] = loc[:, 1]
    return out.reshape(xz.shape[:-1])


def compute_height_raster(
    mesh: trimesh.Trimesh,
    cell: float = DEFAULT_CELL,
    *,
    bounds_xz: tuple[tuple[float, float], tuple[float, float]] | None = None,
    outside: float | None = None,
    source: str = "",
) -> HeightRaster:
    """Height raster of a scene mesh by downward ray casting (one ray per cell centre).

    cell       cell size in metres (``MIN_CELL`` .. ``MAX_CELL``; 0.01-0.02 is the intended range)
    bounds_xz  ``((x_min, z_min), (x_max, z_max))`` area to cover, metres; default the mesh's x/z bounds.
               The grid starts at the minimum corner and covers at least up to the maximum.
    outside    height read outside the raster; default the raster's maximum height (off-map = obstacle)
    """
    if not MIN_CELL <= cell <= MAX_CELL:
        raise ValueError(f"cell must be between {MIN_CELL} and {MAX_CELL} m, got {cell}")
    check_finite(mesh)
    if bounds_xz is None:
        lo, hi = mesh_bounds(mesh)
        (x_min, z_min), (x_max, z_max) = (lo[0], lo[2]), (hi[0], hi[2])
    else:
        (x_min, z_min), (x_max, z_max) = bounds_xz
    if not (x_max > x_min and z_max > z_min):
        raise ValueError(f"raster bounds must have positive area, got x {x_min}..{x_max}, z {z_min}..{z_max}")
    # A tiny tolerance keeps an extent that is an exact multiple of the cell from gaining a column.
    nx = max(1, math.ceil((x_max - x_min) / cell - 1e-6))
    nz = max(1, math.ceil((z_max - z_min) / cell - 1e-6))
    x0, z0 = x_min + 0.5 * cell, z_min + 0.5 * cell
    xs = x0 + cell * np.arange(nx)
    zs = z0 + cell * np.arange(nz)
    grid = np.stack(np.meshgrid(xs, zs, indexing="xy"), axis=-1)  # [nz, nx, 2]
    heights = raycast_down(mesh, grid).astype(np.float32)
    if outside is None:
        outside = max(float(heights.max()), 0.0)
    return HeightRaster(heights, (float(x0), float(z0)), float(cell), float(outside), source)


def file_digest(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


def scene_raster(
    mesh_path: str | os.PathLike, cell: float = DEFAULT_CELL, *, cache: str | os.PathLike | None = None
) -> HeightRaster:
    """Raster of the mesh file ``mesh_path``; with ``cache`` (a .npz path) reuses it when it was computed from
    the same file bytes at the same cell size, else recomputes and rewrites it."""
    digest = file_digest(mesh_path)
    if cache is not None and Path(cache).exists():
        try:
            r = HeightRaster.load(cache)
            if r.source == digest and abs(r.cell - cell) < 1e-9:
                return r
        except RasterError:
            pass  # a stale or broken cache entry is rebuilt below
    r = compute_height_raster(load_scene_mesh(mesh_path), cell, source=digest)
    if cache is not None:
        r.save(cache)
    return r


def dataset_rasters(ds, cell: float = DEFAULT_CELL, *, cache_dir=None, progress: bool = False) -> list[HeightRaster]:
    """Rasters of all scenes of a :class:`scemos_jax.data.format.Dataset`, in ``ds.scene_ids`` order.

    With ``cache_dir``, each is kept as ``<cache_dir>/<scene id>.raster-<cell in mm>mm.npz`` and reused while
    the mesh file is unchanged.
    """
    out = []
    for sid in tqdm(ds.scene_ids, desc="height rasters", disable=not progress):
        cache = None if cache_dir is None else Path(cache_dir) / f"{sid}.raster-{cell * 1000:g}mm.npz"
        try:
            out.append(scene_raster(ds.scene_mesh_path(sid), cell, cache=cache))
        except SceneMeshError as e:
            raise SceneMeshError(f"scene {sid!r}: {e}") from None
    return out


@struct.dataclass
class RasterStack:
    """All rasters of a dataset padded to one array, as a pytree of device arrays (a jit argument).

    heights    [S, Hmax, Wmax] float32  raster s in ``heights[s, :nz_s, :nx_s]`` (padding holds ``outside``)
    origin_xz  [S, 2] float32           world (x, z) of cell (0, 0) of each scene, metres
    cell       [S] float32              cell size, metres
    shape      [S, 2] int32             valid (nz, nx) of each scene
    outside    [S] float32              height read outside each scene's footprint, metres
    ids        scene ids (static, not traced): ``ids[s]`` is the scene of index s
    """

    heights: jax.Array
    origin_xz: jax.Array
    cell: jax.Array
    shape: jax.Array
    outside: jax.Array
    ids: tuple[str, ...] = struct.field(pytree_node=False, default=())

    @property
    def num_scenes(self) -> int:
        return int(self.heights.shape[0])

    def index(self, scene_id: str) -> int:
        try:
            return self.ids.index(scene_id)
        except ValueError:
            raise KeyError(f"no scene {scene_id!r} in this raster stack ({len(self.ids)} scenes)") from None

    def raster(self, s: int) -> HeightRaster:
        """Scene ``s`` as a host-side :class:`HeightRaster` (unpadded)."""
        nz, nx = (int(v) for v in np.asarray(self.shape[s]))
        o = np.asarray(self.origin_xz[s], np.float64)
        return HeightRaster(
            np.asarray(self.heights[s, :nz, :nx]), (float(o[0]), float(o[1])), float(self.cell[s]),
            float(self.outside[s]),
        )  # fmt: skip

    @classmethod
    def from_rasters(cls, rasters: Sequence[HeightRaster], ids: Sequence[str] | None = None) -> RasterStack:
        if not rasters:
            raise ValueError("a raster stack needs at least one raster")
        ids = tuple(ids) if ids is not None else tuple(str(i) for i in range(len(rasters)))
        if len(ids) != len(rasters):
            raise ValueError(f"{len(ids)} ids for {len(rasters)} rasters")
        hmax = max(r.shape[0] for r in rasters)
        wmax = max(r.shape[1] for r in rasters)
        if len(rasters) * hmax * wmax >= 2**31:  # the sampler's flat int32 gather indices must not overflow
            raise ValueError(f"raster stack of {len(rasters)} x {hmax} x {wmax} cells is too large; use a coarser cell")
        heights = np.empty((len(rasters), hmax, wmax), np.float32)
        for s, r in enumerate(rasters):
            heights[s] = r.outside
            heights[s, : r.shape[0], : r.shape[1]] = r.heights
        return cls(
            heights=jnp.asarray(heights),
            origin_xz=jnp.asarray(np.array([r.origin_xz for r in rasters], np.float32)),
            cell=jnp.asarray(np.array([r.cell for r in rasters], np.float32)),
            shape=jnp.asarray(np.array([r.shape for r in rasters], np.int32)),
            outside=jnp.asarray(np.array([r.outside for r in rasters], np.float32)),
            ids=ids,
        )


def build_raster_stack(ds, cell: float = DEFAULT_CELL, *, cache_dir=None, progress: bool = False) -> RasterStack:
    """The :class:`RasterStack` of a dataset; scene index s is ``ds.scene_index[scene id]``."""
    return RasterStack.from_rasters(dataset_rasters(ds, cell, cache_dir=cache_dir, progress=progress), ds.scene_ids)
