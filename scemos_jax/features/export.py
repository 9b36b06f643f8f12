"""Export frozen encoders from local Hugging Face folders to ONNX (optional extra: torch CPU + transformers).

- :func:`export_dinov2`: a ``Dinov2Model`` / ``Dinov2WithRegistersModel`` folder -> ONNX with input
  ``pixel_values`` [B, 3, S, S] (ImageNet-normalised) and output ``last_hidden_state`` [B, 1 + R + N, C]. The
  input size S is fixed at export: the interpolated position embedding for S is computed once in torch and
  baked in (its bicubic interpolation does not export reliably).
- :func:`export_t5`: a T5 (encoder) folder -> ONNX with int64 inputs ``input_ids``, ``attention_mask``
  [B, S] and output ``last_hidden_state`` [B, S, C]; the folder's ``tokenizer.json`` is copied beside the file
  as ``<name>.tokenizer.json``, where :func:`scemos_jax.features.encoders.make_text_encoder` finds it.

Both use the TorchScript exporter (``dynamo=False``, opset 17), check the ONNX outputs against torch on the
same inputs (max abs difference < ``tol``, default 1e-4) and write the file atomically only if they agree. The
files carry ``scemos.*`` metadata (patch size, register tokens, image size) that the encoders read.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import warnings
from pathlib import Path

import numpy as np

from scemos_jax import fileio

log = logging.getLogger(__name__)

OPSET = 17
TOLERANCE = 1e-4


class ExportError(RuntimeError):
    """An export that failed or whose ONNX outputs do not match torch; names the source and target."""


def _imports():
    try:
        import torch
        import transformers
    except ImportError as e:
        raise ExportError(
            f"exporting needs the optional extra 'export' (torch CPU + transformers): pip install "
            f"'scemos_jax[export]' ({e})"
        ) from None
    return torch, transformers


def _check_dir(hf_dir) -> Path:
    hf_dir = Path(hf_dir)
    if not (hf_dir / "config.json").is_file():
        raise ExportError(f"{hf_dir}: not a Hugging Face model folder (no config.json)")
    return hf_dir


@contextlib.contextmanager
def _quiet_export(torch):
    """Tracing a Hugging Face model prints many TracerWarnings about shape checks that are constant at a fixed
    input size (which is what is exported); the numeric check afterwards is what guards the result."""
    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.onnx.*")
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
        warnings.filterwarnings("ignore", message=".*aten::index.*")
        yield


def _add_metadata(path: Path, meta: dict[str, str]) -> None:
    import onnx

    model = onnx.load(str(path))
    for k, v in meta.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=str(v)))
    onnx.save(model, str(path))


def _compare(path: Path, feeds: dict[str, np.ndarray], reference: np.ndarray, tol: float, src: Path) -> float:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (out,) = sess.run(["last_hidden_state"], feeds)
    if out.shape != reference.shape:
        raise ExportError(f"{src}: ONNX output shape {out.shape} differs from torch's {reference.shape}")
    diff = float(np.abs(out - reference).max())
    if not diff < tol:
        raise ExportError(f"{src}: ONNX output differs from torch by {diff:.3g} (tolerance {tol:g}); not written")
    return diff


def export_dinov2(hf_dir, out, image_size: int = 98, *, tol: float = TOLERANCE, seed: int = 0) -> Path:
    """Exports a local DINOv2 folder to ``out`` (.onnx) at a fixed ``image_size`` (pixels, a multiple of the
    patch size). Returns ``out``; raises :class:`ExportError` if ONNX and torch disagree."""
    torch, transformers = _imports()
    hf_dir, out = _check_dir(hf_dir), Path(out)
    config = transformers.AutoConfig.from_pretrained(hf_dir)
    if config.model_type not in ("dinov2", "dinov2_with_registers"):
        raise ExportError(f"{hf_dir}: model_type is {config.model_type!r}, expected dinov2 or dinov2_with_registers")
    model = transformers.AutoModel.from_pretrained(hf_dir).eval()
    patch = int(config.patch_size)
    if image_size % patch:
        raise ExportError(f"{hf_dir}: image_size {image_size} is not a multiple of the patch size {patch}")
    registers = int(getattr(config, "num_register_tokens", 0) or 0)
    x = torch.from_numpy(np.random.default_rng(seed).standard_normal((2, 3, image_size, image_size)).astype(np.float32))
    with torch.no_grad():
        reference = model(pixel_values=x).last_hidden_state.numpy()
        emb = model.embeddings
        n = (image_size // patch) ** 2
        baked = emb.interpolate_pos_encoding(torch.zeros(1, 1 + n, config.hidden_size), image_size, image_size)
        baked = baked.detach().clone()

    # The instance attribute shadows the method: the traced graph sees a constant position embedding.
    emb.interpolate_pos_encoding = lambda embeddings, height, width: baked.to(embeddings.dtype)

    class Wrapper(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, pixel_values):
            return self.m(pixel_values=pixel_values).last_hidden_state

    wrapper = Wrapper(model).eval()  # .eval() on the wrapper itself, or dropout stays on in the export
    with fileio.atomic_path(out, ".onnx") as tmp:
        with _quiet_export(torch):
            torch.onnx.export(
                wrapper, (x,), str(tmp), input_names=["pixel_values"], output_names=["last_hidden_state"],
                dynamic_axes={"pixel_values": {0: "batch"}, "last_hidden_state": {0: "batch"}},
                opset_version=OPSET, dynamo=False,
            )  # fmt: skip
        _add_metadata(tmp, {
            "scemos.kind": "dinov2", "scemos.name": f"dinov2-{hf_dir.name}", "scemos.patch_size": patch,
            "scemos.num_register_tokens": registers, "scemos.image_size": image_size, "scemos.normalize": "imagenet",
        })  # fmt: skip
        diff = _compare(tmp, {"pixel_values": x.numpy()}, reference, tol, hf_dir)
    log.info("exported %s -> %s (max |onnx - torch| = %.2g)", hf_dir, out, diff)
    return out


def export_t5(hf_dir, out, max_length: int = 32, *, tol: float = TOLERANCE, seed: int = 0) -> Path:
    """Exports the encoder of a local T5 folder to ``out`` (.onnx) and copies its ``tokenizer.json`` to
    ``<out without .onnx>.tokenizer.json``. Sequence length stays dynamic; ``max_length`` is the length checked
    and recorded. Raises :class:`ExportError` if ONNX and torch disagree."""
    torch, transformers = _imports()
    hf_dir, out = _check_dir(hf_dir), Path(out)
    config = transformers.AutoConfig.from_pretrained(hf_dir)
    if config.model_type not in ("t5", "mt5", "umt5"):
        raise ExportError(f"{hf_dir}: model_type is {config.model_type!r}, expected a T5 model")
    model = transformers.T5EncoderModel.from_pretrained(hf_dir, attn_implementation="eager").eval()
    rng = np.random.default_rng(seed)
    ids = torch.from_numpy(rng.integers(0, config.vocab_size, (2, max_length)).astype(np.int64))
    mask = torch.ones_like(ids)
    mask[1, max_length // 2 :] = 0  # one padded row, so the mask path is part of the check
    with torch.no_grad():
        reference = model(input_ids=ids, attention_mask=mask).last_hidden_state.numpy()

    class Wrapper(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, input_ids, attention_mask):
            return self.m(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state

    wrapper = Wrapper(model).eval()
    tok_src = hf_dir / "tokenizer.json"
    tok_out = out.with_suffix(".tokenizer.json")
    with fileio.atomic_path(out, ".onnx") as tmp:
        with _quiet_export(torch):
            torch.onnx.export(
                wrapper, (ids, mask), str(tmp), input_names=["input_ids", "attention_mask"],
                output_names=["last_hidden_state"],
                dynamic_axes={
                    "input_ids": {0: "batch", 1: "sequence"}, "attention_mask": {0: "batch", 1: "sequence"},
                    "last_hidden_state": {0: "batch", 1: "sequence"},
                },
                opset_version=OPSET, dynamo=False,
            )  # fmt: skip
        _add_metadata(tmp, {"scemos.kind": "t5", "scemos.name": f"t5-{hf_dir.name}", "scemos.max_length": max_length})
        diff = _compare(tmp, {"input_ids": ids.numpy(), "attention_mask": mask.numpy()}, reference, tol, hf_dir)
        if tok_src.is_file():
            with fileio.atomic_path(tok_out, ".json") as tok_tmp:
                shutil.copyfile(tok_src, tok_tmp)
        else:
            log.warning("%s has no tokenizer.json; pass one to make_text_encoder(%s, tokenizer=...)", hf_dir, out)
    log.info("exported %s -> %s (max |onnx - torch| = %.2g)", hf_dir, out, diff)
    return out


def export_main(kind: str, src: str | os.PathLike, out: str | os.PathLike, **opts) -> Path:
    """CLI entry: ``kind`` "dinov2" (opts: image_size, tol) or "t5" (opts: max_length, tol)."""
    if kind == "dinov2":
        return export_dinov2(src, out, **opts)
    if kind == "t5":
        return export_t5(src, out, **opts)
    raise ValueError(f"unknown export kind {kind!r}; expected 'dinov2' or 't5'")
