"""Synthetic motion throughput: frames synthesised per second for a typical action mix.

    .venv/bin/python benchmarks/bench_synth_motion.py [--sequences 20] [--seed 0]

Each sequence walks a three-waypoint path, steps up onto a platform, idles, turns, steps down, walks to a
seat, sits, idles, stands up and walks away (about 40-60 s at 20 fps) with a random body, over an analytic
floor + platform + seat surface. Single process, numpy only. The issue's target: a 30 s sequence well under 1 s.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from scemos_jax.motion import FPS
from scemos_jax.synth import motion as S


def surface_fn(platform_height: float, seat_height: float):
    def surface(x, z):
        h = np.zeros_like(x)
        h = np.where((x >= 1.8) & (x <= 3.0) & (z >= -1.0) & (z <= 1.0), platform_height, h)
        return np.where((x >= -2.25) & (x <= -1.75) & (z >= 0.25) & (z <= 0.75), seat_height, h)

    return surface


def actions(ph: float, sh: float, rng: np.random.Generator) -> list:
    return [
        S.Walk(np.array([[0.0, -2.0], [0.8, -1.0], [1.4, rng.uniform(-0.3, 0.3)]])),
        S.StepUp((2.3, 0.0), ph),
        S.Idle(rng.uniform(0.5, 2.0)),
        S.Turn(-np.pi / 2),
        S.StepDown((1.4, -0.3), 0.0),
        S.Walk(np.array([[1.4, -0.3], [0.0, -1.0], [-0.6, 0.5], [-1.3, 0.5]])),
        S.SitDown((-2.05, sh + S.SEAT_PELVIS_OFFSET, 0.5), np.pi / 2, sh),
        S.Idle(rng.uniform(1.0, 3.0)),
        S.StandUp(),
        S.Walk(np.array([[-1.3, 0.5], [0.0, 1.5], [1.0, -1.5]])),
    ]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    jobs = []
    for _ in range(args.sequences):
        ph, sh = rng.uniform(0.1, 0.3), rng.uniform(0.38, 0.55)
        jobs.append((S.BodyParams.sample(rng), surface_fn(ph, sh), actions(ph, sh, rng), int(rng.integers(1 << 31))))
    body, surf, acts, seed = jobs[0]
    S.synthesize(acts, body, surf, np.random.default_rng(seed))  # warm-up
    frames, times = 0, []
    for body, surf, acts, seed in jobs:
        t = time.perf_counter()
        m = S.synthesize(acts, body, surf, np.random.default_rng(seed))
        times.append(time.perf_counter() - t)
        frames += m.num_frames
    total = sum(times)
    print(f"{args.sequences} sequences, {frames} frames ({frames / FPS:.0f} s of motion) in {total:.2f} s")
    print(f"{frames / total:,.0f} frames/s; {total / frames * 30 * FPS * 1000:.0f} ms per 30 s sequence "
          f"(slowest sequence {max(times) * 1000:.0f} ms)")  # fmt: skip


if __name__ == "__main__":
    main()
