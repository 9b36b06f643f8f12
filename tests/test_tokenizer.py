"""Motion tokenizer: every ablation builds, the decoder is causal per token, A1 ignores the scene, cue points,
losses."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import gait

from scemos_jax import motion
from scemos_jax import rotations as R
from scemos_jax.models.tokenizer import (
    ABLATIONS,
    MotionTokenizer,
    TokenizerConfig,
    decoder_stream_state,
    token_cue_frames,
    token_cue_points,
    tokenizer_loss,
)

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)

TINY = dict(width=32, codebook_size=32, code_dim=16, depth=1, scene_channels=4, scene_dim=8, attn_heads=2)
B = 2


def fast_init(model, *args, seed=0):
    """Variables of ``model`` filled from NumPy (fan-in scaled normals, unit LayerNorm scales, zero biases).

    Same tree as ``model.init``; avoids compiling the threefry-heavy init program (tens of seconds on the
    shared CPU), which the stage tests exercise instead."""
    shapes = jax.eval_shape(lambda: model.init({"params": jax.random.key(0)}, *args))
    rng = np.random.default_rng(seed)

    def fill(path, s):
        name = jax.tree_util.keystr(path)
        if s.dtype == jnp.bool_ or "ema_" in name or "bias" in name:
            return jnp.zeros(s.shape, s.dtype)
        if "scale" in name:
            return jnp.ones(s.shape, s.dtype)
        fan_in = int(np.prod(s.shape[:-1])) if len(s.shape) > 1 else 1
        return jnp.asarray(rng.normal(size=s.shape) / np.sqrt(fan_in), s.dtype)

    return jax.tree_util.tree_map_with_path(fill, shapes)


def cues(cfg, seed=0):
    if cfg.scene == "none":
        return None
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(0, 1, size=(B, cfg.num_tokens, *cfg.cue_shape)), jnp.float32)


def features(cfg, seed=0):
    return jnp.asarray(np.random.default_rng(seed).normal(size=(B, cfg.window, cfg.feature_dim)), jnp.float32)


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_every_ablation_builds_and_runs(name):
    cfg = TokenizerConfig.ablation(name, **TINY)
    model = MotionTokenizer(cfg)
    x, h = features(cfg), cues(cfg)
    variables = fast_init(model, x, h)
    assert set(variables) == {"params", "vq"}
    assert ("scene_encoder" in variables["params"]["decoder"]) == (cfg.scene != "none")

    @jax.jit
    def train_forward(variables, x, h):
        return model.apply(variables, x, h, train=True, rngs={"vq_reset": jax.random.key(1)}, mutable=["vq"])

    (recon, aux), new = train_forward(variables, x, h)
    assert recon.shape == (B, 80, 268) and recon.dtype == jnp.float32
    assert aux["indices"].shape == (B, 20) and aux["z"].shape == (B, 20, 16)
    assert bool(new["vq"]["quantizer"]["initialized"])
    assert np.isfinite(np.asarray(recon)).all()


def test_tokenize_then_decode_indices_is_the_evaluation_forward():
    cfg = TokenizerConfig(**TINY, heightmap_grid=8)
    model = MotionTokenizer(cfg)
    x, h = features(cfg), cues(cfg)
    variables = fast_init(model, x, h)

    @jax.jit
    def run(variables, x, h):
        idx = model.apply(variables, x, method=MotionTokenizer.tokenize)
        dec = model.apply(variables, idx, h, method=MotionTokenizer.decode_indices)
        full, aux = model.apply(variables, x, h)
        return idx, dec, full, aux

    idx, dec, full, aux = run(variables, x, h)
    assert idx.shape == (B, 20) and idx.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(idx), np.asarray(aux["indices"]))
    np.testing.assert_allclose(np.asarray(dec), np.asarray(full), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_streamed_decoding_equals_the_whole_sequence(name):
    """Decoding token by token with the cached convolution states (each token once) gives the frames of the
    whole-sequence decode, for every ablation's decoder; so do uneven chunks (3, 1, 16 tokens)."""
    cfg = TokenizerConfig.ablation(name, **TINY)
    model = MotionTokenizer(cfg)
    x, h = features(cfg), cues(cfg)
    variables = fast_init(model, x, h)
    idx = jnp.asarray(np.random.default_rng(3).integers(0, cfg.codebook_size, (B, cfg.num_tokens)), jnp.int32)
    full = model.apply(variables, idx, h, method=MotionTokenizer.decode_indices)
    step = jax.jit(lambda v, i, c, s: model.apply(v, i, c, s, method=MotionTokenizer.decode_stream))
    fpt = cfg.frames_per_token
    for chunks in ([1] * cfg.num_tokens, [3, 1, 16]):
        states, out, a = decoder_stream_state(cfg, B), [], 0
        for m in chunks:
            cue = None if h is None else h[:, a : a + m]
            frames, states = step(variables, idx[:, a : a + m], cue, states)
            assert frames.shape == (B, m * fpt, cfg.feature_dim)
            out.append(frames)
            a += m
        np.testing.assert_allclose(np.asarray(jnp.concatenate(out, axis=1)), np.asarray(full), atol=2e-5, rtol=1e-5)


