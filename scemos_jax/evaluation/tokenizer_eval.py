"""Tokenizer evaluation (paper Table 2): reconstruct every window of a split through the codebook and score it.

``scemos eval tokenizer --workdir DIR [--split test]`` restores the latest checkpoint of a
``scemos train tokenizer`` run (its ``config.json`` names the dataset and the model), runs the stage's
``eval_step`` over all windows of the split (non-shuffled, the last batch padded and masked), decodes the
reconstructed and the ground-truth features to world joint positions (``motion.decode_world_positions`` with
each window's start pose; metres, y up) and computes, against the dataset's scene height rasters:

* ``mpjpe_mm``            mean per-joint position error (mm), root path included (:func:`metrics.mpjpe`)
* ``mpjve_mm``            mean per-frame per-joint velocity error, mm per frame at 20 fps (:func:`metrics.mpjve`)
* ``contact``             foot contact score of the reconstruction: fraction of frames whose lowest foot sole
                          is within ``eval.contact_tol`` (5 cm) of the surface under it
                          (:func:`metrics.foot_contact_score`)
* ``contact_label_acc``   agreement of the decoded contact channels with the ground truth's (threshold 0.5)
* ``penetration_mean_mm`` / ``penetration_max_mm``  body-into-scene depth (:func:`metrics.penetration`). Body
                          model: 5 points per bone along the 21 bones of the 22-joint skeleton (both joints
                          included), each a sphere with the bone's radius (``metrics.BONE_RADIUS``, 3-9 cm); a
                          point at (x, y, z) with radius r penetrates by ``max(0, s(x, z) - (y - r))`` where s is
                          the top-surface height raster of the scene (2 cm cells). A frame counts its deepest
                          point; the mean is over all frames (0 when none penetrates), the max over all frames.
                          Exact for 2.5D geometry; a body part under an overhang (a table top) counts as inside.
* ``penetration_scene_mean_mm`` / ``_max_mm``  the same over the points above the walkable floor only (floor and
                          furniture), and ``penetration_wall_mean_mm`` / ``_max_mm`` over the points in the walls
                          (outside the scene's ``floor_min`` / ``floor_max`` rectangle shrunk by one raster cell,
                          ``metrics.WALL_MARGIN``); ``wall_frames``: the fraction of frames with a point in a wall.
                          The walls are 2.5 m columns of the raster, so one window that drifts into a wall would
                          otherwise set the max to ~2.5 m and dominate the mean.
* ``codebook_usage`` / ``codebook_perplexity``  fraction of the K codes used on the split, exp(entropy)

Diagnostics that split the position error: ``mpjpe_local_mm`` (joints relative to the pelvis, per frame: the
pose without the root path; the MPJPE of MoMask-style tokenizer evaluations, which subtract the pelvis of each
frame from both the prediction and the ground truth), ``root_error_mm`` (pelvis position) and
``root_height_error_mm`` (|pelvis y error| per frame: what the scene's surface heights determine when sitting or
stepping up).

When the dataset records activity segments per sequence (the synthetic world's ``info.sequences[id].segments``),
``breakdown`` repeats the metrics of ``GROUP_METRICS`` for *interaction* windows (at least
``INTERACTION_MIN_FRAMES`` frames of sitting down, seated, standing up or stepping up/down: the body meets a
surface other than the floor) and *locomotion* windows (the rest), which is where a scene-aware decoder should and
should not make a difference.

The same contact and penetration numbers of the ground truth are reported under ``ground_truth`` (what the
metric gives for the data itself; the synthetic world's motions are built to touch surfaces within 1 cm).
The result is written atomically to ``DIR/eval_<split>.json``; :func:`markdown_row` formats one table row.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from scemos_jax import fileio, motion
from scemos_jax.config import ConfigError
from scemos_jax.evaluation import metrics
from scemos_jax.models.tokenizer import denormalize
from scemos_jax.training.checkpoint import Checkpointer, abstract_like
from scemos_jax.training.loop import CHECKPOINT_DIR, CONFIG_FILE
from scemos_jax.training.restore import saved_config
from scemos_jax.training.tokenizer_run import make_stage, scene_rasters

BATCH_KEYS = ("features", "start", "scene", "mask")
INTERACTION_KINDS = ("sit", "sit_idle", "stand_up", "step_up", "step_down")
INTERACTION_MIN_FRAMES = 10  # 0.5 s at 20 fps
MARKDOWN_HEADER = (
    "| Variant | MPJPE (mm) | MPJVE (mm) | Contact | Pen. mean (mm) | Pen. max (mm) | Code usage | Step |\n"
    "|---|---|---|---|---|---|---|---|"
)


def eval_path(workdir: str | Path, split: str, refined: bool = False, horizontal: bool = False) -> Path:
    return Path(workdir) / f"eval_{split}{'_refined' if refined else ''}{'_xz' if refined and horizontal else ''}.json"


def _eval_fn(stage, refine=None):
    """Jitted (state, batch, context[, refiner params]) -> world positions of reconstruction and ground truth,
    contacts, codes. ``refine(params, normalised features) -> features`` replaces the reconstruction's root."""

    def fn(state, batch, context, refiner_params=None):
        out = stage.eval_step(state, batch, context)
        if refine is not None:
            mean, std = context["norm_mean"][None, None], context["norm_std"][None, None]
            refined = refine(refiner_params, (out["features_raw"] - mean) / std)
            out = dict(out, features_raw=refined * std + mean)
        gt_raw = denormalize(batch["features"], context["norm_mean"], context["norm_std"])
        return {
            "pred": motion.decode_world_positions(out["features_raw"], batch["start"]),  # [B, N, J, 3]
            "gt": motion.decode_world_positions(gt_raw, batch["start"]),
            "pred_contact": out["features_raw"][..., motion.CONTACT],  # [B, N, 4]
            "gt_contact": gt_raw[..., motion.CONTACT],
            "indices": out["indices"],  # [B, n]
        }

    return jax.jit(fn)


