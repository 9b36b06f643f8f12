"""Planner training wiring: configs, token cache, PlannerLoader batches, tiny end-to-end run with resume, encoder
checks. One module fixture builds a 3-scene world, prepares its caches, trains a tiny tokenizer and a tiny
planner (the whole file is meant to stay well under 90 s on 2 CPU cores)."""

import copy
import dataclasses
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
from tiny_stage import persistent_compile_cache
from world_helpers import RENDER, tiny_world

from scemos_jax import cli
from scemos_jax.config import ConfigError, load_config
from scemos_jax.data.format import TextSpan, load_dataset
from scemos_jax.data.planner_data import POSE_CHANNELS, PlannerLoader, pose_channels, window_starts
from scemos_jax.data.windows import WindowLoader, window_index
from scemos_jax.features.cache import find_text_cache, find_view_cache, prepare
from scemos_jax.features.encoders import make_image_encoder
from scemos_jax.training.loop import LOG_DIR
from scemos_jax.training.metrics_log import read_metrics
from scemos_jax.training.planner_run import (
    MODEL_FILE,
    load_planner,
    make_stage,
    planner_config,
    split_tokens,
    token_cache_path,
    train_planner_main,
)
from scemos_jax.training.planner_stage import planner_batch_spec
from scemos_jax.training.restore import checkpoint_steps, load_tokenizer
from scemos_jax.training.tokenizer_run import train_tokenizer_main

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)

ROOT = Path(__file__).resolve().parents[1]
PLANNER_CFG = str(ROOT / "experiments/planner/default.py")
TOKENIZER_CFG = str(ROOT / "experiments/tokenizer/a1_no_scene.py:tiny")  # no scene CNN: compiles fastest
BATCH = 4  # divides the 4 test devices; the world's train split has 7 windows


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("planner_run")
    with persistent_compile_cache(base / "jax_cache"):
        ds = tiny_world(base / "world")
        stand_in = make_image_encoder("builtin-patchstats")
        prepare(ds, image_encoder=stand_in, render_opts=RENDER, progress=False)
        runs = base / "runs"
        tok_over = [f"data.path={ds.root}", f"train.batch_size={BATCH}", "train.steps=2", "train.ckpt_every=2"]
        assert train_tokenizer_main(TOKENIZER_CFG, runs / "tokenizer", tok_over, progress=False) == 0
        # data.path, tokenizer_workdir, tokenizer_step are left to their defaults (the sibling tokenizer run)
        assert train_planner_main(f"{PLANNER_CFG}:tiny", runs / "planner", [], progress=False) == 0
        yield {"ds": ds, "runs": runs, "tok": runs / "tokenizer", "planner": runs / "planner"}


def test_configs_build():
    derived = {"codebook_size": 256, "max_tokens": 20, "text_dim": 384, "image_dim": 768 + POSE_CHANNELS,
               "image_patches": 49}  # fmt: skip
    for arg in (None, "paper", "demo", "tiny"):
        c = load_config(f"{PLANNER_CFG}:{arg}" if arg else PLANNER_CFG)
        cfg = planner_config(c, **derived)
        assert (cfg.codebook_size, cfg.max_tokens, cfg.image_dim) == (256, 20, 772)
        assert c.optim.total_steps == 0 and c.tokenizer_workdir == "" and c.data.path == ""
        assert c.train.batch_size % 4 == 0
        if arg in (None, "paper"):
            assert (cfg.num_layers, cfg.num_heads, cfg.width, c.train.batch_size) == (8, 8, 512, 32)
        if arg == "demo":
            assert cfg.num_layers == 4 and 128 <= cfg.width <= 192
    with pytest.raises(ValueError, match="unknown config argument"):
        load_config(f"{PLANNER_CFG}:huge")
    # the derived fields cannot be set by hand
    c = load_config(f"{PLANNER_CFG}:tiny")
    c.unlock()
    c.model.text_dim = 12
    with pytest.raises(ConfigError, match="text_dim"):
        planner_config(c, **derived)


