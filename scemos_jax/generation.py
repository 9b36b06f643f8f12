"""The generation loop (paper Sec. 3.4): text and scene in, motion out.

For each 80-frame segment:
1. render the bird's-eye view of the scene for the character's current position (scemos_jax/scene/bev.py)
   and encode it with the frozen image encoder, plus the pose channels (scemos_jax/data/planner_data.py);
2. plan the segment's motion tokens with the planner from the text and image features (greedy argmax as the
   paper, or temperature/top-k sampling; classifier-free guidance scale); a goal-input planner with a view goal
   head is fed the point where that head's attention peaks nearest its mean (``goal_readout="mode"``), not the mean;
3. decode the tokens *causally*, token by token: token i's heightmap is sampled where the body stands at the
   last frame of token i-1, decoded from the tokens so far (token 0: at the segment's start). This runs as one
   jitted ``lax.scan`` on the device that decodes each token once, carrying the decoder's convolution states
   (the decoder is causal, so frames already decoded never change when a later heightmap is added);
4. refine the root trajectory with the refiner (it predicts the root from the local joint features);
5. (``candidates > 1``) plan that many token sequences at once -- the greedy one and sampled ones -- decode
   them in one batch and keep the one that leaves the walkable floor and enters furniture least (the greedy one
   on ties) and, with ``select="goal"`` and a view goal head, ends nearest the target that head reads off the
   view (:func:`candidate_scores`; the planner's inputs stay the text and the view, the scene's geometry is the
   user's mesh); with ``max_candidates``, more rounds of them while the best still scores above 0;
6. continue with the next segment, with a fresh view: its window starts where the last ``overlap`` tokens of
   this one begin and its plan is forced to start with those tokens, so the decoder continues the same body
   motion across the seam (``overlap=0``: a fresh window from the last frame's position and heading only).

A *run folder* holds the three trained stages as sub-folders ``tokenizer/``, ``planner/`` and ``refiner/``
(each a training workdir). :class:`Generator` loads them once; :meth:`Generator.generate` is the Python API
that ``scemos generate`` calls. The scene is a scene id of the training dataset or a mesh file (PLY/OBJ,
metres, y up) of the user's; for a mesh file the height raster is computed on the fly.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from scemos_jax import motion
from scemos_jax import rotations as R
from scemos_jax.features.encoders import PATCH_GRID
from scemos_jax.models.tokenizer import decoder_stream_state, denormalize, sample_scene_cue, token_cue_points

DEFAULT_OVERLAP = 4  # tokens (16 frames) a segment shares with the one before it
# The refiner replaces only the ground-plane motion of the root by default: replacing the pelvis height too undoes
# the scene-aware decoder's grounding (16-room world, test split: reconstruction contact 0.811 against 0.746,
# penetration 36 against 71 mm; generation contact 0.646 against 0.637, penetration 343 against 372 mm).
DEFAULT_REFINE = "horizontal"


# candidate selection (candidates > 1): a segment's score is VIOLATION_WEIGHT_M x the fraction of its frames
# whose pelvis leaves the floor or enters furniture, plus how much farther than GOAL_SLACK_M its last pelvis
# lies from the goal head's target (m); the lowest score wins, ties to the greedy plan
VIOLATION_WEIGHT_M = 4.0
GOAL_SLACK_M = 0.5
GOAL_DISTANCE = "footprint"  # what candidate_scores measures a plan's miss from (records written before: "point")
GOAL_BOXES = "named"  # which box the goal may exempt: one the prompt names (records written before: "any")
GOAL_RULE = {"goal_distance": GOAL_DISTANCE, "goal_boxes": GOAL_BOXES}  # as records of select="goal" carry them
SELECTIONS = ("scene", "goal")  # what candidate selection scores: scene violations alone, or also the goal
# where the view goal head's attention puts the target: "mode", the mean shift (radius GOAL_MODE_RADIUS_M) from its
# attention-weighted mean to the mass nearest it, fed to the planner and to candidate selection; "mean", the
# attention-weighted mean itself (what training fits, and what the planner computes for itself)
GOAL_READOUTS = ("mode", "mean")
GOAL_MODE_RADIUS_M = 1.0
# ego views the view goal head reads at each segment's start, turned by 360 / GOAL_VIEWS degrees at a time and
# pooled (models/planner.py: GoalGrounding); the planner's decoder sees the first, the body-aligned one. Chosen on
# the val rooms of the 60-room CPU recipe's two seeds from random headings (goal_views.py): the mode
# within 0.5 m of the target for 0.67 / 0.69 / 0.73 / 0.79 (seed 1) and 0.86 / 0.90 / 0.91 / 0.97 (seed 0) of
# the annotations that must move with 1 / 2 / 4 / 8 views.
GOAL_VIEWS = 8


class GenerationError(ValueError):
    """Bad generation input (prompt, run folder, scene, start pose); the message says which and why."""


# ------------------------------------------------------------------------------------------ causal decoding


def make_causal_decoder(stage, *, streaming: bool = True):
    """A jitted ``decode(state, indices [B, n], start [B, 3], scene [B], context) -> (features [B, N, D]
    normalised, cue_xz [B, n, 2], cue_heading [B, n])`` that samples each token's scene cue where the decoded
    body stands at the last frame of the previous token. Compiles once per shape.

    ``streaming=True`` decodes each token once, as the next chunk of a stream (the decoder's cached convolution
    states, ``TokenizerStage.decode_stream``), carrying the integrated root path; ``streaming=False`` is the
    reference: the whole sequence re-decoded after each token (n decodes). Both give the same frames and cue
    points (tests/test_generation_decode.py)."""
    cfg = stage.cfg
    n, down = cfg.num_tokens, cfg.frames_per_token

    def cues_of(context, scene, xz, heading):
        return sample_scene_cue(cfg, context, scene, xz, heading)

    def redecode(state, indices, start, scene, context):
        b = indices.shape[0]
        xz = jnp.zeros((b, n, 2), jnp.float32).at[:, 0].set(start[:, :2])
        heading = jnp.zeros((b, n), jnp.float32).at[:, 0].set(start[:, 2])
        if cfg.scene == "none":
            return stage.decode_tokens(state, indices, None), xz, heading

        def body(i, carry):
            xz, heading = carry
            feats = stage.decode_tokens(state, indices, cues_of(context, scene, xz, heading))
            raw = denormalize(feats, context["norm_mean"], context["norm_std"])
            pxz, ph = token_cue_points(raw, start, down)  # entry i+1: last frame of token i, already final
            nxt = jax.lax.dynamic_slice_in_dim(pxz, i + 1, 1, axis=1)
            nh = jax.lax.dynamic_slice_in_dim(ph, i + 1, 1, axis=1)
            xz = jax.lax.dynamic_update_slice_in_dim(xz, nxt, i + 1, axis=1)
            heading = jax.lax.dynamic_update_slice_in_dim(heading, nh, i + 1, axis=1)
            return xz, heading

        xz, heading = jax.lax.fori_loop(0, n - 1, body, (xz, heading))
        return stage.decode_tokens(state, indices, cues_of(context, scene, xz, heading)), xz, heading

    def stream(state, indices, start, scene, context):
        b = indices.shape[0]
        if cfg.scene == "none":
            return redecode(state, indices, start, scene, context)
        first = (jnp.arange(down) > 0).astype(jnp.float32)[None, :, None]  # frame 0's velocity is not integrated

        def body(carry, i):
            states, path, xz, heading = carry  # path: window-frame root (x, z) at the last decoded frame
            cue = cues_of(context, scene, xz[:, None], heading[:, None])
            tok = jax.lax.dynamic_slice_in_dim(indices, i, 1, axis=1)
            feats, states = stage.decode_stream(state, tok, cue, states)  # [B, down, D]
            raw = denormalize(feats, context["norm_mean"], context["norm_std"])
            vel = raw[..., motion.ROOT][..., jnp.asarray([0, 2])]  # [B, down, 2] ground-plane root velocity
            path = path + jnp.sum(vel * jnp.where(i == 0, first, 1.0), axis=1)
            last = jnp.stack([path[:, 0], raw[:, -1, motion.ROOT.start + 1], path[:, 1]], axis=-1)
            world = motion.window_to_world(last, start)  # [B, 3]
            h = motion.heading_of_rot6d(raw[:, -1, motion.ROT.start : motion.ROT.start + 6]) + start[:, 2]
            nxt = (states, path, world[:, jnp.asarray([0, 2])], jnp.arctan2(jnp.sin(h), jnp.cos(h)))
            return nxt, (feats, xz, heading)

        init = (decoder_stream_state(cfg, b), jnp.zeros((b, 2), jnp.float32), start[:, :2], start[:, 2])
        _, (feats, xz, heading) = jax.lax.scan(body, init, jnp.arange(n))
        feats = jnp.moveaxis(feats, 0, 1).reshape(b, n * down, -1)
        return feats, jnp.moveaxis(xz, 0, 1), jnp.moveaxis(heading, 0, 1)

    return jax.jit(stream if streaming else redecode)


# The image encoders that ship with the package, by the start of their id: what make_image_encoder takes
NAMED_IMAGE_ENCODERS = {"builtin-patchstats-v1-": "builtin-patchstats", "efficientnet-lite0-": "efficientnet-lite0",
                        "dinov2-vits14-imgfocus-": "dinov2-imgfocus"}  # fmt: skip


def _named_encoder(encoder_id: str):
    """The ``make_image_encoder`` argument of a shipped encoder whose id this is (None, the default, for a
    user's file, which must then be passed and is checked against the id); ``+g<N>`` for one whose id ends
    ``-g7+<N>`` (its fine grid)."""
    arg = next((arg for prefix, arg in NAMED_IMAGE_ENCODERS.items() if encoder_id.startswith(prefix)), None)
    fine = re.search(rf"-g{PATCH_GRID}\+(\d+)$", encoder_id)
    return f"{arg}+g{fine.group(1)}" if arg and fine else arg


def _crossfade(pos, quat, con, new_pos, new_quat, new_con) -> None:
    """Blends the last ``len(new_pos)`` frames of a segment (positions [T, J, 3], quaternions [T, J, 4],
    contacts [T, 4], changed in place) into the next segment's re-decoding of the same tokens: weights rise
    linearly from 1/(m+1) to m/(m+1); quaternions by normalised lerp on the same hemisphere; contacts switch
    halfway. Both decodings describe the same motion, so the blend spreads their small difference over m
    frames instead of a jump at one."""
    m = len(new_pos)
    w = (np.arange(1, m + 1, dtype=np.float32) / (m + 1))[:, None, None]
    pos[-m:] = (1 - w) * pos[-m:] + w * new_pos
    q_new = np.where(np.sum(quat[-m:] * new_quat, axis=-1, keepdims=True) < 0, -new_quat, new_quat)
    q = (1 - w) * quat[-m:] + w * q_new
    quat[-m:] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    con[-m:] = np.where(w[:, :, 0] >= 0.5, new_con, con[-m:])


# ----------------------------------------------------------------------------------------------- scenes


def candidate_scores(pelvis_xz, floor_min, floor_max, boxes_min, boxes_max, goal_xz=None, start_xz=None,
                     goal_boxes=None):  # fmt: skip
    """Scores [N] (lower is better) of N candidate segments from their world pelvis paths ``pelvis_xz`` [N, T, 2].

    ``VIOLATION_WEIGHT_M`` x the fraction of frames outside the floor rectangle or inside a box footprint
    ([K, 2] each), plus ``max(0, distance - GOAL_SLACK_M)`` when ``goal_xz`` [2] is given. Exempt are the
    boxes that contain ``start_xz`` (the seat a seated start is on) and one box for the goal: the nearest to it
    within GOAL_SLACK_M (the target; the one it lies in, else the one it lies beside) among ``goal_boxes`` ([K]
    bool, the boxes the prompt names: :func:`Scene.named_boxes`; None: any). Only one: a goal between
    two pieces of furniture does not license walking through the other, and a goal on a sofa does not license
    sitting on it when the prompt says "take a walk" (on the 60-room recipe's val split from random headings,
    103 of the 156 violating frames were such walks into a box the prompt did not name). The distance is the
    segment end's to that box's footprint, as the evaluation measures a goal reached (``GOAL_DISTANCE``; to the
    point itself where no box is that near): a plan that stops at the near end of a bed whose far end the point
    is on has reached it (on the 60-room recipe's val split from random headings: violations 0.030 -> 0.016 of
    the frames, goal accuracy 46 -> 45 of 72, against the distance to the point)."""
    from scemos_jax.evaluation.generation_metrics import footprint_distance, scene_violation_frames

    p = np.asarray(pelvis_xz, np.float64)
    lo = np.asarray(boxes_min, np.float64).reshape(-1, 2)
    hi = np.asarray(boxes_max, np.float64).reshape(-1, 2)
    exempt = np.zeros(len(lo), bool)
    if start_xz is not None and len(lo):
        exempt |= footprint_distance(np.asarray(start_xz, np.float64)[None], lo, hi) <= 0.0
    target = None  # the goal's box
    if goal_xz is not None and len(lo):
        g = np.asarray(goal_xz, np.float64)
        d = footprint_distance(g[None], lo, hi)
        if goal_boxes is not None:
            d = np.where(np.asarray(goal_boxes, bool), d, np.inf)
        # ties (a goal inside overlapping footprints): the box whose centre is nearest
        k = np.lexsort((np.linalg.norm((lo + hi) / 2 - g, axis=-1), d))[0]
        if d[k] <= GOAL_SLACK_M:
            exempt[k], target = True, k
    bad = scene_violation_frames(p, floor_min, floor_max, lo, hi, exempt)  # [N, T]
    score = VIOLATION_WEIGHT_M * bad.mean(axis=-1)
    if goal_xz is not None:
        if target is not None:  # GOAL_DISTANCE: from the goal's box, as the evaluation measures a goal reached
            to_goal = footprint_distance(p[:, -1], lo[target], hi[target])
        else:
            to_goal = np.linalg.norm(p[:, -1] - np.asarray(goal_xz, np.float64), axis=-1)
        score = score + np.maximum(to_goal - GOAL_SLACK_M, 0.0)
    return score


def footprints(objects) -> tuple[np.ndarray, np.ndarray]:
    """Ground-plane footprints (min [K, 2], max [K, 2]; x, z, float64) of scene-metadata objects."""
    lo = np.asarray([np.asarray(o.box_min)[[0, 2]] for o in objects], np.float64).reshape(-1, 2)
    hi = np.asarray([np.asarray(o.box_max)[[0, 2]] for o in objects], np.float64).reshape(-1, 2)
    return lo, hi


@dataclasses.dataclass
class Scene:
    """A scene to generate in: mesh, optional metadata, its height raster as a one-scene stack."""

    name: str
    mesh: object
    meta: object  # SceneMeta or None
    stack: object  # RasterStack with one scene
    floor_min: tuple[float, float]
    floor_max: tuple[float, float]

    @functools.cached_property
    def furniture(self) -> list:
        """The metadata's objects other than the floor and the walls (none without metadata)."""
        return [] if self.meta is None else [o for o in self.meta.objects if o.label not in ("floor", "wall")]

    @functools.cached_property
    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-plane footprints of :attr:`furniture`: :func:`footprints`."""
        return footprints(self.furniture)

    def named_boxes(self, text: str) -> np.ndarray:
        """[K] bool over :attr:`boxes`: the furniture whose label ``text`` names (``synth.texts.names_label``)."""
        from scemos_jax.synth.texts import names_label

        return np.asarray([names_label(text, o.label) for o in self.furniture], bool)

    def check_start(self, x: float, z: float, margin: float = 0.2, furniture: bool = True) -> None:
        """Refuses a start outside the walkable floor (``margin`` m from the walls) or, with ``furniture``,
        inside the footprint of an object of the scene's metadata (the object is named, with the nearest spot
        outside it)."""
        lo, hi = self.floor_min, self.floor_max
        if not (lo[0] + margin <= x <= hi[0] - margin and lo[1] + margin <= z <= hi[1] - margin):
            raise GenerationError(
                f"start position ({x:.2f}, {z:.2f}) is outside the room {self.name!r}: its floor spans x "
                f"{lo[0]:.2f}..{hi[0]:.2f}, z {lo[1]:.2f}..{hi[1]:.2f} (keep {margin} m from the walls)"
            )
        if not furniture or self.meta is None:
            return
        for o in self.furniture:
            (x0, _, z0), (x1, _, z1) = o.box_min, o.box_max
            if x0 < x < x1 and z0 < z < z1:
                # the nearest point just outside the footprint, on the side the start is closest to
                sides = [(x - x0, (x0 - margin, z)), (x1 - x, (x1 + margin, z)), (z - z0, (x, z0 - margin)),
                         (z1 - z, (x, z1 + margin))]  # fmt: skip
                spot = min(sides)[1]
                raise GenerationError(
                    f"start position ({x:.2f}, {z:.2f}) is inside the {o.color_name} {o.label} {o.name!r} of "
                    f"{self.name!r} (footprint x {x0:.2f}..{x1:.2f}, z {z0:.2f}..{z1:.2f}); start beside it, "
                    f"e.g. --start {spot[0]:.2f},{spot[1]:.2f},<heading>"
                )


def load_scene(scene: str | Path, dataset=None, raster_cell: float = 0.02) -> Scene:
    """A dataset scene (by id) or a mesh file; the mesh's floor extent bounds the valid start positions."""
    from scemos_jax.scene.mesh import load_scene_mesh
    from scemos_jax.scene.meta import load_scene_meta
    from scemos_jax.scene.raster import RasterStack, compute_height_raster, scene_raster

    if dataset is not None and str(scene) in dataset.scene_index:
        sid = str(scene)
        path = dataset.scene_mesh_path(sid)
        meta = dataset.scene_meta(sid)
        cache = dataset.root / "cache" / "rasters" / f"{sid}.raster-{raster_cell * 1000:g}mm.npz"
        raster = scene_raster(path, raster_cell, cache=cache)
        mesh = load_scene_mesh(path)
        return Scene(sid, mesh, meta, RasterStack.from_rasters([raster], [sid]), meta.floor_min, meta.floor_max)
    path = Path(scene)
    if not path.suffix:
        have = ", ".join(dataset.scene_ids[:5]) if dataset is not None else ""
        raise GenerationError(f"{scene!r} is neither a scene of the run's dataset ({have}, ...) nor a mesh file")
    mesh = load_scene_mesh(path)  # SceneMeshError (a ValueError) names the file
    meta_path = path.with_suffix(".json")
    meta = load_scene_meta(meta_path) if meta_path.exists() else None
    raster = compute_height_raster(mesh, raster_cell, source=str(path))
    if meta is not None:
        lo, hi = meta.floor_min, meta.floor_max
    else:
        b = np.asarray(mesh.bounds)
        lo, hi = (float(b[0, 0]), float(b[0, 2])), (float(b[1, 0]), float(b[1, 2]))
    return Scene(path.stem, mesh, meta, RasterStack.from_rasters([raster], [path.stem]), lo, hi)


