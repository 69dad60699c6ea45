"""Data parallelism: the batch is split over a 1-D device mesh, the state is replicated.

With ``jax.sharding`` the same jitted step runs on one device or many; XLA
inserts the gradient all-reduce. Multi-host runs call
:func:`maybe_initialize_distributed` first (it reads the standard
``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``
environment variables), after which ``jax.devices()`` spans every host.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def maybe_initialize_distributed() -> bool:
    """Start ``jax.distributed`` when the coordinator variables are set; True if it did.

    CPU processes reduce across hosts through Gloo unless
    ``JAX_CPU_COLLECTIVES_IMPLEMENTATION`` says otherwise (without it, JAX's CPU backend
    has no cross-process collectives); GPUs use NCCL whatever it says.
    """
    if "JAX_COORDINATOR_ADDRESS" not in os.environ:
        return False
    if "JAX_CPU_COLLECTIVES_IMPLEMENTATION" not in os.environ:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
        num_processes=int(os.environ.get("JAX_NUM_PROCESSES", "1")),
        process_id=int(os.environ.get("JAX_PROCESS_ID", "0")),
    )
    return True


def from_process_zero(tree: Any) -> Any:
    """``tree`` as process 0 holds it, on every process (each must pass the same structure,
    shapes and dtypes: the others' values are ignored); ``tree`` itself with one process.
    Multi-host runs start from process 0's state this way, so the other hosts need no copy
    of its checkpoints or stage-1 encoder (no shared file system)."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    return multihost_utils.broadcast_one_to_all(tree)


def json_from_process_zero(obj: Any) -> Any:
    """A JSON-serialisable value as process 0 has it, on every process (any value elsewhere,
    same dtype-free rules as JSON); ``obj`` itself with one process."""
    if jax.process_count() == 1:
        return obj
    data = np.frombuffer(json.dumps(obj).encode(), np.uint8)
    size = int(from_process_zero(np.asarray(data.size, np.int32)))
    buf = np.zeros(size, np.uint8)
    if jax.process_index() == 0:
        buf[:] = data
    return json.loads(bytes(np.asarray(from_process_zero(buf))))


def computed_on_process_zero(compute: Callable[[], tuple[Any, Any]], template: Any, error):
    """``compute()`` -> (tree, note) run by process 0 alone and handed to every process: the
    tree as host arrays of ``template``'s structure and dtypes (what the other processes pass
    instead), the note any JSON value. An exception on process 0 is raised there and, as
    ``error(its message)``, on every other process, so none waits for a broadcast that
    cannot come."""
    tree, verdict, failure = template, {}, None
    if jax.process_index() == 0:
        try:
            result, note = compute()
            tree = jax.tree.map(lambda t, x: np.asarray(x, t.dtype), template, result)
            verdict = {"note": note}
        except Exception as err:  # any failure: the others must not wait forever
            failure, verdict = err, {"error": str(err)}
    verdict = json_from_process_zero(verdict)
    if failure is not None:
        raise failure
    if "error" in verdict:
        raise error(verdict["error"])
    return from_process_zero(tree), verdict["note"]


def data_mesh(devices: list | None = None) -> Mesh:
    """A mesh with one axis, ``"data"``, over the given (default: all) devices."""
    devs = np.asarray(devices if devices is not None else jax.devices())
    return Mesh(devs, ("data",))


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Place every batch leaf split along its leading axis over the mesh's data axis."""
    n = mesh.devices.size
    sharding = NamedSharding(mesh, PartitionSpec("data"))

    def put(x):
        if x.shape[0] % n:
            raise ValueError(f"batch size {x.shape[0]} is not divisible by {n} devices")
        return jax.device_put(x, sharding)

    return jax.tree.map(put, batch)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Place a pytree (train state, hyperparameters) whole on every device of the mesh."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


class ShardedSource:
    """Wraps a batch source so each batch lands split over the mesh."""

    def __init__(self, source: Any, mesh: Mesh):
        self.source, self.mesh = source, mesh

    def __getattr__(self, name: str) -> Any:
        # the wrapped source's facts (action_stats, samples_per_epoch, ...) read through
        if name in ("source", "mesh"):
            raise AttributeError(name)
        return getattr(self.source, name)

    def batch(self, step: int) -> Any:
        """The wrapped source's batch for ``step``, sharded over the data axis."""
        return shard_batch(self.source.batch(step), self.mesh)
