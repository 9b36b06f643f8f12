"""Models: shared layers, the EMA vector quantiser and the geometry-grounded motion tokenizer."""

from scemos_jax.models.quantizer import VectorQuantizer
from scemos_jax.models.tokenizer import (
    ABLATIONS,
    MotionTokenizer,
    TokenizerConfig,
    sample_scene_cue,
    token_cue_frames,
    token_cue_points,
    tokenizer_loss,
)

__all__ = [
    "ABLATIONS",
    "MotionTokenizer",
    "TokenizerConfig",
    "VectorQuantizer",
    "sample_scene_cue",
    "token_cue_frames",
    "token_cue_points",
    "tokenizer_loss",
]
