"""Training-state memory per device at paper size: replicated (data parallel) against FSDP (``--fsdp M``).

    python benchmarks/bench_fsdp_memory.py [--devices 8]

Builds the paper-size tokenizer (ours) and planner training states abstractly (``jax.eval_shape``: nothing is
allocated), places them with :func:`scemos_jax.training.sharding.state_shardings` on a ``("data",)`` mesh and
on ``("data", "model")`` meshes of fake CPU devices, and prints the bytes each device holds (parameters, Adam
moments, EMA and codebook statistics: the whole ``TrainState``). Activations are not counted.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root, for experiments/


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--devices", type=int, default=8)
    args = ap.parse_args()
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import numpy as np

    from benchmarks.bench_tokenizer import synthetic_inputs
    from experiments.planner.default import get_config
    from experiments.tokenizer.common import experiment_config
    from scemos_jax.training.optim import OptimConfig
    from scemos_jax.training.planner_run import planner_config
    from scemos_jax.training.planner_stage import PlannerStage, random_planner_batch
    from scemos_jax.training.sharding import make_mesh, state_shardings
    from scemos_jax.training.tokenizer_run import optim_config, tokenizer_config
    from scemos_jax.training.tokenizer_stage import TokenizerStage

    def tokenizer_state():
        config = experiment_config("full", "paper")
        cfg = tokenizer_config(config)
        stack, norm, batch = synthetic_inputs(cfg, 4)
        stage = TokenizerStage(cfg, norm, optim_config(config))
        context = stage.make_context(rasters=stack)
        return jax.eval_shape(stage.init_state, jax.random.key(0), batch, context)

    def planner_state():
        cfg = planner_config(get_config("paper"), codebook_size=1024, max_tokens=20, text_dim=384, image_dim=388,
                             image_patches=49)  # fmt: skip
        stage = PlannerStage(cfg, OptimConfig.cosine(warmup_steps=10, total_steps=1000))
        batch = random_planner_batch(cfg, 4, text_len=cfg.max_text_tokens)
        return jax.eval_shape(stage.init_state, jax.random.key(0), batch)

    def per_device(abstract, mesh) -> float:
        """MB on the most loaded device."""
        total = {}
        for leaf, sh in zip(jax.tree.leaves(abstract), jax.tree.leaves(state_shardings(abstract, mesh))):
            shard = sh.shard_shape(leaf.shape)
            for d in mesh.devices.flat:
                total[d] = total.get(d, 0) + int(np.prod(shard)) * np.dtype(leaf.dtype).itemsize
        return max(total.values()) / 1e6

    n = len(jax.devices())
    models = [m for m in (1, 2, 4, 8, 16) if m <= n and n % m == 0]
    print(f"{n} fake CPU devices, jax {jax.__version__}; MB of training state on the most loaded device")
    print("| state | " + " | ".join("replicated" if m == 1 else f"--fsdp {m}" for m in models) + " |")
    print("|---|" + "---|" * len(models))
    for name, build in (("tokenizer (ours, paper size)", tokenizer_state), ("planner (paper size)", planner_state)):
        abstract = build()
        cells = [f"{per_device(abstract, make_mesh(model=m)):.1f}" for m in models]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
