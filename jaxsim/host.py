"""Process-level settings of the XLA host (CPU) platform.

XLA exposes a CPU as a single device, which runs one kernel on one core. Lanes are
independent, so ``evaluate`` shards each block over all local devices; for that to
use every core, the process must ask XLA for one host device per core *before* its
first JAX computation. Entry points (the CLIs, the reward server, the benchmarks)
call :func:`use_host_devices`; a library user can do the same at program start.
"""

from __future__ import annotations

import os
import warnings

_FLAG = "--xla_force_host_platform_device_count"


def cpu_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def use_host_devices(devices: int | None = None) -> int:
    """Ask XLA for ``devices`` host devices (default: one per core); returns the count.

    A device count already present in ``XLA_FLAGS`` wins (it is returned unchanged).
    Has no effect once JAX has initialised its backends, which is reported as a
    warning, because the count is read only then.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    for item in flags.split():
        if item.startswith(_FLAG + "="):
            return int(item.split("=", 1)[1])
    n = int(devices) if devices else cpu_cores()
    if n < 1:
        raise ValueError(f"devices must be >= 1, got {devices!r}")
    try:
        from jax._src import xla_bridge
        initialised = xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # private API moved: assume not yet
        initialised = False
    if initialised:
        warnings.warn(f"JAX is already initialised; {_FLAG}={n} is ignored "
                      "(call use_host_devices before the first JAX computation)", stacklevel=2)
        return n
    os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}={n}".strip()
    return n
