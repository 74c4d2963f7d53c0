"""Several devices and hosts: jax.distributed start-up, the (data, expert) mesh, global batches.

One process per host (or per GPU), all running the same program (JAX's multi-controller model):

    initialize(coordinator_address="10.0.0.1:1234", num_processes=2, process_id=0)
    mesh = training_mesh(batch_size=8, expert_parallel=2)  # axes ("data", "expert") over every device

Each process loads its share of every global batch (`data.pipeline.make_dataset(..., shard=...)`),
and `global_batch` joins the shares into arrays sharded over the mesh (pairs over data x expert).
SwitchMoE expert weights live on the `expert` axis (`expert_spec`). Errors are `DistributedError`
with a message that names the problem (one line at the command line).
"""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import sys
import threading
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from orbax.checkpoint import multihost

EXPERT_LEAVES = ("w1", "b1", "w2", "b2")  # SwitchMoE's stacked expert weights, leading [E] axis
BATCH_AXES = ("data", "expert")  # pairs are split over every device, as vmoe splits token groups


class DistributedError(ValueError):
    """A multi-device / multi-process set-up that cannot work (mismatch, unreachable coordinator)."""


def cluster_detected() -> bool:
    """A launcher that jax.distributed.initialize() reads by itself (SLURM, Open MPI, explicit env)."""
    def count(name: str) -> int:
        try:
            return int(os.environ.get(name, "1"))
        except ValueError:
            return 1

    return count("SLURM_NTASKS") > 1 or count("OMPI_COMM_WORLD_SIZE") > 1 or "JAX_COORDINATOR_ADDRESS" in os.environ


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, timeout_s: int = 300, heartbeat_s: int = 100,
               on_timeout: Callable[[str], None] | None = None) -> bool:
    """Start jax.distributed (before any other JAX call). Explicit flags, else the cluster's own
    variables (SLURM / Open MPI), else nothing (one process). Returns whether it started.
    heartbeat_s: how long the coordination service waits for a silent process before it stops
    every other one (a lost host ends the run instead of hanging it; restart resumes).
    on_timeout(message): called (e.g. to print a one-line error) before the process exits with 2
    when not every process joined within timeout_s."""
    given = [v is not None for v in (coordinator_address, num_processes, process_id)]
    if any(given) and not all(given):
        raise DistributedError("--coordinator_address, --num_processes and --process_id go together")
    if not any(given) and not cluster_detected():
        return False
    if all(given):
        if num_processes < 1:
            raise DistributedError(f"--num_processes {num_processes}: must be >= 1")
        if not 0 <= process_id < num_processes:
            raise DistributedError(f"--process_id {process_id} is not in 0..{num_processes - 1} "
                                   f"(--num_processes {num_processes})")
        host, _, port = coordinator_address.rpartition(":")
        if not host or not port.isdigit():
            raise DistributedError(f"--coordinator_address {coordinator_address!r}: expects HOST:PORT")
    if all(given) and process_id != 0:
        # the JAX client aborts the process (no Python exception) when it cannot register: probe first
        _wait_for_coordinator(host, int(port), timeout_s, process_id, num_processes)
    if jax.config.jax_platforms in (None, "", "cpu") and not _has_accelerator():
        jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU all-reduce across processes
    # When not every process registers in time (fewer started than --num_processes, a duplicate id)
    # the JAX client aborts the process from C++; a watchdog says why first, in one line, exit 2.
    watchdog = threading.Timer(max(timeout_s - 1.0, 0.5), _give_up, args=(
        f"not all {num_processes or 'expected'} processes joined the run at {coordinator_address or 'the coordinator'} "
        f"within {timeout_s} s (this is process {process_id}): start exactly --num_processes processes, with the "
        f"ids 0..N-1 once each, that all reach the coordinator", on_timeout))
    watchdog.daemon = True
    watchdog.start()
    try:
        jax.distributed.initialize(coordinator_address, num_processes, process_id,
                                   initialization_timeout=timeout_s, heartbeat_timeout_seconds=heartbeat_s)
    except Exception as e:  # noqa: BLE001 (XlaRuntimeError, RuntimeError, ValueError by version)
        watchdog.cancel()
        where = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS", "the cluster's coordinator")
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DistributedError(f"could not join the run at {where} within {timeout_s} s "
                               f"(process {process_id} of {num_processes}): {first[:200]}") from None
    watchdog.cancel()
    return True


def _give_up(message: str, on_timeout) -> None:
    if on_timeout is not None:
        on_timeout(message)
    print(f"error: {message}", file=sys.stderr, flush=True)
    os._exit(2)


