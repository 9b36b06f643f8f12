"""3D occupancy grids (ablation A3): voxelisation of boxes, the local grid around the body, file round trip."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from scemos_jax.scene.heightmap import local_offsets
from scemos_jax.scene.occupancy import (
    OccupancyError,
    OccupancyGrid,
    OccupancyStack,
    compute_occupancy,
    layer_heights,
    sample_occupancy,
    scene_occupancy,
)

CELL = 0.05
# local grid with the voxel size: 24 x 24 cells of 5 cm over +-0.6 m, 20 layers of 5 cm up to 1 m
G, L, EXT, HEIGHT = 24, 20, 0.6, 1.0


def box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    b = trimesh.creation.box(extents=hi - lo)
    b.apply_translation((lo + hi) / 2)
    return b


def floor():
    return box((-2.0, -0.05, -2.0), (2.0, 0.0, 2.0))


def local(stack, xz, heading, scene=0):
    return np.asarray(
        sample_occupancy(stack, jnp.int32(scene), jnp.asarray(xz), jnp.float32(heading), G, L, EXT, HEIGHT)
    )


def box_mask(x_range, z_range, y_range):
    """Expected occupancy [G, G, L] of a box given in the body's local frame (row = local z, col = local x)."""
    t = local_offsets(G, EXT)
    y = layer_heights(L, HEIGHT)
    inz = (t > z_range[0]) & (t < z_range[1])
    inx = (t > x_range[0]) & (t < x_range[1])
    iny = (y > y_range[0]) & (y < y_range[1])
    return inz[:, None, None] & inx[None, :, None] & iny[None, None, :]


def test_object_ahead_fills_the_cells_ahead():
    mesh = trimesh.util.concatenate([floor(), box((-0.3, 0.0, 0.3), (0.3, 0.5, 0.6))])
    stack = OccupancyStack.from_grids([compute_occupancy(mesh, CELL)])
    occ = local(stack, [0.0, 0.0], 0.0)
    assert occ.shape == (G, G, L)
    want = box_mask((-0.3, 0.3), (0.3, 0.6), (0.0, 0.5))
    np.testing.assert_array_equal(occ, want.astype(np.float32))
    assert occ[: G // 2].sum() == 0  # nothing behind the body
    # the same box seen by a body facing world +X (heading pi/2) from (1, -1): the box lies ahead of it again
    rot = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])
    moved = box((-0.3, 0.0, 0.3), (0.3, 0.5, 0.6))
    moved.apply_transform(rot)
    moved.apply_translation((1.0, 0.0, -1.0))
    stack2 = OccupancyStack.from_grids([compute_occupancy(trimesh.util.concatenate([floor(), moved]), CELL)])
    np.testing.assert_array_equal(local(stack2, [1.0, -1.0], np.pi / 2), want.astype(np.float32))


def test_under_a_table_top_the_cells_are_free():
    legs = [box((x, 0.0, z), (x + 0.05, 0.7, z + 0.05)) for x in (-0.5, 0.45) for z in (-0.5, 0.45)]
    top = box((-0.5, 0.7, -0.5), (0.5, 0.75, 0.5))
    stack = OccupancyStack.from_grids([compute_occupancy(trimesh.util.concatenate([floor(), top, *legs]), CELL)])
    occ = local(stack, [0.0, 0.0], 0.0)
    y = layer_heights(L, HEIGHT)
    t = local_offsets(G, EXT)
    inner = (np.abs(t) < 0.45)[:, None] & (np.abs(t) < 0.45)[None, :]  # under the top, inside the legs
    below, slab, above = y < 0.7, (y > 0.7) & (y < 0.75), y > 0.75
    assert occ[inner][:, below].sum() == 0  # free space under the table top
    assert occ[inner][:, slab].min() == 1.0  # the top itself
    assert occ[..., above].sum() == 0
    # the legs are solid all the way up
    leg = (t > 0.45) & (t < 0.5)
    assert occ[np.ix_(leg, leg, np.flatnonzero(below))].min() == 1.0


