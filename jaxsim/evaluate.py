"""Batched evaluation: lanes partitioned, padded and sharded, then metrics and reward.

``simulate_metrics`` runs the scoring path of ``simulate`` over any mix of plants.
Lanes are grouped by chunk class (the chunk must not exceed a lane's delay in
samples), the group's delay buffer is sized from its largest delay (or from
``EvalConfig.max_theta``, which fixes it), and the lane count is padded up to one of
``EvalConfig.lane_buckets``; larger batches run in blocks of the largest bucket.
So the set of compiled kernels is small and known in advance (``warmup``), and a
new delay or batch size rarely means a new compile. Padding lanes repeat a real
lane and are dropped afterwards: lanes never interact, so padding cannot change a
result. With several local devices each block is split over them (``shard_map``).

``evaluate`` is the columnar entry point mirrored by the CLI.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import metrics as _metrics
from . import parsing as _parsing
from . import reward as _reward
from . import kernel as _sim
from . import stability as _stability
from . import tuning as _tuning
from .config import Criteria, SimConfig
from .plants import (Gains, PlantBatch, RowError, _parse_numbers, column_values, gains_from_columns,
                     plants_from_columns)

REWARD_VERSION = "pidtune-reward-v2"

INPUT_COLUMNS = ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd")
OPTIONAL_INPUT_COLUMNS = ("prev_iae", "completion", "truncated")
RESULT_COLUMNS = (
    "finite", "iae", "overshoot_pct", "sse_pct", "settling_time", "settled", "success",
    "crossings", "t63", "attenuation_ratio", "oscillation_period", "control_rms",
    "routh_stable", "phase_margin_deg", "crossover_rad_s", "gain_margin",
    "delay_margin_s", "reward", "r_stab", "r_perf", "r_iae", "r_gain", "r_fmt", "q",
    "failure_reason",
)
OUTPUT_COLUMNS = INPUT_COLUMNS + RESULT_COLUMNS


# Default lane buckets. A CPU wants blocks whose delay buffers fit in L2 (see
# EvalConfig.lane_buckets). An accelerator wants a block to fill it: every scan
# iteration costs a few kernel launches whatever the lane count, so its lanes are
# nearly free up to tens of thousands. (Chosen from the kernel's structure; not yet
# measured on an accelerator.)
CPU_LANE_BUCKETS = (16, 64, 256)
ACCELERATOR_LANE_BUCKETS = (16, 256, 4096, 65536)
# Largest block of recorded samples (y, u, e of every lane and step) a kernel that keeps
# trajectories may produce; larger lane buckets are not used for those kernels.
RECORDED_BLOCK_BYTES = 4 << 30


def _on_cpu() -> bool:
    """Whether JAX runs on a CPU (the platform the defaults of EvalConfig follow)."""
    return jax.default_backend() == "cpu"


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Everything that fixes an evaluation's numbers and its compiled shapes.

    Attributes:
      sim: simulation settings (S2).
      criteria: acceptance criteria and S1 feature settings.
      dtype: "float64" (default; needs ``jax_enable_x64``) or "float32".
      lane_buckets: lane counts that kernels are compiled for; a batch is padded to
        the next bucket, larger batches run in blocks of the largest. None (default):
        ``CPU_LANE_BUCKETS`` on a CPU, ``ACCELERATOR_LANE_BUCKETS`` elsewhere (see
        :attr:`buckets`). On a CPU the delay buffers of a block should stay in each
        core's L2 cache (16 KB per lane at max_theta = 200 s): blocks of 256 lanes
        (128 per core, 2 MB of buffer) ran as fast as 512 and 12 % faster than one
        block of 4,096. Blocks that keep trajectories (``features``,
        ``sample_interval``) are limited to ``RECORDED_BLOCK_BYTES`` of samples.
      max_theta: largest dead time in s to accept; fixes the delay-buffer length, so
        that ``warmup`` compiles every kernel a server will ever need. None sizes the
        buffer from each batch (rounded up to a power of two).
      features: also compute attenuation ratio and oscillation period (needs the
        trajectory path; off for pure reward scoring).
      sample_interval: None (full resolution), or a sampling interval in s (a
        multiple of dt) for the time-domain statistics, e.g. 1.0 to reproduce
        statistics computed from 1-second curves. Implies the trajectory path.
      n_grid, n_bisect: phase-margin grid points and bisection steps (S20).
      shard: split blocks over all local devices.
      chunk_classes: the chunk lengths (steps per scan iteration) lanes are grouped
        by; a lane runs in the largest class not above its delay in samples. Powers of
        two, starting at 1. Longer chunks mean fewer scan iterations, which is what an
        accelerator pays for; on a CPU chunks of 16 and 32 measured no faster than 8.
      unroll_steps: write a chunk's steps as straight-line code instead of a loop
        (same results; see ``jaxsim.kernel.chunk_step``). None (default): unrolled on
        accelerators, a loop on a CPU (see :attr:`unroll`).
    """

    sim: SimConfig = SimConfig()
    criteria: Criteria = Criteria()
    dtype: str = "float64"
    lane_buckets: tuple[int, ...] | None = None
    max_theta: float | None = None
    features: bool = True
    sample_interval: float | None = None
    n_grid: int = 2048
    n_bisect: int = 64
    shard: bool = True
    chunk_classes: tuple[int, ...] = _sim.CHUNK_CLASSES
    unroll_steps: bool | None = None

    def __post_init__(self) -> None:
        if self.dtype not in ("float64", "float32"):
            raise ValueError(f"EvalConfig.dtype must be 'float64' or 'float32', got {self.dtype!r}")
        if self.lane_buckets is not None:
            if not self.lane_buckets or any(int(b) < 1 for b in self.lane_buckets):
                raise ValueError(
                    f"EvalConfig.lane_buckets must be positive, got {self.lane_buckets!r}")
            object.__setattr__(self, "lane_buckets",
                               tuple(sorted(int(b) for b in self.lane_buckets)))
        if self.max_theta is not None and not (np.isfinite(self.max_theta) and self.max_theta >= 0):
            raise ValueError(f"EvalConfig.max_theta must be finite and >= 0, got {self.max_theta!r}")
        object.__setattr__(self, "chunk_classes", _sim.checked_chunk_classes(
            self.chunk_classes, "EvalConfig.chunk_classes"))
        if self.sample_interval is not None:
            stride = self.sample_interval / self.sim.dt
            if not (stride >= 1 and abs(stride - round(stride)) < 1e-9):
                raise ValueError(
                    f"EvalConfig.sample_interval must be a multiple of dt = {self.sim.dt}, "
                    f"got {self.sample_interval!r}")

    @property
    def buckets(self) -> tuple[int, ...]:
        """The lane buckets in use: ``lane_buckets``, or the default of the platform
        JAX runs on (asked only here, so constructing a config starts no backend)."""
        if self.lane_buckets is not None:
            return self.lane_buckets
        return CPU_LANE_BUCKETS if _on_cpu() else ACCELERATOR_LANE_BUCKETS

    @property
    def unroll(self) -> bool:
        """Whether the kernels unroll a chunk's steps (``unroll_steps`` or the platform's
        default)."""
        if self.unroll_steps is not None:
            return bool(self.unroll_steps)
        return not _on_cpu()

    @property
    def stride(self) -> int:
        return 1 if self.sample_interval is None else int(round(self.sample_interval / self.sim.dt))

    @property
    def jnp_dtype(self):
        if self.dtype == "float64" and not jax.config.jax_enable_x64:
            raise RuntimeError(
                "EvalConfig.dtype='float64' needs jax_enable_x64: call "
                "jax.config.update('jax_enable_x64', True) at program start, or use "
                "dtype='float32'")
        return jnp.float64 if self.dtype == "float64" else jnp.float32


