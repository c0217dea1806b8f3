"""Process-level settings of the XLA host (CPU) platform.

XLA exposes a CPU as a single device, which runs one kernel on one core. Lanes are
independent, so ``evaluate`` shards each block over all local devices; for that to
use every core, the process must ask XLA for one host device per core *before* its
first JAX computation. Entry points (the CLIs, the reward server, the benchmarks)
call :func:`use_host_devices`; a library user can do the same at program start.

``fuse_outputs=True`` also turns on XLA:CPU's multi-output fusion (a backend option,
off by default). Without it every value the kernel's chunk step carries (plant and
PID state, each S1 sum, the delay buffer) becomes its own fused loop that
re-evaluates the chunk's chain of steps; with it, loops over the same operands share
one pass. ``python -m benchmark.perf.simulate --fuse-outputs`` measures it: on one
core the scoring path gains a third or more, on this project's 2-core machine with a
device per core only a few per cent at 4,096 lanes while 16- to 80-lane calls get
slower, so the entry points leave it off.
"""

from __future__ import annotations

import os
import warnings

_DEVICES = "--xla_force_host_platform_device_count"
_EXTRA = "--xla_backend_extra_options"
_FUSE = "xla_cpu_use_multi_output_fusion"


def cpu_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def _flag(flags: str, name: str) -> str | None:
    for item in flags.split():
        if item.startswith(name + "="):
            return item.split("=", 1)[1]
    return None


def use_host_devices(devices: int | None = None, *, fuse_outputs: bool = False) -> int:
    """Ask XLA for ``devices`` host devices (default: one per core); returns the count.

    With ``fuse_outputs`` also enable XLA:CPU's multi-output fusion. Settings already
    present in ``XLA_FLAGS`` win: a device count there is returned unchanged, and
    existing backend options are left alone. Has no effect once JAX has initialised
    its backends (reported as a warning), because XLA reads the flags only then.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    given = _flag(flags, _DEVICES)
    n = int(given) if given is not None else (int(devices) if devices is not None else cpu_cores())
    if n < 1:
        raise ValueError(f"devices must be >= 1, got {devices!r}")
    add = []
    if given is None:
        add.append(f"{_DEVICES}={n}")
    if fuse_outputs and _flag(flags, _EXTRA) is None:
        add.append(f"{_EXTRA}={_FUSE}")
    if not add:
        return n
    try:
        from jax._src import xla_bridge
        initialised = xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # private API moved: assume not yet
        initialised = False
    if initialised:
        warnings.warn(f"JAX is already initialised; {' '.join(add)} ignored "
                      "(call use_host_devices before the first JAX computation)", stacklevel=2)
        return n
    os.environ["XLA_FLAGS"] = " ".join([flags, *add]).strip()
    return n
