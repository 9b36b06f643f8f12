"""Tokenizer experiments: every config builds its paper row, the stage factory builds the cues each variant needs,
and a tiny `scemos train tokenizer` + resume + `scemos eval tokenizer` runs end to end on a synthetic world."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest
from ml_collections import ConfigDict
from world_helpers import tiny_world

from scemos_jax.cli import main
from scemos_jax.config import ConfigError, load_config
from scemos_jax.data.windows import window_index
from scemos_jax.evaluation import metrics
from scemos_jax.evaluation.tokenizer_eval import evaluate_tokenizer
from scemos_jax.models.tokenizer import ABLATIONS
from scemos_jax.scene.occupancy import OccupancyGrid, OccupancyStack
from scemos_jax.scene.raster import HeightRaster, RasterStack, dataset_rasters
from scemos_jax.training.checkpoint import Checkpointer
from scemos_jax.training.metrics_log import read_metrics
from scemos_jax.training.tokenizer_run import (
    identity_normalizer,
    make_stage,
    normalizer_id,
    optim_config,
    tokenizer_config,
)
from scemos_jax.training.tokenizer_stage import TokenizerStage

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)

EXP = Path(__file__).resolve().parents[1] / "experiments" / "tokenizer"
FILES = {
    "ours": "full", "a1_no_scene": "A1", "a2a_grid16": "A2a", "a2b_grid64": "A2b", "a3_voxels": "A3",
    "a4a_film": "A4a", "a4b_xattn": "A4b",
}  # fmt: skip


def test_one_config_per_table_row():
    present = {p.stem for p in EXP.glob("*.py")} - {"common", "stem_compare", "table2"}  # the builder and scripts
    assert present == set(FILES)
    assert set(FILES.values()) == set(ABLATIONS)


def test_a_config_saved_before_the_patch_stem_reads_the_conv_stem():
    config = load_config(str(EXP / "ours.py:tiny"))
    assert tokenizer_config(config).scene_stem == "patch"  # the default now
    old = config.to_dict()
    del old["model"]["scene_stem"]
    assert tokenizer_config(ConfigDict(old)).scene_stem == "conv"


def _context(stage: TokenizerStage, n_scenes: int = 2):
    flat = HeightRaster(np.zeros((50, 50), np.float32), (-0.5, -0.5), 0.02, outside=1.0)
    occ = OccupancyGrid(np.zeros((20, 20, 10), bool), (0.0, 0.0, 0.0), 0.05)
    return stage.make_context(
        rasters=RasterStack.from_rasters([flat] * n_scenes), occupancy=OccupancyStack.from_grids([occ] * n_scenes)
    )


@pytest.mark.parametrize("name", sorted(FILES))
def test_every_config_builds_its_variant_at_every_size(name):
    path = EXP / f"{name}.py"
    doc = path.read_text()
    assert f"scemos train tokenizer --config experiments/tokenizer/{name}.py" in doc and "Should show:" in doc
    want = ABLATIONS[FILES[name]]
    for arg in (None, "paper", "cpu", "tiny"):
        config = load_config(path if arg is None else f"{path}:{arg}")
        cfg, optim = tokenizer_config(config), optim_config(config)
        assert config.variant == FILES[name] and config.data.path and config.data.window == 80
        for field, value in want.items():  # the field that defines the row survives every size
            assert getattr(cfg, field) == value, (name, arg, field)
        assert cfg.num_tokens == 20 and cfg.frames_per_token == 4
        if arg in (None, "paper"):
            assert (cfg.codebook_size, cfg.code_dim, cfg.width) == (1024, 512, 512)
            assert config.train.batch_size == 128 and optim.lr == 1e-5 and config.train.steps >= 500_000
            assert (cfg.beta, cfg.lambda_rec) == (0.1, 1.0)
        # the model initialises (shapes only) with the cue its variant consumes
        stage = TokenizerStage(cfg, identity_normalizer(), optim)
        batch = {
            "features": np.zeros((2, 80, 268), np.float32), "start": np.zeros((2, 3), np.float32),
            "scene": np.zeros(2, np.int32), "mask": np.ones(2, bool),
        }  # fmt: skip
        context = _context(stage)
        state = jax.eval_shape(stage.init_state, jax.random.key(0), batch, context)
        assert state.model_state["vq"]["quantizer"]["codebook"].shape == (cfg.codebook_size, cfg.code_dim)
        dec = state.params["decoder"]
        assert ("scene_encoder" in dec) == (cfg.scene != "none")
        assert ("film" in dec) == (cfg.scene != "none" and cfg.fusion == "film")
        if cfg.scene == "voxel":  # the L height layers of each 8 x 8 patch are the patch embedding's input
            assert dec["scene_encoder"]["Dense_0"]["kernel"].shape[0] == (cfg.voxel_grid // 4) ** 2 * cfg.voxel_layers
    with pytest.raises(ValueError, match="unknown config argument 'huge'"):
        load_config(f"{path}:huge")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("tok") / "world"
    return tiny_world(root)


def test_stage_factory_builds_the_cues_each_variant_needs(world, tmp_path):
    base = [f"data.path={world.root}"]
    a1, ctx = make_stage(load_config(f"{EXP}/a1_no_scene.py:tiny", base), world, progress=False)
    assert ctx["rasters"] is None and ctx["occupancy"] is None
    assert a1.encoder_ids == {"normalizer": normalizer_id(world.normalizer), "scene": {"kind": "none"}}
    np.testing.assert_array_equal(np.asarray(ctx["norm_std"]), world.normalizer.std)

    ours, ctx = make_stage(load_config(f"{EXP}/ours.py:tiny", base), world, progress=False)
    assert ctx["rasters"].ids == world.scene_ids and ctx["occupancy"] is None
    cached = sorted(p.name for p in (world.root / "cache" / "rasters").iterdir())  # shared with `data prepare`
    assert cached == [f"{s}.raster-20mm.npz" for s in world.scene_ids]
    assert ours.encoder_ids["scene"]["kind"] == "heightmap" and ours.encoder_ids["scene"]["cell"] == 0.02
    r0 = ctx["rasters"].raster(0)
    np.testing.assert_allclose(
        r0.heights, dataset_rasters(world, cache_dir=world.root / "cache" / "rasters")[0].heights
    )

    cache = tmp_path / "elsewhere"
    a3, ctx = make_stage(
        load_config(f"{EXP}/a3_voxels.py:tiny", [*base, f"scene.cache_dir={cache}"]), world, progress=False
    )
    assert ctx["rasters"] is None and ctx["occupancy"].num_scenes == 3
    assert sorted(p.name for p in (cache / "occupancy").iterdir()) == [
        f"{s}.occupancy-50mm.npz" for s in world.scene_ids
    ]
    assert a3.encoder_ids["scene"]["kind"] == "voxel"

    with pytest.raises(ConfigError, match=r"model\.window \(40\) and data\.window \(80\)"):
        make_stage(load_config(f"{EXP}/ours.py:tiny", [*base, "model.window=40"]), world, progress=False)
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(f"{EXP}/ours.py:tiny", ["model.widht=3"])


@pytest.mark.slow  # three compiles of the tiny model on 4 fake devices: ~40-70 s on 2 shared cores
def test_tiny_train_resume_and_eval_end_to_end(world, tmp_path, capsys):
    wd = tmp_path / "run"
    train = ["train", "tokenizer", "--config", f"{EXP}/ours.py:tiny", "--workdir", str(wd),
             f"--config.data.path={world.root}", "--no-progress"]  # fmt: skip
    assert main([*train, "--config.train.steps=2"]) == 0
    assert Checkpointer(wd / "checkpoints").all_steps() == [2]
    # the same command with more steps continues from step 2 (the config may change only in train.steps etc.)
    assert main([*train, "--config.train.steps=4"]) == 0
    ckpt = Checkpointer(wd / "checkpoints")
    assert ckpt.all_steps() == [2, 4]
    meta = ckpt.restore_meta()
    ckpt.close()
    assert meta["stage"] == "tokenizer" and meta["encoders"]["normalizer"] == normalizer_id(world.normalizer)
    logged = read_metrics(wd / "logs")
    assert [r["step"] for r in logged] == [2, 4] and all(np.isfinite(r["train/loss"]) for r in logged)
    assert "perf/steps_per_sec" in logged[-1]
    assert json.loads((wd / "config.json").read_text())["train"]["steps"] == 4
    # another model in the same workdir is refused with the differing key named
    assert main([*train, "--config.train.steps=6", "--config.model.width=48"]) == 2
    assert "model.width" in capsys.readouterr().err

    assert main(["eval", "tokenizer", "--workdir", str(wd), "--split", "test", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "| ours |" in out
    rec = json.loads((wd / "eval_test.json").read_text())
    n_test = len(window_index(world, "test"))
    assert rec["step"] == 4 and rec["split"] == "test" and rec["num_windows"] == n_test
    m = rec["metrics"]
    assert all(np.isfinite(v) for v in m.values())
    assert m["mpjpe_mm"] > 0 and m["mpjve_mm"] > 0 and 0 <= m["contact"] <= 1 and 0 <= m["contact_label_acc"] <= 1
    assert 0 <= m["penetration_mean_mm"] <= m["penetration_max_mm"]
    assert 0 < m["codebook_usage"] <= 1 and 1 <= m["codebook_perplexity"] <= 32
    # the position error splits into pose and root path (triangle inequality per joint and frame)
    assert m["mpjpe_mm"] <= m["mpjpe_local_mm"] + m["root_error_mm"] + 1e-6
    assert m["root_height_error_mm"] <= m["root_error_mm"] + 1e-6
    # the walls apart: the whole body's penetration is the deeper of the floor-and-furniture and the wall parts
    assert max(m["penetration_scene_max_mm"], m["penetration_wall_max_mm"]) == pytest.approx(m["penetration_max_mm"])
    assert m["penetration_scene_mean_mm"] <= m["penetration_mean_mm"] + 1e-9 and 0 <= m["wall_frames"] <= 1
    # interaction / locomotion windows partition the split
    parts = rec["breakdown"]
    assert sum(p["num_windows"] for p in parts.values()) == n_test
    pooled = sum(p["num_windows"] * p["mpjpe_mm"] for p in parts.values()) / n_test
    assert pooled == pytest.approx(m["mpjpe_mm"], rel=1e-9)

    # the ground-truth reference equals the metrics of the dataset's own world positions: the decode path and
    # the start poses put the windows where they are in the scene
    win = window_index(world, "test")
    offs = np.array([world.sequences[s].offset for s in win[:, 0]]) + win[:, 1]
    gt = np.asarray(world.positions)[offs[:, None] + np.arange(80)]  # [W, 80, J, 3]
    scene = np.array([world.scene_index[world.sequences[s].scene] for s in win[:, 0]])
    surfaces = dataset_rasters(world, cache_dir=world.root / "cache" / "rasters")
    walls = [(world.scene_meta(s).floor_min, world.scene_meta(s).floor_max) for s in world.scene_ids]
    pen = metrics.penetration(gt, surfaces, scene, walls=walls)
    assert rec["ground_truth"]["penetration_mean_mm"] == pytest.approx(pen["mean_mm"], abs=0.05)
    assert rec["ground_truth"]["penetration_scene_mean_mm"] == pytest.approx(pen["scene_mean_mm"], abs=0.05)
    assert rec["ground_truth"]["penetration_max_mm"] == pytest.approx(pen["max_mm"], abs=0.1)
    assert rec["ground_truth"]["contact"] == pytest.approx(metrics.foot_contact_score(gt, surfaces, scene), abs=0.01)
    assert rec["ground_truth"]["contact"] > 0.9  # the world's feet touch its surfaces

    # an earlier checkpoint, to a file of its own; the workdir's eval_test.json stays the latest step's
    assert main(["eval", "tokenizer", "--workdir", str(wd), "--step", "2", "--out", str(tmp_path / "s2.json"),
                 "--no-progress"]) == 0  # fmt: skip
    early = json.loads((tmp_path / "s2.json").read_text())
    assert early["step"] == 2 and early["metrics"]["mpjpe_mm"] != m["mpjpe_mm"]
    assert json.loads((wd / "eval_test.json").read_text())["step"] == 4
    assert main(["eval", "tokenizer", "--workdir", str(wd), "--step", "3", "--out", str(tmp_path / "s3.json")]) == 2
    assert "no checkpoint at step 3" in capsys.readouterr().err

    # padding is masked out: another batch size (another padded last batch) gives the same numbers
    other = evaluate_tokenizer(wd, "test", batch_size=3, progress=False, write=False)
    for k, v in m.items():
        assert other["metrics"][k] == pytest.approx(v, rel=1e-5, abs=1e-6), k


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main(["eval", "tokenizer", "--workdir", str(tmp_path / "nothing")]) == 2
    assert "config.json" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "tokenizer", "--workdir", str(tmp_path), "--bogus"])
    with pytest.raises(SystemExit):
        main(["data", "info", str(tmp_path), "--config.train.steps=3"])  # only `train` takes overrides
    with pytest.raises(SystemExit):
        main(["train", "nonexistent-stage", "--workdir", str(tmp_path)])
