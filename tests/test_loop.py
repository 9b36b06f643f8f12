"""The generic training loop: exact resume, one compilation, logging, NaN stop, signals, config checks."""

import json
import os
import signal
import struct

import jax
import numpy as np
import pytest
from helpers import write_walk_dataset
from tiny_stage import TinyStage, persistent_compile_cache, tiny_context

from scemos_jax.config import ConfigError, base_config
from scemos_jax.data.windows import WindowLoader
from scemos_jax.training.checkpoint import Checkpointer, abstract_like
from scemos_jax.training.loop import (
    CHECKPOINT_DIR,
    CONFIG_FILE,
    LOG_DIR,
    NonFiniteError,
    ResumeError,
    Trainer,
    train,
    train_main,
)
from scemos_jax.training.metrics_log import read_metrics
from scemos_jax.training.sharding import make_mesh, replicated_sharding

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)

BATCH = 4


@pytest.fixture(scope="module", autouse=True)
def _compile_cache(tmp_path_factory):
    with persistent_compile_cache(tmp_path_factory.getbasetemp() / "jax_cache"):
        yield


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    # 2 train sequences of 200 frames -> 14 windows -> 3 batches of 4 per epoch
    return write_walk_dataset(tmp_path_factory.mktemp("walks") / "ds")


def tiny_config(**train):
    c = base_config()
    c.train.update(train)
    c.model = {"hidden": 16}
    return c


def run(ds, workdir, total, stage=None, **kw):
    loader = WindowLoader(ds, "train", BATCH, seed=3)
    kw.setdefault("log_every", 2)
    kw.setdefault("ckpt_every", 3)
    trainer = Trainer(
        stage or TinyStage(), workdir=workdir, loader=loader, context=tiny_context(), total_steps=total,
        key=jax.random.key(7), progress=False, **kw,
    )  # fmt: skip
    return trainer, trainer.run(), loader


def host(tree):
    return jax.tree.map(np.asarray, jax.device_get(tree))


def assert_bitwise(a, b):
    # TrainState's optimiser (a static field) is another object in another run; compare the arrays
    a, b = ((s.step, s.params, s.model_state, s.opt_state, s.ema_params) for s in (a, b))
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(host(a)), jax.tree.leaves(host(b))):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def test_resume_is_exact_and_compiles_once(ds, tmp_path):
    # 6 steps in one run == 3 steps, then a new trainer + loader restoring from disk, then 3 more (the restart
    # falls on an epoch boundary of the loader), bitwise, including the data position and the running mean.
    t_full, full, loader_full = run(ds, tmp_path / "a", 6, config=tiny_config(steps=6))
    t1, first, _ = run(ds, tmp_path / "b", 3, config=tiny_config(steps=3))
    t2, second, loader_b = run(ds, tmp_path / "b", 6, config=tiny_config(steps=6))  # only train.steps differs

    assert (full.status, first.status, second.status) == ("completed",) * 3
    assert int(full.state.step) == int(second.state.step) == 6 and second.step == 6
    assert_bitwise(full.state, second.state)  # params, opt_state, model_state, ema_params, step
    assert loader_full.state_dict() == loader_b.state_dict() == {**loader_full.state_dict(), "epoch": 1, "step": 3}
    # the non-param collection was carried (its counter counts every update, across the restart)
    assert int(second.state.model_state["stats"]["count"]) == 6
    assert float(np.abs(host(second.state.model_state["stats"]["mean"])).sum()) > 0
    # ema differs from params (it was updated, not re-initialised)
    assert not np.array_equal(
        host(second.state.ema_params["Dense_0"]["kernel"]), host(second.state.params["Dense_0"]["kernel"])
    )

    # one trace and one executable per run, whatever the logging/checkpoint cadence
    for t in (t_full, t1, t2):
        assert t.num_traces == 1
        assert t._jitted._cache_size() == 1
    assert Checkpointer(tmp_path / "a" / CHECKPOINT_DIR).all_steps() == [3, 6]
    assert json.loads((tmp_path / "b" / CONFIG_FILE).read_text())["train"]["steps"] == 6

    # running again at the end is a no-op that reports the step
    _, again, _ = run(ds, tmp_path / "b", 6, config=tiny_config(steps=6))
    assert again.status == "already_done" and again.step == 6
    assert_bitwise(again.state, second.state)


