"""Process-level settings of the XLA host (CPU) platform.

XLA exposes a CPU as a single device, which runs one kernel on one core. Lanes are
independent, so ``evaluate`` shards each block over all local devices; for that to
use every core, the process must ask XLA for one host device per core *before* its
first JAX computation. Entry points (the CLIs, the reward server, the benchmarks)
call :func:`use_host_devices`; a library user can do the same at program start.

One XLA:CPU backend option matters as much as the device count, and it can only be
set here, before JAX starts (it is not a per-compilation option): the byte limit
under which XLA:CPU compiles a whole ``while`` loop into one function (1 kB by
default). Above it, every fused loop of the body is a separate kernel that the
runtime dispatches on each iteration, and the simulation's scan (one iteration per
8 samples, a few dozen small fused loops each) spent most of its time dispatching.
``compile_loops=True`` (the default) lifts the limit: measured with
``python -m benchmark.perf.simulate [--no-compile-loops]``, 14,574 against 4,691
scored trajectories/s at 4,096 lanes and 3.7 against 13.1 ms per 16-lane call.
The kernels' own per-compilation options are in ``jaxsim.evaluate``
(``CPU_COMPILER_OPTIONS``).
"""

from __future__ import annotations

import os
import warnings

_DEVICES = "--xla_force_host_platform_device_count"
_EXTRA = "--xla_backend_extra_options"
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


def _backend_options(given: str | None, wanted: dict[str, str]) -> str | None:
    """``given`` (comma-separated key[=value]) plus the ``wanted`` keys it lacks, or
    None when nothing is missing. A key the caller set keeps the caller's value."""
    items = [i for i in (given or "").split(",") if i]
    present = {i.split("=", 1)[0] for i in items}
    missing = [f"{k}={v}" for k, v in wanted.items() if k not in present]
    return ",".join(items + missing) if missing else None


def use_host_devices(devices: int | None = None, *, compile_loops: bool = True) -> int:
    """Ask XLA for ``devices`` host devices (default: one per core); returns the count.

    ``compile_loops`` adds the backend option described in the module docstring.
    Settings already in ``XLA_FLAGS`` win: a device count there is returned
    unchanged, and a backend option the caller set keeps its value (the missing ones
    are added). Has no effect once JAX has initialised its backends
    (reported as a warning), because XLA reads the flags only then.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    given = _flag(flags, _DEVICES)
    n = int(given) if given is not None else (int(devices) if devices is not None else cpu_cores())
    if n < 1:
        raise ValueError(f"devices must be >= 1, got {devices!r}")
    wanted: dict[str, str] = {}
    if compile_loops:
        wanted[_LOOPS] = _ANY_LOOP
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
