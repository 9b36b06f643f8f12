"""Synthetic-world generation speed: frames of motion generated per second, end to end (rooms, paths,
motion synthesis, quality gate, dataset writing with statistics).

    .venv/bin/python benchmarks/bench_world.py [--scenes 10] [--sequences 4]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--sequences", type=int, default=4)
    args = ap.parse_args()
    from scemos_jax.synth.world import WorldConfig, build_world

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        ds = build_world(Path(tmp) / "w", WorldConfig(num_scenes=args.scenes, sequences_per_scene=args.sequences),
                         seed=0, progress=False)  # fmt: skip
        dt = time.perf_counter() - t
    hours = ds.num_frames / ds.fps / 3600
    print(f"{args.scenes} scenes x {args.sequences} sequences: {ds.num_frames} frames ({hours:.2f} h of motion) "
          f"in {dt:.1f} s -> {ds.num_frames / dt:,.0f} frames/s; redrawn: {len(ds.info['rejected'])} rejected, "
          f"{ds.info['failures']} failed")  # fmt: skip


if __name__ == "__main__":
    main()