def _wait_for_coordinator(host: str, port: int, timeout_s: float, process_id: int, num_processes: int) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=min(2.0, timeout_s)):
                return
        except OSError as e:
            if time.monotonic() >= deadline:
                raise DistributedError(
                    f"could not join the run at {host}:{port} within {timeout_s:g} s (process {process_id} of "
                    f"{num_processes}): the coordinator (process 0) is not listening there ({e.strerror or e})"
                ) from None
            time.sleep(0.5)


def _has_accelerator() -> bool:
    return any(importlib.util.find_spec(m) is not None for m in ("jax_cuda12_plugin", "jax_cuda13_plugin", "libtpu"))


def training_mesh(batch_size: int, expert_parallel: int = 1) -> Mesh:
    """The ("data", "expert") mesh over every process's devices; checks that it fits the devices
    (that expert_parallel divides model.num_experts is the Config's check)."""
    n = jax.device_count()
    if expert_parallel < 1 or n % expert_parallel:
        raise DistributedError(f"mesh.expert_parallel = {expert_parallel} must divide the {n} devices")
    if batch_size % n:
        raise DistributedError(f"data.batch_size {batch_size} (the global batch) must be a multiple of the {n} "
                               f"devices ({jax.process_count()} process(es))")
    if expert_parallel == 1 and jax.process_count() == 1:  # keep the device order of jax.devices()
        return Mesh(np.array(jax.devices()).reshape(n, 1), BATCH_AXES)
    return jax.make_mesh((n // expert_parallel, expert_parallel), BATCH_AXES,
                         axis_types=(jax.sharding.AxisType.Auto,) * 2)  # GSPMD outside shard_map


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(BATCH_AXES))


def is_expert_leaf(path) -> bool:
    keys = [getattr(k, "key", getattr(k, "name", None)) for k in path]
    return "moe" in keys and keys[-1] in EXPERT_LEAVES


def expert_spec(tree, mesh: Mesh):
    """PartitionSpecs for a state / params tree: expert weights (and their optimiser moments) on
    the `expert` axis, everything else replicated."""
    shard = mesh.shape["expert"] > 1
    return jax.tree_util.tree_map_with_path(
        lambda p, x: PartitionSpec("expert") if shard and is_expert_leaf(p) and np.ndim(x) >= 1 else PartitionSpec(),
        tree)


def state_shardings(tree, mesh: Mesh):
    return jax.tree.map(lambda s: NamedSharding(mesh, s), expert_spec(tree, mesh))


def synchronize(name: str, mesh: Mesh | None = None, timeout_s: int = 1800) -> None:
    """Wait for every process (the coordination service's barrier, no device work), then run tiny
    collectives over one device per process and over every device of `mesh`. XLA:CPU's gloo gives
    the processes 30 s to meet at the first collective of a device set; after this they meet in the
    collective itself, however long one of them compiles. No-op on one process."""
    if jax.process_count() == 1:
        return

    multihost.sync_global_processes(f"psreg:{name}", timeout=timeout_s, processes=set(range(jax.process_count())))
    multihost_utils.sync_global_devices(f"psreg:{name}:hosts")
    if mesh is not None:
        ones = global_batch(np.ones(mesh.devices.size // jax.process_count(), np.float32), batch_sharding(mesh))
        total = jax.jit(jnp.sum, out_shardings=NamedSharding(mesh, PartitionSpec()))(ones)
        if int(total) != mesh.devices.size:
            raise DistributedError(f"warm-up all-reduce over {mesh.devices.size} devices gave {int(total)}")


def host_allgather(values: np.ndarray) -> np.ndarray:
    """[...] on every process -> [num_processes, ...] (identity axis on one process)."""
    values = np.asarray(values)
    if jax.process_count() == 1:
        return values[None]

    return np.asarray(multihost_utils.process_allgather(values, tiled=False))


def allgather_json(obj) -> list:
    """One JSON-able object per process -> the list of all of them, in process order."""
    if jax.process_count() == 1:
        return [obj]
    raw = np.frombuffer(json.dumps(obj).encode(), np.uint8)
    size = int(host_allgather(np.array([raw.size], np.int32)).max())
    padded = np.zeros(size, np.uint8)
    padded[: raw.size] = raw
    return [json.loads(bytes(row).rstrip(b"\0").decode()) for row in host_allgather(padded)]


def common_stage_counts(lengths: np.ndarray) -> np.ndarray:
    """Per-stage point counts [B, 2, S] of this process's share -> the max over the global batch [S]."""
    local = np.asarray(lengths).reshape(-1, np.shape(lengths)[-1]).max(axis=0)
    return host_allgather(local.astype(np.int64)).max(axis=0)


def global_batch(tree, sharding: NamedSharding):
    """This process's share (leading axis = its pairs) -> global arrays sharded over the mesh.
    One process: the arrays as they are (jit shards them)."""
    if jax.process_count() == 1:
        return tree
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)
