"""The causal decode loop of generation: heightmaps re-sampled where the decoded body stands, token by token."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import write_walk_dataset

from scemos_jax.data.windows import WindowLoader
from scemos_jax.generation import make_causal_decoder
from scemos_jax.models.tokenizer import TokenizerConfig, denormalize, token_cue_points
from scemos_jax.scene.raster import HeightRaster, RasterStack
from scemos_jax.training.tokenizer_stage import TokenizerStage

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)

TINY = dict(width=32, codebook_size=32, code_dim=16, depth=1, scene_channels=4, scene_dim=8, heightmap_grid=8)
CELL = 0.05


def _raster(heights):
    return RasterStack.from_rasters([HeightRaster(heights.astype(np.float32), (-8.0, -8.0), CELL, 2.5)], ["s"])


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    ds = write_walk_dataset(tmp_path_factory.mktemp("g") / "walks")
    stage = TokenizerStage(TokenizerConfig(**TINY), ds.normalizer)
    flat = np.zeros((321, 321))
    ctx = stage.make_context(rasters=_raster(flat))
    batch = next(WindowLoader(ds, "train", 2, seed=0))
    state = stage.init_state(jax.random.key(0), batch, ctx)
    # untrained weights: random tokens decode to a body moving with the dataset's mean walking speed
    idx = jax.random.randint(jax.random.key(1), (1, 20), 0, 32)
    start = jnp.asarray([[0.3, -0.2, 0.4]], jnp.float32)
    return stage, state, flat, idx, start


def test_cues_follow_the_decoded_body(setup):
    stage, state, flat, idx, start = setup
    decode = make_causal_decoder(stage)
    ctx = stage.make_context(rasters=_raster(flat))
    feats, xz, heading = decode(state, idx, start, jnp.zeros((1,), jnp.int32), ctx)
    raw = denormalize(feats, ctx["norm_mean"], ctx["norm_std"])
    ref_xz, ref_h = token_cue_points(raw, start, 4)
    # the cues used are exactly the decoded roots at the last frame of each previous token; token 0's is the
    # start pose itself (the window's origin and heading)
    np.testing.assert_allclose(np.asarray(xz[:, 1:]), np.asarray(ref_xz[:, 1:]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(heading[:, 1:]), np.asarray(ref_h[:, 1:]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(xz[0, 0]), [0.3, -0.2], atol=1e-6)
    assert float(heading[0, 0]) == pytest.approx(0.4)
    assert float(jnp.linalg.norm(xz[0, -1] - xz[0, 0])) > 0.5  # the body travels


def test_scene_change_ahead_changes_no_earlier_frame(setup):
    stage, state, flat, idx, start = setup
    decode = make_causal_decoder(stage)
    scene = jnp.zeros((1,), jnp.int32)
    feats_a, xz_a, _ = decode(state, idx, start, scene, stage.make_context(rasters=_raster(flat)))
    i = 10
    # raise the floor everywhere the heightmaps of tokens 0..i-1 do not reach (their squares of +-0.6 m,
    # whatever the heading, plus two raster cells for the bilinear taps)
    gx = -8.0 + CELL * np.arange(flat.shape[1])
    gz = -8.0 + CELL * np.arange(flat.shape[0])
    pts = np.stack(np.meshgrid(gx, gz), -1)  # [nz, nx, 2] (x, z)
    seen = np.asarray(xz_a[0, :i])
    dist = np.linalg.norm(pts[:, :, None, :] - seen[None, None], axis=-1).min(-1)
    bumped = flat + np.where(dist > 0.6 * np.sqrt(2) + 2 * CELL, 0.5, 0.0)
    feats_b, xz_b, _ = decode(state, idx, start, scene, stage.make_context(rasters=_raster(bumped)))
    a, b = np.asarray(feats_a[0]), np.asarray(feats_b[0])
    np.testing.assert_array_equal(a[: 4 * i], b[: 4 * i])  # no frame before token i changes
    np.testing.assert_array_equal(np.asarray(xz_a[0, : i + 1]), np.asarray(xz_b[0, : i + 1]))
    assert np.abs(a[4 * i :] - b[4 * i :]).max() > 1e-4  # the change ahead does reach the later frames


def test_streamed_decode_equals_full_redecoding(setup):
    """Each token decoded once (cached convolution states) gives, token for token and frame for frame, what
    re-decoding the whole sequence after each token gives -- on uneven ground, where the cues matter."""
    stage, state, flat, _, _ = setup
    rng = np.random.default_rng(5)
    ground = flat + np.cumsum(np.cumsum(rng.normal(0, 0.002, flat.shape), 0), 1)  # smooth random terrain
    ctx = stage.make_context(rasters=_raster(ground - ground[160, 160]))
    idx = jax.random.randint(jax.random.key(7), (2, 20), 0, 32)
    start = jnp.asarray([[0.3, -0.2, 0.4], [-1.0, 0.5, -2.0]], jnp.float32)
    scene = jnp.zeros((2,), jnp.int32)
    f_s, xz_s, h_s = make_causal_decoder(stage)(state, idx, start, scene, ctx)
    f_r, xz_r, h_r = make_causal_decoder(stage, streaming=False)(state, idx, start, scene, ctx)
    assert f_s.shape == f_r.shape == (2, 80, f_r.shape[-1])
    np.testing.assert_allclose(np.asarray(xz_s), np.asarray(xz_r), atol=1e-5)
    np.testing.assert_allclose(np.asarray(h_s), np.asarray(h_r), atol=1e-5)
    np.testing.assert_allclose(np.asarray(f_s), np.asarray(f_r), atol=1e-4, rtol=1e-5)
    # the terrain is felt: the same tokens on flat ground decode to other frames
    f_flat, _, _ = make_causal_decoder(stage)(state, idx, start, scene, stage.make_context(rasters=_raster(flat)))
    assert np.abs(np.asarray(f_flat) - np.asarray(f_s)).max() > 1e-3
