"""Tokenizer stage: the jitted train step learns, cues come from the ground-truth roots, eval is stateless."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import write_walk_dataset

from scemos_jax import rotations as R
from scemos_jax.data.windows import WindowLoader
from scemos_jax.models.tokenizer import TokenizerConfig, token_cue_frames
from scemos_jax.scene.heightmap import heightmap_from_raster
from scemos_jax.scene.occupancy import OccupancyGrid, OccupancyStack
from scemos_jax.scene.raster import HeightRaster, RasterStack
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.tokenizer_stage import TokenizerStage, _mpjpe_mm

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)

TINY = dict(width=32, codebook_size=32, code_dim=16, depth=1, scene_channels=4, scene_dim=8, heightmap_grid=8)


def ramp_raster() -> HeightRaster:
    """A tilted plane under all walks (they stay within +-12 m): 0.1 m per metre of x, 0.05 m per metre of z."""
    x = -12.0 + 0.1 * np.arange(241)
    z = -12.0 + 0.1 * np.arange(241)
    heights = (1.5 + 0.1 * x[None, :] + 0.05 * z[:, None]).astype(np.float32)
    return HeightRaster(heights, (-12.0, -12.0), 0.1, outside=5.0)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    ds = write_walk_dataset(tmp_path_factory.mktemp("walks") / "ds", per_scene=2, frames=200)
    loader = WindowLoader(ds, "train", 4, seed=0)
    stage = TokenizerStage(TokenizerConfig(**TINY), ds.normalizer, OptimConfig(lr=3e-3))
    rasters = RasterStack.from_rasters([ramp_raster()] * len(ds.scene_ids), ds.scene_ids)
    context = stage.make_context(rasters=rasters)
    batch = next(loader)
    state = stage.init_state(jax.random.key(0), batch, context)
    return ds, loader, stage, context, batch, state, jax.jit(stage.train_step)


def test_train_step_lowers_the_loss(setup):
    _, _, _, context, batch, state, step = setup
    key = jax.random.key(1)
    losses = []
    for _ in range(30):
        state, metrics = step(state, batch, key, context)
        losses.append(float(metrics["loss"]))
    assert int(state.step) == 30
    assert losses[-1] < 0.6 * losses[0], losses
    for name in ("rec", "commitment", "rec_root", "rec_rot", "rec_pos", "rec_vel", "rec_contact", "perplexity",
                 "usage", "codes_reset", "mpjpe_mm", "grad_norm"):  # fmt: skip
        assert np.isfinite(float(metrics[name])), name
    assert 1.0 <= float(metrics["perplexity"]) <= 32.0 and 0.0 < float(metrics["usage"]) <= 1.0
    assert bool(state.model_state["vq"]["quantizer"]["initialized"])


def test_train_step_is_pure_and_deterministic(setup):
    _, _, _, context, batch, state, step = setup
    a, ma = step(state, batch, jax.random.key(3), context)
    b, mb = step(state, batch, jax.random.key(3), context)
    for x, y in zip(jax.tree.leaves((a.params, a.model_state, ma)), jax.tree.leaves((b.params, b.model_state, mb))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # the input state is untouched (no Python-side state): its codebook is still uninitialised
    assert not bool(state.model_state["vq"]["quantizer"]["initialized"])


def test_cues_are_sampled_at_the_ground_truth_roots(setup):
    ds, loader, stage, context, batch, _, _ = setup
    cue = np.asarray(jax.jit(stage.scene_cue)(batch, context))
    assert cue.shape == (4, 20, 8, 8)
    # reference from the world data: pelvis and heading at frames 0, 3, 7, ... of each window
    frames = token_cue_frames(80, 4)
    raster = ramp_raster()
    for b in range(4):
        seq, start, _ = loader.windows[batch["window"][b]]
        off = ds.sequences[seq].offset + start
        pos = np.asarray(ds.positions[off + frames])  # [n, J, 3]
        heading = R.heading_of(R.quat_to_matrix(np.asarray(ds.rotations[off + frames, 0])))
        want = heightmap_from_raster(raster, pos[:, 0, [0, 2]], heading, 8, 0.6)
        np.testing.assert_allclose(cue[b], want, atol=2e-4)
    # on this ramp the heightmap rises to the body's left (+x) or ahead, depending on its heading
    assert cue.std() > 0.01


def test_eval_step_and_encode_tokens_do_not_change_the_state(setup):
    _, _, stage, context, batch, state, _ = setup
    out = jax.jit(stage.eval_step)(state, batch, context)
    assert out["features"].shape == (4, 80, 268) and out["indices"].shape == (4, 20)
    assert out["positions"].shape == (4, 80, 22, 3)
    np.testing.assert_allclose(
        np.asarray(out["features_raw"]), np.asarray(stage.normalizer.denormalize(np.asarray(out["features"]))),
        rtol=1e-5, atol=1e-5,
    )  # fmt: skip
    tokens = jax.jit(stage.encode_tokens)(state, batch, context)
    np.testing.assert_array_equal(np.asarray(tokens), np.asarray(out["indices"]))
    assert tokens.dtype == jnp.int32
    cue = stage.scene_cue(batch, context)
    dec = jax.jit(stage.decode_tokens)(state, tokens, cue)
    np.testing.assert_allclose(np.asarray(dec), np.asarray(out["features"]), rtol=1e-5, atol=1e-5)


def test_scene_agnostic_and_voxel_stages_build_their_cues(setup):
    ds, _, _, _, batch, _, _ = setup
    a1 = TokenizerStage(TokenizerConfig(**{**TINY, "scene": "none"}), ds.normalizer)
    ctx = a1.make_context()
    assert ctx["rasters"] is None and a1.scene_cue(batch, ctx) is None
    a3 = TokenizerStage(TokenizerConfig(**{**TINY, "scene": "voxel", "voxel_grid": 8, "voxel_layers": 4}),
                        ds.normalizer)  # fmt: skip
    occ = np.zeros((240, 240, 20), bool)  # 0.1 m voxels over x, z in [-12, 12], y in [-0.1, 1.9]
    occ[:, :, :6] = True  # solid up to y = 0.5 m everywhere
    grid = OccupancyGrid(occ, (-11.95, -0.05, -11.95), 0.1)
    ctx3 = a3.make_context(occupancy=OccupancyStack.from_grids([grid] * len(ds.scene_ids), ds.scene_ids))
    cue = np.asarray(a3.scene_cue(batch, ctx3))
    assert cue.shape == (4, 20, 8, 8, 4)  # layers centred at 0.25, 0.75, 1.25, 1.75 m
    np.testing.assert_array_equal(cue[..., 0], 1.0)
    np.testing.assert_array_equal(cue[..., 1:], 0.0)
    with pytest.raises(ValueError, match=r"needs context\['occupancy'\]"):
        a3.make_context()
    with pytest.raises(ValueError, match=r"needs context\['rasters'\]"):
        TokenizerStage(TokenizerConfig(**TINY), ds.normalizer).make_context()


def test_mpjpe_metric_in_millimetres():
    mean, std = jnp.zeros(268), jnp.ones(268)
    target = jnp.zeros((2, 80, 268)).at[..., 1].set(0.9)
    recon = target.at[0, :, 1].add(0.02)  # window 0: every joint 2 cm higher
    mask = jnp.array([True, True])
    assert float(_mpjpe_mm(recon, target, mean, std, mask)) == pytest.approx(10.0, rel=1e-4)
    assert float(_mpjpe_mm(recon, target, mean, std, jnp.array([True, False]))) == pytest.approx(20.0, rel=1e-4)


def test_optimizer_settings():
    tx = OptimConfig(lr=1e-3, clip_norm=1.0).make()
    params = {"w": jnp.zeros(3)}
    with jax.numpy_dtype_promotion("standard"):  # optax mixes weak counters and floats (as TrainState does)
        updates, _ = tx.update({"w": jnp.array([30.0, 40.0, 0.0])}, tx.init(params), params)
    np.testing.assert_allclose(np.asarray(updates["w"]), [-1e-3, -1e-3, 0.0], rtol=1e-3)  # Adam: step of lr
    with pytest.raises(ValueError, match="OptimConfig"):
        OptimConfig(lr=0.0).make()
    assert dataclasses.asdict(OptimConfig())["lr"] == 1e-5  # the paper's learning rate


def test_one_optimiser_config_for_every_stage():
    """The class defaults are the tokenizer's (Adam, constant lr); ``cosine()`` the other stages' (AdamW, warm-up
    then cosine decay); a config saved before the stages shared the class resumes under it."""
    from scemos_jax.training.loop import _implicit

    grads, params = {"w": jnp.array([0.3, -0.4, 0.1])}, {"w": jnp.ones(3)}
    with jax.numpy_dtype_promotion("standard"):
        for cfg, ref in ((OptimConfig(lr=1e-3), optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3))),
                         (OptimConfig(lr=1e-3, clip_norm=0.0, b2=0.99), optax.adam(1e-3, b2=0.99))):  # fmt: skip
            tx, state, ref_state = cfg.make(), cfg.make().init(params), ref.init(params)
            for _ in range(3):  # the tokenizer's optimiser is exactly optax's Adam (checkpoints keep their layout)
                up, state = tx.update(grads, state, params)
                ref_up, ref_state = ref.update(grads, ref_state, params)
                np.testing.assert_array_equal(np.asarray(up["w"]), np.asarray(ref_up["w"]))
            assert jax.tree.structure(state) == jax.tree.structure(ref_state)
    cos = OptimConfig.cosine(lr=1e-3, warmup_steps=10, total_steps=110, final_lr_ratio=0.1)
    lr = cos.schedule()
    assert (cos.b2, cos.weight_decay) == (0.99, 0.01)
    np.testing.assert_allclose([float(lr(jnp.int32(c))) for c in (0, 5, 10, 60, 110, 500)],
                               [0.0, 5e-4, 1e-3, 5.5e-4, 1e-4, 1e-4], rtol=1e-5)  # fmt: skip
    assert OptimConfig().schedule() == 1e-5 and OptimConfig().total_steps == 0
    with pytest.raises(ValueError, match="total_steps"):
        OptimConfig(warmup_steps=10, total_steps=5)
    # resuming a tokenizer run whose saved config predates the shared class (no total_steps / final_lr_ratio)
    assert _implicit("optim.total_steps", "<absent>", 0) and _implicit("optim.final_lr_ratio", "<absent>", 0.01)
    assert not _implicit("optim.total_steps", "<absent>", 500) and not _implicit("model.width", "<absent>", 0)
