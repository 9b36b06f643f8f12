"""Grounding examples (scemos_jax/synth/grounding.py) and the view goal head trained on them: the file's
contents (goals in the body frame of the view's pose), its checks, the loader's draws (reproducible from the
position, split over processes) and a tiny planner run with goal_head="view", goal_input and data.grounding."""

import json

import numpy as np
import pytest
from test_planner_run import BATCH, PLANNER_CFG, ROOT, TOKENIZER_CFG
from tiny_stage import persistent_compile_cache
from world_helpers import RENDER, tiny_world

from scemos_jax.config import ConfigError
from scemos_jax.data.format import DatasetError
from scemos_jax.data.planner_data import PlannerLoader
from scemos_jax.data.windows import window_index
from scemos_jax.features.cache import find_text_cache, find_view_cache, prepare
from scemos_jax.features.encoders import make_image_encoder, make_text_encoder
from scemos_jax.synth import grounding
from scemos_jax.training.metrics_log import read_metrics
from scemos_jax.training.planner_run import load_planner, train_planner_main
from scemos_jax.training.tokenizer_run import train_tokenizer_main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    base = tmp_path_factory.mktemp("grounding")
    with persistent_compile_cache(base / "jax_cache"):
        ds = tiny_world(base / "world")
        enc = make_image_encoder("builtin-patchstats")
        prepare(ds, image_encoder=enc, render_opts={**RENDER, "view": "ego"}, progress=False)
        prepare(ds, image_encoder=enc, render_opts=RENDER, progress=False)  # a corner view too
        path = grounding.write(base / "ground.npz", 3, 2, image_encoder=enc, render_opts=RENDER, progress=False)
        yield {"ds": ds, "base": base, "path": path, "enc": enc}


def test_examples_name_every_piece_of_furniture_with_its_body_frame_goal(world):
    from scemos_jax.rotations import rotate_y
    from scemos_jax.synth.rooms import generate_room

    g = grounding.GroundingSet(world["path"])
    assert g.features.shape == (6, 49, world["enc"].feature_dim) and g.encoder == world["enc"].id
    assert g.view_room.tolist() == [0, 0, 1, 1, 2, 2] and (g.room == g.view_room[g.view]).all()
    views = find_view_cache(world["ds"], view="ego")
    assert g.render == views.key["render"]
    # room 0, its first view: redraw the pose as build does and check every goal
    room = generate_room(int(np.random.SeedSequence([0, grounding.ROOM_SEED_OFFSET, 0]).generate_state(1)[0]), "r")
    furniture = [o for o in room.meta.objects if o.label not in ("floor", "wall")]
    rng = np.random.default_rng([0, 0])
    xz = grounding.view_spots(room.meta, rng, 2)[0]
    h = float(rng.uniform(-np.pi, np.pi))
    rows = np.flatnonzero(g.view == 0)
    assert len(rows) == len(furniture)
    for r, o in zip(rows, furniture):
        c = (np.asarray(o.box_min) + np.asarray(o.box_max)) / 2
        want = rotate_y(np.array([c[0] - xz[0], 0.0, c[2] - xz[1]]), -h)[[0, 2]]
        np.testing.assert_allclose(g.goal[r], want, atol=1e-5)
        text = g.texts[g.text[r]]
        assert {"chair": ("chair", "seat"), "sofa": ("sofa", "couch", "settee")}.get(o.label, ("",))[0] in text \
            or any(w in text for w in ("stair", "step", "platform", "podium", "stool", "seat", "couch", "settee",
                                       "chair", "sofa", "table", "bench"))  # fmt: skip
    # a text names the colour of an object whose label another piece of furniture of its room has
    shared = 0
    for i in range(3):
        room = generate_room(int(np.random.SeedSequence([0, grounding.ROOM_SEED_OFFSET, i]).generate_state(1)[0]), "r")
        furniture = [o for o in room.meta.objects if o.label not in ("floor", "wall")]
        for v in np.flatnonzero(g.view_room == i):
            for r, o in zip(np.flatnonzero(g.view == v), furniture, strict=True):
                if sum(p.label == o.label for p in furniture) > 1:
                    shared += 1
                    assert o.color_name in g.texts[g.text[r]], (o.name, g.texts[g.text[r]])
    assert shared >= 2
    # the same seed draws the same file
    again = grounding.build(3, 2, image_encoder=world["enc"], render_opts=RENDER, progress=False)
    np.testing.assert_array_equal(again["goal"], g.goal)
    np.testing.assert_array_equal(again["features"], g.features)


