"""Tokenizer training speed: jitted train steps per second (heightmap sampling inside the step included).

    .venv/bin/python benchmarks/bench_tokenizer.py [--sizes paper,cpu,tiny] [--variants A1,full,full:conv] [--steps N]

Sizes are those of ``experiments/tokenizer/common.py``: ``paper`` (K = 1024 codes of dim 512, width 512,
80 frames, batch 128), ``cpu`` (the README experiment: width 128, K = 256, batch 16) and ``tiny``. The batch is
random normalised features with start poses inside a stack of 24 synthetic 8 x 6 m height rasters (2 cm cells,
the size of the synthetic world's rooms), so the heightmap gathers touch realistic amounts of memory. The step is
jitted once with state donation (as the training loop does) and XLA's cost analysis of the compiled step gives
its floating-point operations; the compilation is timed separately, then
``--steps`` calls (default: 3 for paper, 20 otherwise) are timed after one warm-up call. ``VARIANT:STEM``
picks the scene encoder's stem (``patch``, the default, or ``conv``, the first design); every variant is timed
in the same run and each one's step time is printed as a ratio to the first variant's (A1 by default).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root, for experiments/

from experiments.tokenizer.common import experiment_config
from scemos_jax import motion
from scemos_jax.scene.raster import HeightRaster, RasterStack
from scemos_jax.training.tokenizer_run import optim_config, tokenizer_config
from scemos_jax.training.tokenizer_stage import TokenizerStage


def synthetic_inputs(cfg, batch_size: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    rasters = []
    for _ in range(24):
        h = np.zeros((300, 400), np.float32)
        for _ in range(6):  # a few boxes (furniture) on the floor
            r, c = rng.integers(0, 260), rng.integers(0, 360)
            h[r : r + 40, c : c + 40] = rng.uniform(0.2, 0.9)
        rasters.append(HeightRaster(h, (-4.0, -3.0), 0.02, outside=2.5))
    stack = RasterStack.from_rasters(rasters)
    norm = motion.Normalizer(
        np.zeros(motion.FEATURE_DIM, np.float32), np.full(motion.FEATURE_DIM, 0.05, np.float32)
    )  # small std: random features decode to short root paths that stay inside the rooms
    batch = {
        "features": rng.standard_normal((batch_size, cfg.window, cfg.feature_dim)).astype(np.float32),
        "start": np.stack(
            [rng.uniform(-3, 3, batch_size), rng.uniform(-2, 2, batch_size), rng.uniform(-3, 3, batch_size)], -1
        ).astype(np.float32),
        "scene": rng.integers(0, 24, batch_size).astype(np.int32),
        "mask": np.ones(batch_size, bool),
    }
    return stack, norm, batch


def bench(size: str, variant: str, steps: int) -> dict:
    variant, _, stem = variant.partition(":")
    config = experiment_config(variant, size)
    if stem:
        config.model.scene_stem = stem
    cfg, optim = tokenizer_config(config), optim_config(config)
    bs = config.train.batch_size
    stack, norm, batch = synthetic_inputs(cfg, bs)
    stage = TokenizerStage(cfg, norm, optim)
    context = stage.make_context(rasters=stack if cfg.scene == "heightmap" else None)
    if cfg.scene == "voxel":
        raise SystemExit("bench_tokenizer: the voxel variant needs occupancy grids; bench a heightmap variant")
    batch = jax.device_put(batch)
    state = jax.jit(stage.init_state)(jax.random.key(0), batch, context)
    key = jax.random.key(1)
    t = time.perf_counter()
    step = jax.jit(stage.train_step, donate_argnums=0).lower(state, batch, key, context).compile()
    compile_s = time.perf_counter() - t
    cost = step.cost_analysis()  # XLA's own count of the compiled step's work
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    state, m = step(state, batch, key, context)
    jax.block_until_ready(m)
    state, m = step(state, batch, key, context)  # warm-up
    jax.block_until_ready(m)
    t = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, batch, key, context)
    jax.block_until_ready((state, m))
    dt = time.perf_counter() - t
    params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.params))
    return {
        "size": size, "variant": variant + (f":{stem}" if stem else ""), "batch": bs, "width": cfg.width,
        "gflops": float(cost.get("flops", float("nan"))) / 1e9, "codes": cfg.codebook_size,
        "code_dim": cfg.code_dim, "params": params, "compile_s": compile_s, "steps": steps,
        "steps_per_s": steps / dt, "windows_per_s": steps * bs / dt, "loss": float(m["loss"]),
    }  # fmt: skip


def main() -> None:
    import os

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="paper,cpu,tiny")
    ap.add_argument("--variants", default="A1,full,full:conv", help="A1, full (ours), A2a, A2b, A4a, A4b [:STEM]")
    ap.add_argument("--steps", type=int, default=None)
    args = ap.parse_args()
    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), {jax.device_count()} device(s), jax {jax.__version__}; "
          f"load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    for size in args.sizes.split(","):
        steps = args.steps or (3 if size == "paper" else 20)
        base = None
        for variant in args.variants.split(","):
            r = bench(size, variant, steps)
            step_s = 1.0 / r["steps_per_s"]
            base = base or step_s
            print(
                f"{r['size']:>6} {r['variant']}: batch {r['batch']}, width {r['width']}, K={r['codes']} x "
                f"{r['code_dim']}, {r['params'] / 1e6:.2f} M params, {r['gflops']:.3g} GFLOP/step (XLA) | compile "
                f"{r['compile_s']:.1f} s | {step_s:.3f} "
                f"s/step ({r['windows_per_s']:.0f} windows/s, {r['steps']} steps timed) | {step_s / base:.2f} x the "
                f"first variant", flush=True,
            )  # fmt: skip
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
