"""Training as two processes (jax.distributed on localhost CPU, gloo collectives): the same losses and parameters
as one process with the same global batch, and an exact resume after both processes are killed."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from world_helpers import tiny_world

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
STEPS, CKPT_EVERY = 16, 4
# Two processes all-reduce the gradients of their half-batches where one process sums the whole batch: the same
# arithmetic in another order, so float32 rounding differences (1e-7 relative per step) compound over the steps.
RTOL_LOSS, ATOL_PARAM = 1e-5, 1e-5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _train_cmd(world: Path, workdir: Path, steps: int = STEPS) -> list[str]:
    return [sys.executable, "-m", "scemos_jax.cli", "train", "tokenizer",
            "--config", f"{ROOT / 'experiments/tokenizer/ours.py'}:tiny", "--workdir", str(workdir),
            f"--config.data.path={world}", f"--config.train.steps={steps}", f"--config.train.ckpt_every={CKPT_EVERY}",
            "--config.train.log_every=1", "--config.train.keep_checkpoints=100", "--no-progress"]  # fmt: skip


def _env() -> dict:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1", JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def _start_pair(world: Path, workdir: Path, logs: Path, steps: int = STEPS) -> list[subprocess.Popen]:
    port = _free_port()
    procs = []
    for i in range(2):
        cmd = [*_train_cmd(world, workdir, steps), "--coordinator", f"localhost:{port}", "--num-processes", "2",
               "--process-id", str(i)]  # fmt: skip
        with open(logs / f"{workdir.name}-p{i}-{time.monotonic_ns()}.log", "w") as log:  # the child keeps its copy
            procs.append(subprocess.Popen(cmd, env=_env(), stdout=log, stderr=subprocess.STDOUT, cwd=logs))
    return procs


def _steps(workdir: Path) -> list[int]:
    d = workdir / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def _losses(workdir: Path) -> dict[int, float]:
    lines = (workdir / "logs" / "metrics.jsonl").read_text().splitlines()
    return {r["step"]: r["train/loss"] for r in map(json.loads, lines)}


def _params(workdir: Path, step: int, like=None):
    """The saved params of ``step`` restored onto this process's first device."""
    path = workdir / "checkpoints" / str(step) / "state"
    ckptr = ocp.StandardCheckpointer()
    if like is None:
        meta = ckptr.metadata(path)
        tree = getattr(meta, "item_metadata", meta)
        tree = getattr(tree, "tree", tree)
        like = jax.tree.map(lambda m: np.zeros(m.shape, m.dtype), tree)
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=dev), like)
    return ckptr.restore(path, target)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist") / "world"
    return tiny_world(root)


def test_two_processes_train_like_one_and_resume_after_both_are_killed(world, tmp_path):
    t0 = time.perf_counter()
    one, two = tmp_path / "one", tmp_path / "two"
    subprocess.run(_train_cmd(world.root, one), env=_env(), check=True, cwd=tmp_path, capture_output=True)

    # Two processes, killed (SIGKILL, no chance to save) once a checkpoint is on disk, then the same command again.
    procs = _start_pair(world.root, two, tmp_path)
    deadline = time.monotonic() + 300
    while not _steps(two) and time.monotonic() < deadline and all(p.poll() is None for p in procs):
        time.sleep(0.02)
    for p in procs:
        p.send_signal(signal.SIGKILL)
        p.wait()
    killed_at = _steps(two)
    assert killed_at and killed_at[-1] < STEPS, f"the pair was not killed mid-run (checkpoints: {killed_at})"
    procs = _start_pair(world.root, two, tmp_path)
    assert [p.wait(timeout=300) for p in procs] == [0, 0], "the resumed pair failed (logs in tmp_path)"
    assert _steps(two)[-1] == STEPS

    # One metrics record per step, from process 0 only, resumed without gaps or repeats; the same losses.
    ref, got = _losses(one), _losses(two)
    assert sorted(got) == list(range(1, STEPS + 1)) == sorted(ref)
    np.testing.assert_allclose([got[s] for s in range(1, STEPS + 1)], [ref[s] for s in range(1, STEPS + 1)],
                               rtol=RTOL_LOSS)  # fmt: skip
    a = _params(one, STEPS)
    b = _params(two, STEPS, like=a)
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), atol=ATOL_PARAM, err_msg=jax.tree_util.keystr(path))
    # the global batch is the same: one process's checkpoint records the loader position of the pair's
    meta_one = json.loads((one / "checkpoints" / str(STEPS) / "meta" / "metadata").read_text())
    meta_two = json.loads((two / "checkpoints" / str(STEPS) / "meta" / "metadata").read_text())
    assert meta_one["data"] == meta_two["data"]
    print(f"two-process test: {time.perf_counter() - t0:.1f} s (killed after step {killed_at[-1]})")


def test_a_signal_to_one_process_stops_both_with_a_checkpoint(world, tmp_path):
    """SIGTERM to process 1 alone: both processes agree at the next boundary, save one checkpoint and exit with
    128 + SIGTERM, so neither is left waiting in a collective."""
    run = tmp_path / "sig"
    procs = _start_pair(world.root, run, tmp_path, steps=400)
    deadline = time.monotonic() + 300
    while not _steps(run) and time.monotonic() < deadline and all(p.poll() is None for p in procs):
        time.sleep(0.02)
    procs[1].send_signal(signal.SIGTERM)
    codes = [p.wait(timeout=120) for p in procs]
    assert codes == [128 + signal.SIGTERM] * 2, codes
    stopped = _steps(run)[-1]
    assert CKPT_EVERY <= stopped < 400  # the checkpoint written where both stopped, before the end
    assert max(_losses(run)) == stopped  # process 0 logged up to the step both stopped at
