"""Scalar logs of a run: TensorBoard event files (tensorboardX) and ``metrics.jsonl`` in the same folder.

``metrics.jsonl`` has one JSON object per logged step: ``{"step": int, "time": unix seconds, name: value}``.
Each record is written with one ``write`` of a complete line and flushed, so a crash can at worst leave a
partial last line; opening the writer again drops that partial line (and, on resume, records of steps after
the restored checkpoint, which the resumed run logs again) so earlier lines are never corrupted or doubled.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path

from scemos_jax import fileio

METRICS_FILE = "metrics.jsonl"


def read_metrics(path: str | Path) -> list[dict]:
    """Records of a ``metrics.jsonl`` (a folder or the file); a partial last line is skipped."""
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines(keepends=True):
        if not line.endswith("\n"):
            break  # a write cut short by a crash
        out.append(json.loads(line))
    return out


def _repair(path: Path, keep_through_step: int | None) -> None:
    """Drops a partial last line and, when given, records with step > ``keep_through_step`` (atomic rewrite)."""
    if not path.exists():
        return
    data = path.read_bytes()
    lines = data.splitlines(keepends=True)
    keep = [ln for ln in lines if ln.endswith(b"\n")]
    if keep_through_step is not None:
        keep = [ln for ln in keep if json.loads(ln).get("step", -1) <= keep_through_step]
    if len(keep) != len(lines):
        fileio.write_bytes(path, b"".join(keep))


def _summary_writer_class():
    """tensorboardX's SummaryWriter, imported without torch.

    tensorboardX imports torch at import time when it is installed (here: the exporter extra), which costs
    seconds and hundreds of MB in every training process; scalars need none of it. A None entry in
    sys.modules makes ``import torch`` raise ImportError, which tensorboardX handles.
    """
    if "torch" in sys.modules or "tensorboardX" in sys.modules:
        from tensorboardX import SummaryWriter

        return SummaryWriter
    sys.modules["torch"] = None
    try:
        from tensorboardX import SummaryWriter
    finally:
        if "torch" in sys.modules and sys.modules["torch"] is None:
            del sys.modules["torch"]
    return SummaryWriter


def _json_value(v):
    v = float(v)
    # JSON has no NaN/inf; keep the record parseable and the value recognisable.
    return v if math.isfinite(v) else str(v)


class MetricWriter:
    """Writes scalar metrics of a step to TensorBoard and ``metrics.jsonl`` under ``logdir``.

    ``resume_step``: the step the run continues from; logged events of later steps (written after that
    checkpoint by an interrupted run) are dropped from both outputs, so the curves have no doubled steps.
    """

    def __init__(self, logdir: str | Path, *, resume_step: int | None = None, tensorboard: bool = True):
        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        self.path = self.logdir / METRICS_FILE
        _repair(self.path, resume_step)
        self._file = open(self.path, "a", encoding="utf-8")
        self._tb = None
        if tensorboard:
            SummaryWriter = _summary_writer_class()
            purge = None if resume_step is None else int(resume_step) + 1
            self._tb = SummaryWriter(str(self.logdir), purge_step=purge, flush_secs=30)

    def write(self, step: int, metrics: Mapping[str, float]) -> None:
        """Logs host scalars (Python or NumPy numbers) of ``step``."""
        step = int(step)
        record = {"step": step, "time": round(time.time(), 3)}
        record.update({str(k): _json_value(v) for k, v in metrics.items()})
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        if self._tb is not None:
            for k, v in metrics.items():
                self._tb.add_scalar(str(k), float(v), step)

    def flush(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if self._file.closed:
            return
        self.flush()
        self._file.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self) -> MetricWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
