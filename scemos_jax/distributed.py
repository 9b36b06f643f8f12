"""Several processes, one training run: ``jax.distributed`` set-up for ``scemos train``.

Every process runs the same command with its own ``--process-id``; JAX then sees every process's devices
(``jax.devices()``), the training mesh spans them all (:mod:`scemos_jax.training.sharding`), each process loads
only its rows of every batch, orbax writes each checkpoint collectively, and only process 0 writes config.json,
logs, progress bars and messages. The run folder must be one folder that every process sees (a shared file
system), as orbax needs for multi-host checkpoints.

* explicit: ``--coordinator HOST:PORT --num-processes N --process-id I`` (``jax.distributed.initialize`` with
  those arguments; process 0 listens on PORT of HOST);
* ``--distributed``: ``jax.distributed.initialize()`` with no arguments, which detects the cluster where JAX
  knows how to (SLURM, Open MPI, Cloud TPU VMs, ...).

On CPU the cross-process collectives use gloo (``jax_cpu_collectives_implementation``), set before the
initialisation; it does not change GPU or TPU collectives.
"""

from __future__ import annotations

import jax


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               *, auto: bool = False) -> bool:  # fmt: skip
    """Joins the multi-process run (module docstring); returns whether one was set up. Call it before anything
    touches a JAX device. Raises ValueError for an incomplete or inconsistent set of arguments."""
    explicit = (coordinator, num_processes, process_id)
    if auto and any(v is not None for v in explicit):
        raise ValueError("--distributed detects the cluster itself; do not combine it with --coordinator, "
                         "--num-processes or --process-id")  # fmt: skip
    if not auto and all(v is None for v in explicit):
        return False
    if not auto:
        if any(v is None for v in explicit):
            raise ValueError("a multi-process run needs all of --coordinator HOST:PORT, --num-processes N and "
                             "--process-id I")  # fmt: skip
        host, _, port = str(coordinator).rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"--coordinator must be HOST:PORT, got {coordinator!r}")
        if int(num_processes) < 1 or not 0 <= int(process_id) < int(num_processes):
            raise ValueError(f"--process-id must be in [0, {num_processes}), got {process_id}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if auto:
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(coordinator, int(num_processes), int(process_id))
    return True
