"""Canonical 80-frame windows and the input pipeline: fixed-shape batches, seeded order, saveable position.

A window is ``(sequence, start)``: frames ``[start, start + length)`` of one sequence, taken every ``stride``
frames (sequences shorter than ``length`` give none). Its text is the annotation that overlaps it most (ties:
the earlier one), as an index into ``Dataset.texts``, or -1 when none overlaps.

Batches are dicts of NumPy arrays (host memory; the training loop puts them on devices)::

    features [B, N, 268] float32   canonical features, normalised with the dataset's train statistics
    start    [B, 3]      float32   (x0, z0, heading0): window frame -> world (motion.window_to_world)
    scene    [B]         int32     index into Dataset.scene_ids
    text     [B]         int32     index into Dataset.texts, -1 if the window has no text
    window   [B]         int32     index into WindowLoader.windows
    mask     [B]         bool      False for padding rows (only in a last, partial batch)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from tqdm.auto import tqdm

from scemos_jax.data.errors import DatasetError
from scemos_jax.motion import FEATURE_DIM, Normalizer, encode
from scemos_jax.rotations import quat_to_rot6d

if TYPE_CHECKING:  # the format module imports this one
    from scemos_jax.data.format import Dataset

WINDOW = 80
STRIDE = 20


def window_index(ds: Dataset, split: str, length: int = WINDOW, stride: int = STRIDE) -> np.ndarray:
    """Windows of a split as int64 rows ``(sequence index, start frame, text index)`` -> [W, 3]."""
    if length < 2 or stride < 1:
        raise ValueError(f"window length must be >= 2 and stride >= 1, got {length}, {stride}")
    rows = []
    for si in ds.split_sequences(split):
        seq = ds.sequences[si]
        spans = [(t.start, t.end, ds.text_index[t.text]) for t in seq.texts]
        for start in range(0, seq.length - length + 1, stride):
            best, best_overlap = -1, 0
            for a, b, tid in spans:
                overlap = min(b, start + length) - max(a, start)
                if overlap > best_overlap:
                    best, best_overlap = tid, overlap
            rows.append((si, start, best))
    return np.asarray(rows, dtype=np.int64).reshape(-1, 3)


def rot6d_table(ds: Dataset) -> np.ndarray:
    """6D rotations [F, J, 6] of all frames, computed once per dataset object and kept."""
    cached = getattr(ds, "_rot6d", None)
    if cached is None:
        cached = quat_to_rot6d(np.asarray(ds.rotations)).astype(np.float32)
        ds._rot6d = cached
    return cached


def window_features(ds: Dataset, windows: np.ndarray, length: int = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Raw (unnormalised) features [B, N, 268] and start poses [B, 3] of windows [B, >=2] (seq, start)."""
    offsets = np.asarray([s.offset for s in ds.sequences], np.int64)[windows[:, 0]]
    first = offsets + windows[:, 1]
    frames = first[:, None] + np.arange(length)[None, :]  # [B, N]
    prev = np.maximum(first - 1, offsets)  # a sequence's first window repeats its first frame: zero velocity
    pos = np.asarray(ds.positions[frames.reshape(-1)]).reshape(len(windows), length, -1, 3)
    rot = rot6d_table(ds)[frames]
    con = np.asarray(ds.contacts[frames.reshape(-1)], np.float32).reshape(len(windows), length, 4)
    prev_pos = np.asarray(ds.positions[prev])
    feats, start = encode(pos, rot, con, prev_pos, fps=ds.fps)
    return feats.astype(np.float32, copy=False), start.astype(np.float32, copy=False)


def compute_normalizer(
    ds: Dataset, length: int = WINDOW, stride: int = STRIDE, chunk: int = 512, progress: bool = False
) -> Normalizer:
    """Feature mean/std over all train-split windows (float64 accumulation)."""
    win = window_index(ds, "train", length, stride)
    if len(win) == 0:
        raise DatasetError(f"{ds.root}: the train split has no {length}-frame window; cannot compute statistics")
    total = np.zeros(FEATURE_DIM, np.float64)
    total_sq = np.zeros(FEATURE_DIM, np.float64)
    for i in tqdm(range(0, len(win), chunk), desc="statistics", disable=not progress, leave=False):
        f, _ = window_features(ds, win[i : i + chunk], length)
        f = f.reshape(-1, FEATURE_DIM).astype(np.float64)
        total += f.sum(0)
        total_sq += (f * f).sum(0)
    return Normalizer.from_moments(total, total_sq, len(win) * length)


