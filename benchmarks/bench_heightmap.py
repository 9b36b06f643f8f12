"""Local heightmap sampling speed: heightmaps per second at batch 1024, g = 32 (jit, on the default device).

    .venv/bin/python benchmarks/bench_heightmap.py [--batch 1024] [--grid 32] [--scenes 8] [--check]

Floor (project issue 4): >= 150,000 heightmaps/s on 2 CPU cores. ``--check`` exits 1 below it.
The stack holds ``--scenes`` rooms of 6 m x 8 m at 2 cm cells (300 x 400), each batch mixes all of them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from scemos_jax.scene.heightmap import sample_heightmaps
from scemos_jax.scene.raster import RasterStack, compute_height_raster

FLOOR = 150_000.0


def room(seed: int) -> trimesh.Trimesh:
    rng = np.random.default_rng(seed)
    floor = trimesh.creation.box(extents=(6.0, 0.02, 8.0))
    floor.apply_translation((0, -0.01, 0))
    parts = [floor]
    for _ in range(8):
        size = rng.uniform([0.3, 0.2, 0.3], [1.5, 1.0, 1.5])
        b = trimesh.creation.box(extents=size)
        b.apply_translation((rng.uniform(-2.5, 2.5), size[1] / 2, rng.uniform(-3.5, 3.5)))
        parts.append(b)
    return trimesh.util.concatenate(parts)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--grid", type=int, default=32)
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--check", action="store_true", help="exit 1 if below the floor")
    a = p.parse_args()

    stack = RasterStack.from_rasters([compute_height_raster(room(s), 0.02) for s in range(a.scenes)])
    rng = np.random.default_rng(0)
    scene = jnp.asarray(rng.integers(0, a.scenes, a.batch), jnp.int32)
    root = jnp.asarray(rng.uniform([-2.5, -3.5], [2.5, 3.5], (a.batch, 2)), jnp.float32)
    heading = jnp.asarray(rng.uniform(-np.pi, np.pi, a.batch), jnp.float32)
    f = jax.jit(lambda st, s, r, h: sample_heightmaps(st, s, r, h, a.grid, 0.6))
    f(stack, scene, root, heading).block_until_ready()  # compile
    rates = []
    c0 = time.process_time()
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        for _ in range(a.iters):
            out = f(stack, scene, root, heading)
        out.block_until_ready()
        rates.append(a.batch * a.iters / (time.perf_counter() - t0))
    cpu = (time.process_time() - c0) / (a.repeats * a.iters)
    rate = statistics.median(rates)
    dev = jax.devices()[0]
    print(
        f"heightmaps/s: {rate:,.0f} (median of {a.repeats}; best {max(rates):,.0f}) | batch {a.batch}, "
        f"g {a.grid}, {a.scenes} scenes {tuple(stack.heights.shape[1:])} | {dev.platform} {dev.device_kind}"
    )
    # On a shared machine the wall time includes waiting for the cores; CPU time does not.
    print(
        f"CPU seconds per batch (all threads): {cpu * 1e3:.2f} ms; load average {os.getloadavg()[0]:.2f} "
        f"on {os.cpu_count()} cores"
    )
    if dev.platform == "cpu":
        verdict = "ok" if rate >= FLOOR else "BELOW FLOOR"
        print(f"floor {FLOOR:,.0f}/s on 2 CPU cores: {verdict}")
        if a.check and rate < FLOOR:
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
