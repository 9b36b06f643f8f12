"""BEV renders: variant choice, corner choice by visibility, camera geometry, colours, marker, determinism."""

import numpy as np
import pytest
import trimesh
from scene_helpers import box_room

from scemos_jax.scene import bev

pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def room():
    return box_room()


def _pixel(img, cam, point, r=1):
    """Mean colour of the (2r+1)^2 pixels around the projection of a world point."""
    (c, row), depth = cam.project(np.asarray(point, float))
    assert depth > 0
    c, row = int(c), int(row)
    return img[row - r : row + r + 1, c - r : c + r + 1].reshape(-1, 3).mean(axis=0)


def test_variant_selection_is_safe():
    v = bev.select_variant()
    assert v in bev.VARIANTS
    assert bev._variant_works("no_such_variant") is False  # a failing probe reports, never raises or crashes


def test_corners_and_tie_order(room):
    mesh, meta = room
    corners = bev.camera_corners(meta, height=2.7, inset=0.3)
    np.testing.assert_allclose(corners, [[-1.7, 2.7, -2.2], [1.7, 2.7, -2.2], [1.7, 2.7, 2.2], [-1.7, 2.7, 2.2]])
    # Without metadata the mesh's x/z bounds are used (here: the walls' outer faces, 2.1 / 2.6).
    np.testing.assert_allclose(bev.camera_corners(None, mesh, inset=0.3)[2], [1.8, bev.HEIGHT, 2.3])
    counts = bev.visible_counts(mesh, corners, (0.0, 0.0))
    assert counts.tolist() == [8, 8, 8, 8]  # nothing between any corner and the room centre
    cam = bev.choose_camera(mesh, meta, (0.0, 0.0), height=2.7)
    assert cam.origin == pytest.approx((-1.7, 2.7, -2.2))  # a tie goes to the first corner


def test_occluded_corner_is_avoided():
    # A 2.4 m pillar between corner 0 (-1.7, -2.2) and the character at (0, 0); a 1 m cabinet just in front
    # of the character on the way to corner 1 hides only the lower body.
    pillar = ("pillar", "shelf", (0.5, 0.5, 0.5), (-1.0, 0.0, -1.4), (-0.7, 2.4, -1.1))
    cabinet = ("cabinet", "shelf", (0.5, 0.5, 0.5), (0.2, 0.0, -0.6), (0.5, 1.0, -0.3))
    mesh, meta = box_room([pillar, cabinet])
    counts = bev.visible_counts(mesh, bev.camera_corners(meta), (0.0, 0.0))
    assert counts[0] == 0 and 0 < counts[1] < 8 and counts[2] == counts[3] == 8
    cam = bev.choose_camera(mesh, meta, (0.0, 0.0))
    assert cam.origin[0] == pytest.approx(1.7) and cam.origin[2] == pytest.approx(2.2)  # corner 2 (first of 8s)


def test_camera_looks_at_the_character(room):
    mesh, meta = room
    cam = bev.choose_camera(mesh, meta, (0.5, -0.3), resolution=64)
    (c, r), d = cam.project(np.array([0.5, 0.0, -0.3]))
    assert (c, r) == pytest.approx((32.0, 32.0), abs=1e-9) and d > 0
    # World up points up the image.
    (_, r_up), _ = cam.project(np.array([0.5, 1.0, -0.3]))
    assert r_up < r
    # Directly below a corner the view is vertical; the up vector falls back to a horizontal axis.
    below = bev.choose_camera(mesh, meta, (-1.7, -2.2))
    assert below.up == (0.0, 0.0, 1.0)


def test_face_colors_follow_metadata(room):
    mesh, meta = room
    colors = bev.face_colors(mesh, meta)
    chair, table = meta.objects
    assert np.allclose(colors[chair.faces[0] : chair.faces[1]], chair.color)
    assert np.allclose(colors[table.faces[0] : table.faces[1]], table.color)
    floor_faces = np.arange(12)  # the floor box comes first in box_room; its top and bottom are floor-coloured
    top = floor_faces[mesh.face_normals[:12, 1] > 0.9]
    assert np.allclose(colors[top], bev.FLOOR_COLOR)
    assert np.allclose(colors[12:24], bev.WALL_COLOR)  # first wall
    grey = bev.face_colors(mesh, None)
    assert np.allclose(grey[:, 0], grey[:, 1]) and np.allclose(grey[:, 1], grey[:, 2])
    assert grey[chair.faces[0] : chair.faces[1]].max() < grey[12:24].max()  # lighter with height


