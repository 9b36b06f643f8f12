"""`scemos demo` sizes: every stage config they name builds, from any working directory."""

import dataclasses
from pathlib import Path

import pytest

from scemos_jax.config import load_config
from scemos_jax.demo import PLANNER_FIELDS, SIZES, DemoConfig, _exp
from scemos_jax.generation import GOAL_READOUTS, GOAL_VIEWS, SELECTIONS
from scemos_jax.models.planner import PlannerConfig
from scemos_jax.scene.bev import VIEWS


@pytest.mark.parametrize("size", sorted(SIZES))
def test_demo_sizes_name_configs_that_build(size, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the demo resolves experiments/ against the repository, not the cwd
    cfg = SIZES[size]
    for field in ("tokenizer", "planner", "refiner", "evaluator"):
        config = load_config(_exp(getattr(cfg, field)))
        assert config.train.steps > 0, field
    assert cfg.view in VIEWS and cfg.num_scenes >= 3
    # its planner options make a valid planner on the ego view's 7 x 7 patches
    PlannerConfig(**{k: getattr(cfg, k) for k in PLANNER_FIELDS}, image_patches=49, image_dim=388)
    assert cfg.candidates >= 1
    assert cfg.goal_head == "token" or cfg.view == "ego"
    assert not cfg.grounding_rooms or cfg.goal_head == "view"
    # the goal head is tuned on the grounding rooms (and more), and the goal selection needs a view goal head
    assert not cfg.goal_tune_steps or cfg.grounding_rooms
    assert cfg.select in SELECTIONS and (cfg.select == "scene" or cfg.goal_head == "view")
    assert cfg.goal_readout in GOAL_READOUTS and cfg.temperature > 0 and cfg.goal_views >= 1
    assert dataclasses.replace(cfg, seed=3).seed == 3
    assert DemoConfig().goal_views == GOAL_VIEWS


def test_demo_rooms_flag_sets_the_world_size(monkeypatch):
    import scemos_jax.demo as demo
    from scemos_jax.cli import main

    seen = {}
    monkeypatch.setattr(demo, "run_demo", lambda out, cfg: seen.update(cfg=cfg))
    assert main(["demo", "--size", "cpu", "--rooms", "60", "--seed", "2", "--out", "x"]) == 0
    assert seen["cfg"] == dataclasses.replace(SIZES["cpu"], num_scenes=60, seed=2)
    with pytest.raises(SystemExit, match="--rooms must be >= 3"):
        main(["demo", "--rooms", "2"])


def test_results_table_names_a_demo_run_by_its_command(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))
    from experiments.generation.make_tables import demo_command

    cfg = dataclasses.asdict(dataclasses.replace(SIZES["cpu"], seed=1))
    assert demo_command(cfg) == "`scemos demo --size cpu --seed 1`"
    cfg = dataclasses.asdict(dataclasses.replace(SIZES["cpu"], num_scenes=24, seed=1))
    assert demo_command(cfg) == "`scemos demo --size cpu --rooms 24 --seed 1`"  # the world's size is a flag
    cfg = dataclasses.asdict(dataclasses.replace(SIZES["demo"], candidates=8))
    assert demo_command(cfg) == "`scemos demo --size demo` with candidates=8"
    # a report from before a field existed ran as BEFORE_FIELDS says: worlds before distinct texts
    old = {k: v for k, v in dataclasses.asdict(SIZES["cpu"]).items() if k != "distinct_texts"}
    assert demo_command(old) == "`scemos demo --size cpu` with distinct_texts=False"
    old = {k: v for k, v in dataclasses.asdict(SIZES["cpu"]).items() if k != "goal_views"}  # one view then
    assert demo_command(old) == "`scemos demo --size cpu` with goal_views=1"


def test_demo_refuses_to_resume_another_world(tmp_path):
    from scemos_jax.demo import run_demo
    from scemos_jax.synth.world import WorldConfig, build_world

    build_world(tmp_path / "world", WorldConfig(num_scenes=3, sequences_per_scene=1), seed=0, progress=False)
    for cfg in (DemoConfig(num_scenes=4, sequences_per_scene=1), DemoConfig(num_scenes=3, sequences_per_scene=1,
                seed=1), DemoConfig(num_scenes=3, sequences_per_scene=1, distinct_texts=False)):  # fmt: skip
        with pytest.raises(FileExistsError, match="an existing world of 3 rooms x 1 sequences"):
            run_demo(tmp_path, cfg)


