"""Local heightmaps around the body (DESIGN.md), sampled from height rasters inside jit.

A local heightmap is a ``g x g`` grid of top-surface heights (world y, metres; no subtraction of the root or
floor height) on a square of ``+-half_extent`` metres centred on the root and turned with the heading::

    offsets   t_k = -h + (k + 0.5) * 2h / g,  k = 0 .. g-1       (cell centres, h = half_extent)
    cell (i, j) lies at local (x, z) = (t_j, t_i): row i runs along the body's local +Z (behind -> ahead),
              column j along local +X (the body's left)
    world     (x, z) = root_xz + rotate_y((t_j, 0, t_i), heading)
              = (root_x + cos(h) t_j + sin(h) t_i,  root_z - sin(h) t_j + cos(h) t_i)

Values come from the scene's :class:`~scemos_jax.scene.raster.HeightRaster` by bilinear interpolation (see
that module for the edge rule); points off the raster's footprint read the raster's ``outside`` height
(by default the scene's maximum height, an obstacle). :func:`heightmap_by_raycast` computes the same grid
directly from a mesh by ray casting (the reference, and the way to get heightmaps for a user mesh).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from scemos_jax.rotations import xp_of
from scemos_jax.scene.raster import HeightRaster, RasterStack, raycast_down

GRID = 32
HALF_EXTENT = 0.6  # metres


def local_offsets(grid: int = GRID, half_extent: float = HALF_EXTENT) -> np.ndarray:
    """Cell-centre offsets ``[g]`` (metres) along each local axis: ``-h + (k + 0.5) * 2h / g``."""
    if grid < 1 or not half_extent > 0:
        raise ValueError(f"grid must be >= 1 and half_extent > 0, got {grid}, {half_extent}")
    return (-half_extent + (np.arange(grid) + 0.5) * (2.0 * half_extent / grid)).astype(np.float64)


def heightmap_points(root_xz, heading, grid: int = GRID, half_extent: float = HALF_EXTENT):
    """World (x, z) of every heightmap cell: ``root_xz [..., 2]``, ``heading [...]`` (radians) -> ``[..., g, g, 2]``.

    NumPy or JAX, following the inputs.
    """
    xp = xp_of(root_xz, heading)
    dtype = jnp.float32 if xp is jnp else np.float64
    root_xz = xp.asarray(root_xz, dtype)
    heading = xp.asarray(heading, dtype)
    lead = np.broadcast_shapes(root_xz.shape[:-1], heading.shape)
    root_xz = xp.broadcast_to(root_xz, (*lead, 2))
    heading = xp.broadcast_to(heading, lead)
    t = xp.asarray(local_offsets(grid, half_extent), dtype)
    n = len(lead)
    tx = t.reshape((1,) * n + (1, grid))  # column offsets (local x)
    tz = t.reshape((1,) * n + (grid, 1))  # row offsets (local z)
    c, s = xp.cos(heading)[..., None, None], xp.sin(heading)[..., None, None]
    wx = root_xz[..., 0][..., None, None] + c * tx + s * tz
    wz = root_xz[..., 1][..., None, None] - s * tx + c * tz
    return xp.stack([wx, wz], axis=-1)


@functools.partial(jax.jit, static_argnames=("grid", "half_extent"))
def sample_heightmaps(
    stack: RasterStack, scene, root_xz, heading, grid: int = GRID, half_extent: float = HALF_EXTENT
) -> jax.Array:
    """Local heightmaps from a raster stack, bilinear, jittable, batched over any leading axes.

    stack      :class:`RasterStack` (device arrays)
    scene      [...] int32 scene index into the stack
    root_xz    [..., 2] world (x, z) of the root, metres
    heading    [...] yaw of the body's forward axis (radians; 0 faces world +Z, pi/2 faces +X)
    returns    [..., g, g] float32 world heights (metres); row i along local +Z, column j along local +X;
               ``stack.outside[scene]`` off the raster's footprint

    ``grid`` and ``half_extent`` are static (Python numbers; jitted per value). The leading shapes broadcast
    against each other. Inside another jitted function this inlines like any jnp code.
    """
    scene = jnp.asarray(scene, jnp.int32)
    root_xz = jnp.asarray(root_xz, jnp.float32)
    heading = jnp.asarray(heading, jnp.float32)
    lead = jnp.broadcast_shapes(scene.shape, root_xz.shape[:-1], heading.shape)
    scene = jnp.broadcast_to(scene, lead)
    root_xz = jnp.broadcast_to(root_xz, (*lead, 2))
    heading = jnp.broadcast_to(heading, lead)

    def per_map(a):  # [...] -> [..., 1, 1]: explicit rank against the [..., g, g] cells (strict promotion)
        return a[..., None, None]

    n = len(lead)
    t = jnp.asarray(local_offsets(grid, half_extent), jnp.float32)
    tx = t.reshape((1,) * n + (1, grid))  # local x of column j
    tz = t.reshape((1,) * n + (grid, 1))  # local z of row i
    # Continuous raster indices (cell centres on integers) as one affine map per heightmap, with the per-map
    # coefficients computed on [...] before broadcasting: u along columns (world x), v along rows (world z).
    origin = stack.origin_xz[scene]  # [..., 2]
    inv_cell = 1.0 / stack.cell[scene]
    c = per_map(jnp.cos(heading) * inv_cell)
    s = per_map(jnp.sin(heading) * inv_cell)
    bu = per_map((root_xz[..., 0] - origin[..., 0]) * inv_cell)
    bv = per_map((root_xz[..., 1] - origin[..., 1]) * inv_cell)
    u = bu + c * tx + s * tz  # [..., g, g]
    v = bv - s * tx + c * tz

    shape = stack.shape[scene]  # [..., 2] valid (nz, nx)
    nz_i, nx_i = per_map(shape[..., 0]), per_map(shape[..., 1])
    nz, nx = nz_i.astype(jnp.float32), nx_i.astype(jnp.float32)
    inside = (u >= -0.5) & (u <= nx - 0.5) & (v >= -0.5) & (v <= nz - 0.5)
    uc = jnp.clip(u, 0.0, nx - 1.0)
    vc = jnp.clip(v, 0.0, nz - 1.0)
    # Lower tap at most n - 2 so that the upper tap exists; the weight then lies in [0, 1]. (This integer-clip
    # form measured ~2x faster on CPU than the same arithmetic in floats: XLA fuses it better.)
    j0 = jnp.clip(jnp.floor(uc).astype(jnp.int32), 0, jnp.maximum(nx_i - 2, 0))
    i0 = jnp.clip(jnp.floor(vc).astype(jnp.int32), 0, jnp.maximum(nz_i - 2, 0))
    fx = uc - j0.astype(jnp.float32)
    fz = vc - i0.astype(jnp.float32)

    # Four taps from the flattened stack: a hand-written gather is faster than map_coordinates here.
    _, hmax, wmax = stack.heights.shape
    flat = stack.heights.reshape(-1)
    dj = (nx_i > 1).astype(jnp.int32)  # step to the upper tap; 0 on a one-cell-wide raster
    di = (nz_i > 1).astype(jnp.int32) * wmax
    k00 = per_map(scene) * (hmax * wmax) + i0 * wmax + j0
    k10 = k00 + di

    def tap(k):
        return flat.at[k].get(mode="promise_in_bounds")

    top = (1.0 - fx) * tap(k00) + fx * tap(k00 + dj)
    bottom = (1.0 - fx) * tap(k10) + fx * tap(k10 + dj)
    h = (1.0 - fz) * top + fz * bottom
    return jnp.where(inside, h, per_map(stack.outside[scene]))


def heightmap_from_raster(
    raster: HeightRaster, root_xz, heading, grid: int = GRID, half_extent: float = HALF_EXTENT
) -> np.ndarray:
    """NumPy local heightmaps from one raster (same layout and values as :func:`sample_heightmaps`)."""
    pts = heightmap_points(np.asarray(root_xz, np.float64), np.asarray(heading, np.float64), grid, half_extent)
    return raster.height_at(pts).astype(np.float32)


def heightmap_by_raycast(
    mesh: trimesh.Trimesh, root_xz, heading, grid: int = GRID, half_extent: float = HALF_EXTENT, floor: float = 0.0
) -> np.ndarray:
    """Reference local heightmaps straight from a mesh: one downward ray per cell -> ``[..., g, g]`` float32.

    Same layout as :func:`sample_heightmaps`; cells whose ray hits nothing read ``floor`` (there is no
    raster footprint here, so no ``outside`` value).
    """
    pts = heightmap_points(np.asarray(root_xz, np.float64), np.asarray(heading, np.float64), grid, half_extent)
    return raycast_down(mesh, pts, floor=floor).astype(np.float32)