def interaction_windows(ds, windows: np.ndarray, length: int) -> np.ndarray | None:
    """[W] bool: window (seq, start) overlaps interaction segments by >= INTERACTION_MIN_FRAMES frames; None when
    the dataset records no segments."""
    seqs = (ds.info or {}).get("sequences")
    if not isinstance(seqs, dict) or not seqs:
        return None
    out = np.zeros(len(windows), bool)
    for i, (si, start) in enumerate(np.asarray(windows)[:, :2]):
        segments = (seqs.get(ds.sequences[int(si)].id) or {}).get("segments") or []
        overlap = sum(
            max(0, min(int(g["stop"]), start + length) - max(int(g["start"]), start))
            for g in segments
            if g.get("kind") in INTERACTION_KINDS
        )
        out[i] = overlap >= INTERACTION_MIN_FRAMES
    return out


def _masked_mean(x: np.ndarray, mask: np.ndarray) -> float:
    """Mean of per-frame values [B, N] over the valid windows (mask [B]) and all frames."""
    w = np.asarray(mask, np.float64)[:, None]
    return float((x * w).sum() / max(w.sum() * x.shape[1], 1.0))


GROUPS = ("interaction", "locomotion")
GROUP_METRICS = ("mpjpe_mm", "mpjpe_local_mm", "mpjve_mm", "root_height_error_mm", "contact", "penetration_mean_mm",
                 "penetration_scene_mean_mm", "penetration_wall_mean_mm", "wall_frames")  # fmt: skip