# ------------------------------------------------------------------------------------------- generator


@dataclasses.dataclass
class GenerationResult:
    """A generated motion (world frame, metres, 20 fps)."""

    positions: np.ndarray  # [T, 22, 3]
    rotations: np.ndarray  # [T, 22, 4] quaternions (w, x, y, z): joint 0 global, others local
    contacts: np.ndarray  # [T, 4]
    tokens: np.ndarray  # [S, n] planned tokens per segment (with the forced overlap tokens)
    starts: np.ndarray  # [S, 3] start pose (x, z, heading) of each segment's window
    segment_frames: np.ndarray  # [S] first output frame of each segment
    text: str
    scene: str
    timings: dict  # seconds per stage, summed over segments
    bev: list  # the rendered view of each segment, uint8 [H, W, 3]
    fps: int = motion.FPS
    # [S, 2] world (x, z) where the planner's goal head put the target at each segment's start (NaN without a
    # view goal head, PlannerConfig.goal_head="view")
    goals: np.ndarray | None = None

    def save(self, out: str | Path, scene: Scene | None = None, gif: bool = True) -> dict[str, str]:
        """Writes motion.npz, motion.bvh, motion.glb (with the scene's mesh when given), bev_<s>.png and (with the
        scene) motion.gif into ``out``."""
        from PIL import Image

        from scemos_jax import bvh, viz
        from scemos_jax.fileio import atomic_path, write_json, write_npz
        from scemos_jax.gltf import write_glb

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        files = {}
        write_npz(out / "motion.npz", positions=self.positions, rotations=self.rotations, contacts=self.contacts,
                  tokens=self.tokens, starts=self.starts, segment_frames=self.segment_frames,
                  fps=np.int32(self.fps), **({} if self.goals is None else {"goals": self.goals}))  # fmt: skip
        files["npz"] = str(out / "motion.npz")
        bvh.write_bvh(out / "motion.bvh", self.rotations, self.positions[:, 0], fps=self.fps)
        files["bvh"] = str(out / "motion.bvh")
        # glTF 2.0 binary: the animated skeleton (and the room, when known) for Blender and three.js viewers
        write_glb(out / "motion.glb", self.rotations, self.positions[:, 0], fps=self.fps,
                  scene_mesh=None if scene is None else scene.mesh)  # fmt: skip
        files["glb"] = str(out / "motion.glb")
        for s, img in enumerate(self.bev):
            with atomic_path(out / f"bev_{s:02d}.png", ".png") as tmp:
                Image.fromarray(img).save(tmp, format="PNG")
        if gif and scene is not None:
            viz.animate(scene.mesh, scene.meta, self.positions, out / "motion.gif", every=2, caption=self.text)
            files["gif"] = str(out / "motion.gif")
        write_json(out / "generation.json", {"text": self.text, "scene": self.scene, "frames": len(self.positions),
                                             "segments": len(self.tokens), "starts": self.starts.tolist(),
                                             "timings_s": self.timings, "files": files})  # fmt: skip
        return files


