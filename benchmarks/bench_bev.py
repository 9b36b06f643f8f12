"""BEV render speed: seconds per 224 x 224 render at 16 spp (the whole render_bev call: camera choice,
scene build, render, sRGB conversion), after one warm-up render that compiles the kernels.

    .venv/bin/python benchmarks/bench_bev.py [--variant llvm_ad_rgb] [--renders 10] [--check]

Floor (project issue 4): <= 0.15 s per render on CPU (llvm_ad_rgb). ``--check`` exits 1 above it.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import trimesh

from scemos_jax.scene import bev
from scemos_jax.scene.meta import SceneMeta, SceneObject

FLOOR_S = 0.15


def furnished_room(seed: int = 0) -> tuple[trimesh.Trimesh, SceneMeta]:
    """A 5 m x 6 m room with walls and ten coloured boxes (about the size of a procedural room)."""
    rng = np.random.default_rng(seed)
    hx, hz, wall, h = 2.5, 3.0, 0.1, 2.5

    def box(lo, hi):
        b = trimesh.creation.box(extents=np.subtract(hi, lo))
        b.apply_translation(np.add(lo, hi) / 2)
        return b

    parts = [
        box((-hx - wall, -0.02, -hz - wall), (hx + wall, 0.0, hz + wall)),
        box((-hx - wall, 0, -hz - wall), (-hx, h, hz + wall)), box((hx, 0, -hz - wall), (hx + wall, h, hz + wall)),
        box((-hx, 0, -hz - wall), (hx, h, -hz)), box((-hx, 0, hz), (hx, h, hz + wall)),
    ]  # fmt: skip
    objects, start = [], sum(len(p.faces) for p in parts)
    for k in range(10):
        size = rng.uniform([0.4, 0.3, 0.4], [1.2, 1.0, 1.2])
        c = rng.uniform([-hx + 0.7, -hz + 0.7], [hx - 0.7, hz - 0.7])
        lo, hi = (c[0] - size[0] / 2, 0.0, c[1] - size[2] / 2), (c[0] + size[0] / 2, size[1], c[1] + size[2] / 2)
        b = box(lo, hi)
        parts.append(b)
        objects.append(SceneObject(
            name=f"obj_{k}", label="table", color=tuple(rng.uniform(0.1, 0.9, 3)), color_name="x", box_min=lo,
            box_max=hi, yaw=0.0, faces=(start, start + len(b.faces)), top_height=float(size[1]),
        ))  # fmt: skip
        start += len(b.faces)
    meta = SceneMeta(id="bench", mesh="bench.ply", floor_min=(-hx, -hz), floor_max=(hx, hz), wall_height=h,
                     objects=tuple(objects))  # fmt: skip
    return trimesh.util.concatenate(parts), meta


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default=None, help="Mitsuba variant (default: bev.select_variant())")
    p.add_argument("--renders", type=int, default=10)
    p.add_argument("--resolution", type=int, default=224)
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--check", action="store_true", help="exit 1 if above the floor")
    a = p.parse_args()
    variant = a.variant or bev.select_variant()
    mesh, meta = furnished_room()
    rng = np.random.default_rng(1)
    spots = rng.uniform([-2.0, -2.5], [2.0, 2.5], (a.renders + 1, 2))
    t0 = time.perf_counter()
    bev.render_bev(mesh, meta, spots[0], resolution=a.resolution, spp=a.spp, variant=variant)
    first = time.perf_counter() - t0
    times = []
    c0 = time.process_time()
    for at in spots[1:]:
        t0 = time.perf_counter()
        bev.render_bev(mesh, meta, at, resolution=a.resolution, spp=a.spp, variant=variant)
        times.append(time.perf_counter() - t0)
    cpu = (time.process_time() - c0) / a.renders
    med = statistics.median(times)
    print(
        f"seconds per render: {med:.3f} median, {min(times):.3f} best, {statistics.mean(times):.3f} mean "
        f"({a.renders} renders; first incl. compile {first:.2f} s) | {a.resolution}x{a.resolution}, "
        f"{a.spp} spp, {variant}, {len(mesh.faces)} faces"
    )
    # On a shared machine the wall time includes waiting for the cores; CPU time does not.
    print(
        f"CPU seconds per render (all threads): {cpu:.3f}; load average {os.getloadavg()[0]:.2f} "
        f"on {os.cpu_count()} cores"
    )
    if variant.startswith("llvm"):
        print(f"floor {FLOOR_S} s on CPU: {'ok' if med <= FLOOR_S else 'ABOVE FLOOR'}")
        if a.check and med > FLOOR_S:
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