def test_run_config_resolved_from_tokenizer(run):
    saved = json.loads((run["planner"] / "config.json").read_text())
    assert saved["data"]["path"] == str(run["ds"].root)
    assert Path(saved["tokenizer_workdir"]) == run["tok"]
    assert saved["tokenizer_step"] == 2 and saved["optim"]["total_steps"] == 4
    record = json.loads((run["planner"] / MODEL_FILE).read_text())
    text, views = find_text_cache(run["ds"]), find_view_cache(run["ds"])
    assert record["planner"]["text_dim"] == text.feature_dim
    assert record["planner"]["image_dim"] == views.feature_dim + POSE_CHANNELS
    assert record["encoders"]["text"] == text.encoder_id and record["encoders"]["image"] == views.key
    assert record["encoders"]["tokenizer"]["step"] == 2


def test_token_cache_matches_encode_tokens(run, monkeypatch):
    ds, tok = run["ds"], run["tok"]
    stage, state, context, config, _ = load_tokenizer(tok, dataset=ds)
    windows = window_index(ds, "val", 80, 20)
    codes = split_tokens(tok, ds, "val", 20)
    assert codes.dtype == np.int32 and codes.shape == (len(windows), 20)
    assert codes.min() >= 0 and codes.max() < stage.cfg.codebook_size
    loader = WindowLoader(ds, "val", len(windows), shuffle=False, repeat=False, normalize=config.data.normalize)
    batch = loader.batch(np.arange(len(windows)))
    direct = np.asarray(stage.encode_tokens(state, {"features": batch["features"]}, context))
    np.testing.assert_array_equal(codes, direct)
    path = token_cache_path(tok, "val", 80, 20, 2)
    assert path.exists()
    with np.load(path) as z:
        np.testing.assert_array_equal(z["windows"], windows)
        assert str(z["dataset"]) == str(ds.root.resolve())
    # a second call reads the file and never touches the tokenizer
    monkeypatch.setattr("scemos_jax.training.planner_run.load_tokenizer", lambda *a, **k: 1 / 0)
    np.testing.assert_array_equal(split_tokens(tok, ds, "val", 20), codes)


def _loader(run, ds=None, **kw):
    ds = ds or run["ds"]
    tokens = split_tokens(run["tok"], run["ds"], "train", 20)
    kw.setdefault("tokens", tokens)
    return PlannerLoader(ds, "train", BATCH, text=find_text_cache(ds), views=find_view_cache(ds), seed=1, **kw)


def test_loader_batches(run):
    ds = run["ds"]
    stage, _ = make_stage(load_config(f"{PLANNER_CFG}:tiny", [f"tokenizer_workdir={run['tok']}"]), ds)
    loader = _loader(run)
    text, views = loader.text_cache, loader.view_cache
    batch = next(loader)
    spec = planner_batch_spec(stage.cfg, BATCH, text_len=text.tokens.shape[1])
    for k, s in spec.items():
        assert batch[k].shape == s.shape and batch[k].dtype == s.dtype, k
    rows = batch["window"]
    all_windows = window_index(ds, "train", 80, 20)
    np.testing.assert_array_equal(batch["tokens"], split_tokens(run["tok"], ds, "train", 20)[rows])
    np.testing.assert_array_equal(batch["text_tokens"], text.tokens[all_windows[rows, 2]].astype(np.float32))
    np.testing.assert_array_equal(batch["text_mask"], text.mask[all_windows[rows, 2]])
    # the start poses are the WindowLoader's; the view is the one under the first-frame root
    ref = WindowLoader(ds, "train", BATCH, shuffle=False, normalize=False).batch(rows)
    np.testing.assert_allclose(batch["start"], ref["start"], atol=1e-6)
    np.testing.assert_allclose(window_starts(ds, all_windows[rows]), ref["start"], atol=1e-6)
    scene_ids = [ds.sequences[s].scene for s in all_windows[rows, 0]]
    vrows = views.view_of(scene_ids, ref["start"][:, :2])
    np.testing.assert_array_equal(batch["view"], vrows)
    view_xz = np.asarray([[views.views[r]["x"], views.views[r]["z"]] for r in vrows])
    pose = pose_channels(ref["start"], view_xz, views.camera_yaw(vrows))
    np.testing.assert_allclose(batch["image"][..., -POSE_CHANNELS:], np.broadcast_to(pose[:, None], (BATCH, 49, 4)),
                               atol=1e-6)  # fmt: skip
    np.testing.assert_array_equal(batch["image"][..., :-POSE_CHANNELS], views.features[vrows])
    assert np.all(np.abs(batch["image"][..., -2:]) <= views.cell * np.sqrt(0.5) + 1e-6)  # within the view cell
    # pooled text input
    pooled = _loader(run, text_input="pooled").batch(np.arange(BATCH))
    assert "text_tokens" not in pooled and pooled["text_pooled"].shape == (BATCH, text.feature_dim)
    # the position is saveable: a fresh loader continues with the same batches
    for _ in range(3):
        next(loader)
    again = _loader(run)
    again.load_state_dict(loader.state_dict())
    for a, b in zip(next(loader).values(), next(again).values()):
        np.testing.assert_array_equal(a, b)


