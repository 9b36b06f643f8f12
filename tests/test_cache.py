"""The feature cache: views per visited cell, keyed by encoder and render settings, resumable."""

import numpy as np
import pytest

from scemos_jax.data.windows import window_index
from scemos_jax.features import cache as C
from scemos_jax.features.encoders import builtin_image_encoder, make_text_encoder
from scemos_jax.scene import bev
from scemos_jax.synth.world import WorldConfig, build_world

RENDER = {"resolution": 48, "spp": 2}
pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("cw") / "w", WorldConfig(num_scenes=3, sequences_per_scene=1,
                       seconds=(8.0, 10.0)), seed=1, progress=False)  # fmt: skip


@pytest.fixture(scope="module")
def text_encoder():
    return make_text_encoder(None)


def test_text_cache(world, text_encoder):
    tc = C.prepare_text(world, text_encoder, progress=False)
    assert tc.pooled.shape == (len(world.texts), text_encoder.feature_dim)
    ref = text_encoder.encode(list(world.texts[:5]))
    np.testing.assert_allclose(tc.pooled[:5], ref.pooled, atol=1e-6)
    np.testing.assert_array_equal(tc.mask[:5], ref.mask)
    again = C.find_text_cache(world, text_encoder.id)
    np.testing.assert_array_equal(again.pooled, tc.pooled)
    with pytest.raises(C.CacheError, match="run `scemos data prepare"):
        C.load_text_cache(world, "another-encoder")


def test_views_resumable_keyed_and_looked_up(world, monkeypatch):
    enc = builtin_image_encoder(dim=32)
    monkeypatch.setattr(C, "CHUNK", 4)
    cells = C.visited_cells(world)
    assert len(cells) > 8
    calls = {"n": 0}
    real_render = bev.render_bev

    def counting_render(*a, **k):
        calls["n"] += 1
        return real_render(*a, **k)

    monkeypatch.setattr(bev, "render_bev", counting_render)
    real_encode = enc.encode
    state = {"encodes": 0}

    def failing_encode(images):
        state["encodes"] += 1
        if state["encodes"] == 3:
            raise KeyboardInterrupt  # interrupted during the third chunk
        return real_encode(images)

    monkeypatch.setattr(enc, "encode", failing_encode)
    with pytest.raises(KeyboardInterrupt):
        C.prepare_views(world, enc, render_opts=RENDER, progress=False)
    assert calls["n"] == 12
    monkeypatch.setattr(enc, "encode", real_encode)
    views = C.prepare_views(world, enc, render_opts=RENDER, progress=False)
    assert calls["n"] == 12 + len(cells) - 8  # the two finished chunks were not rendered again
    assert len(views.views) == len(cells) and views.features.shape == (len(cells), 49, 32)
    # a view's features are the encoder's output on its render
    v = views.views[5]
    from scemos_jax.scene.mesh import load_scene_mesh

    mesh = load_scene_mesh(world.scene_mesh_path(v["scene"]))
    img = real_render(mesh, world.scene_meta(v["scene"]), (v["x"], v["z"]), **RENDER)
    np.testing.assert_allclose(views.features[5], real_encode(img[None])[0], atol=1e-5)
    # every window start has a view, in its own scene and cell
    w = window_index(world, "train", 80, 20)
    starts = np.stack([world.translation[world.sequences[s].offset + f][[0, 2]] for s, f, _ in w])
    rows = views.view_of([world.sequences[s].scene for s, _, _ in w], starts)
    assert all(views.views[r]["scene"] == world.sequences[s].scene for r, (s, _, _) in zip(rows, w))
    assert np.abs(np.array([[views.views[r]["x"], views.views[r]["z"]] for r in rows]) - starts).max() <= 0.25 + 1e-9
    # another encoder gets its own folder; the lookup by id picks the right one
    other = C.prepare_views(world, builtin_image_encoder(dim=28), render_opts=RENDER, progress=False)
    assert other.features.shape[-1] == 28
    assert C.find_view_cache(world, enc.id).features.shape[-1] == 32
    with pytest.raises(C.CacheError, match="found 2"):
        C.find_view_cache(world)
    with pytest.raises(C.CacheError, match="no BEV view"):
        views.view_of(["room_0000"], np.array([[100.0, 100.0]]))


def test_ego_views_are_looked_up_by_cell_and_heading(world):
    enc = builtin_image_encoder(dim=28)
    cells = C.visited_cells(world, ego=True)
    assert {len(c) for c in cells} == {4} and len(cells) > len(C.visited_cells(world))  # several bins per cell
    views = C.prepare_views(world, enc, render_opts={**RENDER, "view": "ego"}, progress=False)
    assert views.ego and len(views.views) == len(cells)
    seq = world.sequences[0]
    from scemos_jax.data.planner_data import window_starts

    starts = window_starts(world, window_index(world, "train", 80, 20)[:6])
    rows = views.view_of([seq.scene] * len(starts), starts[:, :2], starts[:, 2])
    yaw = views.camera_yaw(rows)
    # the view of a start is turned to the centre of its heading's 45-degree bin
    assert np.all(np.abs(np.angle(np.exp(1j * (yaw - starts[:, 2])))) <= np.pi / C.HEADING_BINS + 1e-6)
    with pytest.raises(ValueError, match="pass headings"):
        views.view_of([seq.scene], starts[:1, :2])
    # a corner cache of the same encoder beside it: the view picks one
    C.prepare_views(world, enc, render_opts=RENDER, progress=False)
    assert not C.find_view_cache(world, enc.id, "corner").ego and C.find_view_cache(world, enc.id, "ego").ego
    with pytest.raises(C.CacheError, match="found 2"):
        C.find_view_cache(world, enc.id)
