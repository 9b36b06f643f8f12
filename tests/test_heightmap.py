"""Local heightmaps: values against ray casting, orientation conventions, sizes, batching, jit, outside."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scene_helpers import box_room

from scemos_jax.scene.heightmap import (
    heightmap_by_raycast,
    heightmap_from_raster,
    heightmap_points,
    local_offsets,
    sample_heightmaps,
)
from scemos_jax.scene.raster import HeightRaster, RasterStack, compute_height_raster, raycast_down

HALF = np.pi / 2


@pytest.fixture(scope="module")
def room():
    # A box ahead of the origin (+z), one on its left (+x), one on its right (-x), a tall one far behind.
    objects = [
        ("ahead", "stool", (0.5, 0.5, 0.5), (-0.2, 0.0, 0.3), (0.2, 0.30, 0.7)),
        ("left", "stool", (0.5, 0.5, 0.5), (0.3, 0.0, -0.2), (0.7, 0.45, 0.2)),
        ("step", "platform", (0.5, 0.5, 0.5), (-1.5, 0.0, 1.2), (-0.5, 0.15, 2.0)),
        ("table", "table", (0.5, 0.5, 0.5), (0.6, 0.0, -2.0), (1.6, 0.75, -1.2)),
    ]
    return box_room(objects)


@pytest.fixture(scope="module")
def stack(room):
    return RasterStack.from_rasters([compute_height_raster(room[0], 0.02)], ids=["room"])


def _flat_mask(mesh, root_xz, heading, grid, half, margin=0.03):
    """Cells whose surroundings (+-margin in x and z, diagonals included) have the same height: away from
    box edges and corners."""
    pts = heightmap_points(np.asarray(root_xz, float), np.asarray(heading, float), grid, half)
    h = raycast_down(mesh, pts)
    ok = np.ones(h.shape, bool)
    for dx in (-margin, 0, margin):
        for dz in (-margin, 0, margin):
            ok &= np.abs(raycast_down(mesh, pts + np.asarray([dx, dz])) - h) < 1e-6
    return ok


def test_local_offsets_are_cell_centres():
    t = local_offsets(32, 0.6)
    assert t[0] == pytest.approx(-0.58125) and t[-1] == pytest.approx(0.58125)
    np.testing.assert_allclose(np.diff(t), 1.2 / 32)
    assert local_offsets(1, 0.6).tolist() == [0.0]


@pytest.mark.parametrize("grid", [16, 32, 64])
def test_matches_ray_casting_on_flat_tops(room, stack, grid):
    mesh = room[0]
    rng = np.random.default_rng(grid)
    # Half the maps centred on the boxes, half anywhere in the room.
    on_boxes = np.array([[0.0, 0.5], [0.5, 0.0], [-1.0, 1.6], [1.1, -1.6], [0.0, 0.0], [0.3, 0.3]])
    roots = np.concatenate([on_boxes, rng.uniform(-1.2, 1.2, (6, 2))])  # maps stay on the raster
    headings = rng.uniform(-np.pi, np.pi, 12)
    hm = np.asarray(sample_heightmaps(stack, jnp.zeros(12, jnp.int32), roots, headings, grid, 0.6))
    ref = heightmap_by_raycast(mesh, roots, headings, grid, 0.6)
    assert hm.shape == ref.shape == (12, grid, grid)
    flat = _flat_mask(mesh, roots, headings, grid, 0.6)
    assert flat.mean() > 0.8
    assert (ref[flat] > 0.1).sum() > 0.1 * flat.sum()  # box tops are among the compared cells
    assert np.abs(hm[flat] - ref[flat]).max() < 0.01  # < 1 cm away from edges
    # Bilinear reads across an edge stay within the two heights it separates.
    assert hm.min() >= -1e-6 and hm.max() <= 2.5 + 1e-5


def test_box_ahead_fills_rows_ahead(stack):
    hm = np.asarray(sample_heightmaps(stack, 0, jnp.zeros(2), 0.0))  # at the origin, facing +z
    t = local_offsets(32, 0.6)
    ahead = (t[:, None] > 0.35) & (t[:, None] < 0.58) & (np.abs(t[None, :]) < 0.15)
    behind = (t[:, None] < -0.05) & (np.abs(t[None, :]) < 0.25)
    assert np.allclose(hm[ahead], 0.30, atol=1e-5)  # the 0.30 m box at z 0.3..0.7
    assert np.allclose(hm[behind], 0.0, atol=1e-6)
    left = (t[None, :] > 0.35) & (t[None, :] < 0.58) & (np.abs(t[:, None]) < 0.15)
    right = (t[None, :] < -0.05) & (np.abs(t[:, None]) < 0.15)
    assert np.allclose(hm[left], 0.45, atol=1e-5)  # the box at +x is on the body's left: columns j high
    assert np.allclose(hm[right], 0.0, atol=1e-6)


def test_heading_rotates_the_map(stack):
    hm0 = np.asarray(sample_heightmaps(stack, 0, jnp.zeros(2), 0.0))
    hm90 = np.asarray(sample_heightmaps(stack, 0, jnp.zeros(2), HALF))
    g = 32
    # Facing +x, cell (i, j) sits at world (t_i, -t_j), which is cell (g-1-j, i) when facing +z.
    i, j = np.meshgrid(np.arange(g), np.arange(g), indexing="ij")
    np.testing.assert_allclose(hm90, hm0[g - 1 - j, i], atol=1e-4)
    # Facing +x (left is then world -z): the "left" box (+x) is ahead and the "ahead" box (+z) on the right.
    t = local_offsets(g, 0.6)
    assert np.allclose(hm90[(t > 0.35) & (t < 0.58), 15:17], 0.45, atol=1e-5)
    assert np.allclose(hm90[15:17, (t < -0.35) & (t > -0.58)], 0.30, atol=1e-5)
    assert np.allclose(hm90[15:17, (t > 0.05)], 0.0, atol=1e-6)
    # A full turn gives the same map; a half turn mirrors both axes.
    np.testing.assert_allclose(np.asarray(sample_heightmaps(stack, 0, jnp.zeros(2), 2 * np.pi)), hm0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(sample_heightmaps(stack, 0, jnp.zeros(2), np.pi)), hm0[::-1, ::-1], atol=1e-4)


def test_values_are_world_heights_not_relative(stack):
    # Standing on the 0.15 m platform: the map reads 0.15 there, not 0.
    hm = np.asarray(sample_heightmaps(stack, 0, jnp.array([-1.0, 1.6]), 0.0, 16, 0.3))
    assert np.allclose(hm, 0.15, atol=1e-5)


def test_batched_shapes_and_broadcasting(stack):
    rng = np.random.default_rng(1)
    roots = jnp.asarray(rng.uniform(-1, 1, (3, 5, 2)), jnp.float32)
    heads = jnp.asarray(rng.uniform(-3, 3, (3, 5)), jnp.float32)
    scene = jnp.zeros((3, 5), jnp.int32)
    hm = sample_heightmaps(stack, scene, roots, heads)
    assert hm.shape == (3, 5, 32, 32) and hm.dtype == jnp.float32
    one = sample_heightmaps(stack, 0, roots[2, 4], heads[2, 4])
    assert one.shape == (32, 32)
    np.testing.assert_allclose(np.asarray(hm[2, 4]), np.asarray(one), atol=1e-6)
    # A scalar scene and heading broadcast against the roots' leading axes.
    hm_b = sample_heightmaps(stack, 0, roots, 0.5, 16, 0.6)
    assert hm_b.shape == (3, 5, 16, 16)
    np.testing.assert_allclose(
        np.asarray(hm_b[1, 2]), np.asarray(sample_heightmaps(stack, 0, roots[1, 2], 0.5, 16, 0.6)), atol=1e-6
    )


def test_jit_matches_eager_with_stack_as_argument(stack):
    rng = np.random.default_rng(2)
    roots = jnp.asarray(rng.uniform(-1, 1, (8, 2)), jnp.float32)
    heads = jnp.asarray(rng.uniform(-3, 3, 8), jnp.float32)
    scene = jnp.zeros(8, jnp.int32)
    f = jax.jit(sample_heightmaps, static_argnames=("grid", "half_extent"))
    np.testing.assert_allclose(
        np.asarray(f(stack, scene, roots, heads, grid=32, half_extent=0.6)),
        np.asarray(sample_heightmaps(stack, scene, roots, heads)),
        atol=1e-6,
    )
    # vmap over the batch gives the same as the batched call.
    v = jax.vmap(lambda s, r, h: sample_heightmaps(stack, s, r, h))(scene, roots, heads)
    np.testing.assert_allclose(
        np.asarray(v), np.asarray(f(stack, scene, roots, heads, grid=32, half_extent=0.6)), atol=1e-6
    )


def test_numpy_twin_matches(room, stack):
    raster = stack.raster(0)
    rng = np.random.default_rng(3)
    roots, heads = rng.uniform(-2.5, 2.5, (6, 2)), rng.uniform(-3, 3, 6)
    np.testing.assert_allclose(
        heightmap_from_raster(raster, roots, heads), np.asarray(sample_heightmaps(stack, 0, roots, heads)), atol=1e-4
    )


def test_outside_the_raster_reads_outside(stack):
    out = float(stack.outside[0])
    assert out == pytest.approx(2.5, abs=1e-5)  # default: the room's top (walls)
    far = np.asarray(sample_heightmaps(stack, 0, jnp.array([20.0, 0.0]), 0.3))
    assert np.all(far == out)
    # Standing 0.2 m inside the raster's +x edge, facing +x: the rows more than 0.2 m ahead are off the map.
    x_edge = stack.raster(0).extent[1]
    hm = np.asarray(sample_heightmaps(stack, 0, jnp.array([x_edge - 0.2, 0.0]), HALF))
    t = local_offsets(32, 0.6)
    assert x_edge == pytest.approx(2.1)  # the outer face of the +x wall (x 2.0 .. 2.1)
    assert np.all(hm[t > 0.201] == out)
    assert np.allclose(hm[t < 0.08], 0.0, atol=1e-6)  # the room's floor (world x < 1.98)
    assert np.allclose(hm[(t > 0.12) & (t < 0.199)], 2.5, atol=1e-5)  # the wall, up to the raster's edge


def test_scenes_of_a_stack_do_not_bleed(room):
    big = compute_height_raster(room[0], 0.02)
    small = HeightRaster(np.full((20, 10), 0.25, np.float32), (0.0, 0.0), 0.05, 1.0)
    st = RasterStack.from_rasters([big, small])
    alone = RasterStack.from_rasters([small])
    roots = jnp.array([[0.45, 0.95], [0.2, 0.5], [0.6, 0.1]], jnp.float32)  # near the small raster's corners
    heads = jnp.array([0.3, -2.0, 1.0], jnp.float32)
    a = np.asarray(sample_heightmaps(st, jnp.ones(3, jnp.int32), roots, heads))
    b = np.asarray(sample_heightmaps(alone, jnp.zeros(3, jnp.int32), roots, heads))
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert set(np.unique(a).round(4)) <= {0.25, 1.0}  # its own heights or its own outside, never padding
    # Mixed scenes in one batch.
    mixed = np.asarray(sample_heightmaps(st, jnp.array([0, 1], jnp.int32), jnp.zeros((2, 2)), 0.0))
    np.testing.assert_allclose(mixed[0], np.asarray(sample_heightmaps(st, 0, jnp.zeros(2), 0.0)), atol=1e-6)
    np.testing.assert_allclose(mixed[1], np.asarray(sample_heightmaps(alone, 0, jnp.zeros(2), 0.0)), atol=1e-6)


def test_one_cell_wide_raster():
    r = HeightRaster(np.array([[0.1, 0.3]], np.float32), (0.0, 0.0), 0.1, 5.0)  # one row, two columns
    st = RasterStack.from_rasters([r])
    hm = np.asarray(sample_heightmaps(st, 0, jnp.array([0.05, 0.0]), 0.0, 4, 0.04))
    # Columns at x = 0.02 .. 0.08 between the centres 0.0 (0.1) and 0.1 (0.3); the single row is held in z.
    np.testing.assert_allclose(hm, np.tile([0.14, 0.18, 0.22, 0.26], (4, 1)), atol=1e-5)
    np.testing.assert_allclose(hm, heightmap_from_raster(r, [0.05, 0.0], 0.0, 4, 0.04), atol=1e-6)
