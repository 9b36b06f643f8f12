"""Refiner training wiring: configs, the dataset default from the sibling tokenizer run, tiny end-to-end run with
resume, restoring."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import write_walk_dataset
from tiny_stage import persistent_compile_cache

from scemos_jax import cli, motion
from scemos_jax.config import ConfigError, config_to_json, load_config
from scemos_jax.data.windows import WindowLoader
from scemos_jax.models.refiner import RefinerConfig
from scemos_jax.training.loop import CONFIG_FILE, LOG_DIR
from scemos_jax.training.metrics_log import read_metrics
from scemos_jax.training.refiner_run import load_refiner, make_stage, optim_config, refiner_config, train_refiner_main
from scemos_jax.training.restore import checkpoint_steps
from scemos_jax.training.tokenizer_run import normalizer_id

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)

ROOT = Path(__file__).resolve().parents[1]
REFINER_CFG = str(ROOT / "experiments/refiner/default.py")
TOKENIZER_CFG = str(ROOT / "experiments/tokenizer/ours.py:tiny")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("refiner_run")
    with persistent_compile_cache(base / "jax_cache"):
        ds = write_walk_dataset(base / "walks")  # 14 train windows of 80 frames
        runs = base / "runs"
        # a tokenizer run folder beside the refiner's: only its config.json (the dataset) is read
        tok = load_config(TOKENIZER_CFG, [f"data.path={ds.root}"])
        (runs / "tokenizer").mkdir(parents=True)
        (runs / "tokenizer" / CONFIG_FILE).write_text(config_to_json(tok))
        assert train_refiner_main(f"{REFINER_CFG}:tiny", runs / "refiner", [], progress=False) == 0
        yield {"ds": ds, "runs": runs, "refiner": runs / "refiner"}


def test_configs_build():
    for arg in (None, "paper", "demo", "tiny"):
        c = load_config(f"{REFINER_CFG}:{arg}" if arg else REFINER_CFG)
        cfg = refiner_config(c)
        opt = optim_config(c)
        assert opt.total_steps == c.train.steps > opt.warmup_steps  # 0 in the file: the run's length
        assert c.train.batch_size % 4 == 0 and c.data.path == ""
        if arg in (None, "paper"):
            assert cfg == RefinerConfig(lambda_r=1.0, lambda_v=1.0)  # the paper's weights, default architecture
        if arg == "demo":
            assert cfg.channels == 128
    with pytest.raises(ValueError, match="unknown config argument"):
        load_config(f"{REFINER_CFG}:huge")


def test_stage_context_is_the_dataset_normaliser(run):
    ds = run["ds"]
    stage, context = make_stage(load_config(f"{REFINER_CFG}:tiny", [f"data.path={ds.root}"]), ds)
    np.testing.assert_array_equal(np.asarray(context["norm_mean"]), ds.normalizer.mean.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(context["norm_std"]), ds.normalizer.std.astype(np.float32))
    assert stage.encoder_ids == {"normalizer": normalizer_id(ds.normalizer)}
    ident, ctx = make_stage(load_config(f"{REFINER_CFG}:tiny", ["data.normalize=false"]), ds)
    assert np.all(np.asarray(ctx["norm_std"]) == 1.0) and ident.encoder_ids != stage.encoder_ids


def test_data_path_comes_from_the_sibling_tokenizer(run, tmp_path):
    saved = json.loads((run["refiner"] / CONFIG_FILE).read_text())
    assert saved["data"]["path"] == str(run["ds"].root)
    assert saved["optim"]["total_steps"] == 4
    with pytest.raises(ConfigError, match="no tokenizer run"):
        train_refiner_main(f"{REFINER_CFG}:tiny", tmp_path / "alone" / "refiner", [], progress=False)


def test_refiner_resumes_and_restores(run):
    workdir = run["refiner"]
    assert checkpoint_steps(workdir) == [2, 4]
    before = [r["step"] for r in read_metrics(workdir / LOG_DIR)]
    argv = ["train", "refiner", "--config", f"{REFINER_CFG}:tiny", "--workdir", str(workdir), "--no-progress",
            "--config.train.steps=6"]  # fmt: skip
    assert cli.main(argv) == 0
    rows = read_metrics(workdir / LOG_DIR)
    assert checkpoint_steps(workdir)[-1] == 6
    assert [r["step"] for r in rows] == [*before, 6]  # continued at 4
    stage, state, context, config, ds = load_refiner(workdir)
    assert int(state.step) == 6 and config.train.steps == 6 and ds.root == run["ds"].root
    # the restored refiner gives the eval loss of its logged terms' magnitude, in metres
    batch = WindowLoader(ds, "train", 4, shuffle=False).batch(np.arange(4))
    metrics = jax.jit(stage.eval_step)(state.params, {"features": batch["features"]}, context)
    assert 0.0 < float(metrics["pos_l1"]) < 1.0 and np.isfinite(float(metrics["vel_l1"]))
    refined = np.asarray(stage.refine(state.params, batch["features"]))
    np.testing.assert_array_equal(refined[..., motion.LOCAL], batch["features"][..., motion.LOCAL])
