"""The simulation kernel: the PID loop of S2 for a batch of lanes, one ``lax.scan`` over time.

The loop (S2, eq. S5-S8), for n = 1..N-1 with dt = sim_time / (N-1)::

    x      = (n-1) - θ/dt                  fractional index into the control history
    u_d[n] = 0                                           if x < 0
           = (1-f) u[floor x] + f u[min(floor x + 1, n-1)]  otherwise, f = x - floor x
    FOPDT:  y[n] = y[n-1] + dt/T (K u_d - y[n-1])
    SOPDT:  x1 += dt/τ1 (K u_d - x1);  x2 += dt/τ2 (x1 - x2);  y[n] = x2
    e[n] = r - y[n];  I += e[n] dt;  u[n] = Kp e[n] + Ki I + Kd (e[n] - e[n-1]) / dt

with e[0] = r, u[0] = Kp r. A lane is invalid from the first n at which y or u is
non-finite or |y| exceeds the bound; its samples are then frozen at step n-1.

Design. Write L = ceil(θ/dt) and f = L - θ/dt; for every n the
delayed input is u_d[n] = (1-f) u[n-1-L] + f u[n-L] (zero while n-1 < L). So the
delay is a constant integer lag plus a constant interpolation weight per lane, and
the delay line can store the interpolated controls v[i] = (1-f) u[i-1] + f u[i]
(v[i] = 0 for i <= 0) instead of the controls: then u_d[n] = v[n-L], one read per
step, and the zero before the history exists is the buffer's initial zeros. (The
same two products and sum, so the same rounding as interpolating at the read; a
lane with θ = 0 is stored as L = 1, f = 1, v[0] = u[0].) The scan advances
``chunk`` steps per iteration, with chunk <= L: every delayed sample a chunk needs
was written by an earlier chunk, so one gather reads them all and one contiguous
slice writes the chunk's v back into a ring buffer (the scan state;
``buffer_len`` > L, a multiple of ``chunk``). Inside the chunk a short loop runs
the steps with precomputed coefficients (dt/τ, Kd/dt) and checks validity at each
step; the S1 sums are then taken once per chunk over its samples. Lanes are
partitioned by chunk class and delay bucket by the caller (see ``evaluate``), so a
new delay rarely means a new compile.

The same chunk step serves every path: ``score_kernel`` accumulates the S1
quantities inside the scan (no [lanes, N] array), ``features_kernel`` also keeps y
(for the peak features), ``trajectory_kernel`` stacks y, u and e.

Beyond the paper's loop, three options of ``SimConfig`` enter :func:`step` and
nowhere else (None, the default, compiles exactly the paper's kernel):

* ``actuator``: the plant and the delay line receive clip(u, u_min, u_max), and the
  recorded u is the clipped one; the limits are per lane (``LaneCoeffs.u_lo``,
  ``u_hi``), scaled by r/K when relative. Anti-windup "clamp" is conditional integration:
  at a step where the unclipped u lies beyond a limit and the controller's error
  drives it further out, the integral keeps its previous value (u recomputed with
  it, then clipped).
* ``load``: a step load of ``size`` (per lane, ``LaneCoeffs.load``; times r/K when
  relative) added to the plant input of every Euler step n-1 -> n with
  t_{n-1} >= ``time``.
* ``noise``: the controller measures y_m[n] = y[n] + std w[n] (n = 0 included) and
  acts on e_m = r - y_m (proportional, integral and derivative terms); y, e = r - y
  and the metrics stay those of the process. w[n] of a lane is a function of
  (seed, lane id, n) only (:func:`noise_samples`, a counter-based generator), so it
  does not depend on the block, the padding or the chunk a lane runs in.

What costs time on a CPU. ``python -m benchmark.perf.kernel_variants`` times this
kernel against variants of itself in one process (one 128-lane block on one core).
The chunk's steps are a loop that writes each sample once: unrolled, every fused
loop consuming the chain re-evaluates it (0.76-0.79x; ``KernelConfig.unroll`` keeps the
straight-line form for accelerators, where each fused loop is a kernel launch). The
loop writes over the previous chunk's sample arrays, carried in the scan state
(filling two new arrays per chunk is 2-5 % slower), and the chunks before the
steady-state tail run in a scan of their own without the tail sum (0-2 %). The
validity check and freeze of S2 cost 6-10 % in all; chunks of 16 and 32 are 0.94-0.97x
and 0.65-0.68x. A scan runs fast only when XLA compiles the whole loop into one function
(``jaxsim.host`` lifts the size limit for that); otherwise each fused loop of the
body is dispatched on every iteration. Blocks of 128 lanes per core (buffers in L2)
are the best trade-off measured.

From one-off experiments outside the benchmark scripts (a sampling profile and
variants timed once, kept here as the record of what was tried): the chunk-step
loop, the window gather and the S1 sums take about a third of the time each. XLA:CPU
emits the gather as scalar loads (its target options ask LLVM for no vector gathers
on AVX-512 CPUs, and with the ISA capped at AVX2 LLVM scalarises them too), and each
step of the chunk loop as nine fused loops over the lanes. No faster or slower: a
lane-major buffer (one contiguous slice per lane instead of a gather), a skewed
buffer (per-lane scatter on write), a buffer tiled by 8 steps per lane, a flattened
buffer (its write turned scalar), pairs of samples per complex128 element (half the
gathered elements, but slower), a gather of whole 8-lane vectors (XLA:CPU emits it
as scalar loads too), sums kept per row of the chunk, indices and counts in floating
point, pairwise (tree) sums over the chunk (other rounding), validity judged once per
chunk after the loop (slower: the freeze is a chain over the chunk's steps), the
unrolled chunk with XLA:CPU's multi-output fusion (that option makes the looped
kernel about 3x slower), and the loop state as one stacked array (3-5x slower).
Nor (128 lanes, one core): the freeze applied per chunk without a chain (the loop
then runs five fused loops per step, plant and PID only; the first failing step
found by one reduction, the frozen sample by one gather: 0.90-0.95x), the plant in
closed form over the chunk (its output a sum of impulse-response terms of the
delayed inputs, since a chunk's inputs do not depend on its outputs: 0.55x), a
plant-only loop with the PID evaluated over the chunk afterwards (0.66-0.68x), the
S1 sums taken every 2-8 chunks instead of every chunk (0.57-0.93x), a partly
unrolled step loop (2 or 4 steps per iteration: 0.92-0.97x) and float masks
instead of booleans (no faster, or 0.77x). The machine code (XLA's object file,
disassembled) shows why: the step loop is fully vectorised, 51 instructions per step
and 8-lane vector, of which 24 load or store the loop state between the fused loops,
12 are arithmetic and 6 turn stored booleans into mask registers; fewer fused loops
move the same loads and stores into the chunk-level code.

The S1 sums other than Σ|e| cost 23-31 % of the kernel (dropping each in turn: the
crossing count 2-16 %, the extremes 4-10 %, t63 4-5 %, the last excursion 0-6 %). The
crossing count and the sign it compares with are one chain over the chunk's samples;
carried as one packed integer (``Accumulators.crossing_state``) the chain is
evaluated once instead of once per output (0.99-1.09x, median 1.04x). Neither faster: no validity
flag in the loop state (a failed step poisons x1 with NaN, so every later step fails
its check too: 0.81-0.82x), the crossings from running maxima of the last +/- sample
index instead of a chain (0.79-0.80x), the extremes and sums as row-by-row chains
(1.00x), all the chunk's reductions as one variadic reduce (0.95x), and y_keep/u_keep
read back from the chunk's sample rows instead of carried (0.98-1.00x). XLA's min/max
without NaN propagation (median 1.04x) is what ``evaluate`` compiles loops without an
actuator with (see ``evaluate.kernel_compiler_options``): there the only extremes are
those of finite samples, while an actuator's clip would turn a NaN control into a
limit that passes the validity check.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .config import Criteria, SimConfig
from .plants import Gains, PlantBatch

CHUNK_CLASSES = (1, 2, 4, 8)


@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """Static shape of one compiled kernel: part of the jit cache key."""

    sim: SimConfig
    criteria: Criteria
    chunk: int  # steps per scan iteration, <= max(L, 1) of every lane
    buffer_len: int  # ring buffer length, > max L, a power of two, multiple of chunk
    unroll: bool = False  # the chunk's steps as straight-line code instead of a loop

    def __post_init__(self) -> None:
        if self.chunk < 1 or self.buffer_len % self.chunk:
            raise ValueError(f"buffer_len {self.buffer_len} must be a multiple of chunk {self.chunk}")
        if self.buffer_len & (self.buffer_len - 1):
            raise ValueError(f"buffer_len {self.buffer_len} must be a power of two (see buffer_length)")


class LaneCoeffs(NamedTuple):
    """Per-lane constants of the step (precomputed on the host in float64)."""

    k: jax.Array  # [lanes], process gain
    a1: jax.Array  # [lanes], dt/τ1 (dt/T for FOPDT)
    a2: jax.Array  # [lanes], dt/τ2 (unused for FOPDT)
    sopdt: jax.Array  # [lanes], bool
    w0: jax.Array  # [lanes], 1 - f, weight of u[i-1] in v[i]
    w1: jax.Array  # [lanes], f, weight of u[i] in v[i]
    w_first: jax.Array  # [lanes], weight of u[0] in v[0]: 1 for θ = 0, 0 for θ > 0, NaN for no θ
    lag: jax.Array  # [lanes], int32 L = ceil(θ/dt), at least 1
    kp: jax.Array  # [lanes]
    ki: jax.Array  # [lanes], 1/s
    kd_dt: jax.Array  # [lanes], Kd/dt
    k_theta: jax.Array  # [lanes], int32: first sample index k with k dt >= θ
    lane_id: jax.Array | None = None  # [lanes], uint32 noise stream (only with SimConfig.noise)
    u_lo: jax.Array | None = None  # [lanes], actuator limits (only with SimConfig.actuator)
    u_hi: jax.Array | None = None
    load: jax.Array | None = None  # [lanes], load step size (only with SimConfig.load)


class LoopState(NamedTuple):
    """Plant and controller state after the last sample.

    y, e and u are frozen once the lane is invalid; x1 and the integral of an invalid
    lane are left as they come (nothing reads them again).
    """

    x1: jax.Array  # [lanes], first lag state (equals y for FOPDT)
    y: jax.Array  # [lanes], output
    integral: jax.Array  # [lanes], ∫e dt
    e: jax.Array  # [lanes], last error
    u: jax.Array  # [lanes], last control
    alive: jax.Array  # [lanes], bool: still valid
    ym: jax.Array | None = None  # [lanes], last measured output (only with SimConfig.noise)


class Accumulators(NamedTuple):
    """Running S1 statistics, updated once per chunk inside the scan."""

    abs_e: jax.Array  # [lanes], Σ|e|
    y_max: jax.Array  # [lanes]
    y_min: jax.Array  # [lanes]
    tail: jax.Array  # [lanes], Σ y over the last min(tail_samples, N) samples
    u_sq: jax.Array  # [lanes], Σ u²
    last_outside: jax.Array  # [lanes], int32 index of the last sample outside the band (-1: none)
    # [lanes], int32 4 * (significant setpoint crossings, S2 of S1) + (s + 1), s the
    # sign of the last significant deviation (0: none yet). One integer, because the
    # count and the sign it compares with are one chain over the chunk's samples: kept
    # apart, each became a fused loop that re-evaluated that chain (median 4 % slower).
    crossing_state: jax.Array
    t63_index: jax.Array  # [lanes], int32 first k >= k_theta with y >= 0.632 r (-1: none)

    @property
    def crossings(self):
        """[lanes], int32 significant setpoint crossings (S2 of S1)."""
        return self.crossing_state >> 2


class ChunkSamples(NamedTuple):
    """The samples of one chunk, [chunk, lanes] each (frozen values after invalidity)."""

    y: jax.Array
    e: jax.Array
    u: jax.Array


class ScoreOutput(NamedTuple):
    """Scan results of the scoring path (raw sums; see metrics.finalize)."""

    acc: Accumulators
    final: LoopState


def step(c: LaneCoeffs, x1, y, integral, ym_prev, ud, sim: SimConfig, load=None, noise=None):
    """One Euler step of plant and PID (S2, S7, S8) given the delayed control ``ud``.

    FOPDT lanes keep x1 == y; SOPDT lanes advance the first lag, then the second with
    the updated first-lag state. ``ym_prev``: the previous measured output (y itself
    without noise), for the derivative term. The options of ``sim`` beyond the
    paper's loop enter here only: ``load`` (the load disturbance of this step, added
    to the plant input), ``noise`` (std w[n], added to the output the controller
    measures) and ``sim.actuator`` (limits and anti-windup). Returns (x1, y,
    integral, u, ym), u the actuator's output. Pure and elementwise.
    """
    dtype = y.dtype
    r = jnp.asarray(sim.setpoint, dtype)
    u_in = ud if load is None else ud + load
    x1 = x1 + c.a1 * (c.k * u_in - x1)
    y_new = jnp.where(c.sopdt, y + c.a2 * (x1 - y), x1)
    ym = y_new if noise is None else y_new + noise
    e = r - ym
    i_new = integral + e * jnp.asarray(sim.dt, dtype)
    pid = lambda i: c.kp * e + c.ki * i + c.kd_dt * (e - (r - ym_prev))
    u = pid(i_new)
    act = sim.actuator
    if act is not None:
        if act.anti_windup == "clamp":
            # Conditional integration: hold the integral while the unclipped control
            # is beyond a limit and the error pushes it further out (Ki >= 0).
            winding = ((u > c.u_hi) & (e > 0)) | ((u < c.u_lo) & (e < 0))
            i_new = jnp.where(winding, integral, i_new)
            u = pid(i_new)
        u = jnp.clip(u, c.u_lo, c.u_hi)
    return x1, y_new, i_new, u, ym


def _mix32(x):
    """A 32-bit avalanche mix (the MurmurHash3 finalizer): every output bit depends on
    every input bit. uint32 in, uint32 out; products wrap modulo 2**32."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * jnp.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


