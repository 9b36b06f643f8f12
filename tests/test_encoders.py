"""Frozen ONNX encoders: the real offline text model, the built-in image stand-in, user ONNX files, errors."""

import logging

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from scemos_jax.features.encoders import (
    BUILTIN_IMAGE_NAME,
    IMAGENET_MEAN,
    IMAGENET_STD,
    EncoderError,
    ImageEncoder,
    TextEncoder,
    adaptive_avg_pool,
    builtin_image_model,
    default_text_model,
    make_image_encoder,
    make_text_encoder,
)


@pytest.fixture(scope="module")
def text_encoder():
    return make_text_encoder(None)


@pytest.fixture(scope="module")
def image_encoder():
    return make_image_encoder("builtin-patchstats")


def _cos(a, b):
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


# -------------------------------------------------------------------------------------------------- text


def test_default_text_encoder_is_semantic(text_encoder):
    f = text_encoder.encode(["walk to the sofa", "go to the couch", "the stock market fell sharply today"])
    same, other = _cos(f.pooled[0], f.pooled[1]), _cos(f.pooled[0], f.pooled[2])
    assert same > 0.6 and other < 0.2 and same - other > 0.5


def test_text_features_layout(text_encoder):
    texts = ["sit down", "walk slowly to the chair and then sit down on it carefully", "turn left"]
    f = text_encoder.encode(texts)
    assert text_encoder.feature_dim == 384 and text_encoder.max_length == 32
    assert f.tokens.shape == (3, 32, 384) and f.tokens.dtype == np.float32
    assert f.mask.shape == (3, 32) and f.mask.dtype == bool
    assert f.mask.sum(axis=1).tolist() == [4, 14, 4]  # [CLS] words [SEP]
    assert all(m[: m.sum()].all() for m in f.mask)  # real tokens first, then padding
    w = f.mask[..., None]
    np.testing.assert_allclose(f.pooled, (f.tokens * w).sum(1) / w.sum(1), rtol=1e-5, atol=1e-6)
    # A text's features do not depend on what else is in the batch (fixed length, masked attention).
    alone = text_encoder.encode(["turn left"])
    np.testing.assert_allclose(alone.pooled[0], f.pooled[2], atol=1e-5)
    np.testing.assert_allclose(alone.tokens[0, :4], f.tokens[2, :4], atol=1e-5)
    assert text_encoder.encode([]).tokens.shape == (0, 32, 384)


def test_long_texts_are_truncated_to_the_length():
    enc = make_text_encoder(None, max_length=8)
    f = enc.encode(["walk " * 40])
    assert f.tokens.shape == (1, 8, 384) and f.mask.all()
    assert enc.id != make_text_encoder(None).id and "-S8-" in enc.id


def test_text_id_names_model_tokenizer_and_length(text_encoder):
    model, tok = default_text_model()
    assert model.name == "paraphrase-MiniLM-L3-v2.onnx" and tok.name == "bert-base-uncased-vocab.txt"
    assert text_encoder.id.startswith("paraphrase-minilm-l3-v2-" + text_encoder.sha256[:12])
    assert text_encoder.id.endswith("-S32-meanpool") and text_encoder.tokenizer_sha256[:8] in text_encoder.id
    assert text_encoder.vocab_size == text_encoder.embedding_rows == 30522


