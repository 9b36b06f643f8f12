"""Planner speed: jitted training steps per second and the latency of planning one 80-frame segment.

    .venv/bin/python benchmarks/bench_planner.py [--sizes paper,cpu] [--dtypes float32,bfloat16] [--steps N]

Sizes are those of ``experiments/planner/default.py``: ``paper`` (8 layers x 512, batch 32) and ``cpu`` (its
``demo`` size, 4 layers x 128, the CPU recipe's planner). The vocabulary and inputs are the paper's shapes:
K = 1024 codes, 20 tokens, a prefix of 64 text slots of the default MiniLM text encoder (384-d) and 49 image
patches of the default DINOv2 ViT-S/14 (384-d + 4 pose channels). Random weights and batches (speed does not
depend on them). The training step is jitted with state donation as the training loop does; planning is
:func:`scemos_jax.models.planner.generate` of 20 tokens with classifier-free guidance (cond and uncond stacked:
2 rows), greedy, KV-cached, split into conditioning + prefill (a 1-token plan) and the token steps, which are
set against the memory floor: each step reads all the blocks' weights once, so weight bytes / the measured read
bandwidth bounds a step from below whatever the kernels. The prompt has ``--prompt-tokens`` valid text slots (9:
"walk to the chair and sit down" in MiniLM's tokens) of the 64; planning is timed as it runs now (the text slots
after the prompt's dropped before the prefill) and as it ran before (every slot kept, ``trim_text=False``), and
for 8 candidate plans of one prompt (``--candidates``: the generation loop's best-of-8) with the conditioning and
prefill shared (``repeat=8``) against the prompt repeated 8 times on input (before). Planning keeps the
unconditional branch's prefix between calls (``generate(uncond_cache=)``, as the generation loop does) and is timed
without it too. ``--few-rows 1`` times it with a decoding step's 2-row products as one matrix product each (how
it ran before ``scemos_jax.models.layers.few_row_dot_general``); run it in turns with the default to compare.
Each figure is the best of ``--repeats`` timings after a warm-up call; every configuration runs in the same
process, and the ratios are to the first dtype's.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root, for experiments/

from experiments.planner.default import get_config
from scemos_jax.models import layers
from scemos_jax.models.planner import generate
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.planner_run import planner_config
from scemos_jax.training.planner_stage import PlannerStage, random_planner_batch

SIZE_ARGS = {"paper": "paper", "cpu": "demo"}


def _best(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # warm-up (compiled before)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return min(times)


def _best_in_turns(fns: dict, repeats: int) -> dict:
    """The best time of each of ``fns`` over ``repeats`` rounds that call each once in turn (after a warm-up)."""
    for fn in fns.values():
        jax.block_until_ready(fn())
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(fn())
            times[k].append(time.perf_counter() - t)
    return {k: min(v) for k, v in times.items()}


def bench(size: str, dtype: str, steps: int, repeats: int, prompt_tokens: int = 9, candidates: int = 8) -> dict:
    config = get_config(SIZE_ARGS[size])
    config.model.dtype = dtype
    cfg = planner_config(config, codebook_size=1024, max_tokens=20, text_dim=384, image_dim=388, image_patches=49)
    bs = int(config.train.batch_size)
    stage = PlannerStage(cfg, OptimConfig.cosine(warmup_steps=10, total_steps=1000))
    batch = jax.device_put(random_planner_batch(cfg, bs, text_len=cfg.max_text_tokens))
    state = stage.init_state(jax.random.key(0), batch)
    step = jax.jit(stage.train_step, donate_argnums=0)
    key = jax.random.key(1)
    t = time.perf_counter()
    state, m = step(state, batch, key, None)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t
    holder = [state]

    def train_steps():
        for _ in range(steps):
            holder[0], metrics = step(holder[0], batch, key, None)
        return metrics

    step_s = _best(train_steps, repeats) / steps
    one = random_planner_batch(cfg, 1, text_len=cfg.max_text_tokens, seed=1)
    one["text_mask"] = np.arange(cfg.max_text_tokens)[None] < prompt_tokens
    params = holder[0].params

    null = {}  # the unconditional prefix, kept between calls as the generation loop keeps it

    def plan(n=20, trim=True, rows=1, shared=True, cached=True):
        rep = (lambda a: a) if shared else (lambda a: np.repeat(a, rows, axis=0))
        return generate(stage.model, params, rep(one["text_tokens"]), rep(one["image"]), key,
                        text_mask=rep(one["text_mask"]), num_tokens=n, guidance_scale=2.0, trim_text=trim,
                        repeat=rows if shared else 1, greedy=rows == 1,
                        uncond_cache=null if cached else None).tokens  # fmt: skip

    t = time.perf_counter()
    jax.block_until_ready(plan())
    plan_compile_s = time.perf_counter() - t
    variants = {  # timed in turns, so that a change of load on the shared cores reaches all of them alike
        "plan": plan, "first": lambda: plan(1),  # 1 token: conditioning + prefill
        "uncached": lambda: plan(cached=False), "uncached_first": lambda: plan(1, cached=False),
        "whole": lambda: plan(trim=False, cached=False), "whole_first": lambda: plan(1, False, cached=False),
        "many": lambda: plan(rows=candidates),
        "many_before": lambda: plan(trim=False, rows=candidates, shared=False, cached=False),
    }  # fmt: skip
    best = _best_in_turns(variants, max(repeats, 5))
    plan_s, first_s, whole_s, whole_first_s = best["plan"], best["first"], best["whole"], best["whole_first"]
    many_s, many_before_s = best["many"], best["many_before"]
    # each token step reads every weight of the blocks and the head once (both CFG rows share the read)
    step_bytes = sum(x.nbytes for k, v in params.items() if k.startswith("block") or k in ("head", "ln_f")
                     for x in jax.tree.leaves(v))  # fmt: skip
    return {
        "size": size, "dtype": dtype, "batch": bs, "layers": cfg.num_layers, "width": cfg.width,
        "params": sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params)), "compile_s": compile_s,
        "step_s": step_s, "plan_s": plan_s, "plan_compile_s": plan_compile_s,
        "token_s": (plan_s - first_s) / 19, "prefill_s": first_s, "step_bytes": step_bytes,
        "plan_before_s": whole_s, "prefill_before_s": whole_first_s, "candidates": candidates,
        "plan_uncached_s": best["uncached"], "prefill_uncached_s": best["uncached_first"],
        "candidates_s": many_s, "candidates_before_s": many_before_s,
    }  # fmt: skip


def read_bandwidth(nbytes: int = 512 << 20, repeats: int = 5) -> float:
    """Bytes per second a jitted reduction reads from memory (an array far larger than the caches)."""
    x = jax.numpy.ones((nbytes // 4,), jax.numpy.float32)
    total = jax.jit(jax.numpy.sum)
    return nbytes / _best(lambda: total(x), repeats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="paper,cpu")
    ap.add_argument("--dtypes", default="float32,bfloat16")
    ap.add_argument("--steps", type=int, default=3, help="training steps per timing")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--prompt-tokens", type=int, default=9, help="valid text slots of the planned prompt")
    ap.add_argument("--candidates", type=int, default=8, help="sampled plans of one prompt")
    ap.add_argument("--few-rows", type=int, default=layers.FEW_ROWS,
                    help="products of at most this many rows run row by row (1: never; the baseline)")
    args = ap.parse_args()
    layers.FEW_ROWS = args.few_rows  # before anything is traced
    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), {jax.device_count()} device(s), jax {jax.__version__}; "
          f"load average {os.getloadavg()[0]:.2f}; products of <= {layers.FEW_ROWS} rows row by row")  # fmt: skip
    bw = read_bandwidth()
    print(f"memory read bandwidth (jitted sum over 512 MiB): {bw / 1e9:.1f} GB/s")
    for size in args.sizes.split(","):
        base = None
        for dtype in args.dtypes.split(","):
            r = bench(size, dtype, args.steps, args.repeats, args.prompt_tokens, args.candidates)
            base = base or r
            print(
                f"{r['size']:>6} {r['dtype']}: {r['layers']} layers x {r['width']}, batch {r['batch']}, "
                f"{r['params'] / 1e6:.2f} M params | train {1 / r['step_s']:.2f} steps/s "
                f"({r['batch'] / r['step_s']:.0f} windows/s; compile {r['compile_s']:.1f} s) | plan 20 tokens with "
                f"guidance {r['plan_s'] * 1e3:.1f} ms "
                f"(compile {r['plan_compile_s']:.1f} s) | step {r['step_s'] / base['step_s']:.2f} x, plan "
                f"{r['plan_s'] / base['plan_s']:.2f} x the first dtype", flush=True,
            )  # fmt: skip
            print(f"{'':>6} plan = conditioning + prefill {r['prefill_s'] * 1e3:.1f} ms + 19 tokens x "
                  f"{r['token_s'] * 1e3:.2f} ms; a token step reads {r['step_bytes'] / 1e6:.1f} MB of weights: "
                  f"{r['step_bytes'] / bw * 1e3:.2f} ms at the read bandwidth, so 20 tokens cannot take less "
                  f"than {20 * r['step_bytes'] / bw * 1e3:.0f} ms here", flush=True)  # fmt: skip
            print(f"{'':>6} without the kept unconditional prefix: plan {r['plan_uncached_s'] * 1e3:.1f} ms, prefill "
                  f"{r['prefill_uncached_s'] * 1e3:.1f} ms; now {r['plan_uncached_s'] / r['plan_s']:.2f} x, prefill "
                  f"{r['prefill_uncached_s'] / r['prefill_s']:.2f} x faster", flush=True)  # fmt: skip
            print(f"{'':>6} before (every text slot, no kept prefix): plan {r['plan_before_s'] * 1e3:.1f} ms, prefill "
                  f"{r['prefill_before_s'] * 1e3:.1f} ms; now {r['plan_before_s'] / r['plan_s']:.2f} x, prefill "
                  f"{r['prefill_before_s'] / r['prefill_s']:.2f} x faster | {r['candidates']} sampled plans of one "
                  f"prompt: {r['candidates_s'] * 1e3:.1f} ms sharing the prefix, {r['candidates_before_s'] * 1e3:.1f}"
                  f" ms before ({r['candidates_before_s'] / r['candidates_s']:.2f} x)", flush=True)  # fmt: skip
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
