"""Data parallelism over the local devices with ``jax.sharding`` (no pmap).

One 1-D mesh with axis ``"data"``: batch arrays are split along their leading (batch) axis, one slice per
device; the training state, the base key and the per-dataset context are replicated. XLA inserts the gradient
all-reduce itself when a jitted step takes a data-sharded batch and returns a replicated state.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D ``("data",)`` mesh over ``devices`` (default: all local devices of the default backend)."""
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("make_mesh: no devices given")
    return Mesh(np.asarray(devices, dtype=object), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over ``"data"``, the other axes whole."""
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """The whole array on every device of the mesh."""
    return NamedSharding(mesh, P())


def check_batch(batch: Any, mesh: Mesh) -> None:
    """Every leaf has a leading axis divisible by the mesh size; raises a ValueError naming the field."""
    n = mesh.size
    for path, leaf in jax.tree_util.tree_leaves_with_path(batch):
        name = jax.tree_util.keystr(path)
        shape = np.shape(leaf)
        if not shape:
            raise ValueError(f"batch field {name} is a scalar; batch arrays need a leading batch axis to shard")
        if shape[0] % n:
            raise ValueError(
                f"batch field {name} has {shape[0]} rows, not divisible by the {n} devices of the data mesh; "
                f"choose a batch size that is a multiple of {n}"
            )


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Host (NumPy) batch pytree -> device arrays split along the leading axis over ``mesh``."""
    check_batch(batch, mesh)
    return jax.device_put(batch, batch_sharding(mesh))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """A pytree (state, key, context) copied whole to every device of ``mesh``."""
    return jax.device_put(tree, replicated_sharding(mesh))