def test_tokenizer_vocabulary_mismatch_is_refused(tmp_path):
    from tokenizers import Tokenizer, models, pre_tokenizers

    tok = Tokenizer(models.WordLevel({"[PAD]": 0, "[UNK]": 1, "walk": 2}, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.save(str(tmp_path / "tiny.json"))
    model, _ = default_text_model()
    with pytest.raises(EncoderError, match=r"tokenizer has 3 tokens but .* embeds 30522") as e:
        make_text_encoder(model, tokenizer=tmp_path / "tiny.json")
    assert str(tmp_path / "tiny.json") in str(e.value)
    assert make_text_encoder(model, tokenizer=tmp_path / "tiny.json", check_vocab=False).feature_dim == 384


def test_text_file_errors(tmp_path, text_encoder):
    model, tok = default_text_model()
    with pytest.raises(EncoderError, match="ONNX model file not found"):
        TextEncoder(tmp_path / "none.onnx", tok)
    (tmp_path / "junk.onnx").write_bytes(b"definitely not protobuf")
    with pytest.raises(EncoderError, match="not a loadable ONNX model") as e:
        TextEncoder(tmp_path / "junk.onnx", tok)
    assert str(tmp_path / "junk.onnx") in str(e.value)
    with pytest.raises(EncoderError, match="tokenizer file not found"):
        TextEncoder(model, tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(EncoderError, match=r"not a readable tokenizer\.json"):
        TextEncoder(model, tmp_path / "bad.json")
    image_model = tmp_path / "image.onnx"
    image_model.write_bytes(builtin_image_model())
    with pytest.raises(EncoderError, match="input 'input_ids'"):
        TextEncoder(image_model, tok)
    with pytest.raises(EncoderError, match="no tokenizer given and none found"):
        make_text_encoder(image_model)
    with pytest.raises(TypeError):
        text_encoder.encode("one string")


# ------------------------------------------------------------------------------------------------ images


def test_builtin_image_encoder_warns_and_is_deterministic(caplog, image_encoder):
    with caplog.at_level(logging.WARNING, logger="scemos_jax.features.encoders"):
        enc = make_image_encoder("builtin-patchstats")
    assert "stand-in" in caplog.text
    assert enc.id == image_encoder.id and enc.id.startswith(BUILTIN_IMAGE_NAME + "-")
    assert enc.feature_dim == 64
    imgs = np.random.default_rng(0).integers(0, 256, (5, 224, 224, 3), dtype=np.uint8)
    a = enc.encode(imgs)
    assert a.shape == (5, 49, 64) and a.dtype == np.float32 and np.isfinite(a).all()
    np.testing.assert_array_equal(a, image_encoder.encode(imgs))
    np.testing.assert_array_equal(a[3], enc.encode(imgs[3])[0])  # batch-independent
    assert builtin_image_model() == builtin_image_model.__wrapped__()  # the graph itself is deterministic
    assert make_image_encoder("builtin-patchstats", dim=32).feature_dim == 32


def test_builtin_statistics_values(image_encoder):
    # A uniform image: every patch has mean = the colour, std = 0, no edges (standardised fixed constants).
    img = np.zeros((1, 98, 98, 3), np.uint8)
    img[..., :] = (255, 51, 0)
    f = image_encoder.encode(img)[0]
    c = np.array([1.0, 0.2, 0.0])
    np.testing.assert_allclose(f[:, 0:3], np.tile((c - 0.45) / 0.25, (49, 1)), atol=1e-4)
    np.testing.assert_allclose(f[:, 3:6], (1e-4 - 0.12) / 0.1, atol=1e-3)
    np.testing.assert_allclose(f[:, 6:12], (0.0 - 0.05) / 0.08, atol=1e-4)
    np.testing.assert_allclose(f[:, 12:24], np.tile(np.repeat((c - 0.45) / 0.25, 4), (49, 1)), atol=1e-4)


def test_builtin_tokens_are_row_major_patches(image_encoder):
    img = np.full((1, 224, 224, 3), 128, np.uint8)
    img[0, :32, 192:] = (255, 0, 0)  # top-right patch of the 7x7 grid (32 px = one patch at 224)
    img[0, 96:128, :, :] = (0, 0, 255)  # the middle row of patches turns blue
    f = image_encoder.encode(img)[0].reshape(7, 7, 64)
    red, blue = f[..., 0], f[..., 2]
    assert np.argmax(red.ravel()) == 6  # row 0, column 6
    assert np.all(blue[3] > blue[2].max() + 1.0)
    # Vertical stripes: strong horizontal gradients, none vertical.
    stripes = np.zeros((1, 98, 98, 3), np.uint8)
    stripes[0, :, (np.arange(98) % 4) < 2] = 255  # 2 px wide (1 px stripes cancel in a Sobel)
    g = image_encoder.encode(stripes)[0]
    assert np.all(g[:, 6] > g[:, 7] + 2.0)  # |Sobel x| (red) >> |Sobel y| (red)


def test_images_must_be_uint8_rgb(image_encoder):
    with pytest.raises(ValueError, match="uint8"):
        image_encoder.encode(np.zeros((1, 32, 32, 3), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        image_encoder.encode(np.zeros((1, 32, 32), np.uint8))


def _dino_like(path, size=112, patch=14, registers=0, extra_tokens=0):
    """A hand-made ONNX "ViT": tokens = [CLS, registers, per-patch channel means], C = 3."""
    n = size // patch
    inits = [
        numpy_helper.from_array(np.array([-1, 3, n * n], np.int64), "shape"),
        numpy_helper.from_array(np.zeros((1, 1 + registers + extra_tokens, 3), np.float32), "prefix"),
        numpy_helper.from_array(np.zeros((1, 1, 1), np.float32), "zero"),
    ]
    nodes = [
        helper.make_node(
            "AveragePool", ["pixel_values"], ["pooled"], kernel_shape=[patch, patch], strides=[patch, patch]
        ),
        helper.make_node("Reshape", ["pooled", "shape"], ["flat"]),
        helper.make_node("Transpose", ["flat"], ["patches"], perm=[0, 2, 1]),
        helper.make_node("ReduceMean", ["patches"], ["m"], axes=[1, 2], keepdims=1),  # [B, 1, 1]
        helper.make_node("Mul", ["m", "zero"], ["b0"]),
        helper.make_node("Add", ["prefix", "b0"], ["prefix_b"]),  # broadcast the prefix over the batch
        helper.make_node("Concat", ["prefix_b", "patches"], ["last_hidden_state"], axis=1),
    ]
    graph = helper.make_graph(
        nodes, "vit", [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["b", 3, size, size])],
        [helper.make_tensor_value_info("last_hidden_state", TensorProto.FLOAT, None)], initializer=inits,
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def test_user_onnx_prefix_skipping_and_pooling(tmp_path):
    path = _dino_like(tmp_path / "vit.onnx", size=112, registers=4)
    enc = ImageEncoder(path, num_register_tokens=4)
    assert (enc.image_size, enc.prefix_tokens, enc.grid, enc.feature_dim) == (112, 5, 8, 3)
    imgs = np.random.default_rng(1).integers(0, 256, (2, 112, 112, 3), dtype=np.uint8)
    x = (imgs / 255.0 - np.asarray(IMAGENET_MEAN)) / np.asarray(IMAGENET_STD)
    patch_means = x.reshape(2, 8, 14, 8, 14, 3).mean(axis=(2, 4)).reshape(2, 64, 3)
    np.testing.assert_allclose(enc.encode(imgs), adaptive_avg_pool(patch_means, 8, 8), atol=1e-5)
    assert enc.id.startswith("vit-") and "-112px-imagenet-p14-pre5-" in enc.id


def test_user_onnx_errors_name_the_file(tmp_path):
    path = _dino_like(tmp_path / "vit.onnx", size=98, registers=4)
    with pytest.raises(EncoderError, match="has 54 tokens; expected 50") as e:
        ImageEncoder(path)  # 4 register tokens not declared
    assert str(path) in str(e.value)
    with pytest.raises(EncoderError, match="fixed at 98 px"):
        ImageEncoder(path, image_size=112, num_register_tokens=4)
    with pytest.raises(EncoderError, match="ONNX model file not found"):
        make_image_encoder(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x00\x01 not onnx")
    with pytest.raises(EncoderError, match="not a loadable ONNX model"):
        make_image_encoder(tmp_path / "junk.onnx")
    model, _ = default_text_model()
    with pytest.raises(EncoderError, match="expected one float32 image input"):
        ImageEncoder(model)


def test_adaptive_pool_bins():
    t = np.arange(2 * 14 * 14 * 1, dtype=np.float32).reshape(2, 196, 1)
    p = adaptive_avg_pool(t, 14, 14)
    np.testing.assert_allclose(p[:, :, 0], t.reshape(2, 7, 2, 7, 2).mean(axis=(2, 4)).reshape(2, 49))
    same = np.ones((1, 49, 4), np.float32)
    assert adaptive_avg_pool(same, 7, 7) is same


def test_the_default_image_encoder_is_dinov2():
    pytest.importorskip("onnx")
    enc = make_image_encoder(None)
    assert enc.id.startswith("dinov2-vits14-imgfocus-") and enc.feature_dim == 384


def test_fine_grid_follows_the_7x7_patches(tmp_path):
    """``fine_grid``: every row holds the 7 x 7 pooled patches (as without it), then the model's patches pooled
    to the fine grid (the patches themselves at the model's own grid); the id and ``+g<N>`` names say so."""
    path = _dino_like(tmp_path / "vit.onnx", size=224, registers=0)
    coarse, fine = ImageEncoder(path), ImageEncoder(path, fine_grid=16)
    assert (coarse.num_patches, fine.num_patches) == (49, 49 + 256)
    assert fine.id == coarse.id + "+16" and coarse.id.endswith("-g7")
    imgs = np.random.default_rng(2).integers(0, 256, (3, 224, 224, 3), dtype=np.uint8)
    x = (imgs / 255.0 - np.asarray(IMAGENET_MEAN)) / np.asarray(IMAGENET_STD)
    patches = x.reshape(3, 16, 14, 16, 14, 3).mean(axis=(2, 4)).reshape(3, 256, 3)
    out = fine.encode(imgs)
    assert out.shape == (3, 305, 3)
    np.testing.assert_array_equal(out[:, :49], coarse.encode(imgs))
    np.testing.assert_allclose(out[:, 49:], patches, atol=1e-5)
    np.testing.assert_allclose(ImageEncoder(path, fine_grid=8).encode(imgs)[:, 49:],
                               adaptive_avg_pool(patches, 16, 16, 8), atol=1e-5)  # fmt: skip
    assert make_image_encoder(f"{path}+g16").id == fine.id
    for bad in (7, 17):
        with pytest.raises(EncoderError, match=f"fine_grid={bad} must be finer than 7") as e:
            ImageEncoder(path, fine_grid=bad)
        assert str(path) in str(e.value)
    assert coarse.encode(np.zeros((0, 224, 224, 3), np.uint8)).shape == (0, 49, 3)
    assert fine.encode(np.zeros((0, 224, 224, 3), np.uint8)).shape == (0, 305, 3)


def test_a_runs_fine_grid_encoder_is_named_again():
    """Generation rebuilds a shipped encoder from the id a run recorded, fine grid included."""
    from scemos_jax.generation import _named_encoder
    from scemos_jax.training.planner_run import view_patches

    base = "dinov2-vits14-imgfocus-02d8a65f37ff-224px-imagenet-p14-pre1-g7"
    assert (_named_encoder(base), _named_encoder(base + "+16")) == ("dinov2-imgfocus", "dinov2-imgfocus+g16")
    assert _named_encoder("myvit-0123abcd-224px-imagenet-p14-pre1-g7+16") is None  # a user's file: passed
    assert view_patches(49) == {"image_patches": 49, "goal_patches": 0}
    assert view_patches(49 + 256) == {"image_patches": 49, "goal_patches": 256}