class Generator:
    """The three trained stages of a run folder, loaded once, plus the frozen encoders."""

    def __init__(self, tokenizer, planner, refiner, *, dataset=None, image_encoder=None, text_encoder=None,
                 run: str | Path = "<in memory>"):  # fmt: skip
        """``tokenizer``, ``planner``, ``refiner``: (stage, state) pairs; ``dataset``: where scene ids are looked
        up (None: mesh files only). The planner stage's ``encoder_ids`` name the encoders its features came from."""
        self.run = Path(run)
        (self.tok_stage, self.tok_state), (self.plan_stage, self.plan_state) = tokenizer, planner
        self.ref_stage, self.ref_state = refiner
        self.dataset = dataset
        if self.tok_stage.cfg.scene == "voxel":
            raise GenerationError(f"{run}: generation supports heightmap and scene-agnostic tokenizers, not voxels")
        scene_ids = getattr(self.tok_stage, "encoder_ids", {}).get("scene", {})
        self.raster_cell = float(scene_ids.get("cell", 0.02))
        ids = self.plan_stage.encoder_ids
        self.render_opts = dict(ids["image"].get("render_opts") or {})
        self.image_encoder, self.text_encoder = self._encoders(image_encoder, text_encoder)
        self._decode = make_causal_decoder(self.tok_stage)
        self._refine = jax.jit(self.ref_stage.refine, static_argnums=2)
        self._uncond = {}  # guidance's unconditional prefix per input shape (planner.generate(uncond_cache=))

    @classmethod
    def load(cls, run: str | Path, *, image_encoder=None, text_encoder=None) -> Generator:
        """The stages of a run folder (``tokenizer/``, ``planner/``, ``refiner/``: training workdirs)."""
        from scemos_jax.training.planner_run import load_planner
        from scemos_jax.training.refiner_run import load_refiner
        from scemos_jax.training.restore import load_tokenizer

        run = Path(run)
        if not run.is_dir():
            raise GenerationError(f"{run}: run folder not found")
        for part in ("tokenizer", "planner", "refiner"):
            if not (run / part / "config.json").exists():
                raise GenerationError(
                    f"{run}: not a complete run folder: {run / part / 'config.json'} is missing (train it with "
                    f"`scemos train {part} --workdir {run / part} --config ...`)"
                )
        tok_stage, tok_state, _, _, dataset = load_tokenizer(run / "tokenizer")
        plan_stage, plan_state, _ = load_planner(run / "planner")
        ref_stage, ref_state, _, _, _ = load_refiner(run / "refiner", dataset=dataset)
        return cls((tok_stage, tok_state), (plan_stage, plan_state), (ref_stage, ref_state), dataset=dataset,
                   image_encoder=image_encoder, text_encoder=text_encoder, run=run)  # fmt: skip

    def _encoders(self, image_encoder, text_encoder):
        from scemos_jax.features.encoders import make_image_encoder, make_text_encoder

        ids = self.plan_stage.encoder_ids
        image_encoder = image_encoder or make_image_encoder(_named_encoder(ids["image"]["encoder"]))
        text_encoder = text_encoder or make_text_encoder(None)
        for kind, want, enc in (("image", ids["image"]["encoder"], image_encoder), ("text", ids["text"], text_encoder)):
            if want != enc.id:
                raise GenerationError(
                    f"{self.run / 'planner'}: trained with the {kind} encoder {want!r}, but {enc.id!r} is given; "
                    f"pass the same --{kind}-encoder file"
                )
        return image_encoder, text_encoder

    def _text(self, text_features):
        if self.plan_stage.cfg.text_input == "tokens":
            return jnp.asarray(text_features.tokens, jnp.float32), jnp.asarray(text_features.mask)
        return jnp.asarray(text_features.pooled, jnp.float32), None

    def plan(self, text_features, image, key, *, guidance, temperature, top_k, greedy, prefix=None,
             goal=None, rows: int = 1, greedy_first: bool = False) -> np.ndarray:  # fmt: skip
        """Motion token indices [rows, n] of one segment (always n codes: END is not allowed mid-motion), the
        first ones forced to ``prefix`` [1, m] when given; ``goal`` [1, 2] (body-frame metres) replaces the goal
        head's (goal-input planners; a diagnostic). ``rows`` > 1 plans that many from the same inputs at once
        (different samples unless ``greedy``; the conditioning and the prefix are computed once for them);
        ``greedy_first`` makes the first of them the greedy plan and the others the ``rows - 1`` that sampling
        with ``key`` draws (:func:`scemos_jax.models.planner.generate`)."""
        from scemos_jax.models.planner import generate as planner_generate

        cfg = self.plan_stage.cfg
        text, mask = self._text(text_features)
        plan = planner_generate(
            self.plan_stage.model, self.plan_state.params, text, jnp.asarray(image, jnp.float32), key,
            text_mask=mask, num_tokens=cfg.max_tokens, guidance_scale=guidance, temperature=temperature,
            top_k=top_k, greedy=greedy, allow_end=False, prefix_tokens=prefix, goal=goal, repeat=rows,
            greedy_first=greedy_first, uncond_cache=None if guidance is None else self._uncond,
        )  # fmt: skip
        return np.asarray(plan.tokens)

    def predicted_goal(self, text_features, image, readout: str = "mode") -> np.ndarray | None:
        """[2] body-frame (x, z) metres where the goal head puts the target (None without a view goal head);
        ``image`` [1, P, D] one view, or [1, K, P, D] K views of the start pose, pooled; ``readout``: one of
        GOAL_READOUTS."""
        if not self.plan_stage.cfg.view_goal:
            return None
        if readout not in GOAL_READOUTS:
            raise GenerationError(f"goal_readout must be one of {GOAL_READOUTS}, got {readout!r}")
        text, mask = self._text(text_features)
        radius = GOAL_MODE_RADIUS_M if readout == "mode" else None
        goal, _ = self._goal_fn(self.plan_state.params, text, mask, jnp.asarray(image, jnp.float32), radius)
        return np.asarray(goal)[0]

    def views(self, sc: Scene, x: float, z: float, h: float, n: int = 1, timings: dict | None = None):
        """The renders [n, H, W, 3] uint8 at (x, z) and their planner image inputs [n, P, D]: the view the
        planner sees from heading ``h``, then (ego views) ``n - 1`` more turned by 360 / n degrees at a time, for
        the view goal head (``generate(goal_views=n)``). Adds the seconds to ``timings`` "render" / "encoders"."""
        from scemos_jax.data.planner_data import image_input, pose_channels
        from scemos_jax.scene.bev import camera_yaw, render_bev, view_camera

        t = time.perf_counter()
        cams = [view_camera(sc.mesh, sc.meta, (x, z), h + 2.0 * np.pi * j / n, **self.render_opts) for j in range(n)]
        imgs = np.stack([render_bev(sc.mesh, sc.meta, (x, z), camera=c, **self.render_opts) for c in cams])
        t1 = time.perf_counter()
        pose = pose_channels(np.tile([[x, z, h]], (n, 1)), np.tile([[x, z]], (n, 1)),
                             np.array([camera_yaw(c) for c in cams]))  # fmt: skip
        image = image_input(self.image_encoder.encode(imgs), pose)
        if timings is not None:
            timings["render"] += t1 - t
            timings["encoders"] += time.perf_counter() - t1
        return imgs, image

    @functools.cached_property
    def _goal_fn(self):
        from scemos_jax.models.planner import MotionPlanner

        model = self.plan_stage.model

        def goal(p, t, m, i, radius):
            return model.apply({"params": p}, t, m, i, radius, method=MotionPlanner.predict_goal)

        return jax.jit(goal, static_argnums=4)

    def generate(
        self,
        scene: str | Path | Scene,
        text: str,
        *,
        start: tuple[float, float, float] | None = None,
        segments: int = 1,
        seed: int = 0,
        guidance: float | None = 2.0,
        temperature: float = 1.0,
        top_k: int | None = None,
        greedy: bool = True,
        refine: bool | str = DEFAULT_REFINE,
        allow_inside: bool = False,
        overlap: int = DEFAULT_OVERLAP,
        tokens: np.ndarray | None = None,
        goal_at: tuple[float, float] | None = None,
        candidates: int = 1,
        select: str = "scene",
        max_candidates: int | None = None,
        goal_readout: str = "mode",
        goal_views: int = GOAL_VIEWS,
    ) -> tuple[GenerationResult, Scene]:
        """Generates ``segments`` segments for ``text`` in ``scene`` (a scene id, a mesh file, or a :class:`Scene`
        already loaded with :func:`load_scene`) from ``start`` = (x, z, heading).

        The first segment is 80 frames. Each later one continues the motion, not just its end position: it
        starts where the last ``overlap`` tokens of the previous one begin, with those tokens forced as the first
        ones of its plan (so the causal decoder continues the same body motion); the previous segment's last
        4 x ``overlap`` frames are cross-faded into its re-decoding of them, and the 80 - 4 x ``overlap`` frames
        after them are added (``overlap=0``: a fresh 80-frame window from the last frame's position and heading;
        the pose then jumps at the seam). A start inside a piece of furniture or within 0.2 m of a wall is
        refused (GenerationError naming it) unless ``allow_inside`` (the evaluation starts where the data's pelvis
        is: seated for "stand up", on a step beside a wall). ``refine``: "horizontal" (the default) replaces
        the decoded root's ground-plane motion by the refiner's (the pelvis height stays the scene-aware
        decoder's), True / "all" the whole root trajectory, False keeps the decoder's. ``tokens`` [segments, n]
        replaces the planner's tokens (a diagnostic: the evaluation's ground-truth-token oracle); ``goal_at``
        (world x, z) replaces the goal head's target for planners that take a goal (a diagnostic: the
        evaluation's true-goal oracle). ``goal_readout`` (GOAL_READOUTS): how the view goal head's attention
        becomes its target; with "mode" that target is fed to the planner in place of its own attention-weighted
        mean; ``goal_views``: how many ego views, turned by 360 / ``goal_views`` degrees at a time, that head reads
        and pools (GOAL_VIEWS; 1 with any other view). ``candidates`` > 1: each segment plans the greedy sequence and
        ``candidates - 1`` sampled ones (``temperature``, ``top_k``), decodes them in one batch and keeps the best
        by :func:`candidate_scores`: ``select="scene"`` by scene violations alone, ``"goal"`` also by the distance
        to the goal head's target (or to ``goal_at``). ``max_candidates`` (> ``candidates``): while a segment's best
        plan still scores above 0 (for ``"scene"``: some frame leaves the floor or enters furniture), ``candidates``
        more sampled plans are drawn, decoded and scored, up to ``max_candidates`` plans in all; the best of all
        drawn is kept."""
        if not isinstance(text, str) or not text.strip():
            raise GenerationError("the prompt is empty: describe the motion, e.g. 'walk to the chair and sit down'")
        if segments < 1:
            raise GenerationError(f"segments must be >= 1, got {segments}")
        if candidates < 1 or (candidates > 1 and tokens is not None):
            raise GenerationError(f"candidates must be >= 1 (1 with given tokens), got {candidates}")
        max_candidates = candidates if max_candidates is None else max_candidates
        if max_candidates < candidates or (max_candidates > 1 and tokens is not None):
            raise GenerationError(f"max_candidates must be >= candidates ({candidates}; 1 with given tokens), got "
                                  f"{max_candidates}")  # fmt: skip
        if select not in SELECTIONS:
            raise GenerationError(f"select must be one of {SELECTIONS}, got {select!r}")
        if goal_readout not in GOAL_READOUTS:
            raise GenerationError(f"goal_readout must be one of {GOAL_READOUTS}, got {goal_readout!r}")
        if not isinstance(goal_views, (int, np.integer)) or goal_views < 1:
            raise GenerationError(f"goal_views must be an integer >= 1, got {goal_views!r}")
        n_views = goal_views if self.plan_stage.cfg.view_goal and self.render_opts.get("view") == "ego" else 1
        if refine not in (False, True, "all", "horizontal"):
            raise GenerationError(f"refine must be True, False, 'all' or 'horizontal', got {refine!r}")
        sc = scene if isinstance(scene, Scene) else load_scene(scene, self.dataset, self.raster_cell)
        if start is None:
            start = self._default_start(sc, seed)
        x, z, h = (float(v) for v in start)
        sc.check_start(x, z, margin=0.0 if allow_inside else 0.2, furniture=not allow_inside)
        context = self.tok_stage.make_context(rasters=sc.stack)
        timings = {"render": 0.0, "encoders": 0.0, "plan": 0.0, "decode": 0.0, "refine": 0.0}
        t = time.perf_counter()
        text_f = self.text_encoder.encode([text.strip()])
        named = sc.named_boxes(text)
        timings["encoders"] += time.perf_counter() - t
        key = jax.random.key(seed)
        all_pos, all_rot, all_con, planned, starts, views, frames, goals = [], [], [], [], [], [], [], []
        n_tok = self.tok_stage.cfg.num_tokens
        if not 0 <= overlap < n_tok:
            raise GenerationError(f"overlap must be in [0, {n_tok}) tokens, got {overlap}")
        keep_from = overlap * self.tok_stage.cfg.frames_per_token
        for s in range(segments):
            starts.append((x, z, h))
            imgs, views_in = self.views(sc, x, z, h, n_views, timings)  # the planner's view, then the turned ones
            image = views_in[:1]
            t = time.perf_counter()
            prefix = None if s == 0 or not overlap else planned[-1][None, -overlap:]
            told = None
            if goal_at is not None:  # the world point in this segment's body frame
                told = R.rotate_y(np.array([goal_at[0] - x, 0.0, goal_at[1] - z]), -h)[None, [0, 2]]
            body_goal = self.predicted_goal(text_f, views_in[None] if n_views > 1 else image, goal_readout)
            if told is None and body_goal is not None and goal_readout == "mode" and self.plan_stage.cfg.goal_input:
                told = body_goal[None]
            if body_goal is None:
                goals.append((np.nan, np.nan))
            else:
                w = R.rotate_y(np.array([body_goal[0], 0.0, body_goal[1]], np.float64), h)
                goals.append((x + w[0], z + w[2]))
            seg_key = jax.random.fold_in(key, s)
            opts = dict(guidance=guidance, top_k=top_k, prefix=prefix, goal=told, temperature=temperature)
            goal_xz = goal_at if goal_at is not None else (None if body_goal is None else goals[-1])
            goal_xz = goal_xz if select == "goal" else None
            timings["plan"] += time.perf_counter() - t
            start_pose = np.array([x, z, h], np.float32)
            plans, raws, worlds, scores = [], [], [], []
            while True:  # rounds of `candidates` plans, the first led by the greedy one
                t = time.perf_counter()
                if tokens is not None:
                    idx = np.asarray(tokens, np.int32)[s : s + 1]
                elif not plans and candidates > 1 and greedy:  # the greedy plan and the sampled ones, one call
                    idx = self.plan(text_f, image, jax.random.fold_in(seg_key, 1), greedy=False, rows=candidates,
                                    greedy_first=True, **opts)  # fmt: skip
                elif not plans:
                    idx = self.plan(text_f, image, seg_key, greedy=greedy, **opts)
                    if candidates > 1:
                        more = self.plan(text_f, image, jax.random.fold_in(seg_key, 1), greedy=False,
                                         rows=candidates - 1, **opts)  # fmt: skip
                        idx = np.concatenate([idx, more])
                else:
                    idx = self.plan(text_f, image, jax.random.fold_in(seg_key, len(plans) + 1), greedy=False,
                                    rows=candidates, **opts)  # fmt: skip
                timings["plan"] += time.perf_counter() - t
                t = time.perf_counter()
                n = len(idx)
                st = jnp.asarray([[x, z, h]] * n, jnp.float32)
                out, _, _ = self._decode(self.tok_state, jnp.asarray(idx, jnp.int32), st,
                                         jnp.zeros((n,), jnp.int32), context)  # fmt: skip
                out.block_until_ready()
                timings["decode"] += time.perf_counter() - t
                t = time.perf_counter()
                if refine:
                    out = self._refine(self.ref_state.params, out, refine == "horizontal")
                raw_n = np.asarray(denormalize(out, context["norm_mean"], context["norm_std"]))
                timings["refine"] += time.perf_counter() - t
                plans.append(idx)
                raws += list(raw_n)
                worlds += [motion.decode_world_positions(r, start_pose) for r in raw_n]  # [T, J, 3] each
                if max_candidates == 1:
                    break
                paths = np.stack([w[:, 0, [0, 2]] for w in worlds[len(scores) :]])
                scores += list(candidate_scores(paths, sc.floor_min, sc.floor_max, *sc.boxes, goal_xz=goal_xz,
                                                start_xz=(x, z), goal_boxes=named))  # fmt: skip
                if min(scores) <= 0 or len(scores) + candidates > max_candidates:
                    break
            best = int(np.argmin(scores)) if scores else 0  # the first lowest: the greedy plan on ties
            idx = np.concatenate(plans)[best : best + 1]
            raw, pos = raws[best], worlds[best]
            rot = motion.decode_rotations(raw)
            rot[:, 0] = R.yaw_matrix(np.full(len(rot), h, np.float32)) @ rot[:, 0]
            quat = R.matrix_to_quat(rot)
            con = (raw[:, motion.CONTACT] > 0.5).astype(np.float32)
            keep = 0
            if prefix is not None:  # the overlap was output by the previous segment: cross-fade into this one
                keep = keep_from
                _crossfade(all_pos[-1], all_rot[-1], all_con[-1], pos[:keep], quat[:keep], con[:keep])
            frames.append(sum(len(p) for p in all_pos))
            all_pos.append(np.array(pos[keep:]))
            all_rot.append(np.array(quat[keep:]))
            all_con.append(np.array(con[keep:]))
            planned.append(np.asarray(idx)[0])
            views.append(imgs[0])
            _, heading = motion.decode_root(raw)
            # the next segment starts at the frame where its first `overlap` tokens (this one's last) begin
            nxt = len(raw) - keep_from if overlap else len(raw) - 1
            x, z = float(pos[nxt, 0, 0]), float(pos[nxt, 0, 2])
            h = float(np.angle(np.exp(1j * (heading[nxt] + h))))
        result = GenerationResult(
            positions=np.concatenate(all_pos).astype(np.float32),
            rotations=np.concatenate(all_rot).astype(np.float32),
            contacts=np.concatenate(all_con),
            tokens=np.stack(planned).astype(np.int32),
            starts=np.asarray(starts, np.float32),
            segment_frames=np.asarray(frames, np.int32),
            text=text.strip(),
            scene=sc.name,
            timings={k: round(v, 4) for k, v in timings.items()},
            bev=views,
            goals=np.asarray(goals, np.float32),
        )
        return result, sc

    def _default_start(self, sc: Scene, seed: int) -> tuple[float, float, float]:
        """A free floor spot: from the navigation grid when the scene has metadata, else the floor centre."""
        if sc.meta is not None:
            from scemos_jax.synth.navigation import FreeSpace, random_free_point

            p = random_free_point(FreeSpace.from_meta(sc.meta, body_radius=0.33), np.random.default_rng(seed))
            return float(p[0]), float(p[1]), 0.0
        return (sc.floor_min[0] + sc.floor_max[0]) / 2, (sc.floor_min[1] + sc.floor_max[1]) / 2, 0.0


