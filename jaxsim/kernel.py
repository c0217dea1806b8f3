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

What costs time on a CPU. ``python -m benchmark.perf.kernel_variants`` times this
kernel against variants of itself in one process (one 128-lane block on one core).
The chunk's steps are a loop that writes each sample once: unrolled, every fused
loop consuming the chain re-evaluates it (0.78x; ``KernelConfig.unroll`` keeps the
straight-line form for accelerators, where each fused loop is a kernel launch). The
loop writes over the previous chunk's sample arrays, carried in the scan state
(filling two new arrays per chunk is 2 % slower), and the chunks before the
steady-state tail run in a scan of their own without the tail sum (2 %). The
validity check and freeze of S2 cost 6-8 % in all; chunks of 16 and 32 are 0.96x
and 0.66x. A scan runs fast only when XLA compiles the whole loop into one function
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


class Accumulators(NamedTuple):
    """Running S1 statistics, updated once per chunk inside the scan."""

    abs_e: jax.Array  # [lanes], Σ|e|
    y_max: jax.Array  # [lanes]
    y_min: jax.Array  # [lanes]
    tail: jax.Array  # [lanes], Σ y over the last min(tail_samples, N) samples
    u_sq: jax.Array  # [lanes], Σ u²
    last_outside: jax.Array  # [lanes], int32 index of the last sample outside the band (-1: none)
    crossings: jax.Array  # [lanes], int32 significant setpoint crossings (S2 of S1)
    last_sign: jax.Array  # [lanes], sign of the last significant deviation (0: none yet)
    t63_index: jax.Array  # [lanes], int32 first k >= k_theta with y >= 0.632 r (-1: none)


class ChunkSamples(NamedTuple):
    """The samples of one chunk, [chunk, lanes] each (frozen values after invalidity)."""

    y: jax.Array
    e: jax.Array
    u: jax.Array


class ScoreOutput(NamedTuple):
    """Scan results of the scoring path (raw sums; see metrics.finalize)."""

    acc: Accumulators
    final: LoopState


def step(c: LaneCoeffs, x1, y, integral, y_prev, ud, sim: SimConfig):
    """One Euler step of plant and PID (S2, S7, S8) given the delayed control ``ud``.

    FOPDT lanes keep x1 == y; SOPDT lanes advance the first lag, then the second with
    the updated first-lag state. Returns (x1, y, integral, u). Pure and elementwise.
    """
    dtype = y.dtype
    r = jnp.asarray(sim.setpoint, dtype)
    x1 = x1 + c.a1 * (c.k * ud - x1)
    y_new = jnp.where(c.sopdt, y + c.a2 * (x1 - y), x1)
    e = r - y_new
    integral = integral + e * jnp.asarray(sim.dt, dtype)
    u = c.kp * e + c.ki * integral + c.kd_dt * (e - (r - y_prev))
    return x1, y_new, integral, u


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


def lane_coeffs(plants: PlantBatch, gains: Gains, sim: SimConfig, dtype) -> LaneCoeffs:
    """Host-side precomputation in float64 (reciprocals, lag, weights), then cast (NumPy)."""
    dt = sim.dt
    theta = np.asarray(plants.theta, np.float64)
    delay = theta / dt
    weights = delay_weights(delay)
    lag = np.ceil(delay)
    tau2 = np.asarray(plants.tau2, np.float64)
    sopdt = tau2 > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        a1 = dt / np.asarray(plants.tau1, np.float64)
        a2 = np.where(sopdt, dt / np.where(sopdt, tau2, 1.0), 0.0)
        kd_dt = np.asarray(gains.kd, np.float64) / dt
    # First sample k with k*dt >= θ, with the same float products as t_k = k dt.
    k_theta = np.where(np.isfinite(lag), lag, 0.0)
    k_theta = np.where((k_theta - 1) * dt >= theta, k_theta - 1, k_theta)
    k_theta = np.where(k_theta * dt >= theta, k_theta, k_theta + 1)
    # NumPy out: a (sharded) executable then copies each device's shard straight
    # from the host, instead of resharding arrays committed to the first device.
    f = lambda a: np.asarray(a, np.float64).astype(np.dtype(dtype))
    i32 = lambda a: np.where(np.isfinite(a), a, 0).astype(np.int32)
    return LaneCoeffs(
        k=f(plants.k), a1=f(a1), a2=f(a2), sopdt=np.asarray(sopdt),
        w0=f(weights.w0), w1=f(weights.w1), w_first=f(weights.w_first), lag=weights.lag,
        kp=f(gains.kp), ki=f(gains.ki), kd_dt=f(kd_dt), k_theta=i32(k_theta),
    )