def noise_samples(lane_id, n, noise, dtype):
    """std w[n] for lanes ``lane_id`` [lanes] at samples ``n`` [m]: [m, lanes].

    w is standard normal and a function of (noise.seed, lane, n) only: a counter-based
    generator (seed, lane and sample index hashed into one 32-bit uniform u, then
    w = sqrt(2) erfinv(2u - 1) on 2**23 levels of u), so any lane's noise can be
    generated anywhere without carrying a state; |w| < 5.5. Public so that tests and
    studies can reproduce the noise a kernel saw.
    """
    u32 = lambda v: jnp.asarray(v, jnp.uint32)
    lane = u32(lane_id)[None, :]
    k = u32(n)[:, None]
    seed = _mix32(u32(noise.seed) ^ u32(0x5BD1E995))
    h = _mix32(_mix32(_mix32(seed ^ (lane * u32(0x9E3779B9))) ^ (k * u32(0x85EBCA77))))
    return jnp.asarray(noise.std, dtype) * gaussian_from_bits(h).astype(dtype)


def gaussian_from_bits(h):
    """Standard normal values from uniform uint32 ``h``: the top 23 bits as
    u = (k + 1/2) / 2**23, then sqrt(2) erfinv(2u - 1), in float32.

    float32 whatever the simulation's dtype: the noise needs no more digits, and
    float32 erfinv costs a fraction of float64's (in a one-off comparison the kernel
    with noise ran 2.6x faster than with float64 erfinv, and 2.9x faster than with
    ``jax.random``'s threefry keys). u is exact in float32 and 2u - 1 lies in
    [-1 + 2**-23, 1 - 2**-23], so every value is finite (|w| < 5.5).
    """
    k = jnp.right_shift(jnp.asarray(h, jnp.uint32), jnp.uint32(9)).astype(jnp.float32)
    return math.sqrt(2.0) * jax.lax.erf_inv((k + 0.5) * (2.0 ** -22) - 1.0)


