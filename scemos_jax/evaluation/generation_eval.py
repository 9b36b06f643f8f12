"""Evaluation of generated motion (paper Table 1 and Table A.2): ``scemos eval generation``.

For each sampled annotation of the split (by default every annotation of the test split, whose rooms no stage
saw in training), the run generates from the ground-truth pose at the annotation's first frame, with its text, in
its room, ``ceil(frames / 80)`` segments (at most ``max_frames / 80``). Two start protocols:

- ``gt`` (default): the ground-truth position and heading;
- ``random``: the same position with a heading drawn uniformly from the circle, since a user's start rarely
  faces the goal while ground-truth headings mostly do.

Scores (``metrics`` of the JSON; the same for the ground truth itself under ``ground_truth``):

- ``fid``, ``diversity``, ``r_precision`` (top-1/2/3, pools of 32 distinct texts), ``mm_dist``: HumanML3D's protocol
  on the embeddings of the learned evaluator (scemos_jax/training/evaluator_run.py). FID compares the generated
  motions with the ground-truth segments of the same annotations; the ground-truth row's FID is the one between
  two random halves of the ground truth (the sampling floor at that size). Diversity: 300 random pairs. The
  sampling metrics are repeated 20 times: ``{"mean", "conf95"}``.
- ``pfc``: EDGE's physical foot contact score (x 10^4); ``foot_skating_cm_s``: mean horizontal speed of foot
  joints in contact with the surface under them; ``contact``: fraction of frames whose lowest sole is within
  5 cm of the surface; ``penetration_mean_mm`` / ``_max_mm``: the body model of scemos_jax/evaluation/metrics.py
  against the scene's height raster. Per motion, then averaged over motions (max: over all).
- ``goal_accuracy`` (paper Table A.2: "navigates to within 0.5 m of the target object"): over the annotations
  that start *farther* than 0.5 m from their goal (they have to get there: ``goal_samples`` of them), the
  fraction whose final pelvis ends within 0.5 m (ground plane) of the goal. The goal is the *footprint* of
  the annotation's target object (distance 0 inside it), and for annotations without a target the
  ground-truth pelvis at the annotation's last frame. ``goal_accuracy_object``: the same over annotations with
  a target object; ``goal_accuracy_all``: over every annotation, including the ones that start within reach
  (sit down, stand up, stay seated: ``goal_at_start`` of them, which is what standing still scores);
  ``goal_distance_m``: the mean final distance of the annotations that have to move.
- ``scene_violations``: the fraction of all frames whose pelvis is outside the walkable floor rectangle or inside
  the footprint of a wall or a furniture object it is not meant to touch. Meant to be touched: the target, and
  any object whose footprint the ground-truth pelvis enters during the annotation (a seat it gets up from).
- ``per_sample_goal_distance_m`` / ``per_sample_violation_frames``: per annotation, in the order of the
  evaluated samples, the final goal distance and the number of violating frames (where the misses lie).
- ``direction_cosine``: cosine between the generated and the ground-truth ground-plane displacement from start
  to end, over the annotations whose ground truth moves at least 0.5 m (does it go the right way).
- ``seam_jump_m`` / ``frame_jump_m``: the largest joint displacement (m) from one frame to the next within the
  ``SEAM_WINDOW`` steps up to each segment boundary (where a seam or its cross-fade lies; mean over
  boundaries), and the same over spans of that length that touch no boundary (ordinary motion).

``oracle=True`` (``--oracle-tokens``) replaces the planner's tokens by the tokenizer's codes of the ground-truth
windows at the same places (the first at the annotation's start, each next one where the previous one's
overlap begins): the ceiling of the tokenizer, causal decoding and refiner on these scores, which tells a
planner's failures from theirs. ``oracle_goal=True`` (``--oracle-goal``, planners with ``model.goal_input``)
feeds the token decoder the true target's centre instead of the goal head's: how well it walks to a goal it is
told, apart from how well it finds one. ``goal_head_error_m``: for planners with a view goal head, the mean
distance (m) between where the head puts the target at the first segment's start and the target's footprint
centre, over the annotations with a target (the grounding in the room, from the start the protocol gives).
``candidates`` > 1 (``--candidates N``): every segment keeps the best of N plans (the greedy one and N - 1
sampled ones) by :func:`scemos_jax.generation.candidate_scores`, on scene violations (``select="scene"``) or also
on the distance to the goal head's target (``"goal"``; with ``oracle_goal`` the true target's);
``max_candidates`` (``--max-candidates M``): N more at a time while the best still scores above 0, up to M.

The evaluator must have been trained on the run's dataset (checked by dataset digest). Deterministic for a seed:
sample choice, random headings, the generation seeds (``seed + k``) and the metrics' pools. Writes the JSON
(atomically) and a markdown row (:func:`markdown_rows`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from scemos_jax import fileio
from scemos_jax.data.segments import motion_features, normalize_masked, pad_motion, segment_index
from scemos_jax.data.windows import WINDOW
from scemos_jax.evaluation import generation_metrics as gm
from scemos_jax.evaluation import metrics

GOAL_RADIUS = 0.5  # m, paper Table A.2
SEAM_WINDOW = 17  # frames before a segment's first one that seam_jump_m looks at (a 16-frame cross-fade + 1)
MIN_DISPLACEMENT = 0.5  # m: annotations whose ground truth moves this far count for direction_cosine
PROTOCOLS = ("gt", "random")
COLUMNS = (
    ("FID", "fid", "{:.3f}"), ("Div.", "diversity", "{:.3f}"), ("R@1", "r_precision.top1", "{:.3f}"),
    ("R@3", "r_precision.top3", "{:.3f}"), ("MM-Dist", "mm_dist", "{:.3f}"), ("PFC", "pfc", "{:.3f}"),
    ("Skate (cm/s)", "foot_skating_cm_s", "{:.2f}"), ("Contact", "contact", "{:.3f}"),
    ("Pen. mean (mm)", "penetration_mean_mm", "{:.1f}"), ("Pen. max (mm)", "penetration_max_mm", "{:.0f}"),
    ("Goal acc.", "goal_accuracy", "{:.3f}"), ("Goal acc. (object)", "goal_accuracy_object", "{:.3f}"),
    ("Violations", "scene_violations", "{:.3f}"), ("Dir. cos", "direction_cosine", "{:.2f}"),
)  # fmt: skip


@dataclasses.dataclass
class Sample:
    """One annotation to generate for, with what its scores need from the ground truth."""

    seq: int
    start: int
    end: int
    text: int  # index into Dataset.texts
    scene: str
    target: str | None
    pose: tuple[float, float, float]  # start (x, z, heading) used for generation
    segments: int


def sample_annotations(ds, split: str, samples: int | None, seed: int, heading: str, max_frames: int) -> list[Sample]:
    """The annotations to evaluate (all when ``samples`` is None or larger), in dataset order."""
    if heading not in PROTOCOLS:
        raise ValueError(f"heading must be one of {PROTOCOLS}, got {heading!r}")
    segs = segment_index(ds, split)
    if len(segs) == 0:
        raise ValueError(f"{ds.root}: split {split!r} has no annotated segments to generate for")
    rng = np.random.default_rng([seed, 17])
    if not samples or samples >= len(segs):
        chosen = np.arange(len(segs))
    else:
        chosen = np.sort(rng.choice(len(segs), samples, replace=False))
    headings = rng.uniform(-math.pi, math.pi, len(segs))  # drawn for all, so a sample's heading is fixed
    from scemos_jax.data.planner_data import window_starts

    poses = window_starts(ds, segs[chosen, :2])  # [N, 3] the true pose at each annotation's first frame
    out = []
    for k, (x, z, h) in zip(chosen, poses.tolist()):
        si, a, b, tid = (int(v) for v in segs[k])
        seq = ds.sequences[si]
        span = next(t for t in seq.texts if (t.start, t.end) == (a, b) and ds.text_index[t.text] == tid)
        pose = (x, z, h)
        if heading == "random":
            pose = (pose[0], pose[1], float(headings[k]))
        n_seg = int(np.clip(math.ceil((b - a) / WINDOW), 1, max(1, max_frames // WINDOW)))
        out.append(Sample(si, a, b, tid, seq.scene, span.target, pose, n_seg))
    return out


def _oracle_tokens(encode, gen, ds, s: Sample) -> np.ndarray:
    """The tokenizer's codes [segments, n] (``encode(state, normalised features)``) of the ground-truth windows
    the generation's segments stand for: window k starts at ``s.start + k * (80 - 4 * overlap)`` (clamped to the
    sequence)."""
    from scemos_jax.data.windows import window_features
    from scemos_jax.generation import DEFAULT_OVERLAP

    cfg = gen.tok_stage.cfg
    n_frames = cfg.num_tokens * cfg.frames_per_token
    hop = n_frames - DEFAULT_OVERLAP * cfg.frames_per_token
    length = ds.sequences[s.seq].length
    starts = [min(s.start + k * hop, max(length - n_frames, 0)) for k in range(s.segments)]
    feats, _ = window_features(ds, np.asarray([[s.seq, a] for a in starts], np.int64), n_frames)
    feats = np.asarray(ds.normalizer.normalize(feats), np.float32)
    return np.asarray(encode(gen.tok_state, feats))


class _SceneInfo:
    """Per scene: the height raster and the footprints the violation and goal scores need."""

    def __init__(self, ds, scene: str, raster_cell: float):
        from scemos_jax.generation import footprints, load_scene
        from scemos_jax.scene.raster import scene_raster

        self.scene = load_scene(scene, ds, raster_cell)  # what generation runs in, loaded once per scene
        self.meta = self.scene.meta
        cache = ds.root / "cache" / "rasters" / f"{scene}.raster-{raster_cell * 1000:g}mm.npz"
        self.raster = scene_raster(ds.scene_mesh_path(scene), raster_cell, cache=cache)  # the unpadded float64 one
        objs = [o for o in self.meta.objects if o.label != "floor"]
        self.names = [o.name for o in objs]
        self.lo, self.hi = footprints(objs)

    def exempt(self, target: str | None, gt_pelvis_xz: np.ndarray) -> np.ndarray:
        """[K] bool: the target and every object whose footprint the ground-truth pelvis enters."""
        inside = ((gt_pelvis_xz[:, None] > self.lo[None]) & (gt_pelvis_xz[:, None] < self.hi[None])).all(-1).any(0)
        return inside | np.asarray([n == target for n in self.names], bool)

    def violations(self, pelvis_xz: np.ndarray, exempt: np.ndarray) -> np.ndarray:
        return gm.scene_violation_frames(pelvis_xz, np.asarray(self.meta.floor_min), np.asarray(self.meta.floor_max),
                                         self.lo, self.hi, exempt)  # fmt: skip

    def centre(self, target: str) -> np.ndarray:
        """The ground-plane centre (x, z) of an object's footprint (what the goal head is trained to find)."""
        k = self.names.index(target)
        return (self.lo[k] + self.hi[k]) / 2

    def goal_distance(self, target: str | None, xz: np.ndarray, gt_end_xz: np.ndarray) -> float:
        if target is None:
            return float(np.linalg.norm(np.asarray(xz) - gt_end_xz))
        k = self.names.index(target)
        return float(gm.footprint_distance(np.asarray(xz, np.float64), self.lo[k], self.hi[k]))


