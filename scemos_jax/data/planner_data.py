"""Planner inputs: the image features of the bird's-eye view plus where the body stands in it.

The planner predicts motion tokens of a *canonical* window (the body at the origin facing +Z). The BEV image
shows the scene from a room corner looking at the character, so the planner must also know which way the body
faces relative to that camera, which the image alone does not say (the marker is a disc). Every patch feature
is therefore extended by ``POSE_CHANNELS`` numbers describing the start pose in the camera's frame:

    sin(h - yaw_cam), cos(h - yaw_cam), dx, dz

where h is the window's start heading, yaw_cam the heading (yaw about +y) of the camera's forward axis, and
(dx, dz) the start position minus the view's render point, rotated into the camera's yaw frame (metres; zero
at generation time, when the view is rendered exactly where the body stands; up to half a view cell in
training, where views are rendered per cell, see scemos_jax/features/cache.py). The image input of the planner
is ``[B, 49, C + 4]``.

:class:`PlannerLoader` turns the token cache, the text cache and the view cache into the planner's training
batches (one row per window that has a text).
"""

from __future__ import annotations

import numpy as np

from scemos_jax.data.format import DatasetError
from scemos_jax.data.windows import STRIDE, WINDOW, WindowLoader, pad_rows
from scemos_jax.rotations import rotate_y

POSE_CHANNELS = 4


def pose_channels(start: np.ndarray, view_xz: np.ndarray, camera_yaw: np.ndarray) -> np.ndarray:
    """[B, 4] float32 pose channels from start poses [B, 3] (x0, z0, heading0), render points [B, 2], camera
    yaws [B] (radians)."""
    start = np.asarray(start, np.float64)
    rel = start[:, 2] - np.asarray(camera_yaw, np.float64)
    d = np.stack([start[:, 0] - view_xz[:, 0], np.zeros(len(start)), start[:, 1] - view_xz[:, 1]], axis=-1)
    d = rotate_y(d, -np.asarray(camera_yaw, np.float64))
    return np.stack([np.sin(rel), np.cos(rel), d[:, 0], d[:, 2]], axis=-1).astype(np.float32)