def test_bad_grounding_files_are_refused(world, tmp_path):
    with pytest.raises(ValueError, match=">= 1 room"):
        grounding.build(0, 10, image_encoder=world["enc"])
    bad = tmp_path / "bad.npz"
    np.savez(bad, features=np.zeros((1, 49, 4), np.float32))
    with pytest.raises(ValueError, match=r"bad\.npz: not a grounding file"):
        grounding.GroundingSet(bad)
    (tmp_path / "junk.npz").write_bytes(b"nope")
    with pytest.raises(ValueError, match=r"junk\.npz: cannot read"):
        grounding.GroundingSet(tmp_path / "junk.npz")


def _loader(world, **kw):
    ds = world["ds"]
    text, views = find_text_cache(ds), find_view_cache(ds, view="ego")
    n = len(window_index(ds, "train", 80, 20))
    g = grounding.GroundingSet(world["path"])
    return PlannerLoader(ds, "train", BATCH, tokens=np.zeros((n, 20), np.int32), text=text, views=views,
                         grounding=g, grounding_text=make_text_encoder(None).encode(g.texts), **kw)  # fmt: skip


def test_loader_draws_grounding_rows_from_its_position(world):
    a, b = _loader(world), _loader(world)
    first = next(a)
    assert first["ground_image"].shape == (BATCH, 49, world["enc"].feature_dim + 4)
    np.testing.assert_array_equal(first["ground_image"][:, :, -4:], np.tile([0.0, 1.0, 0.0, 0.0], (BATCH, 49, 1)))
    second = next(a)
    b.load_state_dict(a.state_dict())
    a_next, b_next = next(a), next(b)
    for k in ("ground_goal", "ground_text_tokens", "ground_image"):
        np.testing.assert_array_equal(a_next[k], b_next[k])
    assert not np.array_equal(first["ground_goal"], second["ground_goal"])
    # two processes load the two halves of the same rows
    halves = [_loader(world) for _ in range(2)]
    for i, ld in enumerate(halves):
        ld.set_process_shard(i, 2)
    whole = next(_loader(world))
    parts = [next(ld) for ld in halves]
    np.testing.assert_array_equal(np.concatenate([p["ground_goal"] for p in parts]), whole["ground_goal"])


def test_loader_refuses_examples_of_another_encoder(world, tmp_path):
    other = grounding.write(tmp_path / "other.npz", 1, 1, image_encoder=world["enc"], progress=False)  # 224 px
    ds = world["ds"]
    g = grounding.GroundingSet(other)
    n = len(window_index(ds, "train", 80, 20))
    with pytest.raises(DatasetError, match=r"other\.npz: its views were encoded"):
        PlannerLoader(ds, "train", BATCH, tokens=np.zeros((n, 20), np.int32), text=find_text_cache(ds),
                      views=find_view_cache(ds, view="ego"), grounding=g,
                      grounding_text=make_text_encoder(None).encode(g.texts))  # fmt: skip


@pytest.fixture(scope="module")
def ground_run(world):
    """A run folder whose tiny planner has the view goal head, the goal input and the grounding examples."""
    from scemos_jax.training.refiner_run import train_refiner_main

    runs = world["base"] / "runs"
    with persistent_compile_cache(world["base"] / "jax_cache"):
        tok = [f"data.path={world['ds'].root}", f"train.batch_size={BATCH}", "train.steps=2", "train.ckpt_every=2"]
        assert train_tokenizer_main(TOKENIZER_CFG, runs / "tokenizer", tok, progress=False) == 0
        over = ["features.view=ego", "model.goal_head=view", "model.goal_weight=1.0", "model.goal_input=True",
                f"data.grounding={world['path']}", f"train.batch_size={BATCH}"]  # fmt: skip
        assert train_planner_main(f"{PLANNER_CFG}:tiny", runs / "planner", over, progress=False) == 0
        ref = [f"data.path={world['ds'].root}"]
        assert train_refiner_main(str(ROOT / "experiments/refiner/default.py:tiny"), runs / "refiner", ref,
                                  progress=False) == 0  # fmt: skip
    return runs