def _motion_scores(positions: list[np.ndarray], samples: list[Sample], scenes: dict, ds) -> dict:
    """Physical, goal, violation and direction scores of world motions [T_k, J, 3], one per sample."""
    per = {k: [] for k in ("skate", "contact", "pen_mean", "pen_max", "goal", "goal0", "viol", "frames", "cos")}
    has_target = np.asarray([s.target is not None for s in samples])
    for pos, s in zip(positions, samples):
        info = scenes[s.scene]
        seq = ds.sequences[s.seq]
        gt = np.asarray(ds.positions[seq.offset + s.start : seq.offset + s.end, 0][:, [0, 2]], np.float64)
        per["skate"].append(gm.foot_skating(pos, info.raster))
        per["contact"].append(metrics.foot_contact_score(pos, info.raster))
        pen = metrics.penetration(pos, info.raster)
        per["pen_mean"].append(pen["mean_mm"])
        per["pen_max"].append(pen["max_mm"])
        per["goal"].append(info.goal_distance(s.target, pos[-1, 0, [0, 2]], gt[-1]))
        per["goal0"].append(info.goal_distance(s.target, pos[0, 0, [0, 2]], gt[-1]))
        v = info.violations(np.asarray(pos[:, 0, [0, 2]], np.float64), info.exempt(s.target, gt))
        per["viol"].append(float(v.sum()))
        per["frames"].append(len(pos))
        d_gt, d = gt[-1] - gt[0], pos[-1, 0, [0, 2]] - pos[0, 0, [0, 2]]
        if np.linalg.norm(d_gt) >= MIN_DISPLACEMENT:
            per["cos"].append(float(d @ d_gt / max(np.linalg.norm(d) * np.linalg.norm(d_gt), 1e-9)))
    goal, goal0 = np.asarray(per["goal"]), np.asarray(per["goal0"])
    move = goal0 > GOAL_RADIUS  # annotations that have to get to their goal
    reach = lambda sel: gm.goal_accuracy(goal[sel], GOAL_RADIUS) if sel.any() else None  # noqa: E731
    return {
        "pfc": gm.pfc_score(positions),
        "foot_skating_cm_s": float(np.mean(per["skate"])),
        "contact": float(np.mean(per["contact"])),
        "penetration_mean_mm": float(np.mean(per["pen_mean"])),
        "penetration_max_mm": float(np.max(per["pen_max"])),
        "goal_accuracy": reach(move),
        "goal_accuracy_object": reach(move & has_target),
        "goal_accuracy_all": gm.goal_accuracy(goal, GOAL_RADIUS),
        "goal_at_start": gm.goal_accuracy(goal0, GOAL_RADIUS),
        "goal_samples": int(move.sum()),
        "goal_distance_m": float(goal[move].mean()) if move.any() else None,
        "scene_violations": float(np.sum(per["viol"]) / np.sum(per["frames"])),
        "direction_cosine": float(np.mean(per["cos"])) if per["cos"] else None,
        "direction_samples": len(per["cos"]),
        "per_sample_goal_distance_m": [round(float(g), 3) for g in goal],
        "per_sample_violation_frames": [int(v) for v in per["viol"]],
    }


