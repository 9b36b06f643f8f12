"""The built-in synthetic world: procedural rooms, scene-aware motions in them and their texts.

``build_world(out, WorldConfig(...), seed)`` writes a dataset in the one format (scemos_jax/data/format.py):

- scenes: ``generate_room`` rooms (scemos_jax/synth/rooms.py), split by scene: the first ``n_train`` scenes
  train, then val, then test (fractions 0.7 / 0.1 / 0.2, at least one scene each);
- per scene ``sequences_per_scene`` sequences of 10-60 s (configurable): a random body (proportions, speed,
  stride) starts on free floor and performs *activities* until the sequence is long enough — walk to a seat and
  sit down (stay seated a while, stand up), walk to a platform or stairs and step up onto it (then down), walk
  to an object, walk to a free spot, turn around, stand still. Paths come from the free-space planner, motions
  from the kinematic synthesiser (scemos_jax/synth/motion/), heights from the scene's surfaces;
- texts: one per action segment from the templates of scemos_jax/synth/texts.py, naming the object and often
  its colour ("walk to the red chair", "sit down on the couch", "step up onto the platform"); each annotation
  also names its target object and interaction kind (scemos_jax/data/format.py).

Every sequence passes a quality gate (:func:`check_motion`: no joint more than 1 cm below the scene's top
surface, planted feet sliding less than 2 cm/s on average); one that fails is drawn again. ``dataset.json``'s
``info`` keeps the world config and seed, the failed and rejected draws, and per sequence its body and
segments (kind, frames, target, object name, text), which evaluation uses for goal distances. Everything is drawn from
``numpy.random.default_rng([seed, scene, sequence])``: the same seed gives a byte-identical dataset.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from scemos_jax.data.format import Dataset, DatasetWriter
from scemos_jax.scene.meta import SceneMeta, SceneObject
from scemos_jax.skeleton import ANKLE_HEIGHT, FOOT_JOINTS, JOINT
from scemos_jax.synth import motion as sm
from scemos_jax.synth import navigation as nav
from scemos_jax.synth.furniture import scene_boxes
from scemos_jax.synth.rooms import CLIMB_LABELS, SEAT_LABELS, RoomConfig, generate_room
from scemos_jax.synth.texts import describe, distinguishing_color


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Size and variety of the synthetic world (seconds, metres)."""

    num_scenes: int = 10
    sequences_per_scene: int = 4
    seconds: tuple[float, float] = (10.0, 40.0)  # target length of each sequence
    split_fractions: tuple[float, float, float] = (0.7, 0.1, 0.2)
    # relative frequency of activities; an activity needing an object the room lacks is skipped
    activity_weights: tuple[tuple[str, float], ...] = (
        ("sit", 3.0),
        ("step", 2.5),
        ("visit", 1.0),
        ("wander", 1.0),
        ("turn", 0.5),
        ("idle", 0.5),
    )
    # paths keep 0.33 m from obstacles: the swinging hands and the knees reach that far from the pelvis
    # stand spots 0.4 m in front of an object: a walk to it ends inside the evaluation's 0.5 m goal radius
    # (scemos_jax/evaluation/generation_eval.py) and outside the 0.33 m clearance of the paths
    room: RoomConfig = dataclasses.field(default_factory=lambda: RoomConfig(body_radius=0.33, stand_distance=0.4))
    # a text naming an object that shares its label with other furniture of the room always names its colour, so
    # that it names one object ("the red chair"; :func:`~scemos_jax.synth.texts.distinguishing_color`); False: the
    # colour some of the time whatever the room, as worlds before 2026-12-21 (the same rooms and motions)
    distinct_texts: bool = True

    def __post_init__(self):
        if self.num_scenes < 3:
            raise ValueError(f"num_scenes must be >= 3 (one per split), got {self.num_scenes}")
        if self.sequences_per_scene < 1:
            raise ValueError(f"sequences_per_scene must be >= 1, got {self.sequences_per_scene}")
        lo, hi = self.seconds
        if not 4.0 <= lo <= hi:
            raise ValueError(f"seconds must be (low, high) with 4 <= low <= high, got {self.seconds}")

    def splits(self) -> list[str]:
        n = self.num_scenes
        n_val = max(1, round(self.split_fractions[1] * n))
        n_test = max(1, round(self.split_fractions[2] * n))
        n_train = n - n_val - n_test
        return ["train"] * n_train + ["val"] * n_val + ["test"] * n_test