def test_demo_redoes_an_evaluation_of_another_planner_step_or_selection(tmp_path):
    """A resumed demo keeps an evaluation only when it scored the planner's latest checkpoint with the size's
    candidates and selection (a tuned goal head is a new checkpoint)."""
    import json

    from scemos_jax.demo import _is_current

    path = tmp_path / "gt.json"
    want = {"planner_step": 2001, "candidates": 8, "max_candidates": 32, "select": "goal", "goal_distance": "footprint",
            "goal_boxes": "named"}  # fmt: skip
    assert not _is_current(path, want)
    path.write_text(json.dumps({**want, "metrics": {}}))
    assert _is_current(path, want)
    for k, v in (("planner_step", 2000), ("select", "scene"), ("max_candidates", None), ("goal_distance", None),
                 ("goal_boxes", None)):
        path.write_text(json.dumps({**want, k: v}))
        assert not _is_current(path, want), k


def test_recipe_rows_change_one_field_of_the_run_and_share_the_rest(tmp_path, monkeypatch):
    """experiments/generation/recipe_rows.py: the row's DemoConfig is the run's with the row's field changed (the
    table names it by that field), the world is linked, the evaluator, refiner and the row's shared files are
    copies, and an unfinished run is refused by name."""
    import json

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))
    from experiments.generation import recipe_rows
    from experiments.generation.make_tables import demo_command

    run = tmp_path / "cpu60"
    with pytest.raises(FileNotFoundError, match=r"report\.json: not found"):
        recipe_rows.row_config(run, "a5")
    base = dataclasses.replace(SIZES["cpu"], seed=1)
    for part in ("world/dataset.json", "evaluator/ckpt", "run/refiner/ckpt", "run/tokenizer/ckpt", "grounding.npz",
                 "grounding_tune.npz"):  # fmt: skip
        (run / part).parent.mkdir(parents=True, exist_ok=True)
        (run / part).write_text(part)
    (run / "report.json").write_text(json.dumps({"config": {**dataclasses.asdict(base), "gone_field": 1}}))

    a5 = recipe_rows.row_config(run, "a5")
    assert a5 == dataclasses.replace(base, tokenizer="experiments/tokenizer/a1_no_scene.py:cpu")
    assert "tokenizer=experiments/tokenizer/a1_no_scene.py:cpu" in demo_command(dataclasses.asdict(a5))
    assert recipe_rows.row_config(run, "a6") == dataclasses.replace(base, image_encoder="efficientnet-lite0")

    out = tmp_path / "a5"
    recipe_rows.share(run, out, "a5")
    assert (out / "world").is_symlink() and (out / "world" / "dataset.json").read_text() == "world/dataset.json"
    for part in ("evaluator/ckpt", "run/refiner/ckpt", "grounding.npz", "grounding_tune.npz"):
        assert not (out / part).is_symlink() and (out / part).read_text() == part
    assert not (out / "run" / "tokenizer").exists()  # A5 trains its own (A1) tokenizer
    (out / "grounding.npz").write_text("kept")
    recipe_rows.share(run, out, "a5")  # resuming keeps what is there
    assert (out / "grounding.npz").read_text() == "kept"

    (out / "report.json").write_text(json.dumps({"config": dataclasses.asdict(a5), "seconds": {"total": 60.0}}))
    rec = recipe_rows.mark_shared(out / "report.json", run, "a5")  # the table says its time leaves these out
    assert json.loads((out / "report.json").read_text()) == rec
    assert rec["shared"] == {"run": str(run), "row": "a5", "parts": list(recipe_rows.SHARED["a5"])}

    recipe_rows.share(run, tmp_path / "a6", "a6")
    assert (tmp_path / "a6" / "run" / "tokenizer" / "ckpt").exists()
    assert not (tmp_path / "a6" / "grounding.npz").exists()  # its grounding examples hold its own encoder's features
    (run / "run" / "refiner" / "ckpt").unlink()
    (run / "run" / "refiner").rmdir()
    with pytest.raises(FileNotFoundError, match="refiner: not found"):
        recipe_rows.share(run, tmp_path / "a5b", "a5")
