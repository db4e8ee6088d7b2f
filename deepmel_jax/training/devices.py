"""Devices for training: the data-parallel mesh over every process's devices, batch sharding, multi-process start.

Plumbing only: what a batch holds and how a step runs belong to train.py.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .. import xla
from ..config import Config
from ..errors import ConfigError


def make_mesh() -> Mesh:
    """A 1-D mesh over every JAX device (all processes): the batch is split along 'data', parameters are replicated.

    Devices are ordered by process, so each process's devices hold one contiguous run of a batch's rows.
    """
    return Mesh(np.asarray(sorted(jax.devices(), key=lambda d: (d.process_index, d.id))), ("data",))


def local_rows(mesh: Mesh, batch_size: int) -> slice:
    """The rows of a global batch of `batch_size` that this process's devices hold: the only ones it loads."""
    spans = sorted(
        idx[0].indices(batch_size)[:2]
        for idx in NamedSharding(mesh, P("data")).addressable_devices_indices_map((batch_size,)).values()
    )
    if any(a[1] != b[0] for a, b in zip(spans, spans[1:])):
        raise ConfigError(f"this process's devices hold rows {spans} of a batch of {batch_size}, not one run")
    return slice(spans[0][0], spans[-1][1])


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """This process's rows of a global batch (`local_rows`) -> global arrays sharded on 'data'.

    With one process they are the whole batch; with several, each passes its own rows and none sees the others'.
    """
    sharding = NamedSharding(mesh, P("data"))
    local = len(next(iter(batch.values())))
    size = local * mesh.devices.size // len(mesh.local_devices)
    rows = local_rows(mesh, size)
    if rows.stop - rows.start != local:
        raise ValueError(f"shard_batch: got {local} rows, this process holds {rows} of a batch of {size}")

    def put(v):
        def shard(idx):  # idx: a device's rows of the global batch; v holds rows.start onwards
            start, stop, _ = idx[0].indices(size)
            return v[start - rows.start : stop - rows.start]

        return jax.make_array_from_callback((size,) + v.shape[1:], sharding, shard)

    return {k: put(v) for k, v in batch.items()}


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, NamedSharding(mesh, P()))


def maybe_initialize_distributed(cfg: Config) -> None:
    """jax.distributed.initialize from the [distributed] section (unset fields: from the cluster); a second call
    in one process (e.g. VO then loc in the demo) does nothing. Must run before anything starts a JAX backend."""
    d = cfg.distributed
    if not d.enabled or jax.distributed.is_initialized():
        return
    if xla.backend_started():
        raise ConfigError(
            "distributed.enabled: a JAX backend already started in this process; train in a fresh "
            "process (python -m deepmel_jax.train) so jax.distributed.initialize comes first"
        )
    # read when the CPU backend starts, so it must be set before: the collectives of a multi-process CPU run
    jax.config.update("jax_cpu_collectives_implementation", d.cpu_collectives)
    kwargs = {}
    if d.coordinator_address:
        kwargs["coordinator_address"] = d.coordinator_address
    if d.num_processes > 0:
        kwargs["num_processes"] = d.num_processes
    if d.process_id >= 0:
        kwargs["process_id"] = d.process_id
    try:
        jax.distributed.initialize(
            **kwargs,
            initialization_timeout=d.initialization_timeout_s,
            heartbeat_timeout_seconds=d.heartbeat_timeout_s,
            shutdown_timeout_seconds=d.shutdown_timeout_s,
        )
    except (RuntimeError, ValueError) as e:
        raise ConfigError(
            f"distributed: jax.distributed.initialize failed ({e}); check "
            "distributed.coordinator_address, num_processes and process_id (or the cluster's "
            "environment)"
        ) from None


def sync_processes(name: str) -> None:
    """Wait until every process gets here (nothing with one process)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def make_mesh_for(cfg: Config) -> Mesh:
    """The mesh of a run (after jax.distributed starts, where the config asks); batches that split over it."""
    maybe_initialize_distributed(cfg)
    mesh = make_mesh()
    ndev = mesh.devices.size
    for key, bs in (("train.batch_size", cfg.train.batch_size), ("eval.batch_size", cfg.eval.batch_size)):
        if bs % ndev:
            raise ConfigError(f"{key}={bs} is not divisible by the {ndev} devices; pick a multiple of {ndev}")
    return mesh