@dataclasses.dataclass
class _Script:
    """Actions with their texts, and where the body will stand after them (planning state)."""

    actions: list = dataclasses.field(default_factory=list)
    info: list = dataclasses.field(default_factory=list)  # per action: {"text", "object"}
    xz: np.ndarray = None
    seconds: float = 0.0

    def add(self, action, text: str, obj: SceneObject | None, seconds: float) -> None:
        self.actions.append(dataclasses.replace(action, tag=str(len(self.info))))
        self.info.append({"text": text, "object": None if obj is None else obj.name})
        self.seconds += seconds


def _stand_targets(obj: SceneObject):
    return [t for t in obj.targets if t.kind == "stand"]


def _walk_to(script: _Script, free: nav.FreeSpace, goal_xz, text: str, obj, speed: float) -> bool:
    try:
        path = nav.plan_path(free, script.xz, goal_xz)
    except nav.NoPathError:
        return False
    length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    if length < 0.3:  # already there: no walk segment
        return True
    script.add(sm.Walk(path), text, obj, length / speed + 1.0)
    script.xz = np.asarray(goal_xz, np.float64)
    return True


def _seat_pelvis(obj: SceneObject, sit, body: sm.BodyParams) -> tuple[float, float, float]:
    """The sit target, moved towards the seat's front edge when the thighs would otherwise end over the seat.

    With the feet planted on the floor, the knee can be at most a shin above the ankle; on a high seat the
    thighs slope down, and their horizontal reach shrinks. The knee must end past the front edge (by a knee
    radius), or the shins would pass through the seat front. Heights are metres, world y up.
    """
    off = body.offsets()
    thigh = float(np.linalg.norm(off[JOINT["left_knee"]]))
    shin = float(np.linalg.norm(off[JOINT["left_ankle"]]))
    hip_y = sit.position[1] + float(off[JOINT["left_hip"], 1])  # hips below the pelvis joint
    knee_y = ANKLE_HEIGHT + shin
    drop = max(0.0, hip_y - knee_y)
    reach = math.sqrt(max(thigh**2 - drop**2, 0.0)) - 0.06  # knee radius + margin
    fwd = np.array([math.sin(sit.heading), math.cos(sit.heading)])
    lo, hi = np.asarray(obj.box_min)[[0, 2]], np.asarray(obj.box_max)[[0, 2]]
    p = np.asarray(sit.position)[[0, 2]]
    corners = np.array([lo, hi, [lo[0], hi[1]], [hi[0], lo[1]]])
    edge = float(np.max((corners - p) @ fwd))  # distance from the pelvis to the front edge
    shift = max(0.0, edge - reach)
    q = p + fwd * shift
    return (float(q[0]), float(sit.position[1]), float(q[1]))


def _open_steps(steps, surface, ahead: float = 0.45, headroom: float = 0.2):
    """The step targets (lowest first) up to the first one with a wall or taller object within ``ahead`` metres
    in front: the knee and the toes move forward over the tread when stepping up, so they need room there."""
    d = np.linspace(0.05, ahead, 9)
    out = []
    for t in steps:
        x = t.position[0] + math.sin(t.heading) * d
        z = t.position[2] + math.cos(t.heading) * d
        if (surface(x, z) > t.position[1] + headroom).any():
            break
        out.append(t)
    return out


