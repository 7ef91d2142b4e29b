"""Application-level setup: one XLA CPU device per core, and jax.distributed for studies over
several processes or hosts (called by the CLI, benchmarks and `monte_carlo`'s distributed
arguments; never on import).

XLA:CPU runs a scan body on one thread, so a study whose runs are sharded over one CPU device
leaves the other cores idle. Splitting the host into one device per core lets
`adaptive_jax.monte_carlo` shard the runs axis over them. This must run before JAX initialises
its backends, and it is the application's choice.

Several processes (one per host, or several per host) join through jax.distributed
(multi-controller JAX): each process drives its own local devices, and process 0 runs the
coordination service that the others connect to. Under SLURM (`srun`) and Open MPI (`mpirun`)
jax reads the coordinator, the process count and the process index from the environment
(SLURM_JOB_ID, SLURM_STEP_NODELIST, SLURM_NTASKS, SLURM_PROCID, SLURM_LOCALID; Open MPI's
OMPI_MCA_orte_hnp_uri, OMPI_COMM_WORLD_SIZE, OMPI_COMM_WORLD_RANK); the coordinator's port is
then derived from the job id, or taken from JAX_COORDINATOR_PORT.
"""

from __future__ import annotations

import atexit
import os

import jax
from jax._src import distributed as jax_distributed
from jax._src import xla_bridge

_FLAG = "--xla_force_host_platform_device_count"


def _usable_cores() -> int:
    # the cores this process may run on (a SLURM task or a taskset), not the host's
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0)) or 1
    return os.cpu_count() or 1


def use_all_cpu_cores(count: int | None = None) -> None:
    """Ask XLA for `count` (default: the cores this process may use) host devices, unless
    XLA_FLAGS already sets a count (that one stands) or JAX has started in this process (then
    nothing is set: it would change nothing here and only reach the processes this one starts,
    such as notebook kernels).

    Also gives the CPU client a thread pool of more threads than devices (PJRT_NPROC, unless
    set): the client runs each device's share of a multi-device program on a thread of that
    pool, which waits there for work queued to the same pool, so with as many threads as
    devices a refined study deadlocked (see `cpu_pool_size`)."""
    if _jax_started():
        return
    flags = os.environ.get("XLA_FLAGS", "")
    given = [f.partition("=")[2] for f in flags.split() if f.startswith(_FLAG + "=")]
    if given:  # the person's own device count stands; the pool is still sized for it
        n = int(given[-1]) if given[-1].isdigit() else 1
    else:
        n = count if count is not None else _usable_cores()
        if n > 1:
            os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}={n}".strip()
    if n > 1 and not any(os.environ.get(k, "").strip() for k in _POOL_ENV):
        os.environ["PJRT_NPROC"] = str(max(n + 1, _usable_cores()))


# the environment variables XLA's CPU client sizes its thread pool by, in its order
_POOL_ENV = ("PJRT_NPROC", "NPROC")


def cpu_pool_size() -> int:
    """Threads of XLA's CPU client pool: PJRT_NPROC or NPROC where set to an integer, else
    the cores this process may use (as XLA reads them when the client starts).

    A program over n CPU devices occupies n of those threads for as long as it runs, and the
    work those threads wait for is queued to the same pool: with n threads or fewer, such a
    program can wait forever (observed: a vmapped refined study over 2 devices on 2 cores,
    idle in device_get; fixed-grid studies happened to pass). `monte_carlo` uses at most
    cpu_pool_size() - 1 CPU devices."""
    for k in _POOL_ENV:
        v = os.environ.get(k, "").strip()
        if v.isdigit():
            return int(v)
    return _usable_cores()


def _jax_started() -> bool:
    return bool(xla_bridge.backends_are_initialized())


def _check_coordinator(coordinator) -> None:
    if not isinstance(coordinator, str):
        raise TypeError(f"coordinator must be a 'HOST:PORT' string, got {coordinator!r}")
    host, sep, port = coordinator.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"coordinator must be 'HOST:PORT' (port 1..65535), got {coordinator!r}")


def init_distributed(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    timeout_s: int = 300,
) -> tuple[int, int]:
    """Start jax.distributed for this process unless it runs already; returns
    (process_id, num_processes).

    Args:
        coordinator: "HOST:PORT" of process 0's coordination service (every process gives the
            same; process 0 listens on PORT).
        num_processes: processes in the job (>= 1).
        process_id: this process' index, 0 <= process_id < num_processes.
        timeout_s: how long to wait for all processes to connect.

    Arguments left None are read by jax from a SLURM or Open MPI environment (module
    docstring). Must run before anything in this process starts JAX (creating an array or a
    PRNG key, listing devices). jax.distributed is shut down at exit.

    Raises ValueError / TypeError on malformed arguments (naming them), ValueError when
    arguments are missing and no cluster environment provides them, ValueError when
    jax.distributed runs already with other arguments, RuntimeError when JAX has started.
    """
    if coordinator is not None:
        _check_coordinator(coordinator)
    for name, v in (("num_processes", num_processes), ("process_id", process_id)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
            raise TypeError(f"{name} must be an int, got {v!r}")
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"num_processes must be >= 1, got {num_processes}")
    if process_id is not None and (
        process_id < 0 or (num_processes is not None and process_id >= num_processes)
    ):
        raise ValueError(
            f"process_id must be in 0..num_processes - 1 = {(num_processes or 0) - 1}, "
            f"got {process_id}"
        )
    if jax.distributed.is_initialized():
        st = jax_distributed.global_state
        asked = {"coordinator": coordinator, "num_processes": num_processes}
        asked["process_id"] = process_id
        running = {"coordinator": st.coordinator_address, "num_processes": st.num_processes}
        running["process_id"] = st.process_id
        diff = {k: (v, running[k]) for k, v in asked.items() if v is not None and v != running[k]}
        if diff:
            raise ValueError(f"jax.distributed runs already with other arguments: {diff}")
        return st.process_id, st.num_processes
    try:
        jax.distributed.initialize(
            coordinator, num_processes, process_id, initialization_timeout=timeout_s
        )
    except RuntimeError as err:
        if "before" in str(err):
            raise RuntimeError(
                "jax.distributed must start before anything in this process uses JAX (here "
                "JAX has started already): call init_distributed (or monte_carlo with an int "
                "seed as key) before creating arrays, keys or listing devices"
            ) from err
        raise
    except ValueError as err:
        raise ValueError(
            f"cannot start jax.distributed ({err}): give coordinator='HOST:PORT', "
            "num_processes and process_id (CLI: --coordinator, --num-processes, "
            "--process-id), or start the processes with SLURM's srun or Open MPI's mpirun, "
            "whose environment jax reads"
        ) from err
    atexit.register(jax.distributed.shutdown)
    return jax.process_index(), jax.process_count()
