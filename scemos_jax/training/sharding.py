"""Data parallelism, optionally with sharded parameters (FSDP), over every device of every process (no pmap).

The mesh spans ``jax.devices()``: all devices of all processes (one process: its local devices). Two layouts:

* ``("data",)`` (``model=1``, the default): batch arrays are split along their leading (batch) axis, one slice
  per device; the training state, the base key and the per-dataset context are replicated. XLA inserts the
  gradient all-reduce itself when a jitted step takes a data-sharded batch and returns a replicated state.
* ``("data", "model")`` (``model=M > 1``, FSDP / ZeRO-3 style): the batch is split over all devices (both axes);
  every parameter and optimiser-state array with an axis divisible by M is split along its largest such axis
  over ``"model"`` (:func:`state_shardings`), the rest replicated. XLA gathers the parameters where the step
  needs them and reduce-scatters the gradients, so each device holds about 1/M of the state.

Batches come from the host process-locally: each process loads only its rows of the global batch (the loaders'
``set_process_shard``) and :func:`shard_batch` assembles the global array with
``jax.make_array_from_process_local_data``. Devices are laid out in ``jax.devices()`` order (process by
process), so a process's devices hold one contiguous block of rows: its own.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"
MODEL_AXIS = "model"


def make_mesh(devices: Sequence[jax.Device] | None = None, model: int = 1) -> Mesh:
    """A ``("data",)`` mesh over ``devices`` (default: every device of every process), or with ``model > 1`` a
    ``("data", "model")`` mesh of shape ``(n / model, model)`` for :func:`state_shardings`."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("make_mesh: no devices given")
    model = int(model)
    if model < 1 or len(devices) % model:
        raise ValueError(f"make_mesh: the model axis ({model}) must divide the {len(devices)} devices")
    if model == 1:
        return Mesh(np.asarray(devices, dtype=object), (DATA_AXIS,))
    grid = np.asarray(devices, dtype=object).reshape(len(devices) // model, model)
    return Mesh(grid, (DATA_AXIS, MODEL_AXIS))


def _batch_axes(mesh: Mesh):
    return tuple(mesh.axis_names) if len(mesh.axis_names) > 1 else mesh.axis_names[0]


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over every device of the mesh (all its axes), the other axes whole."""
    return NamedSharding(mesh, P(_batch_axes(mesh)))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """The whole array on every device of the mesh."""
    return NamedSharding(mesh, P())


def check_batch(batch: Any, mesh: Mesh) -> None:
    """Every leaf has a leading axis divisible by this process's devices of the mesh (its rows of the global
    batch are split over them); raises a ValueError naming the field."""
    n = max(1, mesh.size // jax.process_count())
    for path, leaf in jax.tree_util.tree_leaves_with_path(batch):
        name = jax.tree_util.keystr(path)
        shape = np.shape(leaf)
        if not shape:
            raise ValueError(f"batch field {name} is a scalar; batch arrays need a leading batch axis to shard")
        if shape[0] % n:
            raise ValueError(
                f"batch field {name} has {shape[0]} rows, not divisible by the {n} devices of the data mesh; "
                f"choose a batch size that is a multiple of {n * jax.process_count()}"
            )


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """This process's rows of the global batch (a host NumPy pytree) -> global device arrays split along the
    leading axis over the mesh (the global batch has ``rows x process_count`` rows)."""
    check_batch(batch, mesh)
    sharding, procs = batch_sharding(mesh), jax.process_count()

    def put(x):
        x = np.asarray(x)
        if procs == 1:
            return jax.device_put(x, sharding)
        return jax.make_array_from_process_local_data(sharding, x, (x.shape[0] * procs, *x.shape[1:]))

    return jax.tree.map(put, batch)


def _to_host(x):
    """A leaf as host data that ``device_put`` can place on any mesh (keys as their raw data)."""
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return "key", jax.random.key_impl(x), np.asarray(jax.random.key_data(x))
    return "array", None, np.asarray(x)


def put(tree: Any, shardings: Any) -> Any:
    """A pytree of host or single-device values placed with ``shardings`` (one sharding, or a matching pytree).

    Every process passes the same values (as for any replicated input of a multi-process program)."""
    leaves, treedef = jax.tree.flatten(tree)
    if isinstance(shardings, jax.sharding.Sharding):
        shards = [shardings] * len(leaves)
    else:
        shards = treedef.flatten_up_to(shardings)
    out = []
    for leaf, s in zip(leaves, shards):
        kind, impl, data = _to_host(leaf)
        placed = jax.device_put(data, s)
        out.append(jax.random.wrap_key_data(placed, impl=impl) if kind == "key" else placed)
    return jax.tree.unflatten(treedef, out)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """A pytree (state, key, context) copied whole to every device of ``mesh``."""
    return put(tree, replicated_sharding(mesh))


def leaf_spec(shape: Sequence[int], mesh: Mesh) -> P:
    """FSDP placement of one state array: its largest axis divisible by the ``"model"`` axis is split over it
    (the first of equal ones); scalars and arrays without such an axis are replicated."""
    if MODEL_AXIS not in mesh.axis_names:
        return P()
    m = mesh.shape[MODEL_AXIS]
    axes = [i for i, d in enumerate(shape) if d >= m and d % m == 0]
    if not axes:
        return P()
    best = max(axes, key=lambda i: (shape[i], -i))
    return P(*[MODEL_AXIS if i == best else None for i in range(len(shape))])


def state_shardings(abstract_state: Any, mesh: Mesh) -> Any:
    """Per-leaf shardings of a (abstract) training state: replicated on a ``("data",)`` mesh, FSDP-split
    (:func:`leaf_spec`) on a ``("data", "model")`` mesh."""
    return jax.tree.map(lambda x: NamedSharding(mesh, leaf_spec(np.shape(x), mesh)), abstract_state)


def bytes_per_device(tree: Any) -> dict[jax.Device, int]:
    """Bytes of ``tree``'s arrays held by each addressable device (what sharding the state saves)."""
    out: dict[jax.Device, int] = {}
    for leaf in jax.tree.leaves(tree):
        for shard in leaf.addressable_shards:
            out[shard.device] = out.get(shard.device, 0) + shard.data.nbytes
    return out