def _activity(kind: str, script: _Script, meta: SceneMeta, free: nav.FreeSpace, rng, body: sm.BodyParams,
              surface, distinct: bool = True) -> bool:  # fmt: skip
    """Appends one activity to the script; False when the room cannot host it (nothing is appended then).
    ``distinct``: texts name an object's colour whenever another piece of furniture has its label."""
    speed = body.walk_speed
    furniture = [o for o in meta.objects if o.label not in ("floor", "wall")]

    def say(kind_, obj, color=True):  # a text naming obj
        return describe(kind_, rng, label=obj.label, color=obj.color_name if color else None,
                        always_color=distinguishing_color(obj, furniture) if distinct else None)  # fmt: skip

    n_before = len(script.actions)
    ok = True
    if kind == "sit":
        seats = [o for o in furniture if o.label in SEAT_LABELS and any(t.kind == "sit" for t in o.targets)]
        if not seats:
            return False
        obj = seats[int(rng.integers(len(seats)))]
        sits, stands = [t for t in obj.targets if t.kind == "sit"], _stand_targets(obj)
        k = int(rng.integers(len(sits)))
        sit, stand = sits[k], stands[min(k, len(stands) - 1)]
        walk_text = say("walk_to", obj)
        ok = _walk_to(script, free, np.asarray(stand.position)[[0, 2]], walk_text, obj, speed)
        if ok:
            act = sm.SitDown(_seat_pelvis(obj, sit, body), sit.heading, obj.top_height)
            script.add(act, say("sit", obj), obj, 3.0)
            secs = float(rng.uniform(1.0, 5.0))
            script.add(sm.Idle(secs), say("sit_idle", obj, color=False), obj, secs)
            script.add(sm.StandUp(), say("stand_up", obj, color=False), obj, 2.5)
    elif kind == "step":
        climbs = [o for o in furniture if o.label in CLIMB_LABELS and any(t.kind == "step" for t in o.targets)]
        if not climbs:
            return False
        obj = climbs[int(rng.integers(len(climbs)))]
        steps = _open_steps([t for t in obj.targets if t.kind == "step"], surface)
        if not steps:
            return False
        stand = _stand_targets(obj)[0]
        floor_xz = np.asarray(stand.position)[[0, 2]]
        walk_text = say("walk_to", obj)
        ok = _walk_to(script, free, floor_xz, walk_text, obj, speed)
        if ok:
            up = say("step_up", obj)
            for t in steps:  # lowest first: one step up per tread
                act = sm.StepUp((t.position[0], t.position[2]), t.position[1], heading=t.heading)
                script.add(act, up, obj, 1.5)
            secs = float(rng.uniform(0.5, 3.0))
            script.add(sm.Idle(secs), describe("idle", rng), obj, secs)
            down = say("step_down", obj, color=False)
            for t in steps[-2::-1]:
                script.add(sm.StepDown((t.position[0], t.position[2]), t.position[1]), down, obj, 1.5)
            script.add(sm.StepDown(tuple(floor_xz), 0.0), down, obj, 1.5)
            script.xz = floor_xz
    elif kind == "visit":
        objs = [o for o in furniture if _stand_targets(o)]
        if not objs:
            return False
        obj = objs[int(rng.integers(len(objs)))]
        stands = _stand_targets(obj)
        goal = np.asarray(stands[int(rng.integers(len(stands)))].position)[[0, 2]]
        ok = _walk_to(script, free, goal, say("walk_to", obj), obj, speed)
    elif kind == "wander":
        goal = nav.random_free_point(free, rng)
        if np.linalg.norm(goal - script.xz) < 1.0:
            return False
        ok = _walk_to(script, free, goal, describe("walk", rng), None, speed)
    elif kind == "turn":
        heading = float(rng.uniform(-math.pi, math.pi))
        script.add(sm.Turn(heading), describe("turn", rng), None, 2.0)
    elif kind == "idle":
        secs = float(rng.uniform(1.0, 3.0))
        script.add(sm.Idle(secs), describe("idle", rng), None, secs)
    else:
        raise ValueError(f"unknown activity {kind!r}")
    if not ok:
        del script.actions[n_before:], script.info[n_before:]
    return ok


def plan_sequence(meta: SceneMeta, free: nav.FreeSpace, surface, rng, cfg: WorldConfig, body: sm.BodyParams) -> _Script:
    """A random script of activities whose estimated length reaches a random target in ``cfg.seconds``."""
    kinds = [k for k, _ in cfg.activity_weights]
    weights = np.asarray([w for _, w in cfg.activity_weights], np.float64)
    weights /= weights.sum()
    target = float(rng.uniform(*cfg.seconds))
    script = _Script(xz=nav.random_free_point(free, rng))
    # start with an object interaction so short sequences still show the scene mattering
    first = ["sit", "step"][int(rng.integers(2))]
    _activity(first, script, meta, free, rng, body, surface, cfg.distinct_texts)
    tries = 0
    while script.seconds < target and tries < 50:
        tries += 1
        kind = kinds[int(rng.choice(len(kinds), p=weights))]
        _activity(kind, script, meta, free, rng, body, surface, cfg.distinct_texts)
    if not script.actions or not isinstance(script.actions[0], sm.Walk):
        # the synthesiser starts from the first walk's first waypoint; make sure there is one
        for _ in range(10):
            goal = nav.random_free_point(free, rng)
            path = None
            try:
                path = nav.plan_path(free, script.xz, goal)
            except nav.NoPathError:
                continue
            if len(path) >= 3:
                walk = sm.Walk(path, tag="0")
                script.actions = [walk] + [dataclasses.replace(a, tag=str(i + 1)) for i, a in enumerate(script.actions)]
                script.info = [{"text": describe("walk", rng), "object": None}, *script.info]
                break
    return script