def test_goal_labels_are_the_targets_in_the_body_frame(run):
    """Each window's goal, turned back by its start heading and added to its start, is the footprint centre of
    the object its annotation names; windows of annotations without a target have none."""
    from scemos_jax.rotations import rotate_y

    ds = run["ds"]
    loader = _loader(run)
    assert loader.has_goal.any()
    for i in range(len(loader.windows)):
        si, start = loader.windows[i, :2]
        seq = ds.sequences[int(si)]
        span = max(seq.texts, key=lambda t: min(t.end, start + 80) - max(t.start, start))
        assert loader.has_goal[i] == (span.target is not None)
        if span.target is None:
            np.testing.assert_array_equal(loader.goals[i], 0.0)
            continue
        o = ds.scene_meta(seq.scene).object(span.target)
        centre = (np.asarray(o.box_min) + np.asarray(o.box_max)) / 2
        g = loader.goals[i]
        world = rotate_y(np.array([g[0], 0.0, g[1]]), float(loader.starts[i, 2]))
        np.testing.assert_allclose(world[[0, 2]] + loader.starts[i, :2], centre[[0, 2]], atol=1e-4)
    batch = loader.batch(np.arange(BATCH))
    np.testing.assert_array_equal(batch["goal"], loader.goals[:BATCH])
    np.testing.assert_array_equal(batch["goal_mask"], loader.has_goal[:BATCH])


def test_windows_without_text_are_left_out(run):
    ds = copy.copy(run["ds"])
    # the train sequences keep text on their first 30 frames only: windows starting at 40 or later have none
    ds.sequences = tuple(
        dataclasses.replace(s, texts=(TextSpan(0, 30, s.texts[0].text),)) if s.split == "train" else s
        for s in ds.sequences
    )  # fmt: skip
    assert ds.texts == run["ds"].texts  # the text table (and so the text cache) is unchanged
    all_windows = window_index(ds, "train", 80, 20)
    kept = np.flatnonzero(all_windows[:, 2] >= 0)
    assert 0 < len(kept) < len(all_windows)
    tokens = np.arange(len(all_windows) * 20, dtype=np.int32).reshape(-1, 20) % 32
    with pytest.raises(Exception, match="fewer than one batch"):
        _loader(run, ds=ds, tokens=tokens)  # 2 text windows < one batch of 4
    loader = PlannerLoader(ds, "train", 2, tokens=tokens, text=find_text_cache(ds), views=find_view_cache(ds),
                           shuffle=False, drop_remainder=False, repeat=False)  # fmt: skip
    np.testing.assert_array_equal(loader.rows, kept)
    seen = np.concatenate([b["window"][b["mask"]] for b in loader])
    np.testing.assert_array_equal(seen, kept)
    assert np.all(loader.windows[:, 2] >= 0)
    with pytest.raises(ValueError, match="token array"):
        _loader(run, tokens=tokens[:3])


