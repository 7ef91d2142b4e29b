"""Application-level setup: one XLA CPU device per core (called by the CLI and benchmarks only).

XLA:CPU runs a scan body on one thread, so a study whose runs are sharded over one CPU device
leaves the other cores idle. Splitting the host into one device per core lets
`adaptive_jax.monte_carlo` shard the runs axis over them (DESIGN.md §4e, §9). The library never
calls this on import: it must run before JAX initialises its backends, and it is the
application's choice.
"""

from __future__ import annotations

import os

_FLAG = "--xla_force_host_platform_device_count"


def use_all_cpu_cores(count: int | None = None) -> None:
    """Ask XLA for `count` (default: all cores) host devices, unless XLA_FLAGS already sets it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if _FLAG in flags:
        return
    n = count if count is not None else (os.cpu_count() or 1)
    if n > 1:
        os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}={n}".strip()
