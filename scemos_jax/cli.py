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

    q = data.add_parser("import-trumans", help="convert a TRUMANS release folder into a scemos dataset")
    q.add_argument("--root", type=Path, required=True, help="the TRUMANS folder (human_pose.npy, Action/, ...)")
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--source-fps", type=float, default=30.0, help="frame rate of the release's motion arrays")
    q.add_argument("--overwrite", action="store_true")
    q.set_defaults(func=cmd_import_trumans)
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