def _checked_step(c: LaneCoeffs, x1, integral, alive, y_keep, u_keep, ud, sim: SimConfig):
    """One step of :func:`step` with the validity check and the freeze of S2."""
    # y_keep is y while the lane is valid; a dead lane's state is never read.
    x1, y, integral, u = step(c, x1, y_keep, integral, y_keep, ud, sim)
    # |y| <= bound is False for NaN; |u| < inf is False for NaN and ±inf.
    alive = alive & (jnp.abs(y) <= sim.y_bound) & (jnp.abs(u) < jnp.inf)
    return x1, integral, alive, jnp.where(alive, y, y_keep), jnp.where(alive, u, u_keep)


def chunk_step(c: LaneCoeffs, s: LoopState, ud, sim: SimConfig, unroll: bool = False,
               out: tuple | None = None):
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
    previous chunk's saves filling two fresh arrays on every chunk.
    """
    dtype = s.y.dtype
    r = jnp.asarray(sim.setpoint, dtype)
    if unroll:
        x1, integral, alive, y_keep, u_keep = s.x1, s.integral, s.alive, s.y, s.u
        ys, us = [], []
        for j in range(ud.shape[0]):
            x1, integral, alive, y_keep, u_keep = _checked_step(
                c, x1, integral, alive, y_keep, u_keep, ud[j], sim)
            ys.append(y_keep)
            us.append(u_keep)
        y_all, u_all = jnp.stack(ys), jnp.stack(us)
    else:
        def one(j, carry):
            *st, y_all, u_all = carry
            x1, integral, alive, y_keep, u_keep = _checked_step(c, *st, ud[j], sim)
            y_all = jax.lax.dynamic_update_index_in_dim(y_all, y_keep, j, 0)
            u_all = jax.lax.dynamic_update_index_in_dim(u_all, u_keep, j, 0)
            return x1, integral, alive, y_keep, u_keep, y_all, u_all

        # A loop, not unrolled code, on a CPU: every consumer of an unrolled chain
        # (the stacked samples, each S1 sum, the state) became its own fused loop
        # that re-evaluated the chain up to its step, about 36 step evaluations per
        # chunk of 8 for the stack alone. The loop writes each step's samples once;
        # with XLA:CPU compiling whole loops (jaxsim.host) it costs no dispatch.
        y_all, u_all = (jnp.zeros_like(ud), jnp.zeros_like(ud)) if out is None else out
        x1, integral, alive, y_keep, u_keep, y_all, u_all = jax.lax.fori_loop(
            0, ud.shape[0], one, (s.x1, s.integral, s.alive, s.y, s.u, y_all, u_all))
    samples = ChunkSamples(y_all, r - y_all, u_all)
    # The next chunk continues from the frozen y (the derivative term reads it).
    state = LoopState(x1=x1, y=y_keep, integral=integral, e=r - y_keep, u=u_keep, alive=alive)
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
    seen = a.last_sign.astype(jnp.int32)
    crossings = a.crossings
    for j in range(y.shape[0]):
        crossings = crossings + ((sign[j] != 0) & (seen != 0) & (sign[j] != seen)).astype(jnp.int32)
        seen = jnp.where(sign[j] != 0, sign[j], seen)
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
        crossings=crossings,
        last_sign=seen.astype(dtype),
        t63_index=jnp.where((a.t63_index < 0) & (first_reached < big), first_reached, a.t63_index),
    )


def _initial(c: LaneCoeffs, cfg: KernelConfig, dtype):
    """State after sample 0 (y = 0, e = r, u = Kp r), its accumulators and the buffer."""
    sim = cfg.sim
    lanes = c.k.shape
    zero = jnp.zeros(lanes, dtype)
    r = jnp.full(lanes, sim.setpoint, dtype)
    u0 = c.kp * r
    state = LoopState(zero, zero, zero, r, u0, jnp.ones(lanes, bool))
    acc = Accumulators(zero, jnp.full(lanes, -jnp.inf, dtype), jnp.full(lanes, jnp.inf, dtype),
                       zero, zero, jnp.full(lanes, -1, jnp.int32), jnp.zeros(lanes, jnp.int32),
                       zero, jnp.full(lanes, -1, jnp.int32))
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
    state, samples = chunk_step(c, state, ud, cfg.sim, unroll=cfg.unroll, out=out)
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
    # (carried in the scan state; 2 % faster than filling new arrays per chunk).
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
    # a scan of their own that skips the tail sum (2 % of the scoring path).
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