# --------------------------------------------------------------------------- batching


def _bucket(n: int, buckets: Sequence[int]) -> int:
    for b in buckets:
        if n <= b:
            return b
    return buckets[-1]


def _blocks(index: np.ndarray, buckets: Sequence[int]):
    """Split lane indices into blocks of at most the largest bucket."""
    step = buckets[-1]
    for start in range(0, len(index), step):
        yield index[start:start + step]


def _devices(config: EvalConfig):
    devs = jax.local_devices()
    return devs if (config.shard and len(devs) > 1) else devs[:1]


MIN_LANES_PER_DEVICE = 8


def _block_devices(lanes: int, n_dev: int) -> int:
    """How many of ``n_dev`` devices a block of ``lanes`` lanes is split over.

    All of them, but at least MIN_LANES_PER_DEVICE lanes each: every device pays a
    fixed cost per scan iteration, so on a many-core host a 16-lane call is not
    spread (and padded) over dozens of one-lane devices.
    """
    return max(1, min(n_dev, lanes // MIN_LANES_PER_DEVICE))


# Lanes per device are padded to a power of two up to VECTOR_LANES and to a multiple
# of it beyond: one 512-bit vector of doubles (half of one of floats, which measured
# no slower than whole ones). A device's cost grows with its padded lanes, so coarser
# groups only waste work. Measured (score path, float64, 2 devices, paper horizon,
# min of 30 interleaved calls): 80 lanes run as 2 x 40 in 7.6 ms, as 2 x 48 in 8.0 ms
# and as 2 x 64 (groups of 32) in 9.6 ms; 160 lanes as 2 x 80 in 11.6 ms against
# 14.1 ms as 2 x 96; a 24-lane device costs what a 32-lane one does.
VECTOR_LANES = 8


def _block_shape(lanes: int, n_dev: int) -> tuple[int, int]:
    """(devices, padded lane count) of a block of ``lanes`` lanes."""
    block_dev = _block_devices(lanes, n_dev)
    per_dev = -(-lanes // block_dev)
    if per_dev <= VECTOR_LANES:
        per_dev = 1 << (per_dev - 1).bit_length()
    else:
        per_dev = -(-per_dev // VECTOR_LANES) * VECTOR_LANES
    return block_dev, per_dev * block_dev


# XLA:CPU options of the jitted simulation and stability kernels, per compilation
# (so they hold for library users too; ignored elsewhere). 512-bit vectors where the
# CPU has them: lanes are the minor axis of every array, so wider vectors are plain
# throughput (measured +24 % at 4,096 lanes on an AVX-512 Xeon; LLVM keeps 256 bits
# on AVX2-only CPUs). No YNNPACK fusions: from a few hundred lanes per device XLA
# hands the chunk's sums to a library that runs them on its own thread pool, which
# made a 512-lane block on one device 2x slower than with XLA's own loops. Copy
# insertion by region analysis: it proves more of the loop state's buffers can be
# updated in place, so fewer are copied on every iteration (measured 3-10 % on the
# scoring path at 4,096 lanes; results identical).
CPU_COMPILER_OPTIONS = {
    "xla_cpu_prefer_vector_width": 512,
    "xla_cpu_experimental_ynn_fusion_type": "",
    "xla_cpu_copy_insertion_use_region_analysis": True,
}


def _compiler_options() -> dict:
    return CPU_COMPILER_OPTIONS if _on_cpu() else {}


def kernel_compiler_options(sim: SimConfig) -> dict:
    """XLA options of a simulation kernel for the loop ``sim``: CPU_COMPILER_OPTIONS plus,
    on a CPU and without an actuator, min/max without NaN propagation.

    That is exact there: the kernel's only floating-point extremes are those of the
    recorded samples, which are finite by construction (a sample whose y or u is not
    is replaced by the frozen one), and each such max/min then compiles to one
    instruction instead of a compare-and-select (median 1.04x, 0.98-1.08x, in eight
    one-off interleaved comparisons of one 128-lane block on one core). An actuator's
    clip would turn a NaN control into a limit that passes the validity check, so
    those loops keep IEEE min/max.
    """
    opts = _compiler_options()
    if opts and sim.actuator is None:
        opts = {**opts, "xla_cpu_enable_fast_min_max": True}
    return opts


def _lane_sharded(fn, n_dev: int, opts: dict | None = None):
    """``jax.jit`` of ``fn`` (lane-wise on pytrees of [lanes] arrays), with the lanes
    split over the first ``n_dev`` local devices when there are several; ``opts``:
    its XLA options (default: :data:`CPU_COMPILER_OPTIONS` on a CPU)."""
    opts = _compiler_options() if opts is None else opts
    if n_dev == 1:
        return jax.jit(fn, compiler_options=opts)
    mesh = jax.sharding.Mesh(np.array(jax.local_devices()[:n_dev]), ("lanes",))
    spec = jax.sharding.PartitionSpec("lanes")  # every leaf is [lanes]
    return jax.jit(jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False),
                   compiler_options=opts)


@functools.lru_cache(maxsize=None)
def _runner(cfg: _sim.KernelConfig, n_dev: int, mode: str):
    """A jitted (optionally device-sharded) kernel: mode "score", "features" or "trajectory"."""
    kernel = _sim.KERNELS[mode]
    return _lane_sharded(lambda c: kernel(c, cfg), n_dev, kernel_compiler_options(cfg.sim))


_COMPILED: dict = {}
_COMPILE_LOCK = threading.Lock()


def _executable(cfg: _sim.KernelConfig, n_dev: int, mode: str, coeffs: _sim.LaneCoeffs):
    """The compiled kernel for these static settings and this lane count (cached).

    Compiled ahead of time, so that ``warmup`` can prepare every kernel without
    running a single simulation.
    """
    key = (cfg, n_dev, mode, coeffs.k.shape[0], str(coeffs.k.dtype))
    exe = _COMPILED.get(key)
    if exe is None:
        with _COMPILE_LOCK:
            exe = _COMPILED.get(key)
            if exe is None:
                exe = _runner(cfg, n_dev, mode).lower(coeffs).compile()
                _COMPILED[key] = exe
    return exe


def _kernel_configs(lag: np.ndarray, config: EvalConfig):
    """Group lanes into (KernelConfig, lane indices) by chunk class and buffer size."""
    chunk = _sim.chunk_class(lag, config.chunk_classes)
    groups = []
    for c in sorted(set(chunk.tolist())):
        idx = np.flatnonzero(chunk == c)
        if config.max_theta is not None:
            max_lag = int(_sim.delay_lag(np.array([config.max_theta]), config.sim)[0])
        else:
            max_lag = int(lag[idx].max())
        cfg = _sim.KernelConfig(config.sim, config.criteria, chunk=int(c),
                                buffer_len=_sim.buffer_length(max_lag, int(c)),
                                unroll=config.unroll)
        groups.append((cfg, idx))
    return groups


def _padded_index(idx: np.ndarray, size: int) -> np.ndarray:
    """``idx`` padded to ``size`` with copies of its first lane."""
    return np.concatenate([idx, np.full(size - len(idx), idx[0])])


def _padded(arrays, idx: np.ndarray, size: int):
    return _rows_of(arrays, _padded_index(idx, size))


def _stream_ids(lane_ids, n: int) -> np.ndarray:
    """Measurement-noise stream of each of ``n`` lanes: ``lane_ids`` checked, or 0..n-1."""
    if lane_ids is None:
        return np.arange(n, dtype=np.int64)
    ids = np.asarray(lane_ids)
    if ids.shape != (n,):
        raise ValueError(f"noise_stream must have one entry per row ({n}), got shape {ids.shape}")
    if ids.dtype.kind not in "iu":
        raise ValueError(f"noise_stream must be integers, got dtype {ids.dtype}")
    bad = np.flatnonzero((ids < 0) | (ids >= 2**32))
    if len(bad):
        raise ValueError(f"noise_stream must be in [0, 2**32), got {ids[bad[0]]!r} at row {bad[0]}")
    return ids.astype(np.int64)


def _mode(config: EvalConfig) -> str:
    """Which kernel the metrics of ``config`` need."""
    if config.stride > 1:
        return "trajectory"
    return "features" if config.features else "score"


def _mode_buckets(config: EvalConfig, mode: str) -> tuple[int, ...]:
    """The lane buckets of ``mode``'s kernel: all of them for scoring; for kernels that
    record every sample, those whose samples fit in RECORDED_BLOCK_BYTES (at least the
    smallest bucket)."""
    buckets = config.buckets
    if mode == "score":
        return buckets
    per_lane = config.sim.n_samples * np.dtype(config.dtype).itemsize * len(_sim.ChunkSamples._fields)
    fit = tuple(b for b in buckets if b * per_lane <= RECORDED_BLOCK_BYTES)
    return fit or buckets[:1]


def _run_lanes(plants: PlantBatch, gains: Gains, config: EvalConfig, mode: str, on_block=None,
               lane_ids=None):
    """Run one kernel (see ``_mode``) over all lanes; yields (idx, output).

    ``lane_ids``: each lane's measurement-noise stream (default: its index).
    """
    lag = _sim.delay_lag(plants.theta, config.sim)
    # Noise streams only where there is noise (the kernels read them nowhere else).
    lane_ids = _stream_ids(lane_ids, plants.k.shape[0]) if config.sim.noise is not None else None
    if config.max_theta is not None and np.any(plants.theta > config.max_theta):
        bad = int(np.flatnonzero(plants.theta > config.max_theta)[0])
        raise ValueError(f"theta = {plants.theta[bad]!r} at lane {bad} exceeds "
                         f"EvalConfig.max_theta = {config.max_theta!r}")
    n_dev = len(_devices(config))
    dtype = config.jnp_dtype
    buckets = _mode_buckets(config, mode)

    def launched():
        for cfg, group in _kernel_configs(lag, config):
            # Lanes sorted by delay: neighbouring lanes then read nearby rows of the
            # time-major ring buffer, so one cache line serves several of them.
            group = group[np.argsort(lag[group], kind="stable")]
            for idx in _blocks(group, buckets):
                block_dev, size = _block_shape(_bucket(len(idx), buckets), n_dev)
                coeffs = _sim.lane_coeffs(_padded(plants, idx, size), _padded(gains, idx, size),
                                          config.sim, dtype,
                                          None if lane_ids is None else lane_ids[_padded_index(idx, size)])
                yield idx, _executable(cfg, block_dev, mode, coeffs)(coeffs)  # asynchronous

    # Trajectory blocks are fetched as soon as they are launched (each holds
    # [lanes, N] arrays); scoring blocks one behind.
    for idx, out in (_one_behind(launched()) if mode == "score" else launched()):
        m = len(idx)
        res = jax.tree.map(lambda a: np.asarray(a)[:m], out)
        if on_block is not None:
            on_block(m)
        yield idx, res


def _one_behind(launched):
    """The items of ``launched`` (asynchronously dispatched blocks), each handed out
    only once the next one has been launched: the host prepares block i+1 while the
    devices compute block i, and at most two blocks are in flight."""
    pending = None
    for item in launched:
        if pending is not None:
            yield pending
        pending = item
    if pending is not None:
        yield pending


def _empty_metrics(n: int) -> _metrics.ResponseMetrics:
    nan = np.full(n, np.nan)
    return _metrics.ResponseMetrics(
        finite=np.zeros(n, bool), iae=nan.copy(), overshoot_pct=nan.copy(),
        sse_pct=nan.copy(), settling_time=nan.copy(), settled=np.zeros(n, bool),
        crossings=np.zeros(n, np.int64), t63=nan.copy(), attenuation_ratio=nan.copy(),
        oscillation_period=nan.copy(), control_rms=nan.copy(), y_max=nan.copy(),
        y_min=nan.copy(), y_final=nan.copy())


def _rows_of(tup, rows):
    """The rows ``rows`` of every field of a tuple of arrays (PlantBatch, Gains, ...)."""
    return type(tup)(*(np.asarray(a)[rows] for a in tup))


def _scatter(dst: _metrics.ResponseMetrics, idx, src: _metrics.ResponseMetrics):
    for name in dst._fields:
        getattr(dst, name)[idx] = getattr(src, name)


def simulate_metrics(plants: PlantBatch, gains: Gains, config: EvalConfig = EvalConfig(),
                     *, on_block=None, lane_ids=None) -> _metrics.ResponseMetrics:
    """S1 metrics of every lane (NumPy in, NumPy out).

    Uses the scoring path unless ``config.features`` or ``config.sample_interval``
    ask for trajectory-based quantities; then trajectories are produced in blocks
    and reduced at once, so memory stays bounded by one block. ``lane_ids``: the
    measurement-noise stream of each lane (default: its index; see
    ``SimConfig.noise``).
    """
    plants = PlantBatch(*(np.asarray(a, np.float64) for a in plants))
    gains = Gains(*(np.asarray(a, np.float64) for a in gains))
    n = plants.k.shape[0]
    out = _empty_metrics(n)
    if n == 0:
        return out
    mode = _mode(config)
    for idx, res in _run_lanes(plants, gains, config, mode, on_block=on_block, lane_ids=lane_ids):
        if mode == "trajectory":
            m = _metrics.from_trajectory(res.y, res.u, res.e, res.finite, plants.theta[idx],
                                         config.sim, config.criteria, stride=config.stride)
        elif mode == "features":
            scores, y = res
            m = _metrics.finalize(scores.acc, scores.final, plants.theta[idx], config.sim,
                                  config.criteria)
            att, period = _metrics.peak_features(y, config.sim.dt, config.sim, config.criteria)
            m = m._replace(attenuation_ratio=att, oscillation_period=period)
        else:
            m = _metrics.finalize(res.acc, res.final, plants.theta[idx], config.sim,
                                  config.criteria)
        _scatter(out, idx, m)
    return out


def controller_iae(plants: PlantBatch, gains: Gains, config: EvalConfig = EvalConfig(),
                   *, lane_ids=None) -> np.ndarray:
    """IAE of each row's controller under ``config`` (NumPy in, NumPy out).

    The reference of R_iae (S28), which "compares the new response with the current
    controller": a candidate replacing these gains is scored against this IAE. Rows
    with the same process and gains (a GRPO group's shared controller) are simulated
    once; ``lane_ids``: see :func:`simulate_metrics` (with measurement noise, rows
    of other streams are simulated apart).
    """
    plants = PlantBatch(*(np.asarray(a, np.float64) for a in plants))
    gains = Gains(*(np.asarray(a, np.float64) for a in gains))
    n = plants.k.shape[0]
    if n == 0:
        return np.zeros(0)
    streams = _stream_ids(lane_ids, n)
    key = np.stack([*plants, *gains], axis=1)
    if config.sim.noise is not None:
        key = np.concatenate([key, streams[:, None].astype(np.float64)], axis=1)
    _, first, back = np.unique(key, axis=0, return_index=True, return_inverse=True)
    # IAE needs no peak features (it does need the config's sampling interval).
    m = simulate_metrics(_rows_of(plants, first), _rows_of(gains, first),
                         dataclasses.replace(config, features=False), lane_ids=streams[first])
    return np.asarray(m.iae)[back.reshape(-1)]


def simulate_trajectories_arrays(plants: PlantBatch, gains: Gains, config: EvalConfig = EvalConfig(),
                                 decimate: int = 1, lane_ids=None):
    """Sampled y, u, e [lanes, M] and finite [lanes] (NumPy), every ``decimate``-th sample
    (``lane_ids``: see :func:`simulate_metrics`)."""
    if decimate < 1:
        raise ValueError(f"decimate must be >= 1, got {decimate!r}")
    plants = PlantBatch(*(np.asarray(a, np.float64) for a in plants))
    gains = Gains(*(np.asarray(a, np.float64) for a in gains))
    n = plants.k.shape[0]
    m = len(range(0, config.sim.n_samples, decimate))
    y, u, e = (np.full((n, m), np.nan) for _ in range(3))
    finite = np.zeros(n, bool)
    for idx, res in _run_lanes(plants, gains, config, "trajectory", lane_ids=lane_ids):
        y[idx], u[idx], e[idx] = (np.asarray(a)[:, ::decimate] for a in (res.y, res.u, res.e))
        finite[idx] = res.finite
    time = np.arange(config.sim.n_samples)[::decimate] * config.sim.dt
    return time, y, u, e, finite


# --------------------------------------------------------------------------- stability


@functools.lru_cache(maxsize=None)
def _stability_fn(n_grid: int, n_bisect: int, n_dev: int):
    def fn(args):
        routh = _stability.routh_hurwitz_stable(*args)
        marg = _stability.margins(*args, n_grid=n_grid, n_bisect=n_bisect)
        return routh, marg
    return _lane_sharded(fn, n_dev)


def _launch_stability(plants: PlantBatch, gains: Gains, config: EvalConfig):
    """Dispatch the stability blocks (asynchronously): a list of (idx, device results).

    Every block is launched at once (its results are a few numbers per lane), so a
    caller can queue the simulation behind it and collect both afterwards: the
    devices then run one after the other with no host work in between.
    """
    n_dev = len(_devices(config))
    dtype = config.jnp_dtype
    buckets = config.buckets
    launched = []
    for idx in _blocks(np.arange(plants.k.shape[0]), buckets):
        block_dev, size = _block_shape(_bucket(len(idx), buckets), n_dev)
        args = tuple(np.asarray(a, np.float64).astype(dtype)
                     for a in (*_padded(plants, idx, size), *_padded(gains, idx, size)))
        launched.append((idx, _stability_fn(config.n_grid, config.n_bisect, block_dev)(args)))
    return launched


def _collect_stability(launched, n: int):
    """NumPy (routh, Margins) of n lanes from :func:`_launch_stability`'s blocks."""
    routh = np.zeros(n, bool)
    fields = {name: np.full(n, np.nan) for name in _stability.Margins._fields}
    fields["has_crossover"] = np.zeros(n, bool)
    for idx, (r, marg) in launched:
        routh[idx] = np.asarray(r)[: len(idx)]
        for name in marg._fields:
            fields[name][idx] = np.asarray(getattr(marg, name))[: len(idx)]
    return routh, _stability.Margins(**fields)


def stability_checks(plants: PlantBatch, gains: Gains, config: EvalConfig = EvalConfig()):
    """Routh verdict and exact-delay margins per lane, padded to the lane buckets and
    split over the local devices like the simulation blocks."""
    return _collect_stability(_launch_stability(plants, gains, config), plants.k.shape[0])


# --------------------------------------------------------------------------- evaluate


def _column(values, n: int, name: str, default):
    if values is None:
        return np.full(n, default, dtype=object)
    arr = np.asarray(values, dtype=object).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f"column {name!r} has {arr.shape[0]} values, expected {n}")
    return arr


def _as_bool(v) -> bool:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return False
    if isinstance(v, str):
        s = v.strip().lower()
        if s in ("", "0", "false", "no", "n", "f"):
            return False
        if s in ("1", "true", "yes", "y", "t"):
            return True
        raise ValueError(f"not a boolean: {v!r}")
    return bool(v)


def _has_text(v) -> bool:
    return isinstance(v, str)


def _empty_cells(name: str, values, n: int) -> np.ndarray:
    """Entries of column ``name`` that hold nothing: None or a blank string (the whole
    column when it is not given). Numbers, NaN included, are values."""
    if values is None:
        return np.ones(n, bool)
    if isinstance(values, np.ndarray) and values.dtype.kind in "fiub":
        return np.zeros(n, bool)
    arr = column_values(name, values, n)
    return np.array([v is None or (isinstance(v, str) and not v.strip()) for v in arr], bool)


def evaluate(system, k, t, tau1, tau2, theta, kp, ki, kd, prev_iae=None, completion=None,
             trajectories: bool = False, *, truncated=None, config: EvalConfig = EvalConfig(),
             errors: str = "raise", progress=None,
             scored_gains: bool = False, noise_stream=None, current=None) -> dict[str, np.ndarray]:
    """Simulate, check and score PID candidates given as columns; returns columns.

    Args:
      system: "fopdt" / "sopdt" per row. k: process gain. t: FOPDT time constant [s]
        (unused on SOPDT rows). tau1, tau2: SOPDT time constants [s] (unused on FOPDT
        rows). theta: dead time [s]. kp, ki [1/s], kd [s]: candidate gains (ideal
        parallel PID, S7); on rows with a completion, the current controller's
        gains (the reference of R_iae when prev_iae is not given).
      prev_iae: IAE of the controller being replaced (S28). NaN/None: the IAE of the
        row's current controller (``current``) is simulated (:func:`controller_iae`),
        or R_iae = 0 when that controller is the candidate itself or its gains are not
        all finite.
      completion: raw model text per row (None for rows scored from kp/ki/kd); it is
        parsed with :func:`jaxsim.parse_completion` and the parsed gains are scored.
      trajectories: also return "time" [N] and "y", "u", "e" [rows, N].
      truncated: per row, the completion hit the generation limit (R_fmt = 0).
      config: :class:`EvalConfig`.
      errors: "raise" (default) raises ValueError naming the first bad row and
        column; "mark" scores every good row and puts "invalid_input: ..." into the
        bad rows' failure_reason, with NaN results.
      progress: optional callable receiving the number of lanes finished per block.
      scored_gains: also return "scored_kp", "scored_ki", "scored_kd", the gains each
        row was simulated with (parsed from its completion, or its own kp/ki/kd; NaN
        where a completion did not parse), so a caller need not parse again.
      current: (kp, ki, kd) columns of the controller each row's candidate replaces,
        the reference of R_iae where prev_iae is not given. Default: kp/ki/kd on rows
        with a completion; on rows without one the candidate itself (R_iae = 0).
      noise_stream: with ``config.sim.noise``, the noise stream of each row
        (integers in [0, 2**32); default: the row's index), e.g. the row numbers of
        a file scored in parts.

    Returns:
      dict with the keys of OUTPUT_COLUMNS (plus "prev_iae", "completion",
      "truncated" when given, right after the inputs, and the scored gains last when
      asked for), NumPy arrays of length rows.
    """
    if errors not in ("raise", "mark"):
        raise ValueError(f"errors must be 'raise' or 'mark', got {errors!r}")
    system_col = np.asarray(system, dtype=object).reshape(-1)
    n = system_col.shape[0]
    streams = _stream_ids(noise_stream, n)
    plants, sopdt, row_errors = plants_from_columns(system_col, k, t, tau1, tau2, theta)
    gains = gains_from_columns(kp, ki, kd, n, row_errors)
    cur = None if current is None else Gains(*(
        _numbers(f"current_{name}", col, n, row_errors)
        for name, col in zip(("kp", "ki", "kd"), current)))
    prev = _numbers("prev_iae", prev_iae, n, row_errors)
    texts = _column(completion, n, "completion", None)
    trunc_raw = _column(truncated, n, "truncated", False)
    trunc = np.zeros(n, bool)
    for i, v in enumerate(trunc_raw):
        try:
            trunc[i] = _as_bool(v)
        except ValueError as exc:
            row_errors.append(RowError(i, "truncated", str(exc)))
    # An IAE is finite; NaN (or nothing) means "not given" (see the docstring).
    for i in np.flatnonzero(np.isinf(prev)):
        row_errors.append(RowError(int(i), "prev_iae",
                                   f"must be finite (leave it empty when unknown), got {prev[i]!r}"))
    # A row without a completion is scored from its gains, so an empty gain cell is a
    # missing input (a NaN gain is a candidate, and fails the sign rule).
    has_text = np.array([_has_text(v) for v in texts], bool)
    for name, values in (("kp", kp), ("ki", ki), ("kd", kd)):
        for i in np.flatnonzero(_empty_cells(name, values, n) & ~has_text):
            row_errors.append(RowError(int(i), name, "missing value (a row without a completion "
                                                     "is scored from kp, ki and kd)"))
    row_errors.sort(key=lambda e: e.row)
    if row_errors and errors == "raise":
        raise ValueError(str(row_errors[0]))
    bad = np.zeros(n, bool)
    for err in row_errors:
        bad[err.row] = True

    # Candidates: parsed completions replace kp/ki/kd on their rows.
    parsed = np.ones(n, bool)
    r_fmt = np.ones(n)  # a numeric triplet is canonical by construction
    cand = Gains(*(np.array(a, np.float64) for a in gains))
    for i in np.flatnonzero(has_text):
        p = _parsing.parse_completion(texts[i], truncated=bool(trunc[i]))
        parsed[i], r_fmt[i] = p.parsed, p.r_fmt
        cand.kp[i], cand.ki[i], cand.kd[i] = p.kp, p.ki, p.kd
    # Non-text completions (None/NaN) fall back to the numeric gains.

    good = ~bad
    # R_iae compares the candidate with the current controller (S28): without a
    # prev_iae, that controller's IAE is simulated here, unless it is the candidate
    # itself (bitwise; then R_iae = 0 exactly). By default a row with a completion
    # holds it in kp/ki/kd, and a row without one is its own current controller.
    if cur is None:
        cur, replaced = gains, has_text
    else:
        replaced = has_text | np.any(np.stack(cand).view(np.int64)
                                     != np.stack(cur).view(np.int64), axis=0)
    known = np.all(np.isfinite(np.stack(cur)), axis=0)
    need_prev = np.flatnonzero(good & replaced & np.isnan(prev) & known)
    if len(need_prev):
        prev = prev.copy()
        prev[need_prev] = controller_iae(_rows_of(plants, need_prev), _rows_of(cur, need_prev),
                                         config, lane_ids=streams[need_prev])
    sim_rows = np.flatnonzero(good & parsed)
    m = _empty_metrics(n)
    routh = np.zeros(n, bool)
    marg = _stability.Margins(*(np.full(n, np.nan) for _ in range(5)), np.zeros(n, bool))
    if len(sim_rows):
        # Stability first, asynchronously: the simulation blocks queue behind it and
        # the host prepares them meanwhile.
        stab = _launch_stability(_rows_of(plants, sim_rows), _rows_of(cand, sim_rows), config)
        _scatter(m, sim_rows, simulate_metrics(_rows_of(plants, sim_rows), _rows_of(cand, sim_rows),
                                               config, on_block=progress,
                                               lane_ids=streams[sim_rows]))
        r_sub, m_sub = _collect_stability(stab, len(sim_rows))
        routh[sim_rows] = r_sub
        for name in marg._fields:
            getattr(marg, name)[sim_rows] = getattr(m_sub, name)

    # Gain reference: rounded balanced IMC of each (valid) process.
    refs = [np.full(n, np.nan) for _ in range(3)]
    good_rows = np.flatnonzero(good)
    if len(good_rows):
        kinds = np.where(sopdt[good_rows], "sopdt", "fopdt")
        t_col = np.where(sopdt[good_rows], np.nan, plants.tau1[good_rows])
        ref = _tuning.imc_gains(kinds, plants.k[good_rows], t_col,
                                np.where(sopdt[good_rows], plants.tau1[good_rows], np.nan),
                                np.where(sopdt[good_rows], plants.tau2[good_rows], np.nan),
                                plants.theta[good_rows], style="balanced", round_sig=6)
        for r_arr, v in zip(refs, ref):
            r_arr[good_rows] = v
    tc = plants.tau1 + plants.tau2
    dtype = config.jnp_dtype
    f = lambda a: np.asarray(a, np.float64).astype(dtype)
    inputs = _reward.RewardInputs(
        parsed=np.asarray(parsed), r_fmt=f(r_fmt), kp=f(cand.kp), ki=f(cand.ki), kd=f(cand.kd),
        k=f(plants.k), tc=f(tc), theta=f(plants.theta), finite=np.asarray(m.finite),
        settled=np.asarray(m.settled), overshoot_pct=f(m.overshoot_pct), sse_pct=f(m.sse_pct),
        settling_time=f(m.settling_time), iae=f(m.iae), prev_iae=f(prev),
        routh_stable=np.asarray(routh), phase_margin_deg=f(marg.phase_margin_deg),
        kp_ref=f(refs[0]), ki_ref=f(refs[1]), kd_ref=f(refs[2]),
        sim_time=f(np.full(n, config.sim.sim_time)))
    rb = _bucketed(lambda x: _reward.score(x, config.criteria), inputs, n, config.buckets)
    reasons = np.array([_reward.FAILURE_REASONS[int(c)] for c in rb.failure_code], dtype=object)
    for err in row_errors:
        reasons[err.row] = f"invalid_input: column {err.column!r}: {err.message}"

    def nan_bad(a):
        a = np.asarray(a, np.float64).copy()
        a[bad] = np.nan
        return a

    out: dict[str, np.ndarray] = {
        "system": system_col, "k": _echo(k, n), "t": _echo(t, n), "tau1": _echo(tau1, n),
        "tau2": _echo(tau2, n), "theta": _echo(theta, n), "kp": _echo(kp, n),
        "ki": _echo(ki, n), "kd": _echo(kd, n),
    }
    if prev_iae is not None:
        out["prev_iae"] = _echo(prev_iae, n)
    if completion is not None:
        out["completion"] = texts
    if truncated is not None:
        out["truncated"] = trunc
    success = np.asarray(rb.success, bool) & good & parsed
    out.update({
        "finite": m.finite, "iae": m.iae, "overshoot_pct": m.overshoot_pct,
        "sse_pct": m.sse_pct, "settling_time": m.settling_time, "settled": m.settled,
        "success": success, "crossings": m.crossings, "t63": m.t63,
        "attenuation_ratio": m.attenuation_ratio, "oscillation_period": m.oscillation_period,
        "control_rms": m.control_rms, "routh_stable": routh,
        "phase_margin_deg": marg.phase_margin_deg, "crossover_rad_s": marg.crossover_rad_s,
        "gain_margin": marg.gain_margin, "delay_margin_s": marg.delay_margin_s,
        "reward": nan_bad(rb.reward), "r_stab": nan_bad(rb.r_stab), "r_perf": nan_bad(rb.r_perf),
        "r_iae": nan_bad(rb.r_iae), "r_gain": nan_bad(rb.r_gain), "r_fmt": nan_bad(rb.r_fmt),
        "q": nan_bad(rb.q), "failure_reason": reasons,
    })
    if scored_gains:
        out.update(scored_kp=cand.kp, scored_ki=cand.ki, scored_kd=cand.kd)
    if trajectories:
        m_samples = config.sim.n_samples
        out["time"] = np.arange(m_samples) * config.sim.dt
        for name in ("y", "u", "e"):
            out[name] = np.full((n, m_samples), np.nan)
        if len(sim_rows):
            _, y, u, e, _ = simulate_trajectories_arrays(
                _rows_of(plants, sim_rows), _rows_of(cand, sim_rows), config,
                lane_ids=streams[sim_rows])
            out["y"][sim_rows], out["u"][sim_rows], out["e"][sim_rows] = y, u, e
    return out


def _numbers(name: str, values, n: int, errors: list[RowError]) -> np.ndarray:
    if values is None:
        return np.full(n, np.nan)
    return _parse_numbers(name, column_values(name, values, n), n, errors)


def _bucketed(fn, tree, n: int, buckets: Sequence[int]):
    """Apply a jitted ``fn`` to a pytree of [n] arrays in lane-bucket-sized blocks."""
    # Pad and slice on the host: indexing device arrays would dispatch one gather
    # per leaf and block (several ms per call for a 16-lane request).
    leaves, treedef = jax.tree.flatten(tree)
    leaves = [np.asarray(leaf) for leaf in leaves]
    outs = []
    for idx in _blocks(np.arange(n), buckets):
        size = _bucket(len(idx), buckets)
        take = np.concatenate([idx, np.full(size - len(idx), idx[0])])
        res = fn(jax.tree.unflatten(treedef, [leaf[take] for leaf in leaves]))
        outs.append(jax.tree.map(lambda a: np.asarray(a)[: len(idx)], res))
    if not outs:
        res = fn(tree)
        return jax.tree.map(np.asarray, res)
    return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)


def _echo(values, n: int) -> np.ndarray:
    if values is None:
        return np.full(n, np.nan)
    arr = np.asarray(values).reshape(-1)
    if arr.dtype == object:
        try:
            return np.array([np.nan if v is None or (isinstance(v, str) and not v.strip())
                             else float(v) for v in arr])
        except (TypeError, ValueError):
            return arr
    return arr


def warmup(config: EvalConfig = EvalConfig()) -> None:
    """Compile every kernel ``evaluate`` can need under ``config`` (server start-up).

    With ``config.max_theta`` set the delay buffer is fixed, so afterwards no call
    with theta <= max_theta compiles again, whatever its batch size and delays. The
    simulation kernels are compiled ahead of time without being run; the (cheap)
    stability and reward kernels are run once per lane bucket on stand-in lanes.
    """
    if config.max_theta is None:
        raise ValueError("warmup needs EvalConfig.max_theta (it fixes the delay buffer)")
    dt = config.sim.dt
    max_lag = int(_sim.delay_lag(np.array([config.max_theta]), config.sim)[0])
    lags = sorted({c for c in config.chunk_classes if c <= max(max_lag, 1)})
    n_dev = len(_devices(config))
    mode = _mode(config)
    dtype = config.jnp_dtype
    sim_buckets = _mode_buckets(config, mode)
    for count in config.buckets:
        block_dev, size = _block_shape(count, n_dev)
        ones = np.ones(size)
        for lag in (lags if count in sim_buckets else ()):
            theta = np.full(size, min(config.max_theta, lag * dt))
            plants = PlantBatch(ones, ones * 10.0, ones * 5.0, theta)
            gains = Gains(ones, ones * 0.01, ones)
            (cfg, _), = _kernel_configs(_sim.delay_lag(theta, config.sim), config)
            _executable(cfg, block_dev, mode, _sim.lane_coeffs(plants, gains, config.sim, dtype))
        ones = np.ones(count)
        plants = PlantBatch(ones, ones * 10.0, ones * 5.0, np.full(count, min(config.max_theta, dt)))
        stability_checks(plants, Gains(ones, ones * 0.01, ones), config)
        f = lambda a: jnp.asarray(a, dtype)
        inputs = _reward.RewardInputs(
            parsed=jnp.ones(count, bool), r_fmt=f(ones), kp=f(ones), ki=f(ones * 0.01),
            kd=f(ones), k=f(ones), tc=f(ones * 15.0), theta=f(ones), finite=jnp.ones(count, bool),
            settled=jnp.ones(count, bool), overshoot_pct=f(ones), sse_pct=f(ones * 0.0),
            settling_time=f(ones * 10.0), iae=f(ones), prev_iae=f(ones), routh_stable=jnp.ones(count, bool),
            phase_margin_deg=f(ones * 60.0), kp_ref=f(ones), ki_ref=f(ones), kd_ref=f(ones),
            sim_time=f(ones * config.sim.sim_time))
        _bucketed(lambda x: _reward.score(x, config.criteria), inputs, count, config.buckets)


class TrajectoryResult(NamedTuple):
    """Sampled closed-loop signals of ``simulate_trajectories`` (NumPy)."""

    time: np.ndarray  # [M], s
    y: np.ndarray  # [rows, M], output
    u: np.ndarray  # [rows, M], control
    e: np.ndarray  # [rows, M], error r - y
    finite: np.ndarray  # [rows], bool


def simulate_trajectories(system, k, t, tau1, tau2, theta, kp, ki, kd, *,
                          config: SimConfig | EvalConfig = SimConfig(),
                          decimate: int = 1, noise_stream=None) -> TrajectoryResult:
    """Closed-loop step responses for columns (same inputs as :func:`evaluate`).

    Invalid rows raise ValueError naming the row and column. ``decimate`` keeps every
    k-th sample (the first and the step structure are unchanged). ``noise_stream``:
    see :func:`evaluate`.
    """
    cfg = config if isinstance(config, EvalConfig) else EvalConfig(sim=config)
    system_col = np.asarray(system, dtype=object).reshape(-1)
    n = system_col.shape[0]
    plants, _, errs = plants_from_columns(system_col, k, t, tau1, tau2, theta)
    gains = gains_from_columns(kp, ki, kd, n, errs)
    if errs:
        raise ValueError(str(sorted(errs, key=lambda e: e.row)[0]))
    return TrajectoryResult(*simulate_trajectories_arrays(plants, gains, cfg, decimate,
                                                          _stream_ids(noise_stream, n)))
