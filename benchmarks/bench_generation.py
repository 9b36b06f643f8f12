"""End-to-end generation latency for 80 frames at the paper's model sizes, per stage (CPU or GPU).

    .venv/bin/python benchmarks/bench_generation.py [--repeats 3] [--segments 1] [--candidates 1] [--variants all]

Stages: BEV render (Mitsuba), frozen encoders (image + text, ONNX Runtime), planning (8 layers x 512, 20
tokens, classifier-free guidance, KV cache), causal decoding with a heightmap re-sampled per token (tokenizer
width 512, K = 1024 x 512), trajectory refinement. Weights are random (latency does not depend on them); the
first call compiles and is not counted. The paper reports ~8 s per 80 frames on a V100; the target here is 0.35 s
on 2 CPU cores. ``--candidates 8`` times the best of 8 plans per segment (``scemos generate --candidates 8``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import jax
import numpy as np


def build(tmp: Path, scene_stem: str = "patch"):
    from scemos_jax import motion
    from scemos_jax.features.encoders import make_image_encoder, make_text_encoder
    from scemos_jax.generation import Generator
    from scemos_jax.models.planner import PlannerConfig
    from scemos_jax.models.refiner import RefinerConfig
    from scemos_jax.models.tokenizer import TokenizerConfig
    from scemos_jax.scene.raster import RasterStack, compute_height_raster
    from scemos_jax.synth.rooms import generate_room
    from scemos_jax.training.planner_stage import PlannerStage, random_planner_batch
    from scemos_jax.training.refiner_stage import RefinerStage, refiner_context
    from scemos_jax.training.tokenizer_stage import TokenizerStage

    room = generate_room(3, "bench_room")
    ply, _ = room.save(tmp)
    image_enc, text_enc = make_image_encoder(None), make_text_encoder(None)
    norm = motion.Normalizer(np.zeros(motion.FEATURE_DIM, np.float32), np.full(motion.FEATURE_DIM, 0.05, np.float32))
    key = jax.random.key(0)

    tok = TokenizerStage(TokenizerConfig(scene_stem=scene_stem), norm)  # paper size: width 512, K = 1024 x 512
    stack = RasterStack.from_rasters([compute_height_raster(room.mesh, 0.02)], ["bench_room"])
    ctx = tok.make_context(rasters=stack)
    batch = {"features": np.zeros((1, 80, motion.FEATURE_DIM), np.float32), "start": np.zeros((1, 3), np.float32),
             "scene": np.zeros((1,), np.int32), "mask": np.ones((1,), bool)}  # fmt: skip
    tok_state = tok.init_state(key, batch, ctx)
    tok.encoder_ids = {"scene": {"kind": "heightmap", "cell": 0.02}}

    pcfg = PlannerConfig(text_dim=text_enc.feature_dim, image_dim=image_enc.feature_dim + 4)  # 8 x 8 x 512
    plan = PlannerStage(pcfg)
    plan_state = plan.init_state(key, random_planner_batch(pcfg, 1, text_len=32))
    plan.encoder_ids = {"text": text_enc.id, "image": {"encoder": image_enc.id, "render_opts": {}}}

    ref = RefinerStage(RefinerConfig())
    ref_state = ref.init_state(key, {"features": batch["features"]}, refiner_context(norm))
    gen = Generator((tok, tok_state), (plan, plan_state), (ref, ref_state), image_encoder=image_enc,
                    text_encoder=text_enc)  # fmt: skip
    params = {
        "tokenizer": sum(x.size for x in jax.tree.leaves(tok_state.params)),
        "planner": sum(x.size for x in jax.tree.leaves(plan_state.params)),
        "refiner": sum(x.size for x in jax.tree.leaves(ref_state.params)),
    }
    return gen, ply, room.meta, params


def _end_to_end(gen, ply, start, segments, repeats, candidates=1):
    """(first call seconds, best total seconds, that run's per-stage timings)."""
    kw = dict(start=start, segments=segments, candidates=candidates)
    t = time.perf_counter()
    gen.generate(ply, "walk to the chair and sit down", **kw)
    first = time.perf_counter() - t
    runs = []
    for r in range(repeats):
        t = time.perf_counter()
        result, _ = gen.generate(ply, "walk to the chair and sit down", seed=r, **kw)
        runs.append((time.perf_counter() - t, result.timings))
    total, timings = min(runs, key=lambda r: r[0])
    return first, total, timings


# (label, the tokenizer's scene stem, streaming decode): the first row is how generation ran before the streaming
# decoder and the patch stem existed
VARIANTS = (("conv stem, re-decoding (before)", "conv", False), ("patch stem, re-decoding", "patch", False),
            ("patch stem, streaming (now)", "patch", True))  # fmt: skip


def main() -> None:
    import os

    from scemos_jax.generation import make_causal_decoder

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--segments", type=int, default=1)
    ap.add_argument("--candidates", type=int, default=1, help="plans per segment (the best kept), as in generate")
    ap.add_argument("--variants", default="all", help="'now' times the last variant only")
    args = ap.parse_args()
    print(f"device: {jax.devices()[0].platform} x{jax.device_count()}; load average before: {os.getloadavg()[0]:.2f}")
    frames = 80 * args.segments
    results = {}
    for label, stem, streaming in VARIANTS if args.variants == "all" else VARIANTS[-1:]:
        with tempfile.TemporaryDirectory() as tmp:
            gen, ply, meta, params = build(Path(tmp), stem)
            gen._decode = make_causal_decoder(gen.tok_stage, streaming=streaming)
            start = ((meta.floor_min[0] + meta.floor_max[0]) / 2, (meta.floor_min[1] + meta.floor_max[1]) / 2, 0.0)
            first, total, timings = _end_to_end(gen, ply, start, args.segments, args.repeats, args.candidates)
        results[label] = total
        stages = ", ".join(f"{k} {v:.3f}" for k, v in timings.items())
        print(f"[{label}] parameters {params}; {args.candidates} plan(s) per segment; first call (compiles) "
              f"{first:.1f} s; {frames} frames end to end "
              f"{total:.3f} s (best of {args.repeats}); per stage (s): {stages}", flush=True)  # fmt: skip
    base = next(iter(results.values()))
    print("end to end, before / each: " + ", ".join(f"{k} {base / v:.2f}x" for k, v in results.items()))
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