def _add_group(acc: dict, pred, gt, surfaces, walls, scene, mask, tol, samples, max_depth) -> dict:
    """Adds the batch's means over the windows of ``mask`` to ``acc`` (GROUP_METRICS); returns its maxima."""
    n = int(mask.sum())
    acc["mpjpe_mm"].add(metrics.mpjpe(pred, gt, mask), n)
    acc["mpjpe_local_mm"].add(metrics.mpjpe(pred - pred[..., :1, :], gt - gt[..., :1, :], mask), n)
    acc["mpjve_mm"].add(metrics.mpjve(pred, gt, mask), n)
    acc["root_height_error_mm"].add(1000.0 * _masked_mean(np.abs(pred[..., 0, 1] - gt[..., 0, 1]), mask), n)
    acc["contact"].add(metrics.foot_contact_score(pred, surfaces, scene, mask, tol=tol), n)
    pen = metrics.penetration(pred, surfaces, scene, mask, samples_per_bone=samples, max_depth=max_depth,
                              walls=walls)  # fmt: skip
    acc["penetration_mean_mm"].add(pen["mean_mm"], n)
    acc["penetration_scene_mean_mm"].add(pen["scene_mean_mm"], n)
    acc["penetration_wall_mean_mm"].add(pen["wall_mean_mm"], n)
    acc["wall_frames"].add(pen["wall_frames"], n)
    return pen


class _Mean:
    """Mean over windows of per-batch means (every window has the same number of frames)."""

    def __init__(self):
        self.total, self.count = 0.0, 0

    def add(self, value: float, n: int) -> None:
        self.total += value * n
        self.count += n

    @property
    def value(self) -> float:
        return self.total / max(self.count, 1)