def _tb_scalars(logdir):
    """{tag: {step: value}} from the TensorBoard event files (TFRecord framing, Event protos)."""
    from tensorboardX.proto import event_pb2

    out = {}
    for name in sorted(os.listdir(logdir)):
        if not name.startswith("events.out.tfevents"):
            continue
        data = (logdir / name).read_bytes()
        pos = 0
        while pos < len(data):
            (n,) = struct.unpack("<Q", data[pos : pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + n])
            pos += 12 + n + 4
            for v in event.summary.value:
                out.setdefault(v.tag, {})[event.step] = v.simple_value
    return out


def test_logs_average_the_steps_since_the_last_log(ds, tmp_path):
    _, res, _ = run(ds, tmp_path, 6, log_every=2, ckpt_every=4)

    # the same steps by hand: the loop splits the base key into (init, step) keys
    loader = WindowLoader(ds, "train", BATCH, seed=3)
    stage, ctx = TinyStage(), tiny_context()
    init_key, step_key = jax.random.split(jax.random.key(7))
    state = jax.jit(stage.init_state)(init_key, next(loader), ctx)
    step = jax.jit(stage.train_step)
    losses = []
    loader = WindowLoader(ds, "train", BATCH, seed=3)
    for _ in range(6):
        state, m = step(state, {k: v for k, v in next(loader).items()}, step_key, ctx)
        losses.append(float(m["loss"]))

    records = read_metrics(tmp_path / LOG_DIR)
    assert [r["step"] for r in records] == [2, 4, 6]
    want = [np.mean(losses[0:2]), np.mean(losses[2:4]), np.mean(losses[4:6])]
    np.testing.assert_allclose([r["train/loss"] for r in records], want, rtol=1e-5)
    assert all(r["perf/steps_per_sec"] > 0 for r in records)
    tb = _tb_scalars(tmp_path / LOG_DIR)
    assert sorted(tb["train/loss"]) == [2, 4, 6]
    np.testing.assert_allclose([tb["train/loss"][s] for s in (2, 4, 6)], want, rtol=1e-5)
    assert res.metrics["train/loss"] == pytest.approx(want[-1], rel=1e-5)

    # a crash after logging step 6 but before its checkpoint: the resumed run logs 5..6 again, once
    import shutil

    ckpt = Checkpointer(tmp_path / CHECKPOINT_DIR)
    assert ckpt.all_steps() == [4, 6]
    shutil.rmtree(tmp_path / CHECKPOINT_DIR / "6")
    with open(tmp_path / LOG_DIR / "metrics.jsonl", "a") as f:
        f.write('{"step": 7, "train/lo')  # a line cut short by the crash
    run(ds, tmp_path, 6, log_every=2, ckpt_every=4)
    again = read_metrics(tmp_path / LOG_DIR)
    assert [r["step"] for r in again] == [2, 4, 6]
    assert again[:2] == records[:2]
    assert again[2]["train/loss"] == pytest.approx(records[2]["train/loss"], rel=0, abs=0)