def test_tiny_planner_trains_the_view_head_on_grounding_examples(world, ground_run):
    runs = ground_run
    recs = read_metrics(runs / "planner" / "logs")
    assert any("train/ground_error_m" in r for r in recs)
    assert all(np.isfinite(r["train/ground_error_m"]) for r in recs if "train/ground_error_m" in r)
    stage, state, _ = load_planner(runs / "planner")
    assert stage.cfg.goal_input and stage.cfg.goal_head == "view" and "grounding" in state.params
    with pytest.raises(ConfigError, match="goal_head=view"):
        train_planner_main(f"{PLANNER_CFG}:tiny", runs / "planner2", ["features.view=ego",
                           f"data.grounding={world['path']}"], progress=False)  # fmt: skip
    with pytest.raises(ConfigError, match="corner view"):
        train_planner_main(f"{PLANNER_CFG}:tiny", runs / "planner3", ["features.view=corner",
                           "model.goal_head=view", "model.goal_weight=1.0"], progress=False)  # fmt: skip


def test_generation_reports_the_goal_head_and_takes_a_told_goal(world, ground_run):
    """Each segment records where the goal head put the target (world x, z: the start plus the body-frame
    prediction turned by the heading): by default the mode of its attention pooled over GOAL_VIEWS ego views
    turned by 360 / GOAL_VIEWS degrees at a time, which the planner is then fed (the same plan as telling it that
    point with ``goal_at``); with ``goal_views=1`` the mode of the planner's own view, with ``goal_readout="mean"``
    the attention-weighted mean the planner computes for itself; ``goal_at`` replaces it in the decoder (the
    evaluation's --oracle-goal)."""
    from scemos_jax.data.planner_data import image_input, pose_channels
    from scemos_jax.generation import GOAL_MODE_RADIUS_M, GOAL_VIEWS, GenerationError, Generator
    from scemos_jax.models.planner import MotionPlanner
    from scemos_jax.rotations import rotate_y
    from scemos_jax.scene.bev import camera_yaw, render_bev, view_camera

    gen = Generator.load(ground_run)
    scene = world["ds"].scenes[0].id
    result, sc = gen.generate(scene, "walk to the chair", start=None, segments=2, seed=0)
    start = tuple(result.starts[0])
    one, _ = gen.generate(scene, "walk to the chair", start=start, seed=0, goal_views=1)
    mean, _ = gen.generate(scene, "walk to the chair", start=start, seed=0, goal_readout="mean", goal_views=1)
    assert result.goals.shape == (2, 2) and np.isfinite(result.goals).all()
    np.testing.assert_array_equal(one.bev[0], result.bev[0])  # the planner's view is the body-aligned one
    x, z, h = start
    tf = gen.text_encoder.encode(["walk to the chair"])
    cams = [view_camera(sc.mesh, sc.meta, (x, z), h + 2 * np.pi * j / GOAL_VIEWS, **gen.render_opts)
            for j in range(GOAL_VIEWS)]  # fmt: skip
    imgs = np.stack([render_bev(sc.mesh, sc.meta, (x, z), camera=c, **gen.render_opts) for c in cams])
    pose = pose_channels(np.tile([start], (GOAL_VIEWS, 1)), np.tile([[x, z]], (GOAL_VIEWS, 1)),
                         np.array([camera_yaw(c) for c in cams]))  # fmt: skip
    views = image_input(gen.image_encoder.encode(imgs), pose)
    for got, image, radius in ((result, views[None], GOAL_MODE_RADIUS_M), (one, views[:1], GOAL_MODE_RADIUS_M),
                               (mean, views[:1], None)):  # fmt: skip
        body, _ = gen.plan_stage.model.apply({"params": gen.plan_state.params}, tf.tokens, tf.mask, image, radius,
                                             method=MotionPlanner.predict_goal)  # fmt: skip
        w = rotate_y(np.array([float(body[0, 0]), 0.0, float(body[0, 1])]), float(h))
        np.testing.assert_allclose(got.goals[0], [x + w[0], z + w[2]], atol=1e-3)
    assert np.linalg.norm(result.goals[0] - one.goals[0]) > 1e-3  # the turned views moved it
    fed, _ = gen.generate(scene, "walk to the chair", start=start, seed=0, goal_readout="mean",
                          goal_at=tuple(result.goals[0]))  # fmt: skip
    np.testing.assert_array_equal(fed.tokens[0], result.tokens[0])
    told, _ = gen.generate(scene, "walk to the chair", start=start, segments=1, seed=0, goal_at=(x + 3.0, z))
    same, _ = gen.generate(scene, "walk to the chair", start=start, segments=1, seed=0)
    np.testing.assert_array_equal(same.tokens[0], result.tokens[0])
    assert told.positions.shape == same.positions.shape
    with pytest.raises(GenerationError, match="goal_readout"):
        gen.generate(scene, "walk to the chair", start=start, goal_readout="peak")
    with pytest.raises(GenerationError, match="goal_views"):
        gen.generate(scene, "walk to the chair", start=start, goal_views=0)