def first_sample_index(t, dt, xp=np):
    """The first sample index k with k dt >= t, using the same float product as
    t_k = k dt (a non-finite t gives 1), as floats; NumPy or ``jax.numpy`` as ``xp``."""
    k = xp.ceil(t / dt)
    k = xp.where(xp.isfinite(k), k, 0.0)
    k = xp.where((k - 1) * dt >= t, k - 1, k)
    return xp.where(k * dt >= t, k, k + 1)


def load_at(n, c: LaneCoeffs, sim: SimConfig):
    """The load disturbance entering the Euler step to sample ``n`` (None without one):
    each lane's ``c.load`` once the step starts at t_{n-1} >= time."""
    if sim.load is None:
        return None
    # The first n with t_{n-1} >= time.
    first = int(first_sample_index(sim.load.time, sim.dt)) + 1
    return jnp.where(n >= first, c.load, jnp.zeros_like(c.load))


class OptionValues(NamedTuple):
    """Per-lane values of the loop options (None where the option is off)."""

    u_lo: object
    u_hi: object
    load: object


def option_values(k, sim: SimConfig, xp=np) -> OptionValues:
    """Actuator limits and load size per lane from the process gains ``k``: the
    options' values, times r/K where they are relative (NumPy or ``jax.numpy``)."""
    act, load = sim.actuator, sim.load
    scale = lambda relative: sim.setpoint / k if relative else xp.ones_like(k)
    lo = hi = size = None
    if act is not None:
        lo, hi = act.u_min * scale(act.relative), act.u_max * scale(act.relative)
    if load is not None:
        size = load.size * scale(load.relative)
    return OptionValues(lo, hi, size)


