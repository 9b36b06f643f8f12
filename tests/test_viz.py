"""Top view and animation drawing: the picture shows the scene's colours and the skeleton where it is."""

import numpy as np
import trimesh
from helpers import gait
from PIL import Image

from scemos_jax import viz
from scemos_jax.scene.meta import SceneMeta, SceneObject


def _scene():
    floor = trimesh.creation.box(extents=(6, 0.02, 6))
    floor.apply_translation((0, -0.01, 0))
    box = trimesh.creation.box(extents=(1, 0.5, 1))
    box.apply_translation((1.5, 0.25, -1.5))
    mesh = trimesh.util.concatenate([floor, box])
    nf = len(floor.faces)
    objs = (
        SceneObject("floor", "floor", (0.8, 0.8, 0.8), "grey", (-3, -0.02, -3), (3, 0, 3), 0.0, (0, nf), 0.0),
        SceneObject(
            "box", "platform", (0.9, 0.1, 0.1), "red", (1, 0, -2), (2, 0.5, -1), 0.0, (nf, len(mesh.faces)), 0.5
        ),
    )
    return mesh, SceneMeta("s", "s.ply", (-3, -3), (3, 3), 2.5, objs)


def test_top_view_colours_and_path(tmp_path):
    mesh, meta = _scene()
    pos, _ = gait(60, heading=0.0, start=(-1.0, -1.0))
    img = np.asarray(viz.top_view(mesh, meta, pos, size=300))
    cam = viz.Camera.top(meta, 300)
    (u, v), _ = cam.project(np.array([1.5, 0.5, -1.5]))
    r, g, b = img[int(v), int(u)].astype(int)
    assert r > 150 and g < 80 and b < 80  # the red platform is drawn red where it is
    (u0, v0), _ = cam.project(pos[0, 0] + [0, 3.0, 0])
    near = img[int(v0) - 3 : int(v0) + 4, int(u0) - 3 : int(u0) + 4].reshape(-1, 3).astype(int)
    assert (near.sum(1) < 400).any()  # the path/skeleton starts there (dark strokes on the light floor)


def test_animation_gif(tmp_path):
    mesh, meta = _scene()
    pos, _ = gait(40)
    out = viz.animate(mesh, meta, pos, tmp_path / "a.gif", every=4, size=160)
    im = Image.open(out)
    assert im.n_frames == 10 and im.size == (160, 160)
    im.seek(0)
    first = np.asarray(im.convert("RGB")).astype(int)
    im.seek(9)
    last = np.asarray(im.convert("RGB")).astype(int)
    assert np.abs(first - last).sum() > 0  # the body moved


def test_animation_of_a_user_mesh_frames_the_furniture_near_the_body():
    """A user mesh without metadata: a 6 x 6 m floor with one box in a corner, the body walking in the other
    half. The GIF's camera must see the box as well as the body."""
    floor = trimesh.creation.box(extents=(6, 0.02, 6))
    floor.apply_translation((0, -0.01, 0))
    box = trimesh.creation.box(extents=(0.8, 0.5, 0.8))
    box.apply_translation((2.4, 0.25, 2.4))
    mesh = trimesh.util.concatenate([floor, box])
    pos, _ = gait(60, heading=np.pi, start=(-1.5, -1.0))  # walks away from the box
    cam = viz.Camera.corner(viz.animation_bounds(mesh, pos), 420)
    for p in ([2.4, 0.25, 2.4], pos[0, 0], pos[-1, 0]):
        uv, depth = cam.project(np.asarray(p, np.float64))
        assert depth > 0 and (0 <= uv).all() and (uv < 420).all(), p
    # a large mesh: the view stays within reach of the body, not the whole 100 m floor
    huge = trimesh.creation.box(extents=(100, 0.02, 100))
    b = viz.animation_bounds(huge, pos)
    assert (b[1] - b[0])[[0, 2]].max() < 15
