"""Process-level settings of the XLA host (CPU) platform.

XLA exposes a CPU as a single device, which runs one kernel on one core. Lanes are
independent, so ``evaluate`` shards each block over all local devices; for that to
use every core, the process must ask XLA for one host device per core *before* its
first JAX computation. Entry points (the CLIs, the reward server, the benchmarks)
call :func:`use_host_devices`; a library user can do the same at program start.

Two XLA:CPU backend options matter as much as the device count, and both can only
be set here, before JAX starts (they are not per-compilation options):

- ``compile_loops=True`` (default) raises the byte limit under which XLA:CPU
  compiles a whole ``while`` loop into one function (1 kB by default). Above it,
  every fused loop of the body is a separate kernel that the runtime dispatches
  each iteration, so a scan whose body has ~60 small fusions spends most of its
  time dispatching. Compiled whole, a 16-lane scoring call fell from 15 ms to 4 ms
  and 4,096 lanes went from 5,700 to about 8,000 trajectories/s (with the kernels'
  512-bit vectors). Results are bit-identical: the same fusions run, in the same
  order.
- ``fuse_outputs=True`` turns on multi-output fusion: loops over the same operands
  share one pass instead of each re-evaluating the chunk's chain of steps. With
  compiled loops it is worth another ~45 % at 4,096 lanes (about 11,700
  trajectories/s) but doubles a 16-lane call (4 -> 8 ms), so it is for batch work
  (the jaxsim and benchmark CLIs, ``benchmark.perf.simulate``), not for the reward
  server's small calls.
"""

from __future__ import annotations

import os
import warnings

_DEVICES = "--xla_force_host_platform_device_count"
_EXTRA = "--xla_backend_extra_options"
_FUSE = "xla_cpu_use_multi_output_fusion"
# Bytes a while loop may touch and still be compiled as one function: any loop.
_LOOPS = "xla_cpu_small_while_loop_byte_threshold"
_ANY_LOOP = str(10**15)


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


def _backend_options(given: str | None, wanted: dict[str, str | None]) -> str | None:
    """``given`` (comma-separated key[=value]) plus the ``wanted`` keys it lacks, or
    None when nothing is missing. A key the caller set keeps the caller's value."""
    items = [i for i in (given or "").split(",") if i]
    present = {i.split("=", 1)[0] for i in items}
    missing = [k if v is None else f"{k}={v}" for k, v in wanted.items() if k not in present]
    return ",".join(items + missing) if missing else None


def use_host_devices(devices: int | None = None, *, fuse_outputs: bool = False,
                     compile_loops: bool = True) -> int:
    """Ask XLA for ``devices`` host devices (default: one per core); returns the count.

    ``compile_loops`` and ``fuse_outputs`` add the backend options described in the
    module docstring. Settings already in ``XLA_FLAGS`` win: a device count there is
    returned unchanged, and a backend option the caller set keeps its value (the
    missing ones are added). Has no effect once JAX has initialised its backends
    (reported as a warning), because XLA reads the flags only then.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    given = _flag(flags, _DEVICES)
    n = int(given) if given is not None else (int(devices) if devices is not None else cpu_cores())
    if n < 1:
        raise ValueError(f"devices must be >= 1, got {devices!r}")
    wanted: dict[str, str | None] = {}
    if compile_loops:
        wanted[_LOOPS] = _ANY_LOOP
    if fuse_outputs:
        wanted[_FUSE] = None
    old_extra = _flag(flags, _EXTRA)
    new_extra = _backend_options(old_extra, wanted)
    items = flags.split()
    if new_extra is not None:
        items = [i for i in items if not i.startswith(_EXTRA + "=")]
    add = []
    if given is None:
        add.append(f"{_DEVICES}={n}")
    if new_extra is not None:
        add.append(f"{_EXTRA}={new_extra}")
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
    os.environ["XLA_FLAGS"] = " ".join([*items, *add])
    return n