def seam_scores(positions: list[np.ndarray], boundaries: list[np.ndarray], window: int = SEAM_WINDOW) -> dict:
    """Largest joint step (m) from one frame to the next within the ``window`` steps up to each segment's first
    frame (where a seam, or its cross-fade, lies; mean over boundaries), and the same statistic over the
    ``window``-step spans that touch no boundary (ordinary motion), over motions [T_k, J, 3] with their segment
    start frames."""
    at, other = [], []
    for pos, b in zip(positions, boundaries):
        step = np.linalg.norm(np.diff(pos, axis=0), axis=-1).max(axis=-1)  # [T-1]
        near = np.zeros(len(step), bool)
        for f in np.asarray(b, np.int64):
            near[max(f - window, 0) : f] = True
            at.append(float(step[max(f - window, 0) : f].max()))
        for a in range(0, len(step) - window + 1, window):
            if not near[a : a + window].any():
                other.append(float(step[a : a + window].max()))
    return {"seam_jump_m": float(np.mean(at)) if at else None,
            "frame_jump_m": float(np.mean(other)) if other else None}  # fmt: skip


def _embedding_scores(ev, motion_emb, text_emb, text_ids, reference_emb, seed: int) -> dict:
    from scemos_jax.training.evaluator_run import R_PRECISION_REPEATS, half_split_fid, text_motion_metrics

    out = text_motion_metrics(motion_emb, text_emb, text_ids, seed=seed)
    out["diversity"] = gm.repeated(lambda rng: gm.diversity(motion_emb, 300, rng), R_PRECISION_REPEATS, seed)["value"]
    out["fid"] = (
        half_split_fid(motion_emb, seed) if reference_emb is None else gm.frechet_distance(motion_emb, reference_emb)
    )
    return out


