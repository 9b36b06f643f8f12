"""Generation end to end on tiny trained stages: dataset scenes, a user mesh, outputs, and clear errors."""

import json

import numpy as np
import pytest
import trimesh
from world_helpers import RENDER, tiny_world

from scemos_jax.bvh import bvh_positions
from scemos_jax.features.cache import prepare
from scemos_jax.features.encoders import make_image_encoder
from scemos_jax.generation import GenerationError, Generator, candidate_scores, load_scene
from scemos_jax.scene.mesh import SceneMeshError
from scemos_jax.training.planner_run import train_planner_main
from scemos_jax.training.refiner_run import train_refiner_main
from scemos_jax.training.tokenizer_run import train_tokenizer_main

pytestmark = [pytest.mark.slow, pytest.mark.render]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("gen")
    ds = tiny_world(root / "world")
    prepare(ds, image_encoder=make_image_encoder("builtin-patchstats"), render_opts=RENDER, progress=False)
    data = [f"--config.data.path={ds.root}"]
    assert (
        train_tokenizer_main("experiments/tokenizer/ours.py:tiny", root / "run" / "tokenizer", data, progress=False)
        == 0
    )
    assert train_planner_main("experiments/planner/default.py:tiny", root / "run" / "planner", [], progress=False) == 0
    assert (
        train_refiner_main("experiments/refiner/default.py:tiny", root / "run" / "refiner", data, progress=False) == 0
    )
    return root / "run", ds


@pytest.fixture(scope="module")
def gen(run):
    return Generator.load(run[0])


def test_generate_in_a_dataset_scene_writes_motion(gen, run, tmp_path):
    _, ds = run
    scene = ds.scene_ids[-1]  # the test split's scene
    meta = ds.scene_meta(scene)
    start = ((meta.floor_min[0] + meta.floor_max[0]) / 2, (meta.floor_min[1] + meta.floor_max[1]) / 2, 0.5)
    result, sc = gen.generate(scene, "walk to the chair", start=start, segments=2, seed=1)
    assert result.positions.shape == (144, 22, 3) and result.rotations.shape == (144, 22, 4)  # 80 + 80 - 16
    assert result.tokens.shape == (2, 20) and result.tokens.max() < gen.tok_stage.cfg.codebook_size
    np.testing.assert_allclose(result.positions[0, 0, [0, 2]], start[:2], atol=1e-4)  # starts where asked
    # the second segment's window starts where the first one's last 4 tokens begin, with a fresh view, and
    # continues from those tokens
    np.testing.assert_array_equal(result.segment_frames, [0, 80])
    np.testing.assert_allclose(result.starts[1, :2], result.positions[64, 0, [0, 2]], atol=1e-4)
    np.testing.assert_array_equal(result.tokens[1, :4], result.tokens[0, -4:])
    assert len(result.bev) == 2 and result.bev[0].shape == (64, 64, 3)
    np.testing.assert_allclose(np.linalg.norm(result.rotations, axis=-1), 1.0, atol=1e-5)
    files = result.save(tmp_path / "out", sc)
    with np.load(files["npz"]) as z:
        np.testing.assert_array_equal(z["positions"], result.positions)
    assert set(files) == {"npz", "bvh", "glb", "gif"}
    pos = bvh_positions(files["bvh"])
    np.testing.assert_allclose(pos[:, 0], result.positions[:, 0], atol=1e-5)  # root channels = the pelvis path
    # the GLB holds the room (read back by trimesh, not the writer) beside the animated skeleton
    glb = trimesh.load(files["glb"], process=False)
    assert set(glb.geometry) == {"scemos_body", "scemos_scene"}
    np.testing.assert_allclose(glb.geometry["scemos_scene"].bounds, sc.mesh.bounds, atol=1e-5)
    assert json.loads((tmp_path / "out" / "generation.json").read_text())["frames"] == 144
    # reproducible from the seed
    again, _ = gen.generate(scene, "walk to the chair", start=start, segments=2, seed=1)
    np.testing.assert_array_equal(again.positions, result.positions)


def test_generate_on_a_user_mesh(gen, tmp_path):
    floor = trimesh.creation.box(extents=(5.0, 0.1, 4.0))
    floor.apply_translation((10.0, -0.05, 10.0))  # not a room of the dataset, elsewhere in the world
    step = trimesh.creation.box(extents=(1.0, 0.3, 1.0))
    step.apply_translation((11.0, 0.15, 10.0))
    path = tmp_path / "my_room.obj"
    trimesh.util.concatenate([floor, step]).export(path)
    result, sc = gen.generate(path, "step up onto the platform", start=(9.0, 10.0, 1.57), seed=0)
    assert sc.name == "my_room" and result.positions.shape == (80, 22, 3)
    np.testing.assert_allclose(result.positions[0, 0, [0, 2]], [9.0, 10.0], atol=1e-4)
    assert np.isfinite(result.positions).all()


