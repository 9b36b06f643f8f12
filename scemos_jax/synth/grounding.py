"""Grounding examples: (ego view, text, target) triples from rooms that need no motion.

The planner's goal head (``PlannerConfig.goal_head="view"``) must find the object a text names in the ego view
of rooms it never saw. Motion windows give it one example per window, from the few rooms a world has sequences
in; a room and its views cost seconds, so this module draws many more rooms of the same generator
(:func:`~scemos_jax.synth.rooms.generate_room`), stands a body at random free spots with random headings,
renders the ego view there (exactly at the pose, as generation does, so the pose channels are
``(0, 1, 0, 0)``), encodes it with the planner's image encoder, and names every piece of furniture with the
world's own sentence templates (:func:`~scemos_jax.synth.texts.describe`), with its colour whenever another piece of
furniture of the room has its label (as the world's texts). The target of a text is the centre
of the named object's footprint in the body frame (+z ahead, +x to the left), as
:func:`~scemos_jax.data.planner_data.window_goals` gives for motion windows.

File (``write``/``load``; one ``.npz``, written atomically)::

    features   [V, P, C]  float32  image features of each view (the planner's encoder)
    view_room  [V]        int32    the room of each view (0 .. rooms - 1)
    view       [N]        int32    view of each example
    text       [N]        int32    index into ``texts``
    goal       [N, 2]     float32  target's body-frame (x, z), metres
    texts      [T]        str      the distinct sentences
    encoder    str                 the image encoder id (checked against the planner's view cache)
    render     str                 the render settings id (bev.bev_settings_id)
    seed, rooms                    how it was drawn

The text features are not stored: the planner run encodes ``texts`` with its own text encoder.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from scemos_jax.fileio import write_npz

# actions by label: the phrase a text uses for each kind of furniture (as the world's activities do)
_KINDS = {"chair": "sit", "sofa": "sit", "stool": "sit", "platform": "step_up", "stairs": "step_up"}
BODY_RADIUS = 0.33  # m: the clearance of a view's spot from walls and furniture (as generation's default start)
ROOM_SEED_OFFSET = 1_000_003  # room seeds of this module never coincide with a world's (seed, i) rooms


def view_spots(meta, rng: np.random.Generator, n: int) -> np.ndarray:
    """[n, 2] random floor points where a body stands (the navigation grid's free cells, as generation's
    default start draws them)."""
    from scemos_jax.synth.navigation import FreeSpace, random_free_point

    return random_free_point(FreeSpace.from_meta(meta, body_radius=BODY_RADIUS), rng, n)


def build(num_rooms: int, views_per_room: int, *, image_encoder, seed: int = 0, render_opts: dict | None = None,
          progress: bool = True) -> dict:  # fmt: skip
    """Draws the examples (module docstring) and returns the arrays of the file."""
    from scemos_jax.rotations import rotate_y
    from scemos_jax.scene import bev
    from scemos_jax.scene.mesh import load_scene_mesh
    from scemos_jax.synth.rooms import generate_room
    from scemos_jax.synth.texts import describe, distinguishing_color

    if num_rooms < 1 or views_per_room < 1:
        raise ValueError(f"grounding examples need >= 1 room and view per room, got {num_rooms} x {views_per_room}")
    render_opts = {"view": "ego", **(render_opts or {})}
    if render_opts["view"] != "ego":
        raise ValueError("grounding examples are ego views (the goal head reads the target's place off them)")
    feats, view_room, example_view, texts, goals, sentences = [], [], [], [], [], {}
    n_views = 0
    bar = tqdm(total=num_rooms * views_per_room, desc="grounding views", unit="view", disable=not progress)
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(num_rooms):
            room = generate_room(int(np.random.SeedSequence([seed, ROOM_SEED_OFFSET, i]).generate_state(1)[0]),
                                 f"ground_{i:05d}")  # fmt: skip
            mesh_path, _ = room.save(tmp)
            mesh, meta = load_scene_mesh(mesh_path), room.meta
            rng = np.random.default_rng([seed, i])
            furniture = [o for o in meta.objects if o.label not in ("floor", "wall")]
            images = []
            for xz in view_spots(meta, rng, views_per_room):
                h = float(rng.uniform(-np.pi, np.pi))
                cam = bev.view_camera(mesh, meta, xz, h, **render_opts)
                images.append(bev.render_bev(mesh, meta, xz, camera=cam, **render_opts))
                for o in furniture:
                    kind = _KINDS.get(o.label, "walk_to") if rng.random() < 0.5 else "walk_to"
                    s = describe(kind, rng, label=o.label, color=o.color_name if rng.random() < 0.5 else None,
                                 always_color=distinguishing_color(o, furniture))  # fmt: skip
                    c = (np.asarray(o.box_min, np.float64) + np.asarray(o.box_max, np.float64)) / 2
                    body = rotate_y(np.array([c[0] - xz[0], 0.0, c[2] - xz[1]]), -h)
                    example_view.append(n_views)
                    texts.append(sentences.setdefault(s, len(sentences)))
                    goals.append((body[0], body[2]))
                view_room.append(i)
                n_views += 1
                bar.update(1)
            if images:
                feats.append(np.asarray(image_encoder.encode(np.stack(images)), np.float32))
            Path(mesh_path).unlink()
    bar.close()
    return {
        "features": np.concatenate(feats),
        "view_room": np.asarray(view_room, np.int32),
        "view": np.asarray(example_view, np.int32),
        "text": np.asarray(texts, np.int32),
        "goal": np.asarray(goals, np.float32),
        "texts": np.asarray(list(sentences), dtype=str),
        "encoder": np.asarray(image_encoder.id),
        "render": np.asarray(bev.bev_settings_id(**render_opts)),
        "seed": np.int64(seed),
        "rooms": np.int64(num_rooms),
    }


def write(path: str | Path, num_rooms: int, views_per_room: int, *, image_encoder, seed: int = 0,
          render_opts: dict | None = None, progress: bool = True) -> Path:  # fmt: skip
    """:func:`build` into ``path`` (an ``.npz``, atomically); returns the path."""
    path = Path(path)
    write_npz(path, **build(num_rooms, views_per_room, image_encoder=image_encoder, seed=seed,
                            render_opts=render_opts, progress=progress))  # fmt: skip
    return path


class GroundingSet:
    """A grounding file loaded and checked: ``features``, ``view_room``, ``view``, ``text``, ``goal``, ``texts``,
    ``encoder``, ``render`` as in the module docstring; ``room`` [N] is each example's room, ``seed`` the seed it
    was drawn with (None for a join of several files, :func:`load_grounding`)."""

    KEYS = ("features", "view_room", "view", "text", "goal", "texts", "encoder", "render")

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            with np.load(self.path, allow_pickle=False) as z:
                missing = [k for k in self.KEYS if k not in z.files]
                if missing:
                    raise ValueError(f"{self.path}: not a grounding file, it lacks {missing}")
                d = {k: z[k] for k in self.KEYS}
                seed = int(z["seed"]) if "seed" in z.files else None
        except (OSError, ValueError, EOFError) as e:
            if isinstance(e, ValueError) and str(self.path) in str(e):
                raise
            raise ValueError(f"{self.path}: cannot read the grounding file ({e})") from None
        self.features = d["features"].astype(np.float32)
        self.view_room = d["view_room"].astype(np.int64)
        self.view, self.text = d["view"].astype(np.int64), d["text"].astype(np.int64)
        self.goal = d["goal"].astype(np.float32)
        self.texts = [str(t) for t in d["texts"]]
        self.encoder, self.render, self.seed = str(d["encoder"]), str(d["render"]), seed
        n = len(self.view)
        if (self.features.ndim != 3 or self.goal.shape != (n, 2) or self.text.shape != (n,)
                or self.view_room.shape != (len(self.features),)):  # fmt: skip
            raise ValueError(f"{self.path}: inconsistent shapes: features {self.features.shape}, view_room "
                             f"{self.view_room.shape}, view {self.view.shape}, text {self.text.shape}, goal "
                             f"{self.goal.shape}")  # fmt: skip
        if n and (self.view.max() >= len(self.features) or self.text.max() >= len(self.texts) or self.view.min() < 0
                  or self.text.min() < 0):  # fmt: skip
            raise ValueError(f"{self.path}: view or text indices out of range")
        self.room = self.view_room[self.view]

    def __len__(self) -> int:
        return len(self.view)


def load_grounding(paths) -> GroundingSet:
    """One GroundingSet of the examples of one file or of several (a list, or one string of comma-separated
    paths), e.g. rooms drawn in two runs of ``scemos data grounding`` with different seeds. ``room`` and
    ``view_room`` number the rooms of all files apart; the files must share the encoder and render settings
    and be drawn with different seeds (the same seed draws the same rooms)."""
    if isinstance(paths, (str, Path)):
        paths = [p for p in str(paths).split(",") if p]
    sets = [GroundingSet(p) for p in paths]
    if not sets:
        raise ValueError("load_grounding: no grounding file given")
    if len(sets) == 1:
        return sets[0]
    first = sets[0]
    seeds = {}
    for g in sets:
        if (g.encoder, g.render) != (first.encoder, first.render):
            raise ValueError(f"{g.path}: encoded with {g.encoder!r} rendered as {g.render!r}, but {first.path} "
                             f"with {first.encoder!r} as {first.render!r}; grounding files to join must share both")
        if g.seed is not None and g.seed in seeds:
            raise ValueError(f"{g.path}: drawn with seed {g.seed} as {seeds[g.seed]} (the same rooms); draw the "
                             f"files to join with different --seed")  # fmt: skip
        seeds[g.seed] = g.path
    out = object.__new__(GroundingSet)
    out.path = Path(",".join(str(g.path) for g in sets))
    view_off = np.cumsum([0] + [len(g.features) for g in sets])[:-1]
    text_off = np.cumsum([0] + [len(g.texts) for g in sets])[:-1]
    room_off = np.cumsum([0] + [int(g.view_room.max()) + 1 if len(g.view_room) else 0 for g in sets])[:-1]
    out.features = np.concatenate([g.features for g in sets])
    out.view_room = np.concatenate([g.view_room + o for g, o in zip(sets, room_off, strict=True)])
    out.view = np.concatenate([g.view + o for g, o in zip(sets, view_off, strict=True)])
    out.text = np.concatenate([g.text + o for g, o in zip(sets, text_off, strict=True)])
    out.goal = np.concatenate([g.goal for g in sets])
    out.texts = [t for g in sets for t in g.texts]
    out.encoder, out.render, out.seed = first.encoder, first.render, None
    out.room = out.view_room[out.view]
    return out