def evaluate_tokenizer(
    workdir: str | Path,
    split: str = "test",
    *,
    batch_size: int | None = None,
    step: int | None = None,
    progress: bool = True,
    write: bool = True,
    refiner: str | Path | None = None,
    horizontal: bool = False,
) -> dict:
    """Scores the tokenizer of a run on every window of ``split`` (module docstring) and returns the record.

    ``batch_size`` defaults to ``config.eval.batch_size``; ``step`` to the latest checkpoint. With ``write`` the
    record is also written to ``workdir/eval_<split>.json`` (atomically). ``refiner``: a ``scemos train refiner``
    workdir whose root trajectory replaces the reconstruction's (the paper's Table 2 row A7 is the reconstruction
    *without* it); the record then goes to ``eval_<split>_refined.json``. ``horizontal``: the refiner replaces
    only the ground-plane motion, the pelvis height stays the decoder's (``eval_<split>_refined_xz.json``).
    """
    from scemos_jax.data.format import load_dataset
    from scemos_jax.data.windows import WindowLoader

    t0 = time.perf_counter()
    workdir = Path(workdir)
    cfg_path = workdir / CONFIG_FILE
    if not cfg_path.exists():
        raise ConfigError(f"{cfg_path}: not found; is {workdir} the workdir of a `scemos train tokenizer` run?")
    config = saved_config(workdir, "tokenizer")
    ev = config.get("eval") or {}
    bs = int(batch_size or ev.get("batch_size", 64))
    tol = float(ev.get("contact_tol", 0.05))
    samples = int(ev.get("samples_per_bone", 5))
    max_depth = float(ev.get("penetration_max_depth", 0.0)) or None
    ds = load_dataset(config.data.path)
    stage, context = make_stage(config, ds, workdir=workdir, progress=progress)
    scene_cfg = config.get("scene") or {}
    surfaces = scene_rasters(config, ds, workdir=workdir, progress=progress)
    walls = [(m.floor_min, m.floor_max) for m in (ds.scene_meta(s) for s in ds.scene_ids)]  # surfaces' order

    loader = WindowLoader(
        ds, split, bs, length=config.data.window, stride=config.data.stride, shuffle=False, drop_remainder=False,
        repeat=False, normalize=config.data.normalize,
    )  # fmt: skip
    ckpt = Checkpointer(workdir / CHECKPOINT_DIR)
    try:
        first = {k: v for k, v in loader.batch(np.arange(min(bs, len(loader.windows)))).items() if k in BATCH_KEYS}
        abstract = jax.eval_shape(stage.init_state, jax.random.key(0), first, context)
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        state, meta = ckpt.restore(abstract_like(abstract, device), step)
    finally:
        ckpt.close()
    if meta.get("stage") != stage.name:
        raise ConfigError(f"{workdir / CHECKPOINT_DIR}: holds a {meta.get('stage')!r} run, not a tokenizer run")
    if meta.get("encoders") not in (None, stage.encoder_ids):
        raise ConfigError(
            f"{workdir / CHECKPOINT_DIR}: the run was trained with {meta.get('encoders')}, but the dataset now gives "
            f"{stage.encoder_ids} (another dataset or changed scenes?)"
        )
    context = jax.device_put(context, device)
    refiner_params = None
    if refiner is not None:
        from scemos_jax.training.refiner_run import load_refiner

        ref_stage, ref_state, _, _, _ = load_refiner(refiner, dataset=ds)  # refuses other feature statistics
        refiner_params = ref_state.params
    fn = _eval_fn(stage, None if refiner is None else functools.partial(ref_stage.refine,
                                                                         horizontal_only=horizontal))  # fmt: skip

    extra = ("contact_label_acc", "root_error_mm", "gt_contact", "gt_penetration_mean_mm",
             "gt_penetration_scene_mean_mm")  # fmt: skip
    means = {k: _Mean() for k in (*GROUP_METRICS, *extra)}
    pen_max = {"max_mm": 0.0, "scene_max_mm": 0.0, "wall_max_mm": 0.0}
    gt_pen_max = {"max_mm": 0.0, "scene_max_mm": 0.0}
    interaction = interaction_windows(ds, loader.windows, config.data.window)
    groups = {} if interaction is None else {g: {k: _Mean() for k in GROUP_METRICS} for g in GROUPS}
    codes = []
    for batch in tqdm(loader, total=len(loader), desc=f"eval {split}", disable=not progress, unit="batch"):
        out = jax.device_get(fn(state, {k: batch[k] for k in BATCH_KEYS}, context, refiner_params))
        mask, scene = batch["mask"], batch["scene"]
        n = int(mask.sum())
        pred, gt = out["pred"], out["gt"]
        pen = _add_group(means, pred, gt, surfaces, walls, scene, mask, tol, samples, max_depth)
        pen_max = {k: max(v, pen[k]) for k, v in pen_max.items()}
        root_err = pred[..., 0, :] - gt[..., 0, :]  # [B, N, 3] metres
        means["root_error_mm"].add(1000.0 * _masked_mean(np.linalg.norm(root_err, axis=-1), mask), n)
        means["gt_contact"].add(metrics.foot_contact_score(gt, surfaces, scene, mask, tol=tol), n)
        means["contact_label_acc"].add(metrics.contact_accuracy(out["pred_contact"], out["gt_contact"], mask), n)
        gpen = metrics.penetration(gt, surfaces, scene, mask, samples_per_bone=samples, max_depth=max_depth,
                                   walls=walls)  # fmt: skip
        means["gt_penetration_mean_mm"].add(gpen["mean_mm"], n)
        means["gt_penetration_scene_mean_mm"].add(gpen["scene_mean_mm"], n)
        gt_pen_max = {k: max(v, gpen[k]) for k, v in gt_pen_max.items()}
        codes.append(np.asarray(out["indices"])[mask])
        if groups:
            inter = interaction[batch["window"]]
            for g, sel in zip(GROUPS, (inter, ~inter)):
                gm = mask & sel
                if gm.any():
                    _add_group(groups[g], pred, gt, surfaces, walls, scene, gm, tol, samples, max_depth)
    usage = metrics.codebook_usage(np.concatenate(codes), stage.cfg.codebook_size)

    record = {
        "name": str(config.get("name", "")) or Path(workdir).name,
        "variant": str(config.get("variant", "")),
        "workdir": str(workdir),
        "refiner": None if refiner is None else str(refiner),
        "refiner_horizontal_only": bool(horizontal),
        "dataset": str(ds.root),
        "split": split,
        "step": int(meta["step"]),
        "num_windows": means["mpjpe_mm"].count,
        "window": config.data.window,
        "stride": config.data.stride,
        "metrics": {
            "mpjpe_mm": means["mpjpe_mm"].value,
            "mpjve_mm": means["mpjve_mm"].value,
            "contact": means["contact"].value,
            "contact_label_acc": means["contact_label_acc"].value,
            "penetration_mean_mm": means["penetration_mean_mm"].value,
            "penetration_max_mm": pen_max["max_mm"],
            "penetration_scene_mean_mm": means["penetration_scene_mean_mm"].value,
            "penetration_scene_max_mm": pen_max["scene_max_mm"],
            "penetration_wall_mean_mm": means["penetration_wall_mean_mm"].value,
            "penetration_wall_max_mm": pen_max["wall_max_mm"],
            "wall_frames": means["wall_frames"].value,
            "codebook_usage": usage["usage"],
            "codebook_perplexity": usage["perplexity"],
            "mpjpe_local_mm": means["mpjpe_local_mm"].value,
            "root_error_mm": means["root_error_mm"].value,
            "root_height_error_mm": means["root_height_error_mm"].value,
        },
        "ground_truth": {
            "contact": means["gt_contact"].value,
            "penetration_mean_mm": means["gt_penetration_mean_mm"].value,
            "penetration_max_mm": gt_pen_max["max_mm"],
            "penetration_scene_mean_mm": means["gt_penetration_scene_mean_mm"].value,
            "penetration_scene_max_mm": gt_pen_max["scene_max_mm"],
        },
        "breakdown": {
            g: {"num_windows": v["mpjpe_mm"].count, **{k: m.value for k, m in v.items()}} for g, v in groups.items()
        },
        "settings": {
            "contact_tol_m": tol,
            "samples_per_bone": samples,
            "penetration_max_depth_m": max_depth,
            "wall_margin_m": metrics.WALL_MARGIN,
            "raster_cell_m": float(scene_cfg.get("raster_cell", 0.02)),
            "body_model": "5 spheres per bone on the 21 bones (radii metrics.BONE_RADIUS), 2.5D top-surface rule",
            "codebook_size": stage.cfg.codebook_size,
        },
        "seconds": time.perf_counter() - t0,
    }
    if write:
        fileio.write_json(eval_path(workdir, split, refiner is not None, horizontal), record)
    return record


