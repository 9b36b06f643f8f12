"""The ``scemos`` command: a thin layer over the package (notebooks import the same functions).

Each sub-command parses its arguments and calls one function of the package; heavy imports happen inside the
handlers so that ``scemos --help`` is instant.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scemos_jax.demo import SIZES as DEMO_SIZES

DEFAULT_REFINE = "horizontal"  # = scemos_jax.generation.DEFAULT_REFINE (here so that --help stays instant)
SELECTIONS = ("scene", "goal")  # = scemos_jax.generation.SELECTIONS
GOAL_READOUTS = ("mode", "mean")  # = scemos_jax.generation.GOAL_READOUTS
GOAL_VIEWS = 8  # = scemos_jax.generation.GOAL_VIEWS


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


def cmd_data_info(args) -> int:
    from scemos_jax.data.format import load_dataset, summary_text

    print(summary_text(load_dataset(args.dir), window=args.window, stride=args.stride))
    return 0


def cmd_import_trumans(args) -> int:
    from scemos_jax.data.trumans import import_trumans_main

    return import_trumans_main(args.root, args.out, source_fps=args.source_fps, overwrite=args.overwrite)


def cmd_data_synth(args) -> int:
    from scemos_jax.synth.world import WorldConfig, build_world

    cfg = WorldConfig(num_scenes=args.scenes, sequences_per_scene=args.sequences_per_scene,
                      seconds=tuple(args.seconds), distinct_texts=args.distinct_texts)  # fmt: skip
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
        from scemos_jax.fileio import atomic_path

        with atomic_path(out, ".png") as tmp:
            viz.top_view(mesh, meta, pos).save(tmp, format="PNG")
    else:
        raise ValueError(f"{out}: the output must end in .png (top view) or .gif (animation)")
    print(f"wrote {out}")
    return 0


def cmd_data_prepare(args) -> int:
    from scemos_jax.data.format import load_dataset
    from scemos_jax.features.cache import prepare
    from scemos_jax.features.encoders import make_image_encoder, make_text_encoder

    ds = load_dataset(args.dir)
    image = make_image_encoder(args.image_encoder)
    text = make_text_encoder(args.text_encoder, tokenizer=args.tokenizer)
    render = {"resolution": args.resolution, "spp": args.spp, **({"view": args.view} if args.view != "corner" else {})}
    summary = prepare(ds, image_encoder=image, text_encoder=text, cell=args.view_cell, render_opts=render)
    for k, v in summary.items():
        print(f"{k:>14}: {v}")
    return 0


def cmd_data_grounding(args) -> int:
    from scemos_jax.features.encoders import make_image_encoder
    from scemos_jax.synth.grounding import GroundingSet, write

    render = {"resolution": args.resolution, "spp": args.spp}
    path = write(args.out, args.rooms, args.views_per_room, image_encoder=make_image_encoder(args.image_encoder),
                 seed=args.seed, render_opts=render)  # fmt: skip
    g = GroundingSet(path)
    print(f"wrote {path}: {len(g)} examples, {len(g.features)} ego views of {args.rooms} rooms, {len(g.texts)} texts")
    return 0


def cmd_data_show_bev(args) -> int:
    from scemos_jax.scene.bev import show_bev

    show_bev(args.dir, args.scene, args.at, args.out, resolution=args.resolution, spp=args.spp)
    print(f"wrote {args.out}")
    return 0


def cmd_encoders_export(args) -> int:
    from scemos_jax.features.export import export_main

    opts = {"image_size": args.image_size} if args.kind == "dinov2" else {"max_length": args.max_length}
    out = export_main(args.kind, args.src, args.out, **opts)
    print(f"wrote {out} (verified against torch)")
    return 0


# Stages ``scemos train`` / ``scemos eval`` know: name -> "module:function" (imported when used).
# train: f(config_spec | None, workdir, overrides, progress=...) -> exit status
# eval:  f(workdir, split, batch_size=..., progress=...) -> printed summary
TRAIN_STAGES = {
    "tokenizer": "scemos_jax.training.tokenizer_run:train_tokenizer_main",
    "planner": "scemos_jax.training.planner_run:train_planner_main",
    "refiner": "scemos_jax.training.refiner_run:train_refiner_main",
    "evaluator": "scemos_jax.training.evaluator_run:train_evaluator_main",
}
EVAL_STAGES = {
    "tokenizer": "scemos_jax.evaluation.tokenizer_eval:eval_tokenizer_main",
    "evaluator": "scemos_jax.training.evaluator_run:eval_evaluator_main",
}


def _resolve(target: str):
    import importlib

    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def cmd_train(args) -> int:
    from scemos_jax import distributed

    multi = distributed.initialize(args.coordinator, args.num_processes, args.process_id, auto=args.distributed)
    fn = _resolve(TRAIN_STAGES[args.stage])
    mesh = None
    if args.fsdp > 1:
        from scemos_jax.training.sharding import make_mesh

        mesh = make_mesh(model=args.fsdp)
    status = int(fn(args.config, args.workdir, list(args.overrides), progress=not args.no_progress, mesh=mesh))
    if multi:
        import jax

        jax.distributed.shutdown()
    return status


def cmd_tune_goal_head(args) -> int:
    from scemos_jax.training.goal_tune import GoalTuneConfig, tune_goal_head

    fields = ("steps", "batch_size", "lr", "val_fraction", "eval_every", "seed")
    cfg = GoalTuneConfig(**{k: getattr(args, k) for k in fields if hasattr(args, k)})
    tune_goal_head(args.workdir, args.grounding, cfg, progress=not args.no_progress)
    return 0


def cmd_eval(args) -> int:
    fn = _resolve(EVAL_STAGES[args.stage])
    extra = {}
    if getattr(args, "refiner", None):
        extra = {"refiner": args.refiner, "horizontal": args.refine_mode == "horizontal"}
    if args.stage == "tokenizer":
        extra.update(step=args.step, out=args.out)
    fn(args.workdir, args.split, batch_size=args.batch_size, progress=not args.no_progress, **extra)
    return 0


def cmd_eval_generation(args) -> int:
    from scemos_jax.evaluation.generation_eval import eval_generation_main

    return eval_generation_main(
        args.run, args.evaluator, args.out, split=args.split, samples=args.samples, seed=args.seed,
        heading=args.heading, refine=False if args.no_refine else args.refine_mode, guidance=args.guidance,
        name=args.name,
        progress=not args.no_progress, oracle=args.oracle_tokens, oracle_goal=args.oracle_goal,
        candidates=args.candidates, select=args.select, max_candidates=args.max_candidates,
        goal_readout=args.goal_readout, temperature=args.temperature, goal_views=args.goal_views,
    )  # fmt: skip


def cmd_generate(args) -> int:
    from scemos_jax.generation import generate_main
    from scemos_jax.xla_cache import enable_compile_cache

    if not args.no_compile_cache:
        enable_compile_cache(args.compile_cache)

    return generate_main(
        args.run, args.scene, args.text, args.out, start=args.start, segments=args.segments, seed=args.seed,
        guidance=args.guidance, temperature=args.temperature, top_k=args.top_k, greedy=not args.sample,
        image_encoder=args.image_encoder, text_encoder=args.text_encoder, tokenizer=args.tokenizer,
        candidates=args.candidates, select=args.select, max_candidates=args.max_candidates,
        goal_readout=args.goal_readout, goal_views=args.goal_views,
    )  # fmt: skip


def cmd_demo(args) -> int:
    import dataclasses

    from scemos_jax.demo import SIZES, run_demo

    cfg = dataclasses.replace(SIZES[args.size], seed=args.seed)
    if args.goal_weight is not None:
        cfg = dataclasses.replace(cfg, goal_weight=args.goal_weight)
    if args.rooms is not None:
        if args.rooms < 3:
            raise SystemExit(f"scemos demo: --rooms must be >= 3 (one room per split), got {args.rooms}")
        cfg = dataclasses.replace(cfg, num_scenes=args.rooms)
    run_demo(args.out, cfg)
    return 0


def _candidate_args(q: argparse.ArgumentParser) -> None:
    """--candidates, --select, --max-candidates, --temperature, --goal-readout and --goal-views of `scemos generate`
    and `scemos eval generation` (Generator.generate's)."""
    q.add_argument("--candidates", type=int, default=1,
                   help="plans per segment (the greedy one + sampled ones), keeping the one that stays on the floor"
                        " and out of furniture best")  # fmt: skip
    q.add_argument("--select", default="scene", choices=SELECTIONS,
                   help="with --candidates: score scene violations alone, or also the distance to the goal head's "
                        "target (whose furniture a plan may enter only when the prompt names it)")  # fmt: skip
    q.add_argument("--max-candidates", type=int, default=None, metavar="M",
                   help="with --candidates N: draw N more plans at a time while the best still leaves the floor or "
                        "enters furniture, up to M in all")  # fmt: skip
    q.add_argument("--temperature", type=float, default=1.0,
                   help="sampling temperature of the sampled plans (--sample, and the candidates after the greedy "
                        "one)")  # fmt: skip
    q.add_argument("--goal-readout", default="mode", choices=GOAL_READOUTS,
                   help="where the view goal head's attention puts the target: the mode nearest its mean (fed to "
                        "the planner and to --select goal) or the mean itself")  # fmt: skip
    q.add_argument("--goal-views", type=int, default=GOAL_VIEWS, metavar="K",
                   help="ego views, turned by 360/K degrees at a time, that the view goal head reads and pools at "
                        "each segment's start (1: the planner's view alone)")  # fmt: skip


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
    q.add_argument("--distinct-texts", action=argparse.BooleanOptionalAction, default=True,
                   help="texts name an object's colour whenever another piece of furniture has its label (default); "
                        "--no-distinct-texts: the colour some of the time, as worlds before 2026-12-21")  # fmt: skip
    q.add_argument("--overwrite", action="store_true")
    q.set_defaults(func=cmd_data_synth)

    q = data.add_parser("show", help="draw a sequence: top view (.png) or animation (.gif)")
    q.add_argument("dir", type=Path)
    q.add_argument("--sequence", required=True)
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--every", type=int, default=2, help="GIF: draw one frame of every N")
    q.set_defaults(func=cmd_data_show)

    q = data.add_parser("prepare", help="height rasters, BEV view features and text features (cached, resumable)")
    q.add_argument("dir", type=Path)
    q.add_argument("--image-encoder", type=Path, default=None,
                   help="ONNX file, or dinov2-imgfocus (default), efficientnet-lite0, builtin-patchstats; a +g<N> "
                        "suffix also keeps an N x N grid for the view goal head (dinov2-imgfocus+g16)")  # fmt: skip
    q.add_argument("--text-encoder", type=Path, default=None, help="T5 ONNX file (default: MiniLM-L3, offline)")
    q.add_argument("--tokenizer", type=Path, default=None,
                   help="tokenizer.json (or a BERT-uncased WordPiece vocab.txt) of --text-encoder")  # fmt: skip
    q.add_argument("--view-cell", type=float, default=0.5, help="one BEV view per visited cell of this size (m)")
    q.add_argument("--view", default="corner", choices=("corner", "ego"),
                   help="corner: the paper's room-corner camera; ego: top-down, turned with the body")  # fmt: skip
    q.add_argument("--resolution", type=int, default=224)
    q.add_argument("--spp", type=int, default=16)
    q.set_defaults(func=cmd_data_prepare)

    q = data.add_parser("grounding", help="(ego view, text, target) examples from many rooms, for the goal head")
    q.add_argument("--out", type=Path, required=True, help="the .npz to write")
    q.add_argument("--rooms", type=int, default=240)
    q.add_argument("--views-per-room", type=int, default=10)
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--image-encoder", type=Path, default=None, help="as for prepare (the planner's)")
    q.add_argument("--resolution", type=int, default=224)
    q.add_argument("--spp", type=int, default=16)
    q.set_defaults(func=cmd_data_grounding)

    q = data.add_parser("show-bev", help="render the bird's-eye view of a scene for a character at x,z")
    q.add_argument("dir", type=Path)
    q.add_argument("--scene", required=True)
    q.add_argument("--at", required=True, type=lambda t: _floats(t, 2, "--at"), help="x,z in metres")
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--resolution", type=int, default=224)
    q.add_argument("--spp", type=int, default=16)
    q.set_defaults(func=cmd_data_show_bev)

    q = data.add_parser("import-trumans", help="convert a TRUMANS release folder into a scemos dataset")
    q.add_argument("--root", type=Path, required=True, help="the TRUMANS folder (human_pose.npy, Action/, ...)")
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--source-fps", type=float, default=30.0, help="frame rate of the release's motion arrays")
    q.add_argument("--overwrite", action="store_true")
    q.set_defaults(func=cmd_import_trumans)
    enc = sub.add_parser("encoders", help="frozen encoders").add_subparsers(dest="enc_command", required=True)
    q = enc.add_parser("export", help="export a local Hugging Face DINOv2 or T5 encoder to ONNX (needs torch)")
    q.add_argument("kind", choices=("dinov2", "t5"))
    q.add_argument("--from", dest="src", type=Path, required=True, help="local Hugging Face model folder")
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--image-size", type=int, default=98, help="dinov2: fixed input size (98 -> 7x7 patches)")
    q.add_argument("--max-length", type=int, default=32, help="t5: fixed token length")
    q.set_defaults(func=cmd_encoders_export)

    q = sub.add_parser(
        "train",
        help="train a stage; re-running the same command continues from the latest checkpoint",
        description="Train a stage from an experiment config. Extra --config.KEY=VALUE arguments override "
        "config fields (e.g. --config.train.steps=1000 --config.data.path=DIR). Without --config the run "
        "in --workdir is resumed with its saved config.json.",
    )
    q.add_argument("stage", choices=sorted(TRAIN_STAGES))
    q.add_argument("--config", default=None, help="experiments/<stage>/<name>.py[:arg]")
    q.add_argument("--workdir", type=Path, required=True, help="run folder: config.json, checkpoints/, logs/")
    q.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = q.add_argument_group("several processes (jax.distributed; every process runs the same command)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address")
    g.add_argument("--num-processes", type=int, default=None, metavar="N")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="0 .. N-1")
    g.add_argument("--distributed", action="store_true",
                   help="detect the cluster (SLURM, Open MPI, Cloud TPU) instead of the three flags above")  # fmt: skip
    q.add_argument("--fsdp", type=int, default=1, metavar="M",
                   help="shard parameters and optimiser state over M devices (a (data, model) mesh; 1: "
                   "replicate them)")  # fmt: skip
    q.set_defaults(func=cmd_train, accepts_overrides=True)

    tune = sub.add_parser("tune", help="train on one part of a trained stage").add_subparsers(
        dest="tune_command", required=True
    )
    q = tune.add_parser(
        "goal-head",
        help="train a planner's view goal head alone on grounding examples (saved as its next checkpoint)",
        description="Trains the view goal head of a `scemos train planner` run alone (the rest frozen) on the "
        "examples of `scemos data grounding` files, keeps the parameters with the lowest error on the held-out "
        "rooms and saves them as the run's next checkpoint (scemos_jax/training/goal_tune.py).",
    )
    q.add_argument("--workdir", type=Path, required=True, help="the planner run (RUN/planner)")
    q.add_argument("--grounding", type=Path, nargs="+", default=None,
                   help="grounding files drawn with different --seed (default: the run's data.grounding)")  # fmt: skip
    # omitted: GoalTuneConfig's defaults (3000 steps of 128 examples, AdamW 1e-3, 10 % of the rooms held out)
    tune_flags = (("--steps", int, None), ("--batch-size", int, None), ("--lr", float, None),
                  ("--val-fraction", float, "of the rooms, held out (the last ones)"),
                  ("--eval-every", int, "steps between held-out evaluations"), ("--seed", int, None))  # fmt: skip
    for flag, kind, what in tune_flags:
        q.add_argument(flag, type=kind, default=argparse.SUPPRESS, help=what)
    q.add_argument("--no-progress", action="store_true")
    q.set_defaults(func=cmd_tune_goal_head)

    ev = sub.add_parser("eval", help="evaluate a trained stage, or generated motion, on a split").add_subparsers(
        dest="stage", required=True
    )
    what = {"tokenizer": "reconstruction (MPJPE, contact, ...)",
            "evaluator": "the text-motion evaluator on real motion (its R-precision ceiling)"}  # fmt: skip
    for stage in ("tokenizer", "evaluator"):
        q = ev.add_parser(stage, help=f"{what[stage]}: JSON in the workdir + a summary")
        q.add_argument("--workdir", type=Path, required=True)
        q.add_argument("--split", default="test", choices=("train", "val", "test"))
        q.add_argument("--batch-size", type=int, default=None, help="windows per batch (default: the config's)")
        q.add_argument("--no-progress", action="store_true")
        if stage == "tokenizer":
            q.add_argument(
                "--refiner", type=Path, default=None, help="a refiner workdir: score with its root (Table 2 A7)"
            )
            q.add_argument("--refine-mode", default="all", choices=("all", "horizontal"),
                           help="the refiner replaces the whole root, or only its ground-plane motion")  # fmt: skip
            q.add_argument("--step", type=int, default=None, help="the checkpoint to evaluate (default: the latest)")
            q.add_argument("--out", type=Path, default=None, help="the result JSON (default: eval_<split>.json "
                           "in the workdir)")  # fmt: skip
        q.set_defaults(func=cmd_eval)
    q = ev.add_parser("generation", help="generate for a split's annotations and score it (paper Tables 1, A.2)")
    q.add_argument("--run", type=Path, required=True, help="folder with tokenizer/, planner/, refiner/ runs")
    q.add_argument("--evaluator", type=Path, required=True, help="a `scemos train evaluator` workdir")
    q.add_argument("--split", default="test", choices=("train", "val", "test"))
    q.add_argument("--samples", type=int, default=None, help="annotations to evaluate (default: all of the split)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--heading", default="gt", choices=("gt", "random"), help="start heading: ground truth or random")
    q.add_argument("--no-refine", action="store_true", help="without the trajectory refiner (Table 1 row A7)")
    q.add_argument("--refine-mode", default=DEFAULT_REFINE, choices=("all", "horizontal"),
                   help="the refiner replaces the whole root trajectory, or only its ground-plane motion")  # fmt: skip
    q.add_argument("--guidance", type=float, default=2.0)
    q.add_argument("--name", default=None, help="the row's label (default: the run folder's name)")
    q.add_argument("--oracle-tokens", action="store_true",
                   help="decode the tokenizer's codes of the true motion, not the planner's (ceiling)")  # fmt: skip
    q.add_argument(
        "--oracle-goal",
        action="store_true",
        help="tell a goal-input planner the true target, not its goal head's (the decoder's ceiling)",
    )
    _candidate_args(q)
    q.add_argument("--out", type=Path, required=True, help="result JSON (a .md table beside it)")
    q.add_argument("--no-progress", action="store_true")
    q.set_defaults(func=cmd_eval_generation)

    q = sub.add_parser("generate", help="text + scene -> motion (npz, BVH, GIF) with a trained run folder")
    q.add_argument("--run", type=Path, required=True, help="folder with tokenizer/, planner/, refiner/ runs")
    q.add_argument("--scene", required=True, help="a scene id of the run's dataset, or a mesh file (PLY/OBJ)")
    q.add_argument("--text", required=True)
    q.add_argument("--start", type=lambda t: _floats(t, 3, "--start"), default=None, help="x,z,heading (m, rad)")
    q.add_argument("--segments", type=int, default=1, help="80-frame segments, each planned from a fresh view")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--guidance", type=float, default=2.0, help="classifier-free guidance scale (1: conditional)")
    q.add_argument("--sample", action="store_true", help="sample tokens instead of argmax (the paper)")
    q.add_argument("--top-k", type=int, default=None)
    _candidate_args(q)
    q.add_argument("--image-encoder", type=Path, default=None, help="the DINOv2 ONNX file the run was trained with")
    q.add_argument("--text-encoder", type=Path, default=None, help="the T5 ONNX file the run was trained with")
    q.add_argument("--tokenizer", type=Path, default=None)
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--compile-cache", type=Path, default=None,
                   help="JAX's persistent compilation cache, so that the next call does not compile again (default:"
                        " $SCEMOS_COMPILE_CACHE or ~/.cache/scemos_jax/xla)")  # fmt: skip
    q.add_argument("--no-compile-cache", action="store_true", help="compile afresh, cache nothing")
    q.set_defaults(func=cmd_generate)

    q = sub.add_parser("demo", help="the main job end to end on the built-in synthetic world")
    q.add_argument("--out", type=Path, default=Path("demo_out"))
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--size", default="demo", choices=tuple(DEMO_SIZES),
                   help="demo: `make demo` (~15 min; the recipe's levers on 8 rooms); demo-plain: the demo before it "
                   "(the paper's planner); cpu: the CPU recipe (60 rooms, ego view, view goal head on DINOv2's 16 x 16 "
                   "patches, trained on grounding examples and then alone on 480 more rooms, best of 8 plans up to "
                   "32 by violations and the goal head's target; 54 min on 2 quiet cores; --rooms 24: 69 min); "
                   "cpu-goal, cpu-ground: the recipes before it (experiments/generation/README.md)")  # fmt: skip
    q.add_argument(
        "--goal-weight",
        type=float,
        default=None,
        help="weight of the planner's auxiliary goal loss (default: the size's; 0 = the paper's planner)",
    )
    q.add_argument("--rooms", type=int, default=None,
                   help="rooms of the synthetic world (default: the size's; 70 / 10 / 20 %% train / val / test)")
    q.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        # only `train` takes --config.KEY=VALUE overrides; anything else unknown is an error as usual
        bad = [a for a in extra if not (getattr(args, "accepts_overrides", False) and a.startswith("--config."))]
        if bad:
            parser.error(f"unrecognized arguments: {' '.join(bad)}")
    args.overrides = extra
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError, KeyError) as e:
        # User-facing errors (bad files, bad arguments) already name the file and the problem.
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"scemos: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
