"""Input-pipeline throughput: canonical, normalised 80-frame windows per second at batch 128.

    .venv/bin/python benchmarks/bench_windows.py [--data DIR] [--batches 200]

Without --data it builds the built-in synthetic world (small size) in a temporary folder. The issue's floor
is 5,000 windows/s on 2 cores. Single process: this is the cost per host thread of window_features.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=None)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--batches", type=int, default=200)
    args = ap.parse_args()

    from scemos_jax.data.format import load_dataset
    from scemos_jax.data.windows import WindowLoader

    if args.data is None:
        from scemos_jax.synth.world import WorldConfig, build_world

        tmp = tempfile.mkdtemp(prefix="bench_windows_")
        t = time.perf_counter()
        build_world(os.path.join(tmp, "world"), WorldConfig(num_scenes=6, sequences_per_scene=3), seed=0)
        print(f"built the synthetic world in {time.perf_counter() - t:.1f} s")
        args.data = os.path.join(tmp, "world")
    ds = load_dataset(args.data)
    ld = WindowLoader(ds, "train", args.batch, seed=0, stride=4)
    print(f"{len(ld.windows)} train windows (stride 4)")
    for _ in range(3):  # warm caches (6D rotation table, page cache)
        next(ld)
    t = time.perf_counter()
    for _ in range(args.batches):
        b = next(ld)
    dt = time.perf_counter() - t
    assert b["features"].shape == (args.batch, 80, 268)
    rate = args.batches * args.batch / dt
    print(f"windows/s at batch {args.batch}: {rate:,.0f} ({dt / args.batches * 1e3:.1f} ms/batch)")


if __name__ == "__main__":
    main()