def test_ablation_settings_follow_the_paper():
    a2a, a2b, full = (TokenizerConfig.ablation(n) for n in ("A2a", "A2b", "full"))
    assert (full.heightmap_grid, full.heightmap_extent, full.num_tokens) == (32, 0.6, 20)
    assert (full.codebook_size, full.code_dim, full.beta) == (1024, 512, 0.1)
    # A2 varies the radius at a constant cell size
    for c in (a2a, a2b):
        assert 2 * c.heightmap_extent / c.heightmap_grid == pytest.approx(2 * 0.6 / 32)
    assert TokenizerConfig.ablation("A1").scene == "none" and TokenizerConfig.ablation("A3").scene == "voxel"
    assert TokenizerConfig.ablation("A4a").fusion == "film" and TokenizerConfig.ablation("A4b").fusion == "xattn"


@pytest.mark.parametrize(
    ("bad", "message"),
    [({"scene": "mesh"}, "scene must be"), ({"fusion": "sum"}, "fusion must be"), ({"window": 78}, "window 78"),
     ({"heightmap_grid": 24}, "heightmap_grid must be"), ({"w_root": -1.0}, "loss weights")],
)  # fmt: skip
def test_bad_config_raises_naming_the_field(bad, message):
    with pytest.raises(ValueError, match=message):
        TokenizerConfig(**bad)


def test_unknown_ablation_raises():
    with pytest.raises(ValueError, match="unknown tokenizer ablation 'A9'"):
        TokenizerConfig.ablation("A9")


@pytest.mark.parametrize("variant", ["concat", "film", "xattn", "voxel"])
def test_decoder_is_causal_per_token(variant):
    over = {"scene": "voxel", "voxel_grid": 8, "voxel_layers": 4} if variant == "voxel" else {"fusion": variant}
    cfg = TokenizerConfig(**{**TINY, "heightmap_grid": 8, **over})
    model = MotionTokenizer(cfg)
    x, h = features(cfg), cues(cfg)
    variables = fast_init(model, x, h)
    if variant == "film":  # FiLM starts as the identity; give it weights so the heightmap matters here
        film = variables["params"]["decoder"]["film"]
        film["kernel"] = jax.random.normal(jax.random.key(5), film["kernel"].shape) * 0.3
    decode = jax.jit(lambda z, h: model.apply(variables, z, h, method=MotionTokenizer.decode))
    z = jnp.asarray(np.random.default_rng(1).normal(size=(B, 20, 16)), jnp.float32)
    base = np.asarray(decode(z, h))
    for i in (0, 7, 19):
        lo = 4 * i
        h2 = h.at[:, i].add(0.7)
        z2 = z.at[:, i].add(1.5)
        for out in (np.asarray(decode(z, h2)), np.asarray(decode(z2, h))):
            np.testing.assert_array_equal(out[:, :lo], base[:, :lo])  # earlier frames bit-for-bit unchanged
            changed = np.abs(out[:, lo:] - base[:, lo:]).max(axis=-1) > 0  # [B, frames >= 4i]
            assert changed[:, :4].all()  # every frame of token i changed


def test_scene_agnostic_decoder_ignores_the_heightmap():
    cfg = TokenizerConfig.ablation("A1", **TINY)
    model = MotionTokenizer(cfg)
    x = features(cfg)
    variables = fast_init(model, x)
    flat = jax.tree_util.tree_flatten_with_path(variables["params"])[0]
    assert not any("scene" in jax.tree_util.keystr(p) or "film" in jax.tree_util.keystr(p) for p, _ in flat)
    full = dataclasses.replace(cfg, scene="heightmap")
    fwd = jax.jit(model.apply)
    a, _ = fwd(variables, x, cues(full, 0))
    b, _ = fwd(variables, x, cues(full, 1))
    c, _ = fwd(variables, x, None)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(c))


def test_scene_aware_decoder_checks_the_cue_shape():
    cfg = TokenizerConfig(**TINY, heightmap_grid=8)
    model = MotionTokenizer(cfg)
    x = features(cfg)
    variables = fast_init(model, x, cues(cfg))
    with pytest.raises(ValueError, match="expected cues of shape"):
        jax.eval_shape(lambda: model.apply(variables, x, None))
    with pytest.raises(ValueError, match="expected cues of shape"):
        jax.eval_shape(lambda: model.apply(variables, x, jnp.zeros((B, 20, 16, 16))))


