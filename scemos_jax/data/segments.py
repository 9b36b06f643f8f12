"""Text-annotated motion segments: the (motion, text) pairs of the text-motion evaluator.

A *segment* is one text annotation of a sequence: frames ``[start, end)`` and its text. Its motion features
are the 268-d features of ``scemos_jax/motion.py`` in the segment's own canonical frame (first pelvis at the
origin facing +Z), with zero displacement and velocity at the first frame (the frame before is not used, so
that a generated motion, which has none, is encoded by the same rule), padded to ``max_frames`` with a frame
mask. Segments longer than ``max_frames`` are cropped: at a random offset while training, from their start for
evaluation.

:func:`motion_features` encodes any motion (ground truth or generated: world positions, quaternions, contacts)
by that rule; :class:`SegmentLoader` gives fixed-shape, seeded, resumable batches::

    features  [B, L, 268] float32  normalised with the dataset's train statistics (padding frames 0)
    frames    [B, L]      bool     True on the segment's frames
    text      [B]         int32    index into Dataset.texts
    segment   [B]         int32    row of SegmentLoader.segments
    mask      [B]         bool     False for padding rows (only in a last, partial batch)
"""

from __future__ import annotations

import numpy as np

from scemos_jax.data.format import Dataset, DatasetError
from scemos_jax.data.windows import ProcessShard, pad_rows, rot6d_table
from scemos_jax.motion import encode
from scemos_jax.rotations import quat_to_rot6d

MAX_FRAMES = 240  # 12 s at 20 fps: three 80-frame generation segments


def segment_index(ds: Dataset, split: str, min_frames: int = 2) -> np.ndarray:
    """Annotations of a split as int64 rows ``(sequence index, start, end, text index)`` -> [S, 4], in the
    dataset's order (annotations shorter than ``min_frames`` are left out)."""
    rows = [
        (si, t.start, t.end, ds.text_index[t.text])
        for si in ds.split_sequences(split)
        for t in ds.sequences[si].texts
        if t.end - t.start >= min_frames
    ]
    return np.asarray(rows, np.int64).reshape(-1, 4)


def motion_features(positions, rot6d, contacts, frames=None):
    """Features [..., L, 268] of motions in their own canonical frame, with the first frame's displacement and
    velocities zero; padding frames (``frames`` [..., L] False) are set to 0 after normalisation by the caller.

    positions [..., L, J, 3] world metres, rot6d [..., L, J, 6] local rotations, contacts [..., L, 4]."""
    feats, _ = encode(np.asarray(positions, np.float32), np.asarray(rot6d, np.float32),
                      np.asarray(contacts, np.float32))  # fmt: skip
    if frames is not None:
        feats = np.where(np.asarray(frames)[..., None], feats, 0.0)
    return feats.astype(np.float32)