def test_nan_stops_and_keeps_last_good_checkpoint(ds, tmp_path):
    with pytest.raises(NonFiniteError) as info:
        run(ds, tmp_path, 10, stage=TinyStage(nan_step=5), log_every=3, ckpt_every=2)
    err = info.value
    assert err.step == 5 and err.last_checkpoint == 4
    assert set(err.metrics) == {"loss", "grad_norm"} and all(np.isnan(v) for v in err.metrics.values())
    assert "step 5" in str(err) and "loss" in str(err) and "step 4" in str(err)
    # detected at the step-6 sync: nothing was saved after the last finite state
    ckpt = Checkpointer(tmp_path / CHECKPOINT_DIR)
    assert ckpt.all_steps() == [2, 4]
    stage = TinyStage()
    batch = next(WindowLoader(ds, "train", BATCH, seed=3))
    abstract = jax.eval_shape(stage.init_state, jax.random.key(0), batch, None)
    state, meta = ckpt.restore(abstract_like(abstract, replicated_sharding(make_mesh())))
    assert int(state.step) == 4 and meta["step"] == 4
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(host((state.params, state.opt_state, state.model_state))))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_finishes_the_step_saves_and_returns(ds, tmp_path, sig):
    before = signal.getsignal(sig)

    def send(step, state):
        if step == 3:
            os.kill(os.getpid(), sig)

    _, res, loader = run(ds, tmp_path, 50, log_every=10, ckpt_every=100, callbacks=[send])
    assert res.status == "interrupted" and res.signal == signal.Signals(sig).name and res.step == 3
    assert signal.getsignal(sig) is before  # the previous handler is back
    ckpt = Checkpointer(tmp_path / CHECKPOINT_DIR)
    assert ckpt.all_steps() == [3]
    assert ckpt.restore_meta()["data"] == loader.state_dict()
    abstract = abstract_like(res.state, replicated_sharding(make_mesh()))
    restored, _ = ckpt.restore(abstract)
    assert_bitwise(restored, res.state)
    assert [r["step"] for r in read_metrics(tmp_path / LOG_DIR)] == [3]


def test_resume_with_another_config_names_the_keys(ds, tmp_path):
    run(ds, tmp_path, 2, config=tiny_config(steps=2))
    changed = tiny_config(steps=4, batch_size=8)
    changed.model.hidden = 32
    with pytest.raises(ResumeError) as info:
        run(ds, tmp_path, 4, config=changed)
    msg = str(info.value)
    differing = msg.split("\n")[0]
    assert "model.hidden" in differing and "train.batch_size" in differing and "train.steps" not in differing
    assert "16 (saved) -> 32 (now)" in msg
    assert str(tmp_path / CONFIG_FILE) in msg
    # config.json still holds the run's config
    assert json.loads((tmp_path / CONFIG_FILE).read_text())["model"]["hidden"] == 16
    # features of other frozen encoders, or another stage, cannot continue the run either
    with pytest.raises(ResumeError, match="encoders"):
        run(ds, tmp_path, 4, config=tiny_config(steps=4), extra_meta={"encoders": {"text": "minilm-l3"}})
    other = TinyStage()
    other.name = "planner"
    with pytest.raises(ResumeError, match="holds a 'tiny' run, not 'planner'"):
        run(ds, tmp_path, 4, stage=other, config=tiny_config(steps=4))


def test_resume_from_another_directory_names_the_same_folders(ds, tmp_path, monkeypatch):
    """A run started with a relative data path resumes from another working directory given the absolute path
    of the same folder (paths.json resolves the saved one); another folder is still a different config."""
    for d in ("data", "other", "elsewhere"):
        (tmp_path / d).mkdir()
    monkeypatch.chdir(tmp_path)
    work = tmp_path / "work"
    first = tiny_config(steps=2)
    first.data.path = "data"
    run(ds, work, 2, config=first)
    monkeypatch.chdir(tmp_path / "elsewhere")
    same = tiny_config(steps=4)
    same.data.path = str(tmp_path / "data")
    _, res, _ = run(ds, work, 4, config=same)
    assert res.step == 4 and res.status == "completed"
    other = tiny_config(steps=6)
    other.data.path = str(tmp_path / "other")
    with pytest.raises(ResumeError, match=r"data\.path"):
        run(ds, work, 6, config=other)