def test_max_scenes_keeps_the_first_rooms_of_the_split(run):
    """data.max_scenes=N trains on the windows of the split's first N rooms only (the rooms curve)."""
    ds = copy.copy(run["ds"])
    # the val room joins the train split: two train rooms
    moved = {s.id for s in ds.scenes if s.split == "val"}
    ds.scenes = tuple(dataclasses.replace(s, split="train") if s.id in moved else s for s in ds.scenes)
    ds.sequences = tuple(dataclasses.replace(s, split="train") if s.scene in moved else s for s in ds.sequences)
    all_windows = window_index(ds, "train", 80, 20)
    tokens = np.arange(len(all_windows) * 20, dtype=np.int32).reshape(-1, 20) % 32
    kw = dict(tokens=tokens, text=find_text_cache(ds), views=find_view_cache(ds), shuffle=False, drop_remainder=False)
    every = PlannerLoader(ds, "train", 2, **kw)
    train_rooms = [s.id for s in ds.scenes if s.split == "train"]
    room_of = np.asarray([ds.sequences[int(i)].scene for i in every.windows[:, 0]])
    assert set(room_of) == set(train_rooms)  # both rooms have text windows
    for n in (1, 2):
        loader = PlannerLoader(ds, "train", 2, max_scenes=n, **kw)
        np.testing.assert_array_equal(loader.rows, every.rows[np.isin(room_of, train_rooms[:n])])
        np.testing.assert_array_equal(loader.tokens, tokens[loader.rows])
    for bad in (3, -1):
        with pytest.raises(ValueError, match=r"max_scenes must be in 1\.\.2"):
            PlannerLoader(ds, "train", 2, max_scenes=bad, **kw)


def test_planner_resumes_from_its_checkpoint(run):
    workdir = run["planner"]
    assert checkpoint_steps(workdir) == [2, 4]
    before = [r["step"] for r in read_metrics(workdir / LOG_DIR)]
    # the same command with a longer run, through the CLI
    argv = ["train", "planner", "--config", f"{PLANNER_CFG}:tiny", "--workdir", str(workdir), "--no-progress",
            "--config.train.steps=6"]  # fmt: skip
    assert cli.main(argv) == 0
    assert checkpoint_steps(workdir)[-1] == 6
    rows = read_metrics(workdir / LOG_DIR)
    assert [r["step"] for r in rows] == [*before, 6]  # continued at 4, did not start over
    assert np.isfinite(rows[-1]["train/loss"])
    stage, state, config = load_planner(workdir)
    assert int(state.step) == 6 and config.train.steps == 6
    assert stage.encoder_ids == json.loads((workdir / MODEL_FILE).read_text())["encoders"]
    # the restored planner scores a loader batch like the trained one (finite, below the uniform loss)
    batch = _loader(run).batch(np.arange(BATCH))
    metrics = jax.jit(stage.eval_step)(state.params, {k: batch[k] for k in ("tokens", "text_tokens", "text_mask",
                                                                              "image", "mask")})  # fmt: skip
    assert float(metrics["loss"]) < np.log(stage.cfg.vocab_size)


def test_other_text_encoder_is_refused(run):
    ds, workdir = run["ds"], run["planner"]
    base = ds.root / "cache" / "text"
    (original,) = [p for p in base.iterdir() if (p / "key.json").exists()]
    aside = base.parent / "text_aside"
    fake = base / "other"
    shutil.move(original, aside)
    try:
        shutil.copytree(aside, fake)
        key = json.loads((fake / "key.json").read_text())
        key["encoder"] = "other-text-encoder"
        (fake / "key.json").write_text(json.dumps(key))
        assert find_text_cache(load_dataset(ds.root)).encoder_id == "other-text-encoder"
        steps = checkpoint_steps(workdir)
        with pytest.raises(ConfigError, match=r"encoders\.text: '.*' \(trained\) -> 'other-text-encoder' \(now\)"):
            train_planner_main(f"{PLANNER_CFG}:tiny", workdir, ["train.steps=8"], progress=False)
    finally:
        shutil.rmtree(fake, ignore_errors=True)
        shutil.move(aside, original)
    assert checkpoint_steps(workdir) == steps  # nothing was trained