class DelayWeights(NamedTuple):
    """How the delay line encodes a dead time (see the module docstring)."""

    lag: object  # int32 L = ceil(θ/dt), at least 1 (0 for a non-finite θ becomes 1)
    w0: object  # 1 - f, weight of u[i-1] in v[i]
    w1: object  # f, weight of u[i] in v[i]
    w_first: object  # weight of u[0] in v[0]: 1 for θ = 0, 0 for θ > 0, NaN for no θ


def delay_weights(delay, xp=np) -> DelayWeights:
    """The delay-line encoding of ``delay`` = θ/dt, with NumPy or ``jax.numpy`` as ``xp``
    (so the batched host precomputation and the traceable one-lane path share it)."""
    lag = xp.ceil(delay)
    frac = lag - delay  # weight of u[n-L]; 0 for an integer delay
    # No delay: u_d[n] = u[n-1], stored as L = 1, f = 1 (v[i] = u[i], v[0] = u[0]).
    # A non-finite θ keeps NaN weights (the lane is invalid from its first step).
    w_first = xp.where(xp.isfinite(delay) & (delay > 0), 0.0, frac)
    w_first = xp.where(delay == 0, 1.0, w_first)
    frac = xp.where(delay == 0, 1.0, frac)
    stored = xp.maximum(xp.where(xp.isfinite(lag), lag, 0), 1).astype(xp.int32)
    return DelayWeights(stored, 1.0 - frac, frac, w_first)