def markdown_row(record: dict) -> str:
    """One row of :data:`MARKDOWN_HEADER` for an :func:`evaluate_tokenizer` record."""
    m = record["metrics"]
    return (
        f"| {record['name']} | {m['mpjpe_mm']:.2f} | {m['mpjve_mm']:.2f} | {m['contact']:.3f} | "
        f"{m['penetration_mean_mm']:.2f} | {m['penetration_max_mm']:.1f} | {m['codebook_usage']:.3f} | "
        f"{record['step']} |"
    )


def eval_tokenizer_main(workdir: str | Path, split: str = "test", *, batch_size: int | None = None,
                        progress: bool = True, refiner: str | Path | None = None, horizontal: bool = False,
                        step: int | None = None, out: str | Path | None = None) -> str:  # fmt: skip
    """What ``scemos eval tokenizer`` runs: evaluates (the checkpoint of ``step``, default the latest), writes the
    JSON (to ``out``, default :func:`eval_path`), prints and returns the markdown row."""
    record = evaluate_tokenizer(workdir, split, batch_size=batch_size, progress=progress, refiner=refiner,
                                horizontal=horizontal, step=step, write=out is None)  # fmt: skip
    if out is not None:
        fileio.write_json(out, record)
    row = markdown_row(record)
    gt = record["ground_truth"]
    print(f"{record['name']} on {split} ({record['num_windows']} windows, step {record['step']}):")
    print(MARKDOWN_HEADER)
    print(row)
    print(
        f"ground truth: contact {gt['contact']:.3f}, penetration {gt['penetration_mean_mm']:.2f} / "
        f"{gt['penetration_max_mm']:.1f} mm; wrote {out or eval_path(workdir, split, refiner is not None, horizontal)}"
    )
    return row
