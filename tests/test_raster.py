"""Scene mesh loading and height rasters: values, axes, interpolation, file round trips, the padded stack."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scene_helpers import box_room

from scemos_jax.scene.mesh import SceneMeshError, check_meta_matches, load_scene_mesh, mesh_digest
from scemos_jax.scene.raster import (
    HeightRaster,
    RasterError,
    RasterStack,
    build_raster_stack,
    compute_height_raster,
    raycast_down,
)


@pytest.fixture(scope="module")
def room():
    return box_room()


@pytest.fixture(scope="module")
def raster(room):
    return compute_height_raster(room[0], 0.02)


# ------------------------------------------------------------------------------------------- mesh loading


def test_load_scene_mesh_keeps_faces_in_file_order(tmp_path, room):
    mesh, meta = room
    path = tmp_path / "room.ply"
    path.write_bytes(mesh.export(file_type="ply"))
    loaded = load_scene_mesh(path)
    np.testing.assert_array_equal(loaded.faces, mesh.faces)
    np.testing.assert_allclose(loaded.vertices, mesh.vertices, atol=1e-6)
    check_meta_matches(loaded, meta, str(path))  # face ranges still select each object's box
    assert mesh_digest(loaded) == mesh_digest(load_scene_mesh(path))


def test_load_obj_with_several_objects_is_merged(tmp_path):
    a, b = trimesh.creation.box(), trimesh.creation.box()
    b.apply_translation((3, 0, 0))
    scene = trimesh.Scene({"a": a, "b": b})
    path = tmp_path / "two.obj"
    path.write_text(scene.export(file_type="obj"))
    m = load_scene_mesh(path)
    assert len(m.faces) == 24
    np.testing.assert_allclose(m.bounds, [[-0.5, -0.5, -0.5], [3.5, 0.5, 0.5]], atol=1e-6)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("missing.ply", None, "not found"),
        ("mesh.stl", b"solid x\nendsolid x\n", "unsupported mesh format"),
        ("garbage.ply", b"this is not a ply file\n", "unreadable mesh"),
        ("empty.obj", b"# nothing here\nv 0 0 0\nv 1 0 0\n", "no faces"),
        ("nan.obj", b"v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n", "non-finite"),
    ],
)
def test_load_scene_mesh_errors_name_the_file(tmp_path, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(SceneMeshError, match=message) as e:
        load_scene_mesh(path)
    assert str(path) in str(e.value)


def test_check_meta_matches_catches_wrong_face_ranges(room):
    import dataclasses

    mesh, meta = room
    chair = meta.objects[0]
    too_far = dataclasses.replace(meta, objects=(dataclasses.replace(chair, faces=(0, len(mesh.faces) + 12)),))
    with pytest.raises(SceneMeshError, match="the mesh has"):
        check_meta_matches(mesh, too_far, "room.ply")
    wrong = dataclasses.replace(meta, objects=(dataclasses.replace(chair, faces=meta.objects[1].faces),))
    with pytest.raises(SceneMeshError, match="outside its box"):
        check_meta_matches(mesh, wrong, "room.ply")


# ---------------------------------------------------------------------------------------------- values


def test_raster_grid_layout(room, raster):
    lo, hi = room[0].bounds[0], room[0].bounds[1]  # x in [-2.1, 2.1], z in [-2.6, 2.6]
    assert raster.cell == 0.02
    assert raster.origin_xz == pytest.approx((lo[0] + 0.01, lo[2] + 0.01))
    assert raster.shape == (260, 210)  # rows along z (5.2 m), columns along x (4.2 m)
    x, z = raster.cell_centres()
    assert x.shape == (210,) and z.shape == (260,)
    assert raster.extent == pytest.approx((lo[0], hi[0], lo[2], hi[2]))


def test_raster_heights_are_top_surfaces(room, raster):
    h = raster.heights
    x, z = raster.cell_centres()

    def at(px, pz):  # rows index z, columns index x
        return h[np.argmin(np.abs(z - pz)), np.argmin(np.abs(x - px))]

    assert at(1.05, 1.25) == pytest.approx(0.45, abs=1e-5)  # chair: x 0.8..1.3, z 1.0..1.5
    assert at(-1.0, -1.2) == pytest.approx(0.75, abs=1e-5)  # table
    assert at(0.0, 0.0) == pytest.approx(0.0, abs=1e-6)  # floor top
    assert at(-2.05, 0.0) == pytest.approx(2.5, abs=1e-5)  # wall
    assert at(1.05, -1.25) == pytest.approx(0.0, abs=1e-6)  # the chair is not mirrored in z ...
    assert at(-1.05, 1.25) == pytest.approx(0.0, abs=1e-6)  # ... nor in x
    # The chair covers 25 x 25 cells exactly (0.5 m / 2 cm; cell centres never sit on its edges).
    assert int(np.isclose(h, 0.45, atol=1e-5).sum()) == 25 * 25
    assert raster.outside == pytest.approx(2.5, abs=1e-5)  # default: the scene's top, an obstacle


def test_cells_without_hits_read_floor_and_outside_is_configurable():
    box = trimesh.creation.box(extents=(1.0, 0.4, 1.0))
    box.apply_translation((0, 0.2, 0))
    r = compute_height_raster(box, 0.02, bounds_xz=((-1.0, -1.0), (1.0, 1.0)), outside=-1.0)
    assert r.shape == (100, 100)
    assert r.heights[0, 0] == 0.0 and r.heights[50, 50] == pytest.approx(0.4, abs=1e-6)
    assert r.outside == -1.0
    assert r.height_at([5.0, 5.0]) == -1.0


def test_fine_raster_agrees_with_coarse_away_from_edges(room, raster):
    fine = compute_height_raster(room[0], 0.01)
    assert fine.shape == (520, 420)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1.9, -2.4], [1.9, 2.4], (2000, 2))
    exact = raycast_down(room[0], pts)
    flat = np.ones(len(pts), bool)  # points at least 5 cm from any height change
    for d in ((0.05, 0), (-0.05, 0), (0, 0.05), (0, -0.05)):
        flat &= np.abs(raycast_down(room[0], pts + np.asarray(d)) - exact) < 1e-6
    assert flat.sum() > 1500
    np.testing.assert_allclose(fine.height_at(pts[flat]), exact[flat], atol=1e-5)
    np.testing.assert_allclose(raster.height_at(pts[flat]), exact[flat], atol=1e-5)


def test_height_at_is_bilinear_with_edge_hold_and_outside():
    zz, xx = np.meshgrid(np.arange(4.0), np.arange(5.0), indexing="ij")
    r = HeightRaster((0.1 * xx + 0.3 * zz).astype(np.float32), origin_xz=(1.0, 2.0), cell=0.5, outside=9.0)
    # A plane is reproduced exactly by bilinear interpolation between cell centres.
    pts = np.array([[1.0, 2.0], [1.3, 2.2], [2.9, 3.1], [3.0, 3.5]])
    expected = 0.1 * (pts[:, 0] - 1.0) / 0.5 + 0.3 * (pts[:, 1] - 2.0) / 0.5
    np.testing.assert_allclose(r.height_at(pts), expected, atol=1e-6)
    # Between the last centre and the footprint edge the edge value holds; beyond it, ``outside``.
    assert r.height_at([0.80, 2.0]) == pytest.approx(0.0)  # x footprint starts at 0.75
    assert r.height_at([0.70, 2.0]) == 9.0
    assert r.height_at([3.2, 3.74]) == pytest.approx(0.4 + 0.9)  # z footprint ends at 3.75
    assert r.height_at([3.2, 3.76]) == 9.0
    assert r.height_at(np.zeros((2, 3, 2))).shape == (2, 3)


# ------------------------------------------------------------------------------------------------- files


def test_save_load_round_trip(tmp_path, raster):
    path = tmp_path / "sub" / "r.npz"
    raster.save(path)
    back = HeightRaster.load(path)
    np.testing.assert_array_equal(back.heights, raster.heights)
    assert (back.origin_xz, back.cell, back.outside, back.source) == (
        raster.origin_xz, raster.cell, raster.outside, raster.source,
    )  # fmt: skip
    assert [p.name for p in path.parent.iterdir()] == ["r.npz"]  # the atomic write left no temporary file


def _write(path, **fields):
    base = dict(
        version=np.asarray(1), heights=np.zeros((3, 4), np.float32), origin_xz=np.zeros(2),
        cell=np.asarray(0.02), outside=np.asarray(1.0),
    )  # fmt: skip
    base.update(fields)
    np.savez(path, **{k: v for k, v in base.items() if v is not None})


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"heights": None}, "missing field 'heights'"),
        ({"version": np.asarray(7)}, "field 'version'"),
        ({"heights": np.zeros((3, 4))}, "'heights' must be float32"),
        ({"heights": np.full((3, 4), np.nan, np.float32)}, "'heights' has non-finite"),
        ({"cell": np.asarray(-1.0)}, "field 'cell'"),
        ({"origin_xz": np.zeros(3)}, "origin_xz"),
    ],
)
def test_load_validates_fields(tmp_path, fields, message):
    path = tmp_path / "bad.npz"
    _write(path, **fields)
    with pytest.raises(RasterError, match=message) as e:
        HeightRaster.load(path)
    assert str(path) in str(e.value)


def test_load_missing_and_garbage_files(tmp_path):
    with pytest.raises(RasterError, match="not found"):
        HeightRaster.load(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(RasterError, match="not a readable"):
        HeightRaster.load(tmp_path / "junk.npz")


def test_cell_size_is_bounded(room):
    with pytest.raises(ValueError, match="cell must be between"):
        compute_height_raster(room[0], 0.5)


# ------------------------------------------------------------------------------------------------- stack


def test_stack_pads_and_round_trips(raster):
    small = HeightRaster(np.ones((3, 5), np.float32), (0.5, -0.5), 0.1, 4.0)
    st = RasterStack.from_rasters([raster, small], ids=["room", "small"])
    assert st.heights.shape == (2, 260, 210) and st.heights.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(st.shape), [[260, 210], [3, 5]])
    assert float(st.heights[1, 10, 10]) == 4.0  # padding holds the scene's outside value
    assert st.index("small") == 1 and st.num_scenes == 2
    back = st.raster(1)
    np.testing.assert_array_equal(back.heights, small.heights)
    assert back.origin_xz == pytest.approx(small.origin_xz) and back.outside == 4.0
    with pytest.raises(KeyError, match="no scene"):
        st.index("kitchen")


def test_stack_is_a_jit_argument_indexed_inside_jit(raster):
    small = HeightRaster(np.full((3, 5), 2.0, np.float32), (0.5, -0.5), 0.1, 4.0)
    st = RasterStack.from_rasters([raster, small], ids=["a", "b"])
    leaves, treedef = jax.tree_util.tree_flatten(st)
    assert len(leaves) == 5  # ids are static metadata, not traced

    @jax.jit
    def corner(stack, s):
        return stack.heights[s, 0, 0] + stack.outside[s]

    assert float(corner(st, jnp.int32(1))) == pytest.approx(6.0)
    assert float(corner(st, jnp.int32(0))) == pytest.approx(float(raster.heights[0, 0]) + raster.outside)
    assert jax.tree_util.tree_unflatten(treedef, leaves).ids == ("a", "b")


def test_build_raster_stack_from_dataset_uses_cache(tmp_path):
    from helpers import write_walk_dataset

    ds = write_walk_dataset(tmp_path / "ds", per_scene=1, frames=100)
    cache = tmp_path / "cache"
    st = build_raster_stack(ds, 0.05, cache_dir=cache)
    assert st.ids == ds.scene_ids and st.num_scenes == 3
    # Flat floor scenes of helpers.floor_scene: 8 m square, top at y = 0.
    np.testing.assert_array_equal(np.asarray(st.shape), [[160, 160]] * 3)
    assert float(jnp.abs(st.heights).max()) < 1e-6
    files = sorted(p.name for p in cache.iterdir())
    assert files == [f"{s}.raster-50mm.npz" for s in sorted(ds.scene_ids)]
    # A cached raster is reused only for the same mesh bytes: a tampered entry is recomputed.
    entry = cache / files[0]
    r = HeightRaster.load(entry)
    HeightRaster(r.heights + 1.0, r.origin_xz, r.cell, r.outside, "sha256:other").save(entry)
    st2 = build_raster_stack(ds, 0.05, cache_dir=cache)
    assert float(jnp.abs(st2.heights).max()) < 1e-6
    assert HeightRaster.load(entry).source == r.source