def lane_coeffs(plants: PlantBatch, gains: Gains, sim: SimConfig, dtype,
                lane_ids=None) -> LaneCoeffs:
    """Host-side precomputation in float64 (reciprocals, lag, weights), then cast (NumPy).

    ``lane_ids``: each lane's measurement-noise stream (default 0, 1, 2, ...); used
    only with ``sim.noise``.
    """
    dt = sim.dt
    theta = np.asarray(plants.theta, np.float64)
    delay = theta / dt
    weights = delay_weights(delay)
    tau2 = np.asarray(plants.tau2, np.float64)
    sopdt = tau2 > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        a1 = dt / np.asarray(plants.tau1, np.float64)
        a2 = np.where(sopdt, dt / np.where(sopdt, tau2, 1.0), 0.0)
        kd_dt = np.asarray(gains.kd, np.float64) / dt
    k_theta = first_sample_index(theta, dt)
    # NumPy out: a (sharded) executable then copies each device's shard straight
    # from the host, instead of resharding arrays committed to the first device.
    f = lambda a: np.asarray(a, np.float64).astype(np.dtype(dtype))
    i32 = lambda a: np.where(np.isfinite(a), a, 0).astype(np.int32)
    with np.errstate(divide="ignore", invalid="ignore"):
        opt = option_values(np.asarray(plants.k, np.float64), sim)
    opt = OptionValues(*(None if v is None else f(v) for v in opt))
    return LaneCoeffs(
        k=f(plants.k), a1=f(a1), a2=f(a2), sopdt=np.asarray(sopdt),
        w0=f(weights.w0), w1=f(weights.w1), w_first=f(weights.w_first), lag=weights.lag,
        kp=f(gains.kp), ki=f(gains.ki), kd_dt=f(kd_dt), k_theta=i32(k_theta),
        lane_id=None if sim.noise is None else _lane_ids(lane_ids, theta.shape[0]),
        u_lo=opt.u_lo, u_hi=opt.u_hi, load=opt.load,
    )


def _lane_ids(lane_ids, lanes: int) -> np.ndarray:
    """The noise streams as uint32 (``evaluate`` checks the user's ``noise_stream``)."""
    ids = np.arange(lanes) if lane_ids is None else np.asarray(lane_ids)
    if ids.shape != (lanes,):
        raise ValueError(f"lane_ids must have one entry per lane ({lanes}), got shape {ids.shape}")
    return ids.astype(np.uint32)


def _checked_step(c: LaneCoeffs, x1, integral, alive, y_keep, u_keep, ud, sim: SimConfig,
                  load=None, noise=None, ym=None):
    """One step of :func:`step` with the validity check and the freeze of S2.

    ``ym``: the previous measured output, carried only with measurement noise
    (without it the measured output is y_keep). Returns (x1, integral, alive,
    y_keep, u_keep, ym).
    """
    # y_keep is y while the lane is valid; a dead lane's state is never read.
    x1, y, integral, u, ym = step(c, x1, y_keep, integral, y_keep if ym is None else ym, ud, sim,
                                  load, noise)
    # |y| <= bound is False for NaN; |u| < inf is False for NaN and ±inf.
    alive = alive & (jnp.abs(y) <= sim.y_bound) & (jnp.abs(u) < jnp.inf)
    return (x1, integral, alive, jnp.where(alive, y, y_keep), jnp.where(alive, u, u_keep),
            None if noise is None else ym)


def chunk_step(c: LaneCoeffs, s: LoopState, ud, sim: SimConfig, unroll: bool = False,
               out: tuple | None = None, n0=None):
    """Advance the loop over one chunk given its delayed inputs ``ud`` [length, lanes].

    The steps run over a small state (x1, y, ∫e). Each step checks validity and
    writes its samples into the chunk's [length, lanes] arrays: a lane whose y or u
    first fails at step j keeps the samples of step j-1 from then on (those from
    before the chunk if it failed at its first step, or earlier). The plant and PID
    state of a dead lane run on unchecked: nothing reads them but its own frozen
    samples. Returns the new state and the chunk's samples (the one step function of
    both the scoring and the trajectory path).

    ``unroll`` writes the steps as straight-line code rather than a loop: the same
    operations in the same order. On a CPU the loop is faster (see below); on a GPU
    the loop's every step is several kernel launches, while the unrolled chain fuses
    into a few kernels per chunk. ``out``: arrays (y, u) [length, lanes] the loop
    writes the samples into, whatever they hold (default: new zeros); passing the
    previous chunk's saves filling two fresh arrays on every chunk. ``n0``: the
    sample index of the chunk's first step (needed by a load disturbance or
    measurement noise only).
    """
    dtype = s.y.dtype
    r = jnp.asarray(sim.setpoint, dtype)
    length = ud.shape[0]
    # Beyond the paper's loop: this chunk's noise, drawn at once, and each step's load.
    noise = (None if sim.noise is None else
             noise_samples(c.lane_id, n0 + jnp.arange(length, dtype=jnp.int32), sim.noise, dtype))
    load = (lambda j: None) if sim.load is None else (lambda j: load_at(n0 + j, c, sim))
    noise_at = lambda j: None if noise is None else noise[j]
    if unroll:
        x1, integral, alive, y_keep, u_keep, ym = s.x1, s.integral, s.alive, s.y, s.u, s.ym
        ys, us = [], []
        for j in range(length):
            x1, integral, alive, y_keep, u_keep, ym = _checked_step(
                c, x1, integral, alive, y_keep, u_keep, ud[j], sim, load(j), noise_at(j), ym)
            ys.append(y_keep)
            us.append(u_keep)
        y_all, u_all = jnp.stack(ys), jnp.stack(us)
    else:
        def one(j, carry):
            *st, ym, y_all, u_all = carry
            x1, integral, alive, y_keep, u_keep, ym = _checked_step(
                c, *st, ud[j], sim, load(j), noise_at(j), ym)
            y_all = jax.lax.dynamic_update_index_in_dim(y_all, y_keep, j, 0)
            u_all = jax.lax.dynamic_update_index_in_dim(u_all, u_keep, j, 0)
            return x1, integral, alive, y_keep, u_keep, ym, y_all, u_all

        # A loop, not unrolled code, on a CPU: every consumer of an unrolled chain
        # (the stacked samples, each S1 sum, the state) became its own fused loop
        # that re-evaluated the chain up to its step, about 36 step evaluations per
        # chunk of 8 for the stack alone. The loop writes each step's samples once;
        # with XLA:CPU compiling whole loops (jaxsim.host) it costs no dispatch.
        y_all, u_all = (jnp.zeros_like(ud), jnp.zeros_like(ud)) if out is None else out
        x1, integral, alive, y_keep, u_keep, ym, y_all, u_all = jax.lax.fori_loop(
            0, length, one, (s.x1, s.integral, s.alive, s.y, s.u, s.ym, y_all, u_all))
    samples = ChunkSamples(y_all, r - y_all, u_all)
    # The next chunk continues from the frozen y (the derivative term reads it).
    state = LoopState(x1=x1, y=y_keep, integral=integral, e=r - y_keep, u=u_keep, alive=alive,
                      ym=ym)
    return state, samples