def test_a_scene_names_the_furniture_a_prompt_names(run):
    """Scene.named_boxes: the boxes (in the order of Scene.boxes) whose label the prompt names, by a synonym too."""
    from scemos_jax.synth.texts import OBJECT_NAMES

    _, ds = run
    sc = load_scene(ds.scene_ids[0], ds)
    labels = [o.label for o in sc.furniture]
    assert len(labels) == len(sc.boxes[0]) > 0 and "wall" not in labels and "floor" not in labels
    label = labels[0]
    for text in (f"sit on the {OBJECT_NAMES.get(label, (label,))[-1]}", f"walk to the red {label}"):
        np.testing.assert_array_equal(sc.named_boxes(text), [lb == label for lb in labels])
    assert not sc.named_boxes("take a walk").any()


def test_candidates_keep_the_plan_that_scores_best(gen, run):
    """candidates=N plans the greedy sequence and N - 1 sampled ones and keeps the best by candidate_scores:
    never worse than the greedy plan alone, one of the sampled ones when it scores better, reproducible."""
    _, ds = run
    scene = ds.scene_ids[-1]
    sc = load_scene(scene, ds)
    lo, hi = sc.floor_min, sc.floor_max
    start = (lo[0] + 0.4, (lo[1] + hi[1]) / 2, np.pi)  # beside a wall, facing it: the greedy plan may leave
    score = lambda r: candidate_scores(r.positions[None, :, 0, [0, 2]], lo, hi, *sc.boxes, start_xz=start[:2])[0]  # noqa: E731
    greedy, _ = gen.generate(sc, "walk forward", start=start, seed=3, allow_inside=True)
    best, _ = gen.generate(sc, "walk forward", start=start, seed=3, allow_inside=True, candidates=6)
    assert score(best) <= score(greedy) + 1e-9
    if score(best) < score(greedy):
        assert not np.array_equal(best.tokens, greedy.tokens)
    again, _ = gen.generate(sc, "walk forward", start=start, seed=3, allow_inside=True, candidates=6)
    np.testing.assert_array_equal(again.positions, best.positions)
    with pytest.raises(GenerationError, match="candidates must be"):
        gen.generate(sc, "walk forward", start=start, candidates=0)
    with pytest.raises(GenerationError, match="select must be one of"):
        gen.generate(sc, "walk forward", start=start, candidates=2, select="nearest")
    # max_candidates: more rounds of 2 while the best still leaves the floor; never worse, the same when the
    # first round was clean, reproducible
    two, _ = gen.generate(sc, "walk forward", start=start, seed=3, allow_inside=True, candidates=2)
    more, _ = gen.generate(sc, "walk forward", start=start, seed=3, allow_inside=True, candidates=2,
                           max_candidates=12)  # fmt: skip
    assert score(more) <= score(two) + 1e-9
    if score(two) == 0:
        np.testing.assert_array_equal(more.positions, two.positions)
    again, _ = gen.generate(sc, "walk forward", start=start, seed=3, allow_inside=True, candidates=2,
                            max_candidates=12)  # fmt: skip
    np.testing.assert_array_equal(again.positions, more.positions)
    with pytest.raises(GenerationError, match="max_candidates must be"):
        gen.generate(sc, "walk forward", start=start, candidates=4, max_candidates=2)


def test_clear_errors(gen, run, tmp_path):
    _, ds = run
    with pytest.raises(GenerationError, match="prompt is empty"):
        gen.generate(ds.scene_ids[0], "   ")
    with pytest.raises(GenerationError, match="outside the room"):
        gen.generate(ds.scene_ids[0], "walk", start=(50.0, 0.0, 0.0))
    with pytest.raises(GenerationError, match="run folder not found"):
        Generator.load(tmp_path / "nowhere")
    (tmp_path / "half" / "tokenizer").mkdir(parents=True)
    (tmp_path / "half" / "tokenizer" / "config.json").write_text("{}")
    with pytest.raises(GenerationError, match=r"planner/config\.json is missing"):
        Generator.load(tmp_path / "half")
    bad = tmp_path / "broken.ply"
    bad.write_text("ply\nformat nonsense\n")
    with pytest.raises(SceneMeshError, match=r"broken\.ply"):
        gen.generate(bad, "walk")
    with pytest.raises(GenerationError, match="neither a scene"):
        gen.generate("no_such_room", "walk")


# ----------------------------------------------------------------------------------- scemos eval generation