def normalize_masked(normalizer, features: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Raw features [..., L, 268] z-normalised with ``normalizer``, padding frames (``frames`` [..., L] False)
    set to 0: the evaluator's input."""
    return np.where(frames[..., None], normalizer.normalize(features), 0.0).astype(np.float32)


def pad_motion(positions, quats, contacts, max_frames: int = MAX_FRAMES):
    """One motion [T, J, 3] / [T, J, 4] / [T, 4] -> the first ``max_frames`` frames, padded by repeating its last
    frame: (positions, rot6d, contacts, frames mask [max_frames])."""
    t = min(len(positions), max_frames)
    if t < 2:
        raise ValueError(f"a motion needs >= 2 frames, got {len(positions)}")
    idx = np.minimum(np.arange(max_frames), t - 1)
    rot6d = quat_to_rot6d(np.asarray(quats, np.float32)[idx]).astype(np.float32)
    return (np.asarray(positions, np.float32)[idx], rot6d, np.asarray(contacts, np.float32)[idx],
            np.arange(max_frames) < t)  # fmt: skip


def segment_features(ds: Dataset, segments: np.ndarray, offsets: np.ndarray | None = None,
                     max_frames: int = MAX_FRAMES) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Raw features [B, L, 268] and frame masks [B, L] of segments [B, >=3] (seq, start, end), each cropped to
    ``max_frames`` frames from ``start + offsets`` (default 0)."""
    segments = np.asarray(segments, np.int64)
    seq_off = np.asarray([s.offset for s in ds.sequences], np.int64)[segments[:, 0]]
    length = segments[:, 2] - segments[:, 1]
    off = np.zeros(len(segments), np.int64) if offsets is None else np.asarray(offsets, np.int64)
    n = np.minimum(length - off, max_frames)  # [B] frames kept
    if (n < 2).any():
        raise ValueError("segment_features: every segment needs >= 2 frames after its offset")
    local = np.minimum(np.arange(max_frames)[None, :], n[:, None] - 1)  # [B, L] repeat the last frame
    frames = seq_off[:, None] + segments[:, 1:2] + off[:, None] + local
    b = len(segments)
    pos = np.asarray(ds.positions[frames.reshape(-1)]).reshape(b, max_frames, -1, 3)
    rot = rot6d_table(ds)[frames]
    con = np.asarray(ds.contacts[frames.reshape(-1)], np.float32).reshape(b, max_frames, 4)
    valid = np.arange(max_frames)[None, :] < n[:, None]
    return motion_features(pos, rot, con, valid), valid


class SegmentLoader(ProcessShard):
    """Fixed-shape batches of a split's annotated segments in a seeded order with a saveable position (the
    contract of :class:`~scemos_jax.data.windows.WindowLoader`: ``state_dict`` / ``load_state_dict``).

    ``crop=True`` (training) takes a random ``max_frames`` crop of longer segments, drawn from
    ``(seed, epoch, step)`` so a resumed run sees the same batches; ``crop=False`` takes their start.
    """

    def __init__(self, ds: Dataset, split: str, batch_size: int, *, seed: int = 0, max_frames: int = MAX_FRAMES,
                 shuffle: bool = True, drop_remainder: bool = True, repeat: bool = True, crop: bool = True,
                 normalize: bool = True):  # fmt: skip
        self.ds, self.split, self.batch_size = ds, split, int(batch_size)
        self.seed, self.max_frames = int(seed), int(max_frames)
        self.shuffle, self.drop_remainder, self.repeat, self.crop = shuffle, drop_remainder, repeat, crop
        self.normalizer = ds.normalizer if normalize else None
        self.segments = segment_index(ds, split)
        n = len(self.segments)
        self.batches_per_epoch = n // self.batch_size if drop_remainder else -(-n // self.batch_size)
        if self.batches_per_epoch == 0:
            raise DatasetError(
                f"{ds.root}: split {split!r} has {n} annotated segments, fewer than one batch of {batch_size}"
            )
        self.epoch, self.step = 0, 0

    def __len__(self) -> int:
        return self.batches_per_epoch

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self.step >= self.batches_per_epoch:
            if not self.repeat:
                raise StopIteration
            self.epoch, self.step = self.epoch + 1, 0
        n = len(self.segments)
        order = np.random.default_rng([self.seed, self.epoch]).permutation(n) if self.shuffle else np.arange(n)
        idx = order[self.step * self.batch_size : (self.step + 1) * self.batch_size]
        # the crop draws of the whole global batch, so that every process's rows get the draws they get in one
        u = np.random.default_rng([self.seed, self.epoch, self.step, 1]).random(self.batch_size) if self.crop else None
        self.step += 1
        return self.batch(self._local(idx), None if u is None else self._local(u))

    def batch(self, idx: np.ndarray, crop: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The batch of segments ``idx`` (rows of ``self.segments``), padded to this process's batch size;
        ``crop`` (uniform draws in [0, 1), one per row of ``idx``) places the crops of segments longer than
        ``max_frames`` (None: offset 0)."""
        idx = np.asarray(idx, np.int64)
        valid = len(idx)
        idx_full = pad_rows(idx, self.local_batch)
        seg = self.segments[idx_full]
        spare = np.maximum(seg[:, 2] - seg[:, 1] - self.max_frames, 0)
        if crop is not None:
            crop = np.concatenate([crop, np.zeros(len(seg) - len(crop))])  # the padding rows (masked)
        offsets = None if crop is None else np.floor(crop * (spare + 1)).astype(np.int64)
        feats, frames = segment_features(self.ds, seg, offsets, self.max_frames)
        if self.normalizer is not None:
            feats = normalize_masked(self.normalizer, feats, frames)
        return {
            "features": feats,
            "frames": frames,
            "text": seg[:, 3].astype(np.int32),
            "segment": idx_full.astype(np.int32),
            "mask": np.arange(self.local_batch) < valid,
        }

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "step": self.step, "seed": self.seed, "split": self.split,
                "batch_size": self.batch_size, "num_segments": len(self.segments)}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        for key in ("seed", "split", "batch_size", "num_segments"):
            if state.get(key) != self.state_dict()[key]:
                raise ValueError(
                    f"data iterator state does not match this loader: {key} is {state.get(key)!r} in the "
                    f"saved state and {self.state_dict()[key]!r} here"
                )
        self.epoch, self.step = int(state["epoch"]), int(state["step"])