def _accumulate(a: Accumulators, smp: ChunkSamples, n, c: LaneCoeffs, cfg: KernelConfig,
                with_tail_sum: bool = True) -> Accumulators:
    """Fold one chunk of samples (sample indices ``n`` [length, 1]) into the S1 sums.

    ``with_tail_sum`` False: the chunk is known to lie before the steady-state tail
    (static), so the tail sum is left alone.
    """
    sim, crit = cfg.sim, cfg.criteria
    y, e, u = smp
    dtype = y.dtype
    r = jnp.asarray(sim.setpoint, dtype)
    dev = y - r
    outside = jnp.abs(dev) > crit.band * sim.setpoint_scale
    sign = jnp.where(outside, jnp.where(dev > 0, 1, -1), 0).astype(jnp.int32)
    state = a.crossing_state
    for j in range(y.shape[0]):
        seen = (state & 3) - 1
        crossed = ((seen != 0) & (sign[j] != seen)).astype(jnp.int32)
        state = jnp.where(sign[j] != 0, ((state >> 2) + crossed) * 4 + (sign[j] + 1), state)
    in_tail = n >= sim.n_samples - min(crit.tail_samples, sim.n_samples)
    reached = (n >= c.k_theta) & (y >= crit.t63_level * sim.setpoint)
    big = jnp.iinfo(jnp.int32).max
    first_reached = jnp.min(jnp.where(reached, n, big), axis=0)
    return Accumulators(
        abs_e=a.abs_e + jnp.sum(jnp.abs(e), axis=0),
        y_max=jnp.maximum(a.y_max, jnp.max(y, axis=0)),
        y_min=jnp.minimum(a.y_min, jnp.min(y, axis=0)),
        tail=(a.tail + jnp.sum(jnp.where(in_tail, y, jnp.zeros_like(y)), axis=0)
              if with_tail_sum else a.tail),
        u_sq=a.u_sq + jnp.sum(u * u, axis=0),
        last_outside=jnp.maximum(a.last_outside, jnp.max(jnp.where(outside, n, -1), axis=0)),
        crossing_state=state,
        t63_index=jnp.where((a.t63_index < 0) & (first_reached < big), first_reached, a.t63_index),
    )


def _initial(c: LaneCoeffs, cfg: KernelConfig, dtype):
    """State after sample 0 (y = 0, e = r, u = Kp r), its accumulators and the buffer.

    With measurement noise the controller's first error is r - std w[0]; with an
    actuator u[0] is clipped.
    """
    sim = cfg.sim
    lanes = c.k.shape
    zero = jnp.zeros(lanes, dtype)
    r = jnp.full(lanes, sim.setpoint, dtype)
    ym0 = None
    if sim.noise is None:
        u0 = c.kp * r
    else:
        ym0 = noise_samples(c.lane_id, jnp.zeros(1, jnp.int32), sim.noise, dtype)[0]
        u0 = c.kp * (r - ym0)
    if sim.actuator is not None:
        u0 = jnp.clip(u0, c.u_lo, c.u_hi)
    state = LoopState(zero, zero, zero, r, u0, jnp.ones(lanes, bool), ym0)
    acc = Accumulators(zero, jnp.full(lanes, -jnp.inf, dtype), jnp.full(lanes, jnp.inf, dtype),
                       zero, zero, jnp.full(lanes, -1, jnp.int32),
                       jnp.ones(lanes, jnp.int32),  # no crossing, no significant sign yet
                       jnp.full(lanes, -1, jnp.int32))
    acc = _accumulate(acc, ChunkSamples(zero[None], r[None], u0[None]),
                      jnp.zeros((1, 1), jnp.int32), c, cfg)
    return state, acc, delay_buffer(c.w_first * u0, cfg)