def test_train_main_starts_and_resumes_from_the_saved_config(ds, tmp_path):
    exp = tmp_path / "exp.py"
    exp.write_text(
        "from scemos_jax.config import base_config\n"
        "def get_config(arg=None):\n"
        "    c = base_config()\n"
        "    c.train.batch_size = 4\n"
        "    c.train.log_every = 2\n"
        "    c.train.ckpt_every = 2\n"
        "    c.model = dict(hidden=16 if arg == 'tiny' else 64)\n"
        "    return c\n"
    )
    seen = []

    def factory(config, dataset):
        seen.append(config.model.hidden)
        return TinyStage(hidden=config.model.hidden), tiny_context()

    wd = tmp_path / "run"
    args = [f"--config.data.path={ds.root}", "--config.train.steps=3"]
    assert train_main(factory, f"{exp}:tiny", wd, args, progress=False) == 0
    assert Checkpointer(wd / CHECKPOINT_DIR).all_steps() == [2, 3]
    saved = json.loads((wd / CONFIG_FILE).read_text())
    assert saved["train"]["steps"] == 3 and saved["model"]["hidden"] == 16 and saved["data"]["path"] == str(ds.root)
    # resume without --config: the saved config, with a longer run
    assert train_main(factory, None, wd, ["train.steps=5"], progress=False) == 0
    assert seen == [16, 16]
    assert Checkpointer(wd / CHECKPOINT_DIR).restore_meta()["step"] == 5
    assert json.loads((wd / CONFIG_FILE).read_text())["train"]["steps"] == 5
    with pytest.raises(ConfigError, match=r"config\.json"):
        train_main(factory, None, tmp_path / "empty", [], progress=False)
    with pytest.raises(ConfigError, match=r"data\.path"):
        train_main(factory, f"{exp}:tiny", tmp_path / "nodata", [], progress=False)


class _DtypeChanging(TinyStage):
    def train_step(self, state, batch, key, context):
        new, metrics = super().train_step(state, batch, key, context)
        return new.replace(step=new.step.astype(np.int16)), metrics


def test_stage_contract_errors_are_clear(ds, tmp_path):
    with pytest.raises(TypeError, match=r"state\.step.*int32.*int16"):
        run(ds, tmp_path / "a", 2, stage=_DtypeChanging())
    with pytest.raises(TypeError, match="state_dict"):
        train(TinyStage(), workdir=tmp_path / "b", loader=iter([]), total_steps=1, key=jax.random.key(0))
    with pytest.raises(ValueError, match="divisible by the 4 devices"):
        Trainer(
            TinyStage(), workdir=tmp_path / "c", loader=WindowLoader(ds, "train", 3), context=tiny_context(),
            total_steps=1, key=jax.random.key(0), progress=False,
        ).run()  # fmt: skip


def test_eval_every_and_best_metric(ds, tmp_path):
    seen = []

    def eval_fn(state):
        seen.append(int(state.step))
        return {"loss": float(jax.numpy.sum(state.params["Dense_1"]["bias"] ** 2)), "eval/count": 1.0}

    _, res, _ = run(ds, tmp_path, 5, eval_fn=eval_fn, eval_every=2, best_metric="eval/loss", best_mode="max")
    assert seen == [2, 4, 5]  # every eval_every steps and at the end
    records = {r["step"]: r for r in read_metrics(tmp_path / LOG_DIR)}
    assert sorted(records) == [2, 4, 5]
    evals = {s: records[s]["eval/loss"] for s in (2, 4, 5)}
    assert all("train/loss" in records[s] and records[s]["eval/count"] == 1.0 for s in records)
    best_step = max(evals, key=evals.get)
    assert res.best == {"metric": "eval/loss", "mode": "max", "value": evals[best_step], "step": best_step}
    meta = Checkpointer(tmp_path / CHECKPOINT_DIR).restore_meta()
    assert meta["best"] == res.best and meta["metrics"]["eval/loss"] == evals[5]
    assert meta["stage"] == "tiny" and meta["step"] == 5 and meta["data"]["step"] == 2  # 5 batches of 3 per epoch