def test_cli_writes_a_grounding_file(tmp_path, capsys):
    from scemos_jax.cli import main

    out = tmp_path / "g.npz"
    args = ["data", "grounding", "--out", str(out), "--rooms", "2", "--views-per-room", "1", "--image-encoder",
            "builtin-patchstats", "--resolution", "64", "--spp", "4"]  # fmt: skip
    assert main(args) == 0
    g = grounding.GroundingSet(out)
    assert len(g.features) == 2 and g.view_room.tolist() == [0, 1] and len(g) >= 2
    assert f"{len(g)} examples, 2 ego views of 2 rooms" in capsys.readouterr().out


def test_joined_grounding_files_number_rooms_apart(world, tmp_path):
    a = grounding.GroundingSet(world["path"])
    other = grounding.write(tmp_path / "seed1.npz", 2, 2, image_encoder=world["enc"], render_opts=RENDER, seed=1,
                            progress=False)  # fmt: skip
    b = grounding.GroundingSet(other)
    j = grounding.load_grounding(f"{world['path']},{other}")
    assert len(j) == len(a) + len(b) and len(j.features) == len(a.features) + len(b.features)
    assert j.room.tolist() == a.room.tolist() + (b.room + 3).tolist()
    for part, rows in ((a, np.arange(len(a))), (b, np.arange(len(b)) + len(a))):
        k = rows - rows[0]
        np.testing.assert_array_equal(j.features[j.view[rows]], part.features[part.view[k]])
        np.testing.assert_array_equal(j.goal[rows], part.goal[k])
        assert [j.texts[t] for t in j.text[rows]] == [part.texts[t] for t in part.text[k]]
    assert grounding.load_grounding([world["path"]]).path == a.path  # one file: itself
    with pytest.raises(ValueError, match="drawn with seed 0"):
        grounding.load_grounding([world["path"], world["path"]])
    px224 = grounding.write(tmp_path / "px224.npz", 1, 1, image_encoder=world["enc"], seed=2, progress=False)
    with pytest.raises(ValueError, match=r"px224\.npz: encoded with .* must share both"):
        grounding.load_grounding([world["path"], px224])


def test_tune_goal_head_trains_the_head_alone_and_saves_the_next_checkpoint(world, ground_run, tmp_path):
    """`scemos tune goal-head`: only params["grounding"] change; the result is checkpoint latest + 1, whose
    held-out error is the record's; a second run is a no-op; a file of other render settings is refused."""
    import shutil

    import jax

    from scemos_jax.cli import main
    from scemos_jax.features.encoders import make_text_encoder
    from scemos_jax.training import goal_tune
    from scemos_jax.training.restore import checkpoint_steps

    run = tmp_path / "planner"
    shutil.copytree(ground_run / "planner", run)
    extra = grounding.write(tmp_path / "seed1.npz", 2, 2, image_encoder=world["enc"], render_opts=RENDER, seed=1,
                            progress=False)  # fmt: skip
    _, state0, _ = load_planner(run)
    steps0 = checkpoint_steps(run)
    with persistent_compile_cache(world["base"] / "jax_cache"):
        assert main(["tune", "goal-head", "--workdir", str(run), "--grounding", str(world["path"]), str(extra),
                     "--steps", "6", "--eval-every", "3", "--val-fraction", "0.4", "--no-progress"]) == 0  # fmt: skip
    assert checkpoint_steps(run)[-1] == steps0[-1] + 1 and steps0[-1] in checkpoint_steps(run)
    rec = json.loads((run / goal_tune.RESULT_FILE).read_text())
    assert rec["rooms"] == {"train": 3, "held_out": 2} and rec["planner_step"] == steps0[-1]
    assert rec["config"]["steps"] == 6 and [c["step"] for c in rec["curve"]] == [0, 3, 6]
    assert rec["after"]["score_m"] <= rec["before"]["score_m"] == rec["curve"][0]["score_m"]
    for b in (rec["before"], rec["after"]):  # the score: the mean of the held-out grounding and val-window errors
        parts = [x["mean_m"] for x in (b["grounding"], b["windows"]) if x]
        assert b["score_m"] == pytest.approx(np.mean(parts))
    stage, state, _ = load_planner(run)
    assert int(state.step) == steps0[-1] + 1
    for name in state0.params:
        same = jax.tree.all(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), state0.params[name],
                                         state.params[name]))  # fmt: skip
        assert same == (name != "grounding" or rec["best_step"] == 0), name  # the rest is frozen
    # the saved head scores the record's held-out error
    g = grounding.load_grounding([world["path"], extra])
    _, val = goal_tune.split_rooms(g, 0.4)
    err = goal_tune.head_errors(stage, state.params, g, make_text_encoder(None).encode(g.texts), val)
    assert err.mean() == pytest.approx(rec["after"]["grounding"]["mean_m"], rel=1e-5)
    again = goal_tune.tune_goal_head(run, progress=False)
    assert again == rec and checkpoint_steps(run)[-1] == steps0[-1] + 1
    fresh = tmp_path / "planner_b"
    shutil.copytree(ground_run / "planner", fresh)
    px224 = grounding.write(tmp_path / "px224.npz", 1, 1, image_encoder=world["enc"], seed=2, progress=False)
    with pytest.raises(ConfigError, match=r"px224\.npz: its views were encoded .* rendered as"):
        goal_tune.tune_goal_head(fresh, [px224], progress=False)