def synthesize_sequence(meta: SceneMeta, free: nav.FreeSpace, surface, rng, cfg: WorldConfig):
    """(SynthMotion, texts [(start, end, text)], segments info, body) of one random sequence in a room."""
    body = sm.BodyParams.sample(rng)
    script = plan_sequence(meta, free, surface, rng, cfg, body)
    motion = sm.synthesize(script.actions, body, surface, rng)
    texts, segments = [], []
    for seg in motion.segments:
        info = script.info[int(seg.tag)]
        kind = "walk_to" if seg.kind == "walk" and info["object"] is not None else seg.kind
        texts.append((seg.start, seg.stop, info["text"], info["object"], kind))
        segments.append(
            {
                "kind": seg.kind,
                "start": seg.start,
                "stop": seg.stop,
                "text": info["text"],
                "object": info["object"],
                "target": seg.target,
            }
        )
    return motion, _merge_repeats(texts), segments, body


# Quality gate of every synthesised sequence (the limits the world promises; see tests/test_world.py).
MAX_PENETRATION = 0.01  # m: no joint below the scene's top surface by more than this
MAX_CONTACT_SLIDE = 0.02  # m/s: mean foot-joint speed over frames in contact


def check_motion(motion: sm.SynthMotion, surface) -> str | None:
    """Why ``motion`` breaks the world's physical limits, or None when it keeps them."""
    pos = motion.positions
    surf = surface(pos[..., 0].ravel(), pos[..., 2].ravel()).reshape(pos.shape[:2])
    depth = float((surf - pos[..., 1]).max())
    if depth > MAX_PENETRATION:
        return f"a joint {depth:.3f} m below the surface"
    feet = pos[:, list(FOOT_JOINTS)]
    speed = np.linalg.norm(np.diff(feet, axis=0), axis=-1) * motion.fps
    planted = (motion.contacts[1:] > 0) & (motion.contacts[:-1] > 0)
    if planted.any() and speed[planted].mean() > MAX_CONTACT_SLIDE:
        return f"planted feet slide at {speed[planted].mean():.3f} m/s"
    return None


def _merge_repeats(texts):
    """Consecutive segments with the same text, target and kind (the steps of one staircase) become one
    annotation ``(start, end, text, target, interaction)``."""
    out = []
    for a, b, *rest in texts:
        if out and out[-1][2:] == tuple(rest) and out[-1][1] == a:
            out[-1] = (out[-1][0], b, *rest)
        else:
            out.append((a, b, *rest))
    return [x for x in out if x[1] > x[0]]


def build_world(
    out: str | Path,
    config: WorldConfig = WorldConfig(),
    seed: int = 0,
    *,
    overwrite: bool = False,
    progress: bool = True,
) -> Dataset:
    """Writes the synthetic world dataset to ``out`` (atomically) and returns it loaded."""
    splits = config.splits()
    writer = DatasetWriter(
        out, name="synthetic-world", source="synthetic", overwrite=overwrite,
        info={"world": _config_json(config), "seed": seed, "sequences": {}, "failures": 0, "rejected": []},
    )  # fmt: skip
    total = config.num_scenes * config.sequences_per_scene
    bar = tqdm(total=total, desc="synthetic world", unit="seq", disable=not progress)
    for i in range(config.num_scenes):
        room = generate_room(int(np.random.SeedSequence([seed, i]).generate_state(1)[0]), f"room_{i:04d}", config.room)
        meta = room.meta
        writer.add_scene(meta, room.ply_bytes(), splits[i], mesh_suffix=".ply")
        free = nav.FreeSpace.from_meta(
            meta, cell=config.room.cell, body_radius=config.room.body_radius, step_over=config.room.step_over
        )
        surface = functools.partial(nav.surface_height, meta, boxes=scene_boxes(meta))
        for k in range(config.sequences_per_scene):
            rng = np.random.default_rng([seed, i, k])
            for _attempt in range(10):
                try:
                    motion, texts, segments, body = synthesize_sequence(meta, free, surface, rng, config)
                except (ValueError, nav.NoPathError):  # an action the body cannot perform here: draw again
                    writer.info["failures"] += 1
                    continue
                problem = check_motion(motion, surface)
                if problem is None:
                    break
                writer.info["rejected"].append(f"{meta.id} sequence {k}: {problem}")
            else:
                raise RuntimeError(f"scene {meta.id}: could not synthesise sequence {k} in 10 attempts")
            seq_id = f"{meta.id}_seq{k:02d}"
            writer.add_sequence(
                seq_id, scene=meta.id, split=splits[i], positions=motion.positions, rotations=motion.rotations,
                contacts=motion.contacts, texts=texts,
            )  # fmt: skip
            writer.info["sequences"][seq_id] = {"segments": segments, "body": dataclasses.asdict(body)}
            bar.update(1)
    bar.close()
    return writer.finish(progress=progress)


def _config_json(config: WorldConfig) -> dict:
    return dataclasses.asdict(config)
