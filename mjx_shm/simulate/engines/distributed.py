"""Several processes (hosts): JAX's multi-controller runtime, `jax.distributed`.

Every process runs the same program (the whole sweep: search loop, store, decisions) on the
same inputs; only the simulations are split. `rollout.Simulator` builds its batch mesh over
`jax.devices()`, all devices of all processes, so one chunk's nodes are spread over every GPU
of every host, and `to_host` gathers each chunk's results back to every process
(`multihost_utils.process_allgather`). Because every process then holds identical results,
they take identical decisions and stay in lockstep with no scheduler of our own.

Outputs: process 0 writes the results of record in the sweep's folder; process i > 0 keeps an
identical mirror in `<folder>.process-<i>` (`output_folder`), which it reads when resuming, so
that every process resumes to the same set of finished nodes. `check_same_batch` turns a
mismatch (e.g. a mirror that lost its last write) into a clear error instead of a hang.

Launch (docs/multi_gpu.md): on every host,
    mjx-shm sweep FILE.yaml --coordinator HOST0:PORT --num-processes N --process-id I
or `--distributed` alone where JAX detects the cluster itself (SLURM, Open MPI).

Layer: engine (`simulate.engines`): imports `mjx_shm.model`, `simulate.physics` and other
engines only.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> None:
    """`jax.distributed.initialize`, before anything else touches a JAX backend.

    With no arguments JAX auto-detects the cluster (SLURM, Open MPI, ...). On CPU the
    cross-process collectives (the result gathers) use gloo.
    """
    given = [a is not None for a in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise ValueError("distributed run: give all of --coordinator, --num-processes and "
                         "--process-id, or none of them (JAX then detects the cluster)")
    if num_processes is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"distributed run: --process-id {process_id} must be in "
                         f"[0, {num_processes})")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs = {} if coordinator is None else dict(coordinator_address=coordinator,
                                                 num_processes=num_processes,
                                                 process_id=process_id)
    jax.distributed.initialize(**kwargs)


def is_multiprocess() -> bool:
    return jax.process_count() > 1


def is_primary() -> bool:
    """Process 0: the one whose files are the results of record."""
    return jax.process_index() == 0


def mesh_devices() -> list:
    """Devices a batch is sharded over: this process's, or every process's when several."""
    return jax.devices() if is_multiprocess() else jax.local_devices()


def output_folder(out: Path) -> Path:
    """`out` for process 0, its mirror `<out>.process-<i>` for process i > 0."""
    out = Path(out)
    if is_primary():
        return out
    return out.with_name(f"{out.name}.process-{jax.process_index()}")


def put(x, sharding):
    """Batch-major array `x` (NumPy or a global jax.Array) onto `sharding`'s devices."""
    if sharding is None:
        return jax.numpy.asarray(x)
    if not is_multiprocess() or isinstance(x, jax.Array):
        return jax.device_put(x, sharding)
    x = np.asarray(x)                       # every process holds the whole batch: slice it
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def replicate(x, sharding):
    """`x` copied onto every device of `sharding`'s mesh (unbatched inputs: the signal)."""
    if sharding is None or not is_multiprocess():
        return jax.numpy.asarray(x)
    from jax.sharding import NamedSharding, PartitionSpec

    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, NamedSharding(sharding.mesh, PartitionSpec()),
                                        lambda idx: x[idx])


def to_host(x) -> np.ndarray:
    """NumPy copy of a (possibly multi-process) array, the same in every process."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def check_same_batch(thetas: np.ndarray) -> None:
    """Every process must simulate the same parameter sets; raise (not hang) if not."""
    if not is_multiprocess():
        return
    from jax.experimental import multihost_utils

    shape = np.array(np.shape(thetas), dtype=np.int64)
    try:
        multihost_utils.assert_equal(np.pad(shape, (0, 2 - shape.size)), "batch shape")
        multihost_utils.assert_equal(np.asarray(thetas, dtype=np.float64), "parameter sets")
    except AssertionError as err:
        raise RuntimeError(
            f"process {jax.process_index()}: the processes were asked to simulate different "
            "parameter sets (a resumed sweep whose per-process folders differ?): "
            f"{err}") from err