def test_goal_head_on_the_encoders_fine_grid_end_to_end(world, ground_run, tmp_path):
    """An image encoder with a fine grid (``fine_grid``; ``+g<N>``) gives the view goal head its own patches:
    the planner run derives goal_patches from the view cache, trains on grounding files of that encoder,
    generates with it, and `scemos tune goal-head` tunes it; the decoder's patches stay the 7 x 7 ones."""
    import shutil

    from test_encoders import _dino_like

    from scemos_jax.data.format import load_dataset
    from scemos_jax.features.encoders import ImageEncoder
    from scemos_jax.generation import Generator
    from scemos_jax.models.planner import MotionPlanner
    from scemos_jax.training import goal_tune

    enc = ImageEncoder(_dino_like(tmp_path / "vit.onnx", size=112, registers=0), fine_grid=8)
    shutil.copytree(world["ds"].root, tmp_path / "world", ignore=shutil.ignore_patterns("views"))
    ds = load_dataset(tmp_path / "world")
    prepare(ds, image_encoder=enc, render_opts={**RENDER, "view": "ego"}, progress=False)
    assert find_view_cache(ds, enc.id, "ego").features.shape[1:] == (49 + 64, 3)
    ground = grounding.write(tmp_path / "ground.npz", 3, 2, image_encoder=enc, render_opts=RENDER, progress=False)
    runs = tmp_path / "runs"
    with persistent_compile_cache(world["base"] / "jax_cache"):
        tok = [f"data.path={ds.root}", f"train.batch_size={BATCH}", "train.steps=2", "train.ckpt_every=2"]
        assert train_tokenizer_main(TOKENIZER_CFG, runs / "tokenizer", tok, progress=False) == 0
        over = ["features.view=ego", f"features.image_encoder={enc.id}", "model.goal_head=view",
                "model.goal_weight=1.0", "model.goal_input=True", f"data.grounding={ground}",
                f"train.batch_size={BATCH}"]  # fmt: skip
        assert train_planner_main(f"{PLANNER_CFG}:tiny", runs / "planner", over, progress=False) == 0
        stage, state, _ = load_planner(runs / "planner")
        assert (stage.cfg.image_patches, stage.cfg.goal_patches, stage.cfg.image_dim) == (49, 64, 7)
        assert state.params["grounding"]["patch_xz"].shape == (64, 2)
        assert state.params["image_pos"].shape[0] == 49
        rec = goal_tune.tune_goal_head(runs / "planner", [ground],
                                       goal_tune.GoalTuneConfig(steps=2, eval_every=1, val_fraction=0.4),
                                       progress=False)  # fmt: skip
    assert np.isfinite(rec["after"]["score_m"])
    shutil.copytree(ground_run / "refiner", runs / "refiner")  # the same world's motion statistics
    gen = Generator.load(runs, image_encoder=enc)
    result, _ = gen.generate(ds.scenes[0].id, "walk to the chair", start=None, segments=1, seed=0)
    assert result.goals.shape == (1, 2) and np.isfinite(result.goals).all()
    from scemos_jax.data.planner_data import image_input

    image = image_input(enc.encode(result.bev[0][None]), np.array([[0.0, 1.0, 0.0, 0.0]], np.float32))
    tf = gen.text_encoder.encode(["walk to the chair"])
    _, att = gen.plan_stage.model.apply({"params": gen.plan_state.params}, tf.tokens, tf.mask, image,
                                        method=MotionPlanner.predict_goal)  # fmt: skip
    assert att.shape == (1, 64)