def image_input(view_features: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Planner image input [B, P, C + 4]: patch features [B, P, C] with the pose channels [B, 4] on each."""
    b, p, _ = view_features.shape
    tiled = np.broadcast_to(pose[:, None, :], (b, p, pose.shape[-1]))
    return np.concatenate([np.asarray(view_features, np.float32), tiled], axis=-1)


# ------------------------------------------------------------------------------------------------- loader


def window_starts(ds, windows: np.ndarray) -> np.ndarray:
    """Start poses [W, 3] float32 (x0, z0, heading0; world metres / radians) of windows [W, >=2] (seq, start).

    The same numbers as the ``start`` of :func:`~scemos_jax.data.windows.window_features` (``motion.start_pose``
    of the first frame), computed from the first frames alone."""
    from scemos_jax.motion import start_pose
    from scemos_jax.rotations import quat_to_rot6d

    windows = np.asarray(windows, np.int64)
    offsets = np.asarray([s.offset for s in ds.sequences], np.int64)
    first = offsets[windows[:, 0]] + windows[:, 1]  # [W]
    pos = np.asarray(ds.positions[first])[:, None]  # [W, 1, J, 3]
    rot = quat_to_rot6d(np.asarray(ds.rotations[first])).astype(np.float32)[:, None]  # [W, 1, J, 6]
    return np.asarray(start_pose(pos, rot), np.float32).reshape(-1, 3)


def window_views(ds, views, windows: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(view rows [W] int64 into ``views.features``, pose channels [W, 4] float32) of windows with start poses.

    The view is the one of the cell under the window's first-frame root (``ViewCache.view_of`` at (x0, z0));
    the pose channels are :func:`pose_channels` of the start pose against that view's render point and camera."""
    scene_ids = [ds.sequences[int(si)].scene for si in np.asarray(windows)[:, 0]]
    rows = views.view_of(scene_ids, starts[:, :2], starts[:, 2])
    view_xz = np.asarray([[views.views[int(r)]["x"], views.views[int(r)]["z"]] for r in rows], np.float64)
    view_xz = view_xz.reshape(-1, 2)
    return rows, pose_channels(starts, view_xz, views.camera_yaw(rows))


def window_goals(ds, windows: np.ndarray, starts: np.ndarray, length: int = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """(goals [W, 2] float32, has_goal [W] bool): where the target object of each window's annotation lies in
    the body frame of the window's start pose (metres; +z ahead, +x to the body's left, as the canonical token
    frame), for the auxiliary goal loss of the planner (PlannerConfig.goal_weight).

    A window's annotation is the one it overlaps most (the rule of ``window_index``); the goal is the centre
    of its target's footprint. Windows whose annotation names no target (or is absent) get zeros and False."""
    windows = np.asarray(windows, np.int64)
    goals = np.zeros((len(windows), 3), np.float64)
    has = np.zeros(len(windows), bool)
    centres: dict[str, dict[str, np.ndarray]] = {}
    for i, (si, start) in enumerate(windows[:, :2]):
        seq = ds.sequences[int(si)]
        best, best_overlap = None, 0
        for t in seq.texts:
            overlap = min(t.end, start + length) - max(t.start, start)
            if overlap > best_overlap:
                best, best_overlap = t, overlap
        if best is None or best.target is None:
            continue
        if seq.scene not in centres:
            centres[seq.scene] = {o.name: (np.asarray(o.box_min, np.float64) + np.asarray(o.box_max, np.float64)) / 2
                                  for o in ds.scene_meta(seq.scene).objects}  # fmt: skip
        c = centres[seq.scene][best.target]
        goals[i] = (c[0] - starts[i, 0], 0.0, c[2] - starts[i, 1])
        has[i] = True
    body = rotate_y(goals, -np.asarray(starts[:, 2], np.float64))
    return body[:, [0, 2]].astype(np.float32), has


class PlannerLoader(WindowLoader):
    """Fixed-shape planner batches (scemos_jax/training/planner_stage.py) over the split's windows that have a
    text, in a seeded order, with the saveable position of :class:`~scemos_jax.data.windows.WindowLoader`.

    Args:
      ds: the dataset; ``split``, ``length``, ``stride`` select ``window_index(ds, split, length, stride)``.
      tokens: [W, n] int32 motion codes of *every* window of that index, in its order (the token cache,
        ``scemos_jax.training.planner_run.split_tokens``).
      text: the dataset's :class:`~scemos_jax.features.cache.TextCache`; ``text_input`` "tokens" gives
        ``text_tokens`` + ``text_mask``, "pooled" gives ``text_pooled`` (PlannerConfig.text_input).
      views: the dataset's :class:`~scemos_jax.features.cache.ViewCache`.
      batch_size, seed, shuffle, drop_remainder, repeat: as WindowLoader.
      max_scenes: 0 keeps every room of the split; N keeps only the windows of its first N rooms (in the
        dataset's scene order), for a curve against the number of training rooms.

    Windows without text (text index -1) are left out: the planner learns p(tokens | text, scene). Batches::

        tokens       [B, n]         int32    codes of the window
        text_tokens  [B, S, Ct]     float32  text-encoder token states     (text_input="tokens")
        text_mask    [B, S]         bool     True on real text tokens      (text_input="tokens")
        text_pooled  [B, Ct]        float32  pooled sentence vector        (text_input="pooled")
        image        [B, P, Ci + 4] float32  view features + pose channels (planner_data.image_input)
        start        [B, 3]         float32  (x0, z0, heading0) of the window, world metres / radians
        scene        [B]            int32    index into Dataset.scene_ids
        text         [B]            int32    index into Dataset.texts (always >= 0 here)
        view         [B]            int32    row of ViewCache.features
        goal         [B, 2]         float32  target's body-frame (x, z) at the window start (window_goals)
        goal_mask    [B]            bool     True where the window's annotation names a target
        window       [B]            int32    row of window_index(ds, split, length, stride) (= of ``tokens``)
        mask         [B]            bool     False for padding rows (only in a last, partial batch)

    With ``grounding`` (a :class:`~scemos_jax.synth.grounding.GroundingSet` and its texts' features
    ``grounding_text``, a TextFeatures of the planner's text encoder), every batch also holds B grounding
    examples, drawn from ``(seed, epoch, step)`` (so a resumed run draws the same), for the goal head::

        ground_text_tokens [B, S', Ct] / ground_text_mask [B, S'] (or ground_text_pooled [B, Ct])
        ground_image       [B, P, Ci + 4]  the example's ego view, pose channels (0, 1, 0, 0)
        ground_goal        [B, 2]          the named object's body-frame (x, z), metres

    ``self.windows`` are the kept (text) windows [W', 3] and ``self.rows`` [W'] their rows in the full index.
    """

    def __init__(
        self,
        ds,
        split: str,
        batch_size: int,
        *,
        tokens: np.ndarray,
        text,
        views,
        text_input: str = "tokens",
        seed: int = 0,
        length: int = WINDOW,
        stride: int = STRIDE,
        shuffle: bool = True,
        drop_remainder: bool = True,
        repeat: bool = True,
        grounding=None,
        grounding_text=None,
        max_scenes: int = 0,
    ):
        if text_input not in ("tokens", "pooled"):
            raise ValueError(f"PlannerLoader: text_input must be 'tokens' or 'pooled', got {text_input!r}")
        super().__init__(
            ds, split, batch_size, seed=seed, length=length, stride=stride, shuffle=shuffle,
            drop_remainder=drop_remainder, repeat=repeat, normalize=False,
        )  # fmt: skip
        all_windows = self.windows
        tokens = np.asarray(tokens)
        if tokens.ndim != 2 or len(tokens) != len(all_windows) or not np.issubdtype(tokens.dtype, np.integer):
            raise ValueError(
                f"{ds.root}: the token array must be [W, n] integers for the {len(all_windows)} windows of split "
                f"{split!r} (length {length}, stride {stride}), got {tokens.dtype}{list(tokens.shape)}"
            )
        if len(text.pooled) != len(ds.texts):
            raise ValueError(f"{ds.root}: the text cache has {len(text.pooled)} rows for {len(ds.texts)} texts")
        # the parent indexed every window; keep the text ones (the position and the epoch order count these)
        keep = all_windows[:, 2] >= 0
        if max_scenes:
            split_scenes = [ds.scene_index[s.id] for s in ds.scenes if s.split == split]
            if not 0 < max_scenes <= len(split_scenes):
                raise ValueError(f"{ds.root}: max_scenes must be in 1..{len(split_scenes)} (the rooms of split "
                                 f"{split!r}) or 0 for all, got {max_scenes}")  # fmt: skip
            keep &= np.isin(self._scene_of_seq[all_windows[:, 0]], split_scenes[:max_scenes])
        rows = np.flatnonzero(keep)
        n = len(rows)
        self.batches_per_epoch = n // self.batch_size if drop_remainder else -(-n // self.batch_size)
        if self.batches_per_epoch == 0:
            raise DatasetError(
                f"{ds.root}: split {split!r} has {n} windows with a text of {len(all_windows)} "
                f"(length {length}, stride {stride}), fewer than one batch of {batch_size}"
            )
        self.rows = rows
        self.windows = all_windows[rows]
        self.tokens = tokens[rows].astype(np.int32)
        self.text_cache, self.view_cache, self.text_input = text, views, text_input
        self.starts = window_starts(ds, self.windows)
        self.view_rows, self.pose = window_views(ds, views, self.windows, self.starts)
        self.goals, self.has_goal = window_goals(ds, self.windows, self.starts, length)
        self.grounding, self.grounding_text = grounding, grounding_text
        if grounding is not None:
            if grounding.encoder != views.key.get("encoder") or grounding.render != views.key.get("render"):
                raise DatasetError(
                    f"{grounding.path}: its views were encoded with {grounding.encoder!r} rendered as "
                    f"{grounding.render!r}, the planner's view cache with {views.key.get('encoder')!r} as "
                    f"{views.key.get('render')!r}; build it with the planner's image encoder and render settings"
                )
            if grounding_text is None or len(grounding_text.pooled) != len(grounding.texts):
                raise ValueError(f"{grounding.path}: grounding_text must hold the features of its "
                                 f"{len(grounding.texts)} texts")  # fmt: skip

    def batch(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """The batch of kept windows ``idx`` (indices into ``self.windows``), padded to this process's batch
        size."""
        idx = np.asarray(idx, np.int64)
        valid = len(idx)
        idx_full = pad_rows(idx, self.local_batch)
        w = self.windows[idx_full]
        tid = w[:, 2]
        vrow = self.view_rows[idx_full]
        out = {"tokens": self.tokens[idx_full]}
        if self.text_input == "tokens":
            out["text_tokens"] = np.asarray(self.text_cache.tokens[tid], np.float32)
            out["text_mask"] = np.asarray(self.text_cache.mask[tid], bool)
        else:
            out["text_pooled"] = np.asarray(self.text_cache.pooled[tid], np.float32)
        out["image"] = image_input(self.view_cache.features[vrow], self.pose[idx_full])
        out.update(
            start=self.starts[idx_full],
            scene=self._scene_of_seq[w[:, 0]],
            text=tid.astype(np.int32),
            view=vrow.astype(np.int32),
            goal=self.goals[idx_full],
            goal_mask=self.has_goal[idx_full],
            window=self.rows[idx_full].astype(np.int32),
            mask=np.arange(self.local_batch) < valid,
        )
        if self.grounding is not None:
            out.update(self._grounding_rows())
        return out

    def _grounding_rows(self) -> dict[str, np.ndarray]:
        """This process's rows of the position's B grounding examples (class docstring)."""
        rows = self._local(
            np.random.default_rng([self.seed, 7, self.epoch, self.step]).integers(0, len(self.grounding),
                                                                                  self.batch_size)
        )  # fmt: skip
        return grounding_batch(self.grounding, self.grounding_text, rows, self.text_input)


def grounding_batch(grounding, text, rows: np.ndarray, text_input: str = "tokens") -> dict[str, np.ndarray]:
    """The ``ground_*`` arrays (PlannerLoader's docstring) of examples ``rows`` of a GroundingSet whose texts'
    features are ``text`` (a TextFeatures)."""
    tid = grounding.text[rows]
    pose = np.broadcast_to(np.asarray([0.0, 1.0, 0.0, 0.0], np.float32), (len(rows), POSE_CHANNELS))
    out = {"ground_image": image_input(grounding.features[grounding.view[rows]], pose),
           "ground_goal": grounding.goal[rows]}  # fmt: skip
    if text_input == "tokens":
        out["ground_text_tokens"] = np.asarray(text.tokens[tid], np.float32)
        out["ground_text_mask"] = np.asarray(text.mask[tid], bool)
    else:
        out["ground_text_pooled"] = np.asarray(text.pooled[tid], np.float32)
    return out