def test_edges_of_the_grid_read_as_obstacle_below_and_free_above():
    mesh = floor()
    grid = compute_occupancy(mesh, CELL)
    stack = OccupancyStack.from_grids([grid])
    occ = local(stack, [1.9, 0.0], 0.0)  # columns reaching x > 2 m are off the scene
    t = local_offsets(G, EXT)
    off = 1.9 + t > 2.0
    assert occ[:, off].min() == 1.0 and occ[:, ~off].max() == 0.0
    # the floor-only grid ends at y = 0: above it is free, below it solid, off its x/z footprint solid
    pts = np.array([[0.0, -0.5, 0.0], [0.0, 0.025, 0.0], [0.0, -0.025, 0.0], [3.0, 0.5, 0.0], [0.0, 9.0, 0.0]])
    np.testing.assert_array_equal(grid.occupied_at(pts), [True, False, True, True, False])


def test_open_surface_marks_only_its_voxels_and_thin_plates_are_kept():
    plane = trimesh.Trimesh(
        vertices=[[-0.5, 0.3, -0.5], [0.5, 0.3, -0.5], [0.5, 0.3, 0.5], [-0.5, 0.3, 0.5]], faces=[[0, 2, 1], [0, 3, 2]]
    )  # facing up: not watertight, only its surface counts
    plate = box((-0.5, 0.61, 1.0), (0.5, 0.62, 1.5))  # 1 cm thick: no voxel centre inside it
    g = compute_occupancy(trimesh.util.concatenate([floor(), plane, plate]), CELL)
    assert g.occupied_at([0.0, 0.275, 0.0]) and not g.occupied_at([0.0, 0.325, 0.0])
    assert not g.occupied_at([0.0, 0.225, 0.0])  # below the plane's voxel: open space
    assert g.occupied_at([0.0, 0.625, 1.2])


def test_stack_pads_scenes_and_selects_by_index_under_jit():
    parts = [box((-1, -0.05, -1), (1, 0, 1)), box((-0.3, 0, 0.3), (0.3, 0.5, 0.6))]
    small = compute_occupancy(trimesh.util.concatenate(parts), CELL)
    big = compute_occupancy(floor(), CELL)
    stack = OccupancyStack.from_grids([big, small], ids=("big", "small"))
    assert stack.occ.shape[1:] == (big.shape[0], big.shape[1], small.shape[2]) and stack.ids == ("big", "small")
    f = jax.jit(lambda s, xz, h: sample_occupancy(stack, s, xz, h, G, L, EXT, HEIGHT))
    out = np.asarray(f(jnp.array([[0], [1]], jnp.int32), jnp.zeros((2, 3, 2)), jnp.zeros((2, 3))))
    assert out.shape == (2, 3, G, G, L)
    assert out[0].sum() == 0  # empty floor
    np.testing.assert_array_equal(out[1, 0], box_mask((-0.3, 0.3), (0.3, 0.6), (0.0, 0.5)).astype(np.float32))


def test_save_load_round_trip_and_errors(tmp_path):
    mesh = trimesh.util.concatenate([floor(), box((-0.3, 0.0, 0.3), (0.3, 0.5, 0.6))])
    path = tmp_path / "scene.ply"
    mesh.export(path)
    cache = tmp_path / "cache" / "scene.occupancy.npz"
    g = scene_occupancy(path, CELL, cache=cache)
    assert cache.exists()
    again = OccupancyGrid.load(cache)
    np.testing.assert_array_equal(again.occ, g.occ)
    assert again.origin == pytest.approx(g.origin) and again.cell == g.cell and again.source.startswith("sha256:")
    np.testing.assert_array_equal(scene_occupancy(path, CELL, cache=cache).occ, g.occ)  # served from the cache
    np.savez(tmp_path / "bad.npz", version=np.int64(1), shape=np.array([2, 2, 2]))
    with pytest.raises(OccupancyError, match=r"bad\.npz: missing field 'bits'"):
        OccupancyGrid.load(tmp_path / "bad.npz")
    with pytest.raises(OccupancyError, match="not found"):
        OccupancyGrid.load(tmp_path / "none.npz")
    with pytest.raises(ValueError, match="cell must be between"):
        compute_occupancy(mesh, 1.0)