@pytest.fixture(scope="module")
def evaluator(run):
    from scemos_jax.training.evaluator_run import train_evaluator_main

    run_dir, ds = run
    workdir = run_dir.parent / "evaluator"
    assert train_evaluator_main("experiments/evaluator/default.py:tiny", workdir, [f"--config.data.path={ds.root}"],
                                progress=False) == 0  # fmt: skip
    return workdir


def test_sampled_annotations_follow_the_protocol(run):
    from scemos_jax.evaluation.generation_eval import sample_annotations

    _, ds = run
    gt = sample_annotations(ds, "test", None, 0, "gt", 240)
    rnd = sample_annotations(ds, "test", None, 0, "random", 240)
    assert len(gt) == sum(len(ds.sequences[i].texts) for i in ds.split_sequences("test"))
    for a, b in zip(gt, rnd):
        assert a.pose[:2] == b.pose[:2] and (a.seq, a.start, a.end) == (b.seq, b.start, b.end)
        assert a.segments == min(3, -(-(a.end - a.start) // 80))
        seq = ds.sequences[a.seq]
        np.testing.assert_allclose(a.pose[:2], ds.positions[seq.offset + a.start, 0, [0, 2]], atol=1e-5)
    assert np.std([b.pose[2] - a.pose[2] for a, b in zip(gt, rnd)]) > 0.5  # other headings
    assert [s.start for s in sample_annotations(ds, "test", 2, 0, "gt", 240)] == [
        s.start for s in sample_annotations(ds, "test", 2, 0, "gt", 240)
    ]


def test_eval_generation_end_to_end(run, evaluator, tmp_path):
    from scemos_jax.cli import main

    run_dir, _ = run
    out = tmp_path / "ours.json"
    args = ["eval", "generation", "--run", str(run_dir), "--evaluator", str(evaluator), "--samples", "4", "--out"]
    assert main([*args, str(out), "--no-progress"]) == 0
    rec = json.loads(out.read_text())
    assert rec["num_samples"] == 4 and rec["refine"] == "horizontal" and rec["heading"] == "gt"
    assert rec["planner_rooms"] == sum(s.split == "train" for s in run[1].scenes)
    assert rec["candidates"] == rec["max_candidates"] == 1
    m, gt = rec["metrics"], rec["ground_truth"]
    for key in ("fid", "mm_dist", "pfc", "foot_skating_cm_s", "contact", "goal_accuracy_all", "scene_violations"):
        assert np.isfinite(m[key]) and np.isfinite(gt[key]), key
    assert 0 <= m["r_precision"]["top1"]["mean"] <= m["r_precision"]["top3"]["mean"] <= 1
    # the ground truth reaches its goals and stays on the walkable floor, off furniture it does not use
    assert gt["goal_accuracy_all"] == 1.0 and gt["goal_accuracy"] in (1.0, None) and gt["scene_violations"] == 0.0
    assert gt["goal_samples"] == m["goal_samples"] == round((1 - gt["goal_at_start"]) * 4)
    # the per-annotation lists agree with the aggregates
    assert len(m["per_sample_goal_distance_m"]) == len(m["per_sample_violation_frames"]) == 4
    assert gt["per_sample_violation_frames"] == [0, 0, 0, 0]
    assert np.mean(np.asarray(m["per_sample_goal_distance_m"]) <= 0.5) == m["goal_accuracy_all"]
    viol = m["per_sample_violation_frames"]
    assert (sum(viol) == 0) == (m["scene_violations"] == 0.0) and min(viol) >= 0
    assert "| ground truth | gt |" in out.with_suffix(".md").read_text()
    # deterministic for a seed; --no-refine and random headings give other motion
    again = tmp_path / "again.json"
    assert main([*args, str(again), "--no-progress"]) == 0
    assert json.loads(again.read_text())["metrics"] == m
    raw = tmp_path / "a7.json"
    assert main([*args, str(raw), "--no-progress", "--no-refine", "--heading", "random", "--name", "A7"]) == 0
    a7 = json.loads(raw.read_text())
    assert a7["refine"] is False and a7["name"] == "A7" and a7["metrics"] != m
    assert a7["ground_truth"]["goal_accuracy_all"] == 1.0  # the ground truth is scored from its own poses
    oracle = tmp_path / "oracle.json"
    assert main([*args, str(oracle), "--no-progress", "--oracle-tokens"]) == 0
    orc = json.loads(oracle.read_text())
    assert orc["oracle_tokens"] is True and orc["metrics"] != m


def test_tokenizer_eval_with_the_refiner_changes_only_the_root(run):
    """Table 2's A7 row: the reconstruction scored with and without the refiner's root trajectory."""
    from scemos_jax.evaluation.tokenizer_eval import evaluate_tokenizer

    run_dir, _ = run
    plain = evaluate_tokenizer(run_dir / "tokenizer", "test", progress=False, write=False)
    refined = evaluate_tokenizer(run_dir / "tokenizer", "test", progress=False, refiner=run_dir / "refiner")
    assert refined["refiner"] == str(run_dir / "refiner") and plain["refiner"] is None
    assert (run_dir / "tokenizer" / "eval_test_refined.json").exists()
    assert refined["metrics"]["mpjpe_local_mm"] == pytest.approx(plain["metrics"]["mpjpe_local_mm"], abs=1e-3)
    assert refined["metrics"]["root_error_mm"] != pytest.approx(plain["metrics"]["root_error_mm"], abs=1e-3)


def test_a_moved_run_folder_generates_from_any_directory(run, tmp_path, monkeypatch):
    """The run and its dataset moved together, and the command run from another folder: the configs' paths
    (absolute, to the old place) are found again relative to the run (paths.json)."""
    import shutil

    run_dir, ds = run
    moved = tmp_path / "moved"
    shutil.copytree(run_dir.parent, moved, ignore=shutil.ignore_patterns("evaluator"))
    old = run_dir.parent / "world"
    hidden = run_dir.parent / "world-away"
    old.rename(hidden)  # the old place is gone
    try:
        elsewhere = tmp_path / "elsewhere"
        elsewhere.mkdir()
        monkeypatch.chdir(elsewhere)
        gen = Generator.load(moved / "run")
        assert gen.dataset.root == (moved / "world").resolve()
        result, _ = gen.generate(ds.scene_ids[-1], "walk to the chair", seed=0)
        assert result.positions.shape == (80, 22, 3) and np.isfinite(result.positions).all()
    finally:
        hidden.rename(old)


def test_a_start_inside_furniture_is_refused_with_the_object_named(gen, run):
    _, ds = run
    scene = ds.scene_ids[-1]
    obj = next(o for o in ds.scene_meta(scene).objects if o.label not in ("floor", "wall"))
    cx, cz = (obj.box_min[0] + obj.box_max[0]) / 2, (obj.box_min[2] + obj.box_max[2]) / 2
    with pytest.raises(GenerationError, match=rf"inside the {obj.color_name} {obj.label} '{obj.name}'.*--start"):
        gen.generate(scene, "walk to the door", start=(cx, cz, 0.0))
    result, _ = gen.generate(scene, "stand up", start=(cx, cz, 0.0), allow_inside=True)  # a seated start
    assert result.positions.shape == (80, 22, 3)


def test_segments_continue_the_pose_without_a_seam(gen, run):
    """At a segment boundary the body moves about as much as between any two frames when the next segment
    continues from the last tokens (overlap), and jumps when it restarts from the last position alone."""
    _, ds = run
    scene = ds.scene_ids[-1]
    meta = ds.scene_meta(scene)
    start = ((meta.floor_min[0] + meta.floor_max[0]) / 2, (meta.floor_min[1] + meta.floor_max[1]) / 2, 0.5)

    from scemos_jax.evaluation.generation_eval import seam_scores

    def jumps(overlap):
        r, _ = gen.generate(scene, "walk to the chair", start=start, segments=3, seed=2, overlap=overlap,
                            allow_inside=True)  # fmt: skip
        np.testing.assert_allclose(np.linalg.norm(r.rotations, axis=-1), 1.0, atol=1e-5)
        s = seam_scores([r.positions], [r.segment_frames[1:]])
        return s["seam_jump_m"], s["frame_jump_m"]

    seam, ordinary = jumps(4)
    cold_seam, _ = jumps(0)
    assert seam < 3 * ordinary + 0.01, (seam, ordinary)
    assert seam < cold_seam, (seam, cold_seam)


def test_a_second_generate_loads_its_programs_from_the_compile_cache(run, tmp_path):
    """`scemos generate --compile-cache DIR` twice, in two processes: the first fills the cache, the second
    finds every program there and writes no new one (and gives the same motion)."""
    import os
    import subprocess
    import sys

    run_dir, ds = run
    cache = tmp_path / "xla"

    def call(out):
        cmd = [sys.executable, "-m", "scemos_jax.cli", "generate", "--run", str(run_dir), "--scene", ds.scene_ids[-1],
               "--text", "walk to the chair", "--out", str(tmp_path / out), "--compile-cache", str(cache)]  # fmt: skip
        env = {**os.environ, "JAX_PLATFORMS": "cpu"}
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        return sorted(p.name for p in cache.rglob("*") if p.is_file())

    first = call("a")
    assert len(first) >= 3  # planner decode, causal tokenizer decode, refiner (at least)
    assert call("b") == first
    with np.load(tmp_path / "a" / "motion.npz") as a, np.load(tmp_path / "b" / "motion.npz") as b:
        np.testing.assert_array_equal(a["positions"], b["positions"])