def evaluate_generation(run: str | Path, evaluator: str | Path, *, split: str = "test", samples: int | None = None,
                        seed: int = 0, heading: str = "gt", refine: bool | str = "horizontal", guidance: float = 2.0,
                        name: str | None = None, progress: bool = True, generator=None,
                        oracle: bool = False, oracle_goal: bool = False, candidates: int = 1,
                        select: str = "scene", max_candidates: int | None = None,
                        goal_readout: str = "mode", temperature: float = 1.0,
                        goal_views: int | None = None) -> dict:  # fmt: skip
    """Generates for the split's annotations with the run in ``run`` and scores it (module docstring)."""
    from scemos_jax.generation import GOAL_RULE, GOAL_VIEWS, Generator
    from scemos_jax.training.evaluator_run import load_evaluator

    goal_views = GOAL_VIEWS if goal_views is None else goal_views

    t0 = time.perf_counter()
    gen = generator or Generator.load(run)
    ds = gen.dataset
    ev = load_evaluator(evaluator)
    ev.check_dataset(ds, f"the run {run}")
    todo = sample_annotations(ds, split, samples, seed, heading, ev.max_frames)
    scenes = {s: _SceneInfo(ds, s, gen.raster_cell) for s in sorted({x.scene for x in todo})}
    encode = jax.jit(lambda st, f: gen.tok_stage.encode_tokens(st, {"features": f}, None)) if oracle else None
    if oracle_goal and not gen.plan_stage.cfg.goal_input:
        raise ValueError(f"{run}: --oracle-goal needs a planner that takes a goal (model.goal_input)")
    gen_pos, feats, frames, seams, head_err = [], [], [], [], []
    timings = {}
    for k, s in enumerate(tqdm(todo, desc=f"generate {split} ({heading} headings)", disable=not progress)):
        toks = _oracle_tokens(encode, gen, ds, s) if oracle else None
        target = None if s.target is None else scenes[s.scene].centre(s.target)
        result, _ = gen.generate(scenes[s.scene].scene, ds.texts[s.text], start=s.pose, segments=s.segments,
                                 seed=seed + k, guidance=guidance, refine=refine, allow_inside=True,
                                 tokens=toks, goal_at=target if oracle_goal else None,
                                 candidates=candidates, select=select, max_candidates=max_candidates,
                                 goal_readout=goal_readout, temperature=temperature,
                                 goal_views=goal_views)  # fmt: skip
        if target is not None and result.goals is not None and np.isfinite(result.goals[0]).all():
            head_err.append(float(np.linalg.norm(result.goals[0] - target)))
        gen_pos.append(np.asarray(result.positions, np.float64))
        seams.append(result.segment_frames[1:])
        p, r, c, m = pad_motion(result.positions, result.rotations, result.contacts, ev.max_frames)
        f = motion_features(p, r, c, m)
        feats.append(normalize_masked(ds.normalizer, f, m))
        frames.append(m)
        for key, v in result.timings.items():
            timings[key] = timings.get(key, 0.0) + v
    segs = np.asarray([(s.seq, s.start, s.end, s.text) for s in todo], np.int64)
    text_ids = segs[:, 3]
    gt_emb = ev.embed_segments(segs)
    text_emb = ev.embed_texts(text_ids)
    gen_emb = ev.embed_motions(np.stack(feats), np.stack(frames))
    gt_pos = [np.asarray(ds.positions[ds.sequences[s.seq].offset + s.start : ds.sequences[s.seq].offset + s.end],
                         np.float64) for s in todo]  # fmt: skip
    record = {
        "name": name or Path(run).name,
        "run": str(run),
        "evaluator": str(evaluator),
        "dataset": str(ds.root),
        "split": split,
        "heading": heading,
        "refine": "all" if refine is True else refine,
        "oracle_tokens": bool(oracle),
        "oracle_goal": bool(oracle_goal),
        "candidates": int(candidates),
        "max_candidates": int(max_candidates or candidates),
        "select": select,
        **GOAL_RULE,  # what select="goal" measures a plan's miss from, and which box its goal may enter
        "goal_readout": goal_readout,
        "goal_views": int(goal_views),
        "temperature": temperature,
        "guidance": guidance,
        "seed": seed,
        "num_samples": len(todo),
        "evaluator_step": int(ev.state.step),
        "planner_step": int(gen.plan_state.step),
        "planner_rooms": planner_rooms(Path(run), ds),
        "metrics": _embedding_scores(ev, gen_emb, text_emb, text_ids, gt_emb, seed)
        | _motion_scores(gen_pos, todo, scenes, ds)
        | seam_scores(gen_pos, seams)
        | {"goal_head_error_m": float(np.mean(head_err)) if head_err else None},
        "ground_truth": _embedding_scores(ev, gt_emb, text_emb, text_ids, None, seed)
        | _motion_scores(gt_pos, todo, scenes, ds),
        "generation_seconds": {k: round(v, 2) for k, v in timings.items()},
        "seconds": round(time.perf_counter() - t0, 1),
    }
    return record