# The delay line: a ring buffer of the interpolated controls, time-major. v[i] lives
# in row (i - 1) mod B, so a chunk (starting at n0 = 1 + m*chunk) writes its v as one
# aligned block of whole rows, and one gather reads a chunk's delayed window
# v[n0-L .. n0-L+chunk-1]. (A lane-major buffer, where each window is one
# contiguous slice per lane, measured slower in the kernel.)

def delay_buffer(v0, cfg: KernelConfig):
    """The buffer holding v[0] = ``v0`` [lanes] (zeros elsewhere): [buffer_len, lanes]."""
    return jnp.zeros((cfg.buffer_len,) + v0.shape, v0.dtype).at[cfg.buffer_len - 1].set(v0)


def interpolated_controls(c: LaneCoeffs, u_before, u):
    """v[i] = (1-f) u[i-1] + f u[i] for the chunk's controls ``u`` [length, lanes];
    ``u_before`` [lanes] is the control before the chunk's first."""
    u_prev = jnp.concatenate([u_before[None], u[:-1]], axis=0)
    return c.w0 * u_prev + c.w1 * u


def write_controls(buf, v, n0, cfg: KernelConfig):
    """Store v [length, lanes], the interpolated controls of samples n0 .. n0+length-1."""
    return jax.lax.dynamic_update_slice_in_dim(buf, v, jnp.mod(n0 - 1, cfg.buffer_len), axis=0)


def read_delayed(buf, n0, c: LaneCoeffs, width: int, cfg: KernelConfig):
    """u_d[n0+j] = v[n0-L+j] for j = 0..width-1, per lane: [width, lanes] in one gather."""
    rows = (n0 - 1 - c.lag)[None, :] + jnp.arange(width, dtype=jnp.int32)[:, None]
    # buffer_len is a power of two, so the mask is the modulo (negative rows too) and
    # every row is in bounds: the gather needs no bounds handling (a few % faster).
    # Rows of v[i <= 0] other than v[0] are never written: they hold the zeros of S2.
    rows = jnp.bitwise_and(rows, cfg.buffer_len - 1)
    return jnp.take_along_axis(buf, rows, axis=0, mode="promise_in_bounds")


def _advance(c, state, acc, buf, ud, n0, length: int, cfg: KernelConfig, out=None,
             with_tail_sum: bool = True):
    """Step one chunk from its delayed inputs ``ud``, fold metrics, write v back.

    The inputs of the *next* chunk are read here, after the write, and carried in the
    scan state: the in-place buffer update then precedes every read of the buffer,
    which keeps XLA from copying the buffer each iteration. ``out``: see chunk_step;
    ``with_tail_sum``: see _accumulate.
    """
    ud = ud[:length]
    n = n0 + jnp.arange(length, dtype=jnp.int32)[:, None]
    u_before = state.u
    state, samples = chunk_step(c, state, ud, cfg.sim, unroll=cfg.unroll, out=out, n0=n0)
    if acc is not None:
        acc = _accumulate(acc, samples, n, c, cfg, with_tail_sum)
    buf = write_controls(buf, interpolated_controls(c, u_before, samples.u), n0, cfg)
    next_ud = read_delayed(buf, n0 + length, c, cfg.chunk, cfg)
    return state, acc, buf, next_ud, samples


