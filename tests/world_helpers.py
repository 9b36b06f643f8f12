"""The tiny synthetic world several test modules train on, and the render settings they prepare it with."""

from __future__ import annotations

from scemos_jax.synth.world import WorldConfig, build_world

RENDER = {"resolution": 64, "spp": 4}  # BEV renders small and fast enough for tests


def tiny_world(root, seed: int = 0):
    """3 rooms x 1 sequence of 8-10 s (train / val / test: one room each), built at ``root``."""
    return build_world(root, WorldConfig(num_scenes=3, sequences_per_scene=1, seconds=(8, 10)), seed=seed,
                       progress=False)  # fmt: skip