def planner_rooms(run: Path, ds) -> int | None:
    """How many rooms the run's planner was trained on (its split's, or the first ``data.max_scenes`` of them);
    None when the run folder has no planner config (a generator built in memory)."""
    path = run / "planner" / "config.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text()).get("data", {})
    rooms = sum(s.split == data.get("split", "train") for s in ds.scenes)
    return int(data.get("max_scenes") or rooms)


def _get(m: dict, key: str):
    for part in key.split("."):
        m = m.get(part) if isinstance(m, dict) else None
    return m["mean"] if isinstance(m, dict) and "mean" in m else m


def markdown_header() -> str:
    names = ["Row", "Starts"] + [c[0] for c in COLUMNS]
    return "| " + " | ".join(names) + " |\n|" + "---|" * len(names)


def markdown_row(label: str, heading: str, metrics_: dict) -> str:
    cells = []
    for _, key, fmt in COLUMNS:
        v = _get(metrics_, key)
        cells.append("-" if v is None else fmt.format(v))
    return f"| {label} | {heading} | " + " | ".join(cells) + " |"


def markdown_rows(record: dict, ground_truth: bool = True) -> str:
    """The record's row (and the ground truth's, first) in the :func:`markdown_header` table."""
    rows = [markdown_row("ground truth", record["heading"], record["ground_truth"])] if ground_truth else []
    rows.append(markdown_row(record["name"], record["heading"], record["metrics"]))
    return "\n".join(rows)