def test_render_shows_objects_marker_and_is_deterministic(room):
    mesh, meta = room
    at = (0.2, 0.3)
    cam = bev.choose_camera(mesh, meta, at)
    img = bev.render_bev(mesh, meta, at, spp=8)
    assert img.shape == (224, 224, 3) and img.dtype == np.uint8
    assert np.array_equal(img, bev.render_bev(mesh, meta, at, spp=8))  # same inputs -> identical pixels
    assert not np.array_equal(img, bev.render_bev(mesh, meta, at, spp=8, seed=1))
    red = _pixel(img, cam, (1.05, 0.45, 1.25))  # chair top centre
    assert red[0] > 1.5 * red[1] and red[0] > 1.5 * red[2]
    blue = _pixel(img, cam, (-1.0, 0.75, -1.2))  # table top centre
    assert blue[2] > 1.5 * blue[0] and blue[2] > 1.2 * blue[1]
    mark = _pixel(img, cam, (at[0], bev.MARKER_HEIGHT, at[1]))
    assert mark[0] > 150 and mark[2] > 150 and mark[1] < 80  # magenta marker where the character stands
    plain = bev.render_bev(mesh, meta, at, spp=8, marker=False)
    floor = _pixel(plain, cam, (at[0], 0.0, at[1]))
    assert abs(floor[0] - floor[2]) < 20 and floor[1] > 80  # neutral floor without the marker


def test_render_options(room):
    mesh, _ = room
    img = bev.render_bev(mesh, None, (0.0, 0.0), resolution=48, spp=2, fov=70.0, height=2.5, marker=False)
    assert img.shape == (48, 48, 3)
    assert np.abs(img[..., 0].astype(int) - img[..., 1]).max() <= 2  # no metadata: grey
    with pytest.raises(ValueError, match="resolution"):
        bev.render_bev(mesh, None, (0.0, 0.0), resolution=4)


def test_ceiling_above_the_camera_is_left_out(room):
    mesh, meta = room
    ceiling = trimesh.creation.box(extents=(4.2, 0.1, 5.2))
    ceiling.apply_translation((0, 3.05, 0))
    with_ceiling = trimesh.util.concatenate([mesh, ceiling])
    a = bev.render_bev(mesh, meta, (0.0, 0.0), resolution=32, spp=2)
    b = bev.render_bev(with_ceiling, meta, (0.0, 0.0), resolution=32, spp=2)
    assert np.array_equal(a, b)


def test_show_bev_writes_png(tmp_path):
    from helpers import write_walk_dataset
    from PIL import Image

    ds = write_walk_dataset(tmp_path / "ds", per_scene=1, frames=100)
    out = tmp_path / "views" / "bev.png"
    img = bev.show_bev(ds.root, ds.scene_ids[0], (0.5, -0.5), out, resolution=32, spp=2)
    assert np.array_equal(np.asarray(Image.open(out)), img)
    with pytest.raises(KeyError, match="no scene"):
        bev.show_bev(ds.root, "kitchen", (0.0, 0.0), out)


def test_settings_id_names_everything():
    a = bev.bev_settings_id(variant="llvm_ad_rgb")
    assert a == f"bev-v{bev.BEV_VERSION}-llvm_ad_rgb-r224-fov60-h2.8-in0.3-spp16-s0-m1"
    assert bev.bev_settings_id(variant="llvm_ad_rgb", spp=32) != a


def test_ego_camera_turns_with_the_body():
    """Ego view: the body's forward is the top of the image and its left (local +X) the image's left, whatever
    the heading; the camera's yaw is the heading."""
    for h in (0.0, 1.0, -2.5):
        cam = bev.ego_camera((1.0, 2.0), h, resolution=64)
        fwd = np.array([np.sin(h), 0.0, np.cos(h)])
        left = np.array([np.cos(h), 0.0, -np.sin(h)])  # rotate_y(+X, h)
        at = np.array([1.0, 0.0, 2.0])
        (c0, r0), _ = cam.project(at)
        (c1, r1), _ = cam.project(at + 2 * fwd)
        (c2, r2), _ = cam.project(at + 2 * left)
        assert (c0, r0) == pytest.approx((32.0, 32.0)) and r1 < r0 - 5 and c1 == pytest.approx(c0, abs=1e-6)
        assert c2 < c0 - 5 and r2 == pytest.approx(r0, abs=1e-6)
        assert bev.camera_yaw(cam) == pytest.approx(h)
    with pytest.raises(ValueError, match="needs the character's heading"):
        bev.view_camera(None, None, (0.0, 0.0), view="ego")
    assert bev.bev_settings_id(view="ego", variant="scalar_rgb").endswith("-ego")
    assert "h6-" in bev.bev_settings_id(view="ego", variant="scalar_rgb")
    assert not bev.bev_settings_id(variant="scalar_rgb").endswith("-ego")
