"""ONNX export of DINOv2 / T5 encoders (optional extra): tiny random models, exported, loaded through the
encoders and compared with torch."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from scemos_jax.features.encoders import ImageEncoder, adaptive_avg_pool, make_text_encoder  # noqa: E402
from scemos_jax.features.export import ExportError, export_dinov2, export_main, export_t5  # noqa: E402


def _dinov2_dir(tmp_path, registers=0):
    torch.manual_seed(0)
    common = dict(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, patch_size=14,
        image_size=56,  # native 4x4 positions: every export below interpolates them
    )  # fmt: skip
    if registers:
        cfg = transformers.Dinov2WithRegistersConfig(num_register_tokens=registers, **common)
        model = transformers.Dinov2WithRegistersModel(cfg)
    else:
        model = transformers.Dinov2Model(transformers.Dinov2Config(**common))
    d = tmp_path / f"dinov2_r{registers}"
    model.eval().save_pretrained(d)
    return d, model


def _images(n=3, size=120, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


@pytest.mark.parametrize("registers", [0, 2])
def test_dinov2_export_matches_torch(tmp_path, registers):
    src, model = _dinov2_dir(tmp_path, registers)
    out = export_dinov2(src, tmp_path / "dino.onnx", image_size=98)
    enc = ImageEncoder(out)
    assert (enc.patch_size, enc.prefix_tokens, enc.image_size, enc.feature_dim) == (14, 1 + registers, 98, 32)
    images = _images()
    feats = enc.encode(images)
    assert feats.shape == (3, 49, 32) and feats.dtype == np.float32
    with torch.no_grad():
        ref = model(pixel_values=torch.from_numpy(enc.preprocess(images))).last_hidden_state.numpy()
    np.testing.assert_allclose(feats, ref[:, 1 + registers :], atol=1e-4)
    # The id names the file's content: a different export gives a different id.
    assert enc.id.startswith("dinov2-") and enc.sha256[:12] in enc.id


def test_dinov2_larger_input_pools_to_7x7(tmp_path):
    src, model = _dinov2_dir(tmp_path)
    enc = ImageEncoder(export_dinov2(src, tmp_path / "dino112.onnx", image_size=112))  # 8x8 patches
    images = _images(2)
    with torch.no_grad():
        ref = model(pixel_values=torch.from_numpy(enc.preprocess(images))).last_hidden_state.numpy()[:, 1:]
    np.testing.assert_allclose(enc.encode(images), adaptive_avg_pool(ref, 8, 8), atol=1e-4)
    # Adaptive pooling of 8 -> 7: the first bin averages patch rows/columns 0-1.
    np.testing.assert_allclose(
        adaptive_avg_pool(ref, 8, 8)[:, 0], ref.reshape(2, 8, 8, 32)[:, :2, :2].mean(axis=(1, 2)), atol=1e-6
    )


def test_dinov2_export_rejects_bad_size_and_folder(tmp_path):
    src, _ = _dinov2_dir(tmp_path)
    with pytest.raises(ExportError, match="multiple of the patch size"):
        export_dinov2(src, tmp_path / "x.onnx", image_size=100)
    with pytest.raises(ExportError, match=r"no config\.json"):
        export_dinov2(tmp_path / "nowhere", tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists()


def _t5_dir(tmp_path):
    from tokenizers import Tokenizer, models, pre_tokenizers, processors

    words = "walk to the sofa go couch sit on chair table turn left right and then slowly".split()
    vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2, **{w: i + 3 for i, w in enumerate(words)}}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    torch.manual_seed(0)
    cfg = transformers.T5Config(
        vocab_size=len(vocab), d_model=32, d_kv=8, d_ff=64, num_layers=2, num_heads=4, decoder_start_token_id=0,
    )  # fmt: skip
    model = transformers.T5EncoderModel(cfg).eval()
    d = tmp_path / "t5"
    model.save_pretrained(d)
    tok.save(str(d / "tokenizer.json"))
    return d, model, len(vocab)


@pytest.mark.parametrize("length", [12, 7])  # the export's length, and another one (sequence axis is dynamic)
def test_t5_export_matches_torch(tmp_path, length):
    src, model, vocab = _t5_dir(tmp_path)
    out = export_main("t5", src, tmp_path / "t5.onnx", max_length=12)
    assert (tmp_path / "t5.tokenizer.json").is_file()  # copied beside the model, found by the factory
    enc = make_text_encoder(out, max_length=length)
    assert enc.feature_dim == 32 and enc.vocab_size == vocab == enc.embedding_rows
    texts = ["walk to the sofa", "turn left and then walk slowly to the table", "sit"]
    f = enc.encode(texts)
    assert f.tokens.shape == (3, length, 32) and f.mask.shape == (3, length) and f.pooled.shape == (3, 32)
    assert f.mask.sum(axis=1).tolist() == [5, min(10, length), 2]  # words + </s>, truncated to the length
    ids, mask = enc.tokenize(texts)
    with torch.no_grad():
        ref = model(input_ids=torch.from_numpy(ids), attention_mask=torch.from_numpy(mask)).last_hidden_state.numpy()
    np.testing.assert_allclose(f.tokens, ref, atol=1e-4)
    m = mask[..., None].astype(np.float32)
    np.testing.assert_allclose(f.pooled, (ref * m).sum(1) / m.sum(1), atol=1e-4)


def test_t5_tokenizer_mismatch_is_refused(tmp_path):
    from scemos_jax.features.encoders import EncoderError, default_text_model

    src, _, _ = _t5_dir(tmp_path)
    out = export_t5(src, tmp_path / "t5.onnx", max_length=8)
    _, bert_tokenizer = default_text_model()  # 30522 tokens vs the model's 18 rows
    with pytest.raises(EncoderError, match="do not belong together"):
        make_text_encoder(out, tokenizer=bert_tokenizer)
    assert json.loads((tmp_path / "t5.tokenizer.json").read_text())["model"]["type"] == "WordLevel"


def test_export_main_rejects_unknown_kind(tmp_path):
    with pytest.raises(ValueError, match="unknown export kind"):
        export_main("clip", tmp_path, tmp_path / "x.onnx")