def generate_main(run, scene, text, out, *, start=None, segments=1, seed=0, guidance=2.0, temperature=1.0,
                  top_k=None, greedy=True, image_encoder=None, text_encoder=None, tokenizer=None,
                  candidates=1, select="scene", max_candidates=None, goal_readout="mode",
                  goal_views=GOAL_VIEWS) -> int:  # fmt: skip
    """What ``scemos generate`` runs; prints the written files and per-stage timings."""
    from scemos_jax.features.encoders import make_image_encoder, make_text_encoder

    gen = Generator.load(
        run,
        image_encoder=make_image_encoder(image_encoder) if image_encoder else None,
        text_encoder=make_text_encoder(text_encoder, tokenizer=tokenizer) if text_encoder else None,
    )
    result, sc = gen.generate(scene, text, start=start, segments=segments, seed=seed, guidance=guidance,
                              temperature=temperature, top_k=top_k, greedy=greedy, candidates=candidates,
                              select=select, max_candidates=max_candidates, goal_readout=goal_readout,
                              goal_views=goal_views)  # fmt: skip
    files = result.save(out, sc)
    print(f"generated {len(result.positions)} frames for {result.text!r} in {result.scene}")
    for k, v in files.items():
        print(f"  {k:>4}: {v}")
    print("  timings (s): " + json.dumps(result.timings))
    return 0


__all__ = ["GenerationError", "GenerationResult", "Generator", "candidate_scores", "footprints", "generate_main",
           "load_scene", "make_causal_decoder"]
