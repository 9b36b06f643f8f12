"""``scemos demo``: the main job end to end on the built-in synthetic world, at a size for 2 CPU cores.

Steps (each is skipped when its output already exists, so an interrupted demo continues):
1. build a small synthetic world and print ``scemos data info`` on it; draw one sequence (PNG + GIF).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from scemos_jax.io import write_json


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    num_scenes: int = 8
    sequences_per_scene: int = 4
    seed: int = 0


def _log(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def run_demo(out: str | Path, cfg: DemoConfig = DemoConfig()) -> dict:
    from scemos_jax import viz
    from scemos_jax.cli import main as cli_main
    from scemos_jax.data.format import DatasetError, load_dataset
    from scemos_jax.data.world import WorldConfig, build_world
    from scemos_jax.scene.mesh import load_scene_mesh

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report: dict = {"config": dataclasses.asdict(cfg)}
    data = out / "world"
    t = time.perf_counter()
    try:
        ds = load_dataset(data)
        _log(f"using the existing world at {data}")
    except DatasetError:
        _log(f"building the synthetic world ({cfg.num_scenes} scenes x {cfg.sequences_per_scene} sequences)")
        world = WorldConfig(num_scenes=cfg.num_scenes, sequences_per_scene=cfg.sequences_per_scene)
        ds = build_world(data, world, seed=cfg.seed, overwrite=True)
    report["world_seconds"] = round(time.perf_counter() - t, 1)
    cli_main(["data", "info", str(data)])

    seq = ds.sequences[0]
    mesh, meta = load_scene_mesh(ds.scene_mesh_path(seq.scene)), ds.scene_meta(seq.scene)
    pos = ds.sequence_arrays(0)["positions"]
    viz.top_view(mesh, meta, pos).save(out / "world_top.png")
    viz.animate(mesh, meta, pos, out / "world_sequence.gif", every=3, caption=seq.texts[0].text if seq.texts else None)
    _log(f"drew {seq.id}: {out / 'world_top.png'}, {out / 'world_sequence.gif'}")
    write_json(out / "report.json", report)
    _log(f"report: {json.dumps(report)}")
    return report
