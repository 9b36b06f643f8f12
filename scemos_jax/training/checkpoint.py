"""Orbax checkpoints of the whole ``TrainState`` plus a JSON record of everything else a resume needs.

Layout: ``<dir>/<step>/state`` (the pytree: step, params, model_state, opt_state, ema_params) and
``<dir>/<step>/meta`` (JSON: data-iterator position, config, stage name, encoder ids, last/best metrics).
Orbax writes a step under a temporary name and renames it when complete, so an interrupted save never shows
up as a step. Saves are asynchronous: ``save`` returns once the arrays are copied to host memory and the
files are written in the background; ``wait`` blocks until they are on disk.

Restoring first compares the saved array metadata with the requested tree (a clear error lists the leaves
that differ), then reads the arrays. It takes an abstract tree (``jax.ShapeDtypeStruct`` leaves with
shardings) built from a freshly initialised state, so a checkpoint written on N devices restores onto any
other device count.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be restored into the requested state; names the folder and step."""


def abstract_like(tree: Any, sharding: Any = None) -> Any:
    """``jax.ShapeDtypeStruct`` leaves with the shapes/dtypes of ``tree`` and ``sharding`` (or their own):
    one sharding for every leaf, or a pytree of shardings matching ``tree``.

    ``tree`` may hold arrays or ShapeDtypeStructs (e.g. from ``jax.eval_shape`` of a stage's ``init_state``).
    """

    def leaf(x, s=None):
        s = s if s is not None else getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s)

    if sharding is None or isinstance(sharding, jax.sharding.Sharding):
        return jax.tree.map(lambda x: leaf(x, sharding), tree)
    return jax.tree.map(leaf, tree, sharding)


def _path_name(path) -> str:
    """A key path as ``"opt_state/1/0/mu/w"``: the same for a TrainState and its saved (dict/list) form."""
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return "/".join(parts)


class Checkpointer:
    """A CheckpointManager over ``directory`` keeping the ``max_to_keep`` latest steps."""

    def __init__(self, directory: str | Path, *, max_to_keep: int = 3):
        if max_to_keep < 1:
            raise ValueError(f"max_to_keep must be >= 1, got {max_to_keep}")
        self.directory = Path(directory).absolute()
        # Registered handlers let a fresh manager read a step's array metadata before restoring it.
        registry = ocp.handlers.DefaultCheckpointHandlerRegistry()
        for args_type in (ocp.args.StandardSave, ocp.args.StandardRestore):
            registry.add("state", args_type, ocp.StandardCheckpointHandler())
        for args_type in (ocp.args.JsonSave, ocp.args.JsonRestore):
            registry.add("meta", args_type, ocp.JsonCheckpointHandler())
        self._mgr = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=int(max_to_keep), create=True),
            handler_registry=registry,
        )

    def all_steps(self) -> list[int]:
        return sorted(int(s) for s in self._mgr.all_steps())

    def latest_step(self) -> int | None:
        """The newest complete step on disk, or None."""
        steps = self.all_steps()
        return steps[-1] if steps else None

    def save(self, step: int, state: Any, meta: dict) -> None:
        """Starts saving ``state`` (a pytree of jax arrays) and the JSON-able ``meta`` as ``step``.

        Returns once the arrays are copied off the devices, so the caller may donate ``state`` afterwards.
        """
        step = int(step)
        if step in self._mgr.all_steps():
            raise CheckpointError(f"{self.directory}: step {step} is already saved")
        self._mgr.save(
            step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(dict(meta)))
        )

    def _step(self, step: int | None) -> int:
        self.wait()
        if step is None:
            step = self.latest_step()
            if step is None:
                raise CheckpointError(f"{self.directory}: no checkpoint to restore")
        elif int(step) not in self.all_steps():
            raise CheckpointError(f"{self.directory}: no checkpoint at step {step} (steps: {self.all_steps()})")
        return int(step)

    def restore_meta(self, step: int | None = None) -> dict:
        """The JSON meta of ``step`` (default: latest) without reading the arrays."""
        step = self._step(step)
        out = self._mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return dict(out.meta)

    def layout(self, step: int | None = None) -> dict[str, tuple[tuple[int, ...], str]]:
        """``{"params/dense/kernel": (shape, dtype name), ...}`` of a saved state, read from its metadata."""
        step = self._step(step)
        tree = self._mgr.item_metadata(step)["state"]
        if tree is None:
            raise CheckpointError(f"{self.directory}: step {step} has no readable state metadata")
        tree = getattr(tree, "tree", tree)
        return {
            _path_name(p): (tuple(m.shape), np.dtype(m.dtype).name)
            for p, m in jax.tree_util.tree_leaves_with_path(tree)
        }

    def _check_layout(self, step: int, abstract_state: Any) -> None:
        saved = self.layout(step)
        want = {
            _path_name(p): (tuple(x.shape), np.dtype(x.dtype).name)
            for p, x in jax.tree_util.tree_leaves_with_path(abstract_state)
        }
        problems = [f"{k}: missing in the checkpoint" for k in sorted(set(want) - set(saved))]
        problems += [f"{k}: in the checkpoint but not in this run's state" for k in sorted(set(saved) - set(want))]
        problems += [
            f"{k}: {saved[k][1]}{list(saved[k][0])} in the checkpoint, {want[k][1]}{list(want[k][0])} in this run"
            for k in sorted(set(want) & set(saved))
            if saved[k] != want[k]
        ]
        if problems:
            shown = "\n  ".join(problems[:10]) + (
                f"\n  ... and {len(problems) - 10} more" if len(problems) > 10 else ""
            )
            raise CheckpointError(
                f"{self.directory}: step {step} does not match the state this run builds (a different model or "
                f"optimiser config?):\n  {shown}"
            )

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, dict]:
        """(state, meta) of ``step`` (default: latest), laid out as ``abstract_state`` says.

        ``abstract_state`` gives the tree structure, shapes, dtypes and shardings (see :func:`abstract_like`);
        a checkpoint of another structure or shape raises :class:`CheckpointError`.
        """
        step = self._step(step)
        self._check_layout(step, abstract_state)
        try:
            out = self._mgr.restore(
                step,
                args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state), meta=ocp.args.JsonRestore()),
            )
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(
                f"{self.directory}: step {step} does not match the state this run builds (a different model or "
                f"optimiser config?): {e}"
            ) from e
        if jax.tree.structure(out.state) != jax.tree.structure(abstract_state):
            raise CheckpointError(f"{self.directory}: step {step} restored into a different tree structure")
        return out.state, dict(out.meta)

    def wait(self) -> None:
        """Blocks until every started save is on disk."""
        self._mgr.wait_until_finished()

    def close(self) -> None:
        self._mgr.wait_until_finished()
        self._mgr.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