def test_bfloat16_compute_keeps_float32_outputs_and_codebook():
    cfg = TokenizerConfig(**TINY, heightmap_grid=8, dtype="bfloat16")
    model = MotionTokenizer(cfg)
    x, h = features(cfg), cues(cfg)
    variables = fast_init(model, x, h)
    (recon, _), new = jax.jit(
        lambda v: model.apply(v, x, h, train=True, rngs={"vq_reset": jax.random.key(1)}, mutable=["vq"])
    )(variables)
    assert recon.dtype == jnp.float32 and new["vq"]["quantizer"]["codebook"].dtype == jnp.float32
    assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(variables["params"]))
    assert np.isfinite(np.asarray(recon)).all()


def test_token_cue_frames():
    np.testing.assert_array_equal(token_cue_frames(80, 4), [0, *range(3, 80, 4)][:20])
    assert token_cue_frames(80, 4)[1] == 3 and token_cue_frames(80, 4)[-1] == 75
    with pytest.raises(ValueError):
        token_cue_frames(78, 4)


def test_token_cue_points_on_a_straight_walk():
    pos, q = gait(81, heading=2.5, start=(1.5, -2.0), speed=1.2, seed=3)
    rot6 = R.quat_to_rot6d(q).astype(np.float32)
    feats, start = motion.encode(pos[1:], rot6[1:], motion.foot_contacts(pos[1:]), prev_positions=pos[0])
    frames = np.array([0, *range(3, 76, 4)])
    want_xz = pos[1:][frames, 0][:, [0, 2]]
    want_h = motion.heading_of_rot6d(rot6[1:][frames, 0])
    # numpy, and jax through the normalise -> denormalise round trip the training step does
    norm = motion.Normalizer(feats.mean(0), np.maximum(feats.std(0), 1e-3))
    for f, s in ((feats[None], start[None]), (jnp.asarray(norm.denormalize(norm.normalize(feats)))[None],
                                               jnp.asarray(start)[None])):  # fmt: skip
        xz, h = token_cue_points(f, s, 4)
        assert xz.shape == (1, 20, 2) and h.shape == (1, 20)
        np.testing.assert_allclose(np.asarray(xz[0]), want_xz, atol=2e-4)
        np.testing.assert_allclose(np.cos(np.asarray(h[0]) - want_h), 1.0, atol=1e-8)
        assert np.all(np.abs(np.asarray(h)) <= np.pi + 1e-6)
    # the walk itself: it goes 1.2 m/s along heading 2.5 rad (sin, cos) from its start
    np.testing.assert_allclose(want_xz[-1] - want_xz[0], 1.2 * 75 / 20 * np.array([np.sin(2.5), np.cos(2.5)]),
                               atol=1e-4)  # fmt: skip


def test_tokenizer_loss_parts_by_hand():
    cfg = TokenizerConfig(**TINY, w_contact=3.0)
    rng = np.random.default_rng(0)
    target = jnp.asarray(rng.normal(size=(2, 80, 268)), jnp.float32)
    recon = target.at[..., motion.CONTACT].add(0.5)
    loss, parts = tokenizer_loss(cfg, recon, target, jnp.float32(0.2))
    assert float(parts["rec_contact"]) == pytest.approx(0.125)  # 0.5 * 0.5^2
    assert float(parts["rec_root"]) == 0.0 and float(parts["rec_vel"]) == 0.0
    assert float(parts["rec"]) == pytest.approx(3 * 0.125 / 7)
    assert float(loss) == pytest.approx(3 * 0.125 / 7 + 0.2)
    # beyond |x| = 1 the loss is linear; a masked window does not count
    recon2 = target.at[0, :, motion.ROT].add(3.0)
    _, p2 = tokenizer_loss(cfg, recon2, target, jnp.float32(0.0), mask=jnp.array([False, True]))
    assert float(p2["rec_rot"]) == 0.0
    _, p3 = tokenizer_loss(cfg, recon2, target, jnp.float32(0.0), mask=jnp.array([True, True]))
    assert float(p3["rec_rot"]) == pytest.approx(2.5 / 2)


def test_joint_position_l1_in_metres():
    cfg = TokenizerConfig(**TINY, w_joints_m=1.0)
    mean, std = jnp.zeros(268), jnp.full((268,), 2.0)
    target = jnp.zeros((1, 80, 268)).at[..., 1].set(0.45)  # root height 0.9 m raw
    recon = target.at[..., 1].add(0.05)  # +0.1 m raw (std 2): every joint 0.1 m higher
    _, parts = tokenizer_loss(cfg, recon, target, jnp.float32(0.0), None, mean, std)
    assert float(parts["joints_l1_m"]) == pytest.approx(0.1 / 3, rel=1e-5)  # one of three coordinates
    with pytest.raises(ValueError, match="norm_mean"):
        tokenizer_loss(cfg, recon, target, jnp.float32(0.0))