def _scan(c: LaneCoeffs, cfg: KernelConfig, dtype, record: bool, accumulate: bool):
    state, acc, buf = _initial(c, cfg, dtype)
    if not accumulate:
        acc = None
    ud = read_delayed(buf, jnp.int32(1), c, cfg.chunk, cfg)
    n_steps = cfg.sim.n_samples - 1
    n_chunks, rem = divmod(n_steps, cfg.chunk)

    # The looped chunk step writes each chunk's samples over the previous chunk's
    # (carried in the scan state; 2-5 % faster than filling new arrays per chunk).
    reuse = not cfg.unroll

    def body(with_tail_sum, carry, _):
        state, acc, buf, ud, n0, out = carry
        state, acc, buf, ud, samples = _advance(c, state, acc, buf, ud, n0, cfg.chunk, cfg, out,
                                                with_tail_sum)
        out = (samples.y, samples.u) if reuse else None
        return (state, acc, buf, ud, n0 + cfg.chunk, out), (samples if record else None)

    out = (jnp.zeros_like(ud), jnp.zeros_like(ud)) if reuse else None
    carry = (state, acc, buf, ud, jnp.int32(1), out)
    # Scoring: the chunks before the steady-state tail (all but the last few) run in
    # a scan of their own that skips the tail sum (0-2 % of the scoring path).
    before_tail = 0
    if accumulate and not record:
        tail_start = cfg.sim.n_samples - min(cfg.criteria.tail_samples, cfg.sim.n_samples)
        before_tail = min(max(0, -(-tail_start // cfg.chunk) - 1), n_chunks)
        if before_tail:
            carry, _ = jax.lax.scan(functools.partial(body, False), carry, None,
                                    length=before_tail)
    carry, outs = jax.lax.scan(functools.partial(body, True), carry, None,
                               length=n_chunks - before_tail)
    state, acc, buf, ud, _, out = carry
    tail = None
    if rem:
        n0 = jnp.int32(1 + n_chunks * cfg.chunk)
        out = tuple(a[:rem] for a in out) if reuse else None
        state, acc, buf, _, tail = _advance(c, state, acc, buf, ud, n0, rem, cfg, out)
    return state, acc, outs, tail


@functools.partial(jax.jit, static_argnames=("cfg",))
def score_kernel(c: LaneCoeffs, cfg: KernelConfig) -> ScoreOutput:
    """Scoring path: S1 sums accumulated in the scan; memory per lane = buffer + O(1)."""
    state, acc, _, _ = _scan(c, cfg, c.k.dtype, record=False, accumulate=True)
    return ScoreOutput(acc, state)


class Trajectory(NamedTuple):
    """Sampled closed-loop signals, [lanes, N] each."""

    y: jax.Array
    u: jax.Array
    e: jax.Array
    finite: jax.Array  # [lanes], bool


def _assemble(first, chunks, tail):
    """Sample 0, the scan's [n_chunks, chunk, lanes] samples and the tail -> [lanes, N]."""
    parts = [first[None]]
    if chunks is not None and chunks.shape[0]:
        parts.append(chunks.reshape((-1,) + chunks.shape[2:]))
    if tail is not None:
        parts.append(tail)
    return jnp.concatenate(parts, axis=0).T


@functools.partial(jax.jit, static_argnames=("cfg",))
def trajectory_kernel(c: LaneCoeffs, cfg: KernelConfig) -> Trajectory:
    """Trajectory path: y, u, e at every sample (same chunk step as scoring)."""
    dtype = c.k.dtype
    state0, _, _ = _initial(c, cfg, dtype)
    state, _, outs, tail = _scan(c, cfg, dtype, record=True, accumulate=False)
    field = lambda name: (getattr(outs, name) if outs is not None else None,
                          getattr(tail, name) if tail is not None else None)
    return Trajectory(_assemble(state0.y, *field("y")), _assemble(state0.u, *field("u")),
                      _assemble(state0.e, *field("e")), state.alive)


@functools.partial(jax.jit, static_argnames=("cfg",))
def features_kernel(c: LaneCoeffs, cfg: KernelConfig):
    """Scoring sums plus the output y [lanes, N], for the peak features of S1."""
    dtype = c.k.dtype
    state0, _, _ = _initial(c, cfg, dtype)
    state, acc, outs, tail = _scan(c, cfg, dtype, record=True, accumulate=True)
    y = _assemble(state0.y, outs.y if outs is not None else None,
                  tail.y if tail is not None else None)
    return ScoreOutput(acc, state), y


KERNELS = {"score": score_kernel, "features": features_kernel, "trajectory": trajectory_kernel}


def checked_chunk_classes(classes, name: str = "chunk_classes") -> tuple[int, ...]:
    """``classes`` as a sorted tuple, after checking they are powers of two starting at 1
    (a chunk must divide the power-of-two ring buffer, and every lane fits chunk 1)."""
    out = tuple(sorted(int(c) for c in classes))
    if not out or out[0] != 1 or any(c & (c - 1) for c in out):
        raise ValueError(f"{name} must be powers of two starting at 1, got {tuple(classes)!r}")
    return out


def chunk_class(lag: np.ndarray, classes: tuple[int, ...] = CHUNK_CLASSES) -> np.ndarray:
    """Largest chunk of ``classes`` (ascending, starting at 1) not exceeding max(L, 1),
    per lane."""
    lag = np.maximum(np.asarray(lag), 1)
    out = np.full(lag.shape, classes[0])
    for c in classes:
        out = np.where(lag >= c, c, out)
    return out


def buffer_length(max_lag: int, chunk: int) -> int:
    """Ring buffer length for lags <= max_lag: a power of two >= max_lag + 1, >= 2 chunks."""
    need = max(int(max_lag) + 1, 2 * chunk, 32)
    return 1 << math.ceil(math.log2(need))


def delay_lag(theta: np.ndarray, sim: SimConfig) -> np.ndarray:
    """L = ceil(θ/dt) as integers (0 for non-finite θ)."""
    lag = np.ceil(np.asarray(theta, np.float64) / sim.dt)
    return np.where(np.isfinite(lag), lag, 0).astype(np.int64)