class ProcessShard:
    """The rows of every batch one process of a multi-process run loads (``jax.distributed``; the contract the
    training loop calls): ``set_process_shard(i, n)`` keeps rows ``[i * B/n, (i + 1) * B/n)`` of each global
    batch of B rows. The batch order, the random draws and ``state_dict()`` stay those of the global batch, so
    n processes together see exactly what one process sees."""

    process_index, process_count = 0, 1

    def set_process_shard(self, index: int, count: int) -> None:
        index, count = int(index), int(count)
        if count < 1 or not 0 <= index < count:
            raise ValueError(f"set_process_shard: process {index} of {count} is not a valid shard")
        if self.batch_size % count:
            raise ValueError(f"the batch size {self.batch_size} is not divisible by the {count} processes")
        self.process_index, self.process_count = index, count

    @property
    def local_batch(self) -> int:
        """Rows per batch of this process."""
        return self.batch_size // self.process_count

    def _local(self, x: np.ndarray) -> np.ndarray:
        """This process's rows of per-row values ``x`` of a global batch."""
        a = self.process_index * self.local_batch
        return x[a : a + self.local_batch]


def pad_rows(idx: np.ndarray, rows: int) -> np.ndarray:
    """``idx`` padded to ``rows`` entries by repeating its first (index 0 when empty; masked out anyway)."""
    pad = rows - len(idx)
    return np.concatenate([idx, np.repeat(idx[:1] if len(idx) else np.zeros(1, idx.dtype), pad)]) if pad else idx


class WindowLoader(ProcessShard):
    """Iterator of fixed-shape batches over a split's windows, in a seeded order, with saveable position.

    ``repeat=True`` (training) runs over epochs forever, reshuffling each epoch from ``(seed, epoch)``;
    ``repeat=False`` (evaluation) stops after one pass. The position is ``state_dict()`` (JSON-able);
    ``load_state_dict`` continues exactly where it was, so a resumed run sees the same batches.
    """

    def __init__(
        self,
        ds: Dataset,
        split: str,
        batch_size: int,
        *,
        seed: int = 0,
        length: int = WINDOW,
        stride: int = STRIDE,
        shuffle: bool = True,
        drop_remainder: bool = True,
        repeat: bool = True,
        normalize: bool = True,
    ):
        self.ds, self.split, self.batch_size = ds, split, int(batch_size)
        self.seed, self.length, self.stride = int(seed), int(length), int(stride)
        self.shuffle, self.drop_remainder, self.repeat = shuffle, drop_remainder, repeat
        self.normalizer = ds.normalizer if normalize else None
        self.windows = window_index(ds, split, length, stride)
        n = len(self.windows)
        self.batches_per_epoch = n // self.batch_size if drop_remainder else -(-n // self.batch_size)
        if self.batches_per_epoch == 0:
            raise DatasetError(
                f"{ds.root}: split {split!r} has {n} windows of {length} frames (stride {stride}), "
                f"fewer than one batch of {batch_size}"
            )
        self._scene_of_seq = np.asarray([ds.scene_index[s.scene] for s in ds.sequences], np.int32)
        self.epoch, self.step = 0, 0
        self._order_epoch, self._order = -1, None

    def __len__(self) -> int:
        return self.batches_per_epoch

    def __iter__(self):
        return self

    def _epoch_order(self) -> np.ndarray:
        if self._order_epoch != self.epoch:
            if self.shuffle:
                self._order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.windows))
            else:
                self._order = np.arange(len(self.windows))
            self._order_epoch = self.epoch
        return self._order

    def __next__(self) -> dict[str, np.ndarray]:
        if self.step >= self.batches_per_epoch:
            if not self.repeat:
                raise StopIteration
            self.epoch, self.step = self.epoch + 1, 0
        order = self._epoch_order()
        idx = order[self.step * self.batch_size : (self.step + 1) * self.batch_size]
        self.step += 1
        return self.batch(self._local(idx))

    def batch(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """The batch of windows ``idx`` (indices into ``self.windows``), padded to this process's batch size."""
        valid = len(idx)
        idx_full = pad_rows(np.asarray(idx, np.int64), self.local_batch)
        w = self.windows[idx_full]
        feats, start = window_features(self.ds, w, self.length)
        if self.normalizer is not None:  # in place: the batch array is ours
            feats -= self.normalizer.mean
            feats *= 1.0 / self.normalizer.std
        return {
            "features": feats,
            "start": start,
            "scene": self._scene_of_seq[w[:, 0]],
            "text": w[:, 2].astype(np.int32),
            "window": idx_full.astype(np.int32),
            "mask": np.arange(self.local_batch) < valid,
        }

    def state_dict(self) -> dict:
        return {
            "epoch": self.epoch,
            "step": self.step,
            "seed": self.seed,
            "split": self.split,
            "batch_size": self.batch_size,
            "num_windows": len(self.windows),
        }

    def load_state_dict(self, state: dict) -> None:
        for key in ("seed", "split", "batch_size", "num_windows"):
            if state.get(key) != self.state_dict()[key]:
                raise ValueError(
                    f"data iterator state does not match this loader: {key} is {state.get(key)!r} in the "
                    f"saved state and {self.state_dict()[key]!r} here"
                )
        self.epoch, self.step = int(state["epoch"]), int(state["step"])
