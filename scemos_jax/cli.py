"""The ``scemos`` command: a thin layer over the package (notebooks import the same functions).

Each sub-command parses its arguments and calls one function of the package; heavy imports happen inside the
handlers so that ``scemos --help`` is instant.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


def cmd_data_info(args) -> int:
    from scemos_jax.data.format import dataset_summary, load_dataset

    ds = load_dataset(args.dir)
    summary = dataset_summary(ds, window=args.window, stride=args.stride)
    print(f"dataset {ds.name!r} (source: {ds.source}, format v{ds.index['format_version']}, {ds.fps} fps) at {ds.root}")
    print(f"windows: {args.window} frames at stride {args.stride}")
    cols = ["sequences", "frames", "hours", "windows", "scenes", "texts", "distinct_texts"]
    print(f"{'split':<6}" + "".join(f"{c:>15}" for c in cols))
    for split, row in summary.items():
        print(f"{split:<6}" + "".join(f"{row[c]:>15}" for c in cols))
    total = {c: sum(r[c] for r in summary.values()) for c in cols if c != "distinct_texts"}
    print(f"{'all':<6}" + "".join(f"{round(total[c], 4):>15}" for c in cols if c in total) + f"{len(ds.texts):>15}")
    return 0


def cmd_import_trumans(args) -> int:
    from scemos_jax.data.trumans import import_trumans_main

    return import_trumans_main(args.root, args.out, source_fps=args.source_fps, overwrite=args.overwrite)


def cmd_data_synth(args) -> int:
    from scemos_jax.data.world import WorldConfig, build_world

    cfg = WorldConfig(num_scenes=args.scenes, sequences_per_scene=args.sequences_per_scene, seconds=tuple(args.seconds))
    ds = build_world(args.out, cfg, seed=args.seed, overwrite=args.overwrite, progress=True)
    hours = ds.num_frames / ds.fps / 3600
    print(f"wrote {ds.root}: {len(ds.scenes)} scenes, {len(ds.sequences)} sequences, {ds.num_frames} frames", end="")
    print(f" ({hours:.3f} h)")
    return 0


def cmd_data_show(args) -> int:
    from scemos_jax import viz
    from scemos_jax.data.format import load_dataset
    from scemos_jax.scene.mesh import load_scene_mesh

    ds = load_dataset(args.dir)
    ids = [s.id for s in ds.sequences]
    if args.sequence not in ids:
        raise ValueError(f"{ds.root}: no sequence {args.sequence!r}; first ones: {', '.join(ids[:5])}")
    i = ids.index(args.sequence)
    seq = ds.sequences[i]
    mesh, meta = load_scene_mesh(ds.scene_mesh_path(seq.scene)), ds.scene_meta(seq.scene)
    pos = ds.sequence_arrays(i)["positions"]
    out = Path(args.out)
    if out.suffix.lower() == ".gif":
        viz.animate(mesh, meta, pos, out, every=args.every, caption=f"{seq.id} ({seq.scene})")
    elif out.suffix.lower() == ".png":
        from scemos_jax.io import atomic_path

        with atomic_path(out, ".png") as tmp:
            viz.top_view(mesh, meta, pos).save(tmp, format="PNG")
    else:
        raise ValueError(f"{out}: the output must end in .png (top view) or .gif (animation)")
    print(f"wrote {out}")
    return 0


def cmd_demo(args) -> int:
    from scemos_jax.demo import DemoConfig, run_demo

    run_demo(args.out, DemoConfig(seed=args.seed))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scemos", description="SceMoS in JAX: text- and scene-driven human motion.")
    sub = p.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="datasets: build, import, inspect").add_subparsers(
        dest="data_command", required=True
    )
    q = data.add_parser("info", help="sequences, frames, hours, windows, scenes and texts per split")
    q.add_argument("dir", type=Path)
    q.add_argument("--window", type=int, default=80)
    q.add_argument("--stride", type=int, default=20)
    q.set_defaults(func=cmd_data_info)

    q = data.add_parser("synth", help="build the built-in synthetic world (rooms, motions, texts)")
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--scenes", type=int, default=10)
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--sequences-per-scene", type=int, default=4)
    q.add_argument("--seconds", type=float, nargs=2, default=(10.0, 40.0), metavar=("MIN", "MAX"))
    q.add_argument("--overwrite", action="store_true")
    q.set_defaults(func=cmd_data_synth)

    q = data.add_parser("show", help="draw a sequence: top view (.png) or animation (.gif)")
    q.add_argument("dir", type=Path)
    q.add_argument("--sequence", required=True)
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--every", type=int, default=2, help="GIF: draw one frame of every N")
    q.set_defaults(func=cmd_data_show)

    q = data.add_parser("import-trumans", help="convert a TRUMANS release folder into a scemos dataset")
    q.add_argument("--root", type=Path, required=True, help="the TRUMANS folder (human_pose.npy, Action/, ...)")
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--source-fps", type=float, default=30.0, help="frame rate of the release's motion arrays")
    q.add_argument("--overwrite", action="store_true")
    q.set_defaults(func=cmd_import_trumans)
    q = sub.add_parser("demo", help="the main job end to end on the built-in synthetic world")
    q.add_argument("--out", type=Path, default=Path("demo_out"))
    q.add_argument("--seed", type=int, default=0)
    q.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError, KeyError) as e:
        # User-facing errors (bad files, bad arguments) already name the file and the problem.
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"scemos: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
