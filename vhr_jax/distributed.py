"""Data parallelism over several devices and processes: the mesh, its checks, and a guarded start-up.

Training is written once, for one global program (``vhr_jax.train``): the scenes in flight
and the replay buffer are split over a one-axis mesh ``("data",)`` along their scene and slot
axes, every optimiser batch along its frame axis, and the parameters and optimiser state are
replicated. XLA's partitioner inserts the collectives (the gradient all-reduce, the gathers
of a sampled batch), so the numbers a run computes do not depend on how many devices run it
(up to the order of floating-point reductions): a run saved on 4 devices resumes on 2.

Several processes (hosts) join one run through ``jax.distributed``: ``initialize`` starts it
with a bounded wait, and ``agree_on_config`` compares every process's config hash before any
work, so a host started with other flags stops the run at once with a message naming it.
"""

from __future__ import annotations

import hashlib

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: The mesh axis that scenes, buffer slots and batch frames are split over.
DATA_AXIS = "data"


class DistributedError(RuntimeError):
    """The devices or processes of a run cannot work together (counts, config, a lost process)."""


def data_mesh(devices: int | None = None) -> Mesh:
    """A ``("data",)`` mesh over the first `devices` of ``jax.devices()`` (all of them if None).

    In a multi-process run ``jax.devices()`` lists every process's devices, so the default mesh
    spans the whole run.
    """
    available = jax.devices()
    count = len(available) if devices is None else int(devices)
    if not 1 <= count <= len(available):
        raise DistributedError(f"{count} devices asked for, {len(available)} available "
                               f"({available[0].platform}); pass a count between 1 and {len(available)}")
    if jax.process_count() > 1 and count != len(available):
        raise DistributedError(f"a {jax.process_count()}-process run uses all {len(available)} devices, "
                               f"not {count}")
    return Mesh(np.asarray(available[:count]), (DATA_AXIS,))


def split_sizes_errors(sizes: dict[str, int], devices: int) -> list[str]:
    """Every size of `sizes` (name -> count) that `devices` does not divide, as messages."""
    return [f"{name}={size} is not divisible by the {devices} devices of the run: use a multiple of {devices}"
            for name, size in sizes.items() if size % devices]


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def split_leading(mesh: Mesh) -> NamedSharding:
    """Arrays split over the mesh along their leading axis (scenes, slots, frames)."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def along_leading(tree, mesh: Mesh):
    """Shardings for `tree`: leaves with a leading axis split along it, scalars replicated."""
    return jax.tree.map(lambda leaf: split_leading(mesh) if np.ndim(leaf) else replicated(mesh), tree)


def to_host(tree):
    """NumPy copies of a pytree of fully replicated (or fully addressable) arrays, in any process."""
    def one(leaf):
        if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
            if not leaf.is_fully_replicated:
                raise DistributedError(f"an array of shape {leaf.shape} is split over processes; "
                                       "only replicated arrays can be read on one host")
            return np.asarray(leaf.addressable_data(0))
        return np.asarray(leaf)
    return jax.tree.map(one, tree)


# --- several processes ----------------------------------------------------------------------------


def initialize(coordinator: str, num_processes: int, process_id: int, *, timeout_s: int = 120,
               heartbeat_timeout_s: int = 60) -> None:
    """Joins a run of `num_processes` processes (call before any other JAX work).

    Process 0 hosts the coordinator at `coordinator` ("host:port"). A process that is not
    reached within `timeout_s` seconds, or that stops answering for `heartbeat_timeout_s`,
    makes the others stop instead of waiting forever: JAX's runtime ends them with
    "Terminating process because the JAX distributed service detected fatal errors ... another
    task died" (an abort, exit status 134, which Python cannot catch; the line printed here
    first says what was awaited). Checkpoints already written stay intact; the same commands
    resume the run. On CPUs the collectives go through gloo.

    Raises:
      DistributedError: bad arguments, or (where the runtime raises) the run could not be formed.
    """
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise DistributedError(f"process id {process_id} is not in [0, {num_processes}) processes")
    if ":" not in coordinator:
        raise DistributedError(f"coordinator {coordinator!r} must be host:port")
    if num_processes == 1:
        return
    if jax.config.jax_platforms in (None, "", "cpu") or str(jax.config.jax_platforms).startswith("cpu"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # The runtime may abort the process (not raise) when the others do not come: say first what it waits for.
    print(f"process {process_id} of {num_processes}: waiting up to {int(timeout_s)} s for the others at "
          f"{coordinator}; a process lost later stops the run within {int(heartbeat_timeout_s)} s", flush=True)
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, initialization_timeout=int(timeout_s),
                                   heartbeat_timeout_seconds=int(heartbeat_timeout_s))
    except Exception as e:  # the runtime raises a bare XlaRuntimeError / RuntimeError
        raise DistributedError(
            f"process {process_id} of {num_processes} could not join the run at {coordinator} within "
            f"{timeout_s} s ({type(e).__name__}: {str(e).splitlines()[0][:300]}): check that every process "
            "was started with the same --coordinator and --num-processes and that process 0 is up") from None


def agree_on_config(digest: str) -> None:
    """Stops the run unless every process holds the config of hash `digest` (a no-op alone).

    Raises:
      DistributedError: naming the processes whose config differs from process 0's.
    """
    if jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils

    mine = np.frombuffer(hashlib.sha256(digest.encode()).digest()[:16], np.uint8)
    everyone = np.asarray(multihost_utils.process_allgather(mine))  # (processes, 16)
    differ = [p for p in range(everyone.shape[0]) if not np.array_equal(everyone[p], everyone[0])]
    if differ:
        raise DistributedError(f"processes {differ} were started with another config than process 0 "
                               f"(this is process {jax.process_index()}, config hash {digest}): start every "
                               "process with the same command line")


def is_writer() -> bool:
    """Whether this process writes the run's files (process 0; the only one when alone)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Waits until every process gets here (a no-op alone)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def any_process(flag: bool) -> bool:
    """Whether `flag` is true on any process (every process must call it; a no-op alone)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(np.any(np.asarray(multihost_utils.process_allgather(np.asarray([flag], np.int32)))))


def gather_to_host(tree):
    """Full NumPy copies of every leaf on every process (every process must call it)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def place(tree, shardings):
    """Device arrays of the host arrays of `tree`, laid out as `shardings` (same value on every process)."""
    def one(leaf, sharding):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])
    return jax.tree.map(one, tree, shardings)