def eval_generation_main(run, evaluator, out, *, split="test", samples=None, seed=0, heading="gt", refine="horizontal",
                         guidance=2.0, name=None, progress=True, oracle=False, oracle_goal=False,
                         candidates=1, select="scene", max_candidates=None, goal_readout="mode",
                         temperature=1.0, goal_views=None) -> int:  # fmt: skip
    """What ``scemos eval generation`` runs: writes ``out`` (JSON) and ``out`` with ``.md`` (the table rows)."""
    record = evaluate_generation(run, evaluator, split=split, samples=samples, seed=seed, heading=heading,
                                 refine=refine, guidance=guidance, name=name, progress=progress,
                                 oracle=oracle, oracle_goal=oracle_goal, candidates=candidates,
                                 select=select, max_candidates=max_candidates,
                                 goal_readout=goal_readout, temperature=temperature,
                                 goal_views=goal_views)  # fmt: skip
    out = Path(out)
    fileio.write_json(out, record)
    table = markdown_header() + "\n" + markdown_rows(record) + "\n"
    fileio.write_bytes(out.with_suffix(".md"), table.encode())
    print(f"{record['name']} on {split} ({record['num_samples']} annotations, {heading} headings, "
          f"refine={record['refine']}) in {record['seconds']} s:")  # fmt: skip
    print(table, end="")
    print(f"wrote {out} and {out.with_suffix('.md')}")
    return 0
