"""Simulator throughput: ``python -m benchmark.perf.simulate [--quick] [--out FILE.md]``.

Measures closed-loop step responses (trajectories) per second of ``jaxsim`` on
random paper-range processes, and compares them, in the same run, with two
baselines that follow S2 to the letter:

* a numba-compiled per-trajectory loop (``benchmark/perf/numba_loop.py``) run on
  ``--numba-procs`` worker processes over lane chunks, and
* a hand-written per-step ``lax.scan`` (one step per iteration, no chunking).

Workloads (rows of the table):

* ``score``: ``jaxsim.simulate_metrics`` with ``EvalConfig(features=False)``, the
  scoring path (S1 sums accumulated inside the scan);
* ``traj``: the same with ``features=True`` (trajectories materialised, then
  peak features; large memory, so only up to ``--traj-max-lanes``);
* ``reward``: the full ``jaxsim.evaluate`` with ``features=False``: simulation,
  metrics, Routh test, exact-delay phase margin and the gated reward;
* ``scan``: the per-step ``lax.scan`` baseline; ``numba``: the numba baseline;
* ``delay``: the scoring kernel's delay line alone (its window gather and block
  write, same blocks and sharding, no plant, PID or metrics): an upper bound for
  any kernel of this design on the machine.

Processes: FOPDT K in [0.2, 0.9], T in [100, 600] s; SOPDT K in [0.1, 3], slow lag
in [10, 100] s, fast/slow ratio in [0.1, 1]; theta in [1, 200] s; gains are the
balanced IMC gains times independent log-uniform factors in [0.5, 2].

Every timed call ends in NumPy arrays (so the device work is complete). For each
row the first call is timed apart (it compiles when it is the first call of a lane
bucket); "steady" is the min over the following repeats, "mean" their mean (first
excluded), and compile = first - steady min. 65,536-lane rows run in a fresh
subprocess each, which reports its peak RSS (VmHWM; ``ru_maxrss`` off Linux). Speed is printed,
never asserted.
"""

from __future__ import annotations

import os

os.environ["JAX_ENABLE_X64"] = "1"  # before jax is imported anywhere

import argparse
import dataclasses
import functools
import itertools
import json
import math
import platform
import resource
import statistics
import subprocess
import sys
import time

import numpy as np

LANES = (1, 16, 256, 4096, 65536)
QUICK_LANES = (1, 16, 256, 4096)
BIG = 65536
SYSTEMS = ("fopdt", "sopdt")
MAX_THETA = 200.0  # paper range; fixes the delay buffer, so one kernel per bucket
DEFAULT_BIG = "score:float64:fopdt,score:float64:sopdt,score:float32:fopdt,reward:float64:fopdt"


def _args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmark.perf.simulate",
        description=__doc__.split("\n\n")[0] + " Compares jaxsim with a numba "
        "per-trajectory loop and a per-step lax.scan; prints a markdown table.",
        epilog="Workloads: score = simulate_metrics(features=False); traj = "
        "features=True; reward = full evaluate(features=False); scan = per-step "
        "lax.scan baseline; numba = per-trajectory numba loop on worker processes.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--quick", action="store_true",
                   help=f"lanes {QUICK_LANES}, no 65,536-lane subprocesses, fewer repeats (~3 min)")
    p.add_argument("--lanes", default=None,
                   help=f"comma-separated lane counts (default {LANES}; with --quick {QUICK_LANES})")
    p.add_argument("--repeats", type=int, default=None,
                   help="timed calls after the first, per row (default 3; --quick 2)")
    p.add_argument("--slow-call", type=float, default=4.0,
                   help="rows whose first call takes longer than this many seconds get 1 repeat")
    p.add_argument("--big-repeats", type=int, default=1,
                   help="timed 65,536-lane calls per subprocess (after a compiling 4096-lane call)")
    p.add_argument("--big", default=DEFAULT_BIG,
                   help="65,536-lane rows, as workload:dtype:system items ('' for none)")
    p.add_argument("--dtypes", default="float64,float32", help="dtypes of the score rows")
    p.add_argument("--reward-dtypes", default="float64", help="dtypes of the reward rows")
    p.add_argument("--traj-max-lanes", type=int, default=256,
                   help="largest lane count of the traj rows (4096 lanes need ~15 GB of RAM)")
    p.add_argument("--scan-max-lanes", type=int, default=None,
                   help="largest lane count of the per-step lax.scan baseline (0: skip; "
                   "default 4096, with --quick 256)")
    p.add_argument("--numba-procs", type=int, default=2, help="worker processes of the numba baseline")
    p.add_argument("--numba-max-lanes", type=int, default=4096,
                   help="largest lane count measured with numba; larger ones are extrapolated")
    p.add_argument("--no-numba", action="store_true", help="skip the numba baseline")
    p.add_argument("--no-compile-loops", action="store_true",
                   help="leave XLA:CPU's default 1 kB limit for compiling a while loop whole "
                        "(jaxsim.host.use_host_devices(compile_loops=False)), to measure what "
                        "lifting it brings")
    p.add_argument("--latency-repeats", type=int, default=20, help="timed 16-lane calls for the latency table")
    p.add_argument("--sim-time", type=float, default=4000.0, help="simulation horizon in s (paper: 4000)")
    p.add_argument("--n-samples", type=int, default=40001, help="samples per response (paper: 40001)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random processes and gains")
    p.add_argument("--unroll-steps", choices=("auto", "yes", "no"), default="auto",
                   help="EvalConfig.unroll_steps: a chunk's steps as straight-line code (yes) or "
                        "a loop (no); auto: the platform's default (a loop on a CPU)")
    p.add_argument("--chunk-classes", default=None,
                   help="comma-separated EvalConfig.chunk_classes, powers of two from 1 "
                        "(default: jaxsim.kernel.CHUNK_CLASSES = 1,2,4,8)")
    p.add_argument("--lane-buckets", default=None,
                   help="comma-separated EvalConfig.lane_buckets (default: the platform's, "
                        "jaxsim.evaluate.CPU_LANE_BUCKETS or ACCELERATOR_LANE_BUCKETS)")
    p.add_argument("--out", default=None, help="also write the report (markdown) to this file")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.repeats is None:
        a.repeats = 2 if a.quick else 3
    def counts(flag: str, text: str) -> tuple[int, ...]:
        try:
            values = tuple(sorted(int(x) for x in text.split(",") if x.strip()))
        except ValueError:
            p.error(f"{flag} must be comma-separated integers, got {text!r}")
        if not values or min(values) < 1:
            p.error(f"{flag} must be positive, got {text!r}")
        return values

    a.lanes = (QUICK_LANES if a.quick else LANES) if a.lanes is None else counts("--lanes", a.lanes)
    if a.lane_buckets is not None:
        a.lane_buckets = counts("--lane-buckets", a.lane_buckets)
    if a.chunk_classes is not None:
        # Imports JAX, but starts no backend (use_host_devices still works afterwards).
        from jaxsim.kernel import checked_chunk_classes

        try:
            a.chunk_classes = checked_chunk_classes(counts("--chunk-classes", a.chunk_classes),
                                                    "--chunk-classes")
        except ValueError as exc:
            p.error(str(exc))
    if a.scan_max_lanes is None:
        a.scan_max_lanes = 256 if a.quick else 4096
    if a.quick:
        a.big = ""
    for name in ("repeats", "big_repeats", "latency_repeats", "numba_procs"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(a, name)!r}")
    for name in ("dtypes", "reward_dtypes"):
        vals = tuple(x for x in getattr(a, name).split(",") if x)
        bad = [v for v in vals if v not in ("float64", "float32")]
        if bad:
            p.error(f"--{name.replace('_', '-')}: unknown dtype {bad[0]!r} (float64 or float32)")
        setattr(a, name, vals)
    big = []
    for item in (x for x in a.big.split(",") if x):
        parts = item.split(":")
        if (len(parts) != 3 or parts[0] not in ("score", "reward", "traj")
                or parts[1] not in ("float64", "float32") or parts[2] not in SYSTEMS):
            p.error(f"--big item {item!r} must be workload:dtype:system, e.g. score:float64:fopdt")
        big.append(tuple(parts))
    a.big = tuple(big)
    return a


# --------------------------------------------------------------------------- cases


@dataclasses.dataclass
class Cases:
    """Random processes and candidate gains, as evaluate columns and as batches."""

    system: np.ndarray
    k: np.ndarray
    t: np.ndarray
    tau1: np.ndarray
    tau2: np.ndarray
    theta: np.ndarray
    kp: np.ndarray
    ki: np.ndarray
    kd: np.ndarray

    @property
    def lag1(self) -> np.ndarray:
        """T for FOPDT, τ1 for SOPDT (the first lag)."""
        return np.where(self.system == "sopdt", self.tau1, self.t)

    @property
    def lag2(self) -> np.ndarray:
        """τ2 for SOPDT, 0 for FOPDT."""
        return np.where(self.system == "sopdt", self.tau2, 0.0)

    def batches(self):
        import jaxsim

        return (jaxsim.PlantBatch(self.k, self.lag1, self.lag2, self.theta),
                jaxsim.Gains(self.kp, self.ki, self.kd))

    def columns(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def head(self, n: int) -> Cases:
        return Cases(**{k: v[:n] for k, v in self.columns().items()})


def make_cases(system: str, lanes: int, seed: int) -> Cases:
    """Paper-range random processes of one class; gains = balanced IMC x [0.5, 2]."""
    import jaxsim

    rng = np.random.default_rng([seed, SYSTEMS.index(system), lanes])
    nan = np.full(lanes, np.nan)
    theta = rng.uniform(1.0, MAX_THETA, lanes)
    if system == "fopdt":
        k, t = rng.uniform(0.2, 0.9, lanes), rng.uniform(100.0, 600.0, lanes)
        tau1, tau2 = nan, nan.copy()
    else:
        k, t = rng.uniform(0.1, 3.0, lanes), nan
        tau1 = rng.uniform(10.0, 100.0, lanes)
        tau2 = tau1 * rng.uniform(0.1, 1.0, lanes)
    sysv = np.full(lanes, system, dtype=object)
    kp, ki, kd = jaxsim.imc_gains(sysv, k, t, tau1, tau2, theta, style="balanced")
    scale = np.exp2(rng.uniform(-1.0, 1.0, (3, lanes)))
    return Cases(sysv, k, t, tau1, tau2, theta, np.asarray(kp) * scale[0],
                 np.asarray(ki) * scale[1], np.asarray(kd) * scale[2])


# --------------------------------------------------------------------------- workloads


def _eval_config(args, dtype: str, features: bool):
    import jaxsim

    return jaxsim.EvalConfig(sim=jaxsim.SimConfig(sim_time=args.sim_time, n_samples=args.n_samples),
                             dtype=dtype, features=features, max_theta=MAX_THETA,
                             lane_buckets=getattr(args, "lane_buckets", None),
                             chunk_classes=getattr(args, "chunk_classes", None)
                             or jaxsim.kernel.CHUNK_CLASSES,
                             unroll_steps={"yes": True, "no": False}.get(
                                 getattr(args, "unroll_steps", "auto")))


def workload_fn(name: str, cases: Cases, args, dtype: str):
    """A no-argument callable running one workload to NumPy results."""
    import jaxsim

    if name in ("score", "traj"):
        cfg = _eval_config(args, dtype, features=(name == "traj"))
        plants, gains = cases.batches()
        return lambda: jaxsim.simulate_metrics(plants, gains, cfg)
    if name == "reward":
        cfg = _eval_config(args, dtype, features=False)
        cols = cases.columns()
        return lambda: jaxsim.evaluate(**cols, config=cfg)
    if name == "scan":
        run = scan_baseline(args.sim_time, args.n_samples, dtype)
        return lambda: run(cases)
    if name == "delay":
        run = delay_line_floor(_eval_config(args, dtype, features=False))
        return lambda: run(cases)
    raise ValueError(f"unknown workload {name!r}")


def delay_line_floor(config):
    """The scoring kernel's delay line alone -> one checksum per lane.

    Same blocks, sharding, chunk (8), ring buffer and the very read/write functions
    of ``jaxsim.kernel`` (one gather of the chunk's delayed window, one block write
    of its interpolated controls), but no plant, controller or metrics: the "control"
    is just half the delayed input. Its throughput bounds what any kernel of this
    design can reach on this machine, whatever the arithmetic costs.
    """
    import jax
    import jax.numpy as jnp

    import jaxsim  # noqa: F401  (loads the jaxsim.evaluate module)
    from jaxsim import kernel as K

    ev = sys.modules["jaxsim.evaluate"]  # the module: the package exports a function of that name
    chunk = K.CHUNK_CLASSES[-1]
    max_lag = int(K.delay_lag(np.array([config.max_theta]), config.sim)[0])
    cfg = K.KernelConfig(config.sim, config.criteria, chunk=chunk,
                         buffer_len=K.buffer_length(max_lag, chunk))
    n_chunks = (config.sim.n_samples - 1) // chunk

    def line(c):
        buf = K.delay_buffer(c.kp, cfg)
        ud = K.read_delayed(buf, jnp.int32(1), c, chunk, cfg)

        def body(carry, _):
            buf, ud, u_last, n0 = carry
            u = 0.5 * ud
            buf = K.write_controls(buf, K.interpolated_controls(c, u_last, u), n0, cfg)
            return (buf, K.read_delayed(buf, n0 + chunk, c, chunk, cfg), u[-1], n0 + chunk), None

        (buf, ud, _, _), _ = jax.lax.scan(body, (buf, ud, c.kp, jnp.int32(1)), None, length=n_chunks)
        return ud.sum(axis=0)

    n_dev = len(ev._devices(config))

    @functools.lru_cache(maxsize=None)
    def jitted(block_dev: int):  # as evaluate splits a block over its devices
        return ev._lane_sharded(line, block_dev)

    def run(cases: Cases) -> np.ndarray:
        plants, gains = cases.batches()
        lag = K.delay_lag(plants.theta, config.sim)
        order = np.argsort(lag, kind="stable")  # as evaluate sorts lanes by delay
        out = []
        for idx in ev._blocks(order, config.buckets):
            block_dev, size = ev._block_shape(ev._bucket(len(idx), config.buckets), n_dev)
            c = K.lane_coeffs(ev._padded(plants, idx, size), ev._padded(gains, idx, size),
                              config.sim, config.jnp_dtype)
            out.append(np.asarray(jitted(block_dev)(c))[: len(idx)])
        return np.concatenate(out)

    return run


def scan_baseline(sim_time: float, n_samples: int, dtype: str):
    """Hand-written per-step ``lax.scan`` of S2 (one sample per iteration) -> IAE [lanes].

    The delayed input is u_d[n] = (1-f) u[n-1-L] + f u[n-L] with L = ceil(θ/dt),
    f = L - θ/dt (zero while n-1 < L), read from a [B, lanes] ring buffer. The two
    delayed controls of step n+1 are gathered right after u[n] is written and are
    carried, so the buffer update stays in place. Lanes freeze on invalidity as in S2.
    """
    import jax
    import jax.numpy as jnp

    dt = sim_time / (n_samples - 1)
    jdtype = jnp.float64 if dtype == "float64" else jnp.float32
    buf_len = 1 << int(np.ceil(np.log2(np.ceil(MAX_THETA / dt) + 2)))

    @jax.jit
    def kernel(k, a1, a2, sopdt, lag, w0, w1, kp, ki, kd_dt):
        lanes = k.shape[0]
        lane = jnp.arange(lanes)
        r = jnp.asarray(1.0, jdtype)
        zero = jnp.zeros(lanes, jdtype)
        u0 = kp * r
        hist = jnp.zeros((buf_len, lanes), jdtype).at[0].set(u0)

        def delayed(hist, n):  # u_d[n] from u[n-1-L], u[n-L]
            a = hist[jnp.mod(n - 1 - lag, buf_len), lane]
            b = hist[jnp.mod(n - lag, buf_len), lane]
            return jnp.where(n - 1 >= lag, w0 * a + w1 * b, zero)

        def body(carry, n):
            x1, y, integral, e, u, alive, hist, ud, abs_e = carry
            nx1 = x1 + a1 * (k * ud - x1)
            ny = jnp.where(sopdt, y + a2 * (nx1 - y), nx1)
            ne = r - ny
            nint = integral + ne * dt
            nu = kp * ne + ki * nint + kd_dt * (ne - e)
            alive = alive & (jnp.abs(ny) <= 3.0) & (jnp.abs(nu) < jnp.inf)
            keep = lambda new, old: jnp.where(alive, new, old)
            x1, y, integral, e, u = keep(nx1, x1), keep(ny, y), keep(nint, integral), keep(ne, e), keep(nu, u)
            hist = jax.lax.dynamic_update_index_in_dim(hist, u, jnp.mod(n, buf_len), 0)
            return (x1, y, integral, e, u, alive, hist, delayed(hist, n + 1), abs_e + jnp.abs(e)), None

        init = (zero, zero, zero, zero + r, u0, jnp.ones(lanes, bool), hist,
                delayed(hist, jnp.int32(1)), zero + r)
        out, _ = jax.lax.scan(body, init, jnp.arange(1, n_samples, dtype=jnp.int32))
        return out[-1] * dt

    def run(cases: Cases) -> np.ndarray:
        d = cases.theta / dt
        lag = np.ceil(d)
        frac = lag - d
        sopdt = cases.system == "sopdt"
        f = lambda a: jnp.asarray(np.asarray(a, np.float64), jdtype)
        with np.errstate(divide="ignore"):
            a2 = np.where(sopdt, dt / np.where(sopdt, cases.lag2, 1.0), 0.0)
        return np.asarray(kernel(f(cases.k), f(dt / cases.lag1), f(a2), jnp.asarray(sopdt),
                                 jnp.asarray(lag.astype(np.int32)), f(1.0 - frac), f(frac),
                                 f(cases.kp), f(cases.ki), f(cases.kd / dt)))

    return run


# --------------------------------------------------------------------------- numba


class NumbaPool:
    """The numba loop on worker processes (spawned, so they never load jax)."""

    def __init__(self, procs: int, sim: dict):
        import multiprocessing as mp

        from benchmark.perf import numba_loop

        self.procs, self.sim = procs, sim
        self.pool = mp.get_context("spawn").Pool(procs)
        t0 = time.perf_counter()
        # Each worker compiles once (cache=False); the max is the start-up cost.
        self.compile_s = max(self.pool.map(_numba_compile, range(procs)))
        self.startup_s = time.perf_counter() - t0
        self.module = numba_loop

    def run(self, cases: Cases):
        """Lanes split into ``procs`` contiguous chunks; returns (out [lanes, F], worker seconds)."""
        arrays = [np.asarray(a, np.float64) for a in (cases.k, cases.lag1, cases.lag2, cases.theta,
                                                      cases.kp, cases.ki, cases.kd)]
        n = len(arrays[0])
        bounds = np.linspace(0, n, min(self.procs, n) + 1).astype(int)
        spans = list(itertools.pairwise(bounds.tolist()))
        jobs = [(tuple(np.ascontiguousarray(a[lo:hi]) for a in arrays), self.sim) for lo, hi in spans]
        res = self.pool.map(self.module.timed_chunk, jobs)
        return (np.concatenate([r[0] for r in res]),
                [(hi - lo, r[1]) for (lo, hi), r in zip(spans, res, strict=True)])

    def close(self) -> None:
        self.pool.close()
        self.pool.join()


def _numba_call(pool: NumbaPool, cases: Cases, chunks: list) -> None:
    chunks.append(pool.run(cases)[1])


def _numba_compile(_) -> float:
    from benchmark.perf import numba_loop

    return numba_loop.compile_now()


# --------------------------------------------------------------------------- timing


@dataclasses.dataclass
class Row:
    workload: str
    system: str
    dtype: str
    lanes: int
    first_s: float
    times: list
    bucket: str = ""
    peak_rss_mb: float = float("nan")
    rss_warm_mb: float = float("nan")
    warm_s: float = float("nan")
    note: str = ""

    @property
    def steady_min(self) -> float:
        return min(self.times)

    @property
    def steady_mean(self) -> float:
        return statistics.fmean(self.times)

    @property
    def compile_s(self) -> float:
        return max(self.first_s - self.steady_min, 0.0) if not math.isnan(self.first_s) else math.nan

    @property
    def per_s(self) -> float:
        return self.lanes / self.steady_min


def timed(fn, repeats: int, slow_call: float):
    """(first call seconds, steady times); one steady repeat if the first call is slow."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(1 if first > slow_call else repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return first, times


def bucket_of(lanes: int, n_dev: int, lane_buckets=None) -> str:
    """The compiled lane bucket a scoring call of ``lanes`` lanes runs in."""
    import jaxsim

    ev = sys.modules["jaxsim.evaluate"]
    buckets = jaxsim.EvalConfig(lane_buckets=lane_buckets).buckets
    _, size = ev._block_shape(ev._bucket(lanes, buckets), n_dev)
    blocks = -(-lanes // buckets[-1]) if lanes > buckets[-1] else 1
    return f"{size}" if blocks == 1 else f"{blocks}x{size}"


def peak_rss_mb() -> float:
    """This process's resident-set high-water mark in MB.

    Linux's VmHWM belongs to the address space, so it starts afresh at exec;
    ``ru_maxrss`` does not (it keeps the forking parent's peak), hence the fallback only.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child_main(spec: dict) -> None:
    """65,536-lane row in a fresh process: compile on 4096 lanes, time, report peak RSS."""
    import jax

    jax.config.update("jax_enable_x64", True)
    args = argparse.Namespace(**spec["args"])
    cases = make_cases(spec["system"], spec["lanes"], args.seed)
    warm = workload_fn(spec["workload"], cases.head(min(4096, spec["lanes"])), args, spec["dtype"])
    t0 = time.perf_counter()
    warm()
    warm_s = time.perf_counter() - t0
    rss_warm = peak_rss_mb()
    fn = workload_fn(spec["workload"], cases, args, spec["dtype"])
    times = []
    for _ in range(spec["repeats"]):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    print(json.dumps({"warm_s": warm_s, "times": times, "rss_after_warm_mb": rss_warm,
                      "peak_rss_mb": peak_rss_mb()}))


def run_child(workload: str, dtype: str, system: str, lanes: int, args) -> dict:
    keep = {k: getattr(args, k) for k in ("sim_time", "n_samples", "seed", "lane_buckets",
                                          "chunk_classes", "unroll_steps")}
    spec = {"workload": workload, "dtype": dtype, "system": system, "lanes": lanes,
            "repeats": args.big_repeats, "args": keep}
    proc = subprocess.run([sys.executable, "-m", "benchmark.perf.simulate", "--child", json.dumps(spec)],
                          capture_output=True, text=True, env=os.environ.copy(), check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{lanes}-lane {workload} {dtype} {system} subprocess failed "
                           f"(exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- report


def environment() -> dict:
    import jax
    import jaxlib
    import scipy

    import jaxsim
    from jaxsim.host import cpu_cores

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            names = [ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    try:
        import numba

        numba_v = numba.__version__
    except ImportError:
        numba_v = "missing"
    devs = jax.devices()
    return {
        "device_kind": devs[0].device_kind, "platform": devs[0].platform, "devices": len(devs),
        "cpu": cpu, "cores": cpu_cores(), "python": platform.python_version(), "jax": jax.__version__,
        "jaxlib": jaxlib.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
        "numba": numba_v, "jaxsim_reward": jaxsim.REWARD_VERSION,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _fmt(x: float, digits: int = 3) -> str:
    if math.isnan(x):
        return "-"
    if x == 0:
        return "0"
    if abs(x) >= 100:
        return f"{x:,.0f}"
    return f"{x:.{digits}g}"


def render(env: dict, args, rows: list[Row], numba_rows: dict, numba_info: dict, latency: list,
           checks: list, load: tuple, wall: float) -> str:
    steps = args.n_samples - 1
    out = ["# jaxsim simulator throughput", ""]
    where = "host devices via XLA_FLAGS" if env["platform"] == "cpu" else "devices"
    out.append(f"- device: `{env['device_kind']}` ({env['platform']}, {env['devices']} {where}), "
               f"CPU: {env['cpu']}, {env['cores']} cores")
    out.append(f"- XLA_FLAGS: `{env['xla_flags']}`")
    out.append(f"- versions: python {env['python']}, jax {env['jax']}, jaxlib {env['jaxlib']}, "
               f"numpy {env['numpy']}, scipy {env['scipy']}, numba {env['numba']}")
    out.append(f"- horizon {args.sim_time:g} s, {args.n_samples} samples ({steps} steps per "
               f"trajectory), EvalConfig(max_theta={MAX_THETA:g}), seed {args.seed}")
    cfg = _eval_config(args, "float64", features=False)
    out.append(f"- lane buckets {cfg.buckets} (larger calls run in blocks of the largest), "
               f"chunk classes {cfg.chunk_classes}, chunk steps "
               f"{'unrolled' if cfg.unroll else 'looped'} (EvalConfig.unroll_steps)")
    out.append(f"- load average (1/5/15 min) at start {load[0]}, at end {load[1]}; wall {wall:.0f} s")
    out.append(f"- repeats: first call timed apart, then up to {args.repeats} (1 when the first "
               f"call > {args.slow_call:g} s); {BIG}-lane rows: {args.big_repeats} call(s) in a "
               f"fresh subprocess after a compiling 4096-lane call")
    out.append("")
    out.append("## Throughput (trajectories/s = lanes / steady min)")
    out.append("")
    out.append("| workload | system | dtype | lanes | bucket | first call s | steady min s | "
               "mean s (n) | traj/s | ns/lane-step | vs numba |")
    out.append("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        nb = numba_rows.get((r.system, r.lanes))
        ratio = "-"
        if nb is not None and r.workload != "numba":
            ratio = ("~" if nb["estimated"] else "") + f"{r.per_s / nb['per_s']:.2f}x"
        ns = r.steady_min / (r.lanes * steps) * 1e9
        out.append(f"| {r.workload} | {r.system} | {r.dtype} | {r.lanes} | {r.bucket} | "
                   f"{_fmt(r.first_s)} | {_fmt(r.steady_min)} | {_fmt(r.steady_mean)} ({len(r.times)}) | "
                   f"{_fmt(r.per_s)} | {_fmt(ns)} | {ratio} |")
    out.append("")
    out.append("ns/lane-step = steady min / (lanes x steps): wall time per simulated sample "
               "of one lane, all cores together. ")
    out.append("vs numba = jaxsim trajectories/s divided by the numba loop's on "
               f"{args.numba_procs} processes at the same lane count and process class "
               "(~: numba extrapolated from its per-trajectory time).")
    out.append("")
    delay = {r.lanes: r for r in rows if r.workload == "delay"}
    score = {r.lanes: r for r in rows if r.workload == "score" and r.dtype == "float64"
             and r.system == SYSTEMS[0]}
    nb = numba_rows.get((SYSTEMS[0], 4096))
    if 4096 in delay and nb is not None:
        d = delay[4096].per_s
        out.append(f"Delay-line floor, 4096 lanes: the kernel's window gather and block write "
                   f"alone run {d:,.0f} traj/s ({d / nb['per_s']:.2f}x numba)"
                   + (f"; the full scoring path reaches {score[4096].per_s / d:.0%} of it"
                      if 4096 in score else "")
                   + f". A 5x-numba scoring path would need {5 * nb['per_s']:,.0f} traj/s.")
        out.append("")
    comp = [r for r in rows if r.note == "first-of-bucket"]
    if comp:
        out.append("## Compile time per bucket (first call - steady min)")
        out.append("")
        out.append("| workload | dtype | bucket | compile s |")
        out.append("|---|---|---:|---:|")
        for r in comp:
            out.append(f"| {r.workload} | {r.dtype} | {r.bucket} | {_fmt(r.compile_s)} |")
        out.append("")
        out.append("The reward rows' compile excludes the simulation kernel (already compiled by "
                   "the score rows): it is the Routh/phase-margin and reward kernels.")
        out.append("")
    big = [r for r in rows if not math.isnan(r.peak_rss_mb)]
    if big:
        out.append(f"## Peak memory, {BIG} lanes (fresh subprocess per row)")
        out.append("")
        out.append("| workload | system | dtype | compiling 4096-lane call s | peak RSS after it MB | peak RSS MB |")
        out.append("|---|---|---|---:|---:|---:|")
        for r in big:
            out.append(f"| {r.workload} | {r.system} | {r.dtype} | {_fmt(r.warm_s)} | "
                       f"{_fmt(r.rss_warm_mb)} | {_fmt(r.peak_rss_mb)} |")
        out.append("")
    if numba_info:
        out.append(f"## numba per-trajectory loop ({args.numba_procs} processes)")
        out.append("")
        out.append(f"- compile per worker {numba_info['compile_s']:.2f} s, pool start-up "
                   f"{numba_info['startup_s']:.2f} s (both excluded from the rows)")
        for system in SYSTEMS:
            if system in numba_info["per_traj_ms"]:
                out.append(f"- {system}: {numba_info['per_traj_ms'][system]:.3f} ms per trajectory "
                           f"in one worker ({numba_info['per_traj_ms'][system] * 1e6 / steps:.1f} ns "
                           f"per step), measured on {numba_info['per_traj_lanes'][system]} lanes")
        out.append("")
    if latency:
        out.append("## 16-lane call latency (after warm-up)")
        out.append("")
        out.append("| call | dtype | min ms | mean ms | n |")
        out.append("|---|---|---:|---:|---:|")
        for name, dtype, ts in latency:
            out.append(f"| {name} | {dtype} | {min(ts) * 1e3:.1f} | {statistics.fmean(ts) * 1e3:.1f} | {len(ts)} |")
        out.append("")
        out.append("8 FOPDT + 8 SOPDT lanes per call.")
        out.append("")
    if checks:
        out.append("## Agreement checks (float64)")
        out.append("")
        for c in checks:
            out.append(f"- {c}")
        out.append("")
    return "\n".join(out)


# --------------------------------------------------------------------------- main


def main(argv=None) -> int:
    args = _args(argv)
    from jaxsim.host import use_host_devices

    if args.child:  # XLA_FLAGS come from the parent, through the environment
        child_main(json.loads(args.child))
        return 0
    use_host_devices(compile_loops=not args.no_compile_loops)  # one host device per core
    import jax

    jax.config.update("jax_enable_x64", True)
    from tqdm import tqdm

    import jaxsim

    load0 = tuple(round(x, 2) for x in os.getloadavg())
    t_start = time.perf_counter()
    env = environment()
    n_dev = len(jax.local_devices())
    lanes_small = [n for n in args.lanes if n != BIG]
    run_big = BIG in args.lanes and bool(args.big)
    print(f"device {env['device_kind']} x{env['devices']}, {env['cpu']}, jax {env['jax']}, "
          f"load {load0}", file=sys.stderr)

    rows: list[Row] = []
    seen_buckets: set = set()
    checks: list[str] = []
    failed = False

    def add(workload, system, dtype, lanes, first, times):
        # The per-step scan baseline is jitted per exact shape; numba has no buckets.
        bucket = ({"numba": "-", "scan": str(lanes)}.get(workload)
                  or bucket_of(lanes, n_dev, args.lane_buckets))
        row = Row(workload, system, dtype, lanes, first, times, bucket=bucket)
        key = (workload, dtype, bucket)
        if workload not in ("numba",) and key not in seen_buckets and system == SYSTEMS[0]:
            seen_buckets.add(key)
            row.note = "first-of-bucket"
        rows.append(row)
        tqdm.write(f"{workload:6s} {system} {dtype} {lanes:6d} lanes: first {first:.3f} s, "
                   f"steady min {row.steady_min:.3f} s, {row.per_s:,.0f} traj/s", file=sys.stderr)
        return row

    plan = []
    for dtype in args.dtypes:
        for system in SYSTEMS:
            for n in lanes_small:
                plan.append(("score", system, dtype, n))
    for dtype in args.reward_dtypes:
        for system in SYSTEMS:
            for n in lanes_small:
                plan.append(("reward", system, dtype, n))
    for system in SYSTEMS:
        for n in lanes_small:
            if n <= args.traj_max_lanes:
                plan.append(("traj", system, "float64", n))
    for system in SYSTEMS:
        for n in lanes_small:
            if n <= args.scan_max_lanes:
                plan.append(("scan", system, "float64", n))
    for n in lanes_small:  # the delay line does not depend on the process class
        if n >= 16:
            plan.append(("delay", SYSTEMS[0], "float64", n))

    # numba baseline first (its pool is spawned before jax starts any heavy threads).
    numba_rows: dict = {}
    numba_info: dict = {}
    pool = None
    if not args.no_numba:
        try:
            import numba  # noqa: F401
        except ImportError:
            print("numba is not installed: skipping the numba baseline", file=sys.stderr)
            args.no_numba = True
    crit = jaxsim.Criteria()
    sim_defaults = jaxsim.SimConfig()
    sim_kw = {"sim_time": float(args.sim_time), "n_samples": int(args.n_samples),
              "setpoint": float(sim_defaults.setpoint), "y_bound": float(sim_defaults.y_bound),
              "band": float(crit.band), "tail_samples": int(crit.tail_samples),
              "t63_level": float(crit.t63_level)}
    if not args.no_numba:
        pool = NumbaPool(args.numba_procs, sim_kw)
        numba_info = {"compile_s": pool.compile_s, "startup_s": pool.startup_s,
                      "per_traj_ms": {}, "per_traj_lanes": {}}
    n_numba = 0 if args.no_numba else len(SYSTEMS) * len([n for n in lanes_small if n <= args.numba_max_lanes])
    bar = tqdm(total=len(plan) + n_numba + (len(args.big) if run_big else 0) + 1,
               desc="benchmark", unit="row", file=sys.stderr)
    if pool is not None:
        for system in SYSTEMS:
            for n in lanes_small:
                if n > args.numba_max_lanes:
                    continue
                c = make_cases(system, n, args.seed)
                chunks = []
                first, times = timed(functools.partial(_numba_call, pool, c, chunks), args.repeats,
                                     args.slow_call)
                row = add("numba", system, "float64", n, first, times)
                numba_rows[(system, n)] = {"per_s": row.per_s, "estimated": False}
                # Per-trajectory time of one worker: best worker seconds per lane.
                per = min(sec / cnt for ch in chunks[1:] for cnt, sec in ch if cnt)
                if n >= numba_info["per_traj_lanes"].get(system, 0):
                    numba_info["per_traj_ms"][system] = per * 1e3
                    numba_info["per_traj_lanes"][system] = n
                bar.update()
        for system in SYSTEMS:
            if system in numba_info["per_traj_ms"]:
                per = numba_info["per_traj_ms"][system] / 1e3
                for n in args.lanes:
                    if (system, n) not in numba_rows:
                        numba_rows[(system, n)] = {"per_s": args.numba_procs / per, "estimated": True}

    for workload, system, dtype, n in plan:
        c = make_cases(system, n, args.seed)
        first, times = timed(workload_fn(workload, c, args, dtype), args.repeats, args.slow_call)
        add(workload, system, dtype, n, first, times)
        bar.update()

    if run_big:
        for workload, dtype, system in args.big:
            res = run_child(workload, dtype, system, BIG, args)
            row = Row(workload, system, dtype, BIG, float("nan"), res["times"],
                      bucket=bucket_of(BIG, n_dev, args.lane_buckets), peak_rss_mb=res["peak_rss_mb"],
                      rss_warm_mb=res["rss_after_warm_mb"], warm_s=res["warm_s"])
            rows.append(row)
            tqdm.write(f"{workload:6s} {system} {dtype} {BIG} lanes: {row.steady_min:.2f} s, "
                       f"{row.per_s:,.0f} traj/s, peak RSS {row.peak_rss_mb:,.0f} MB", file=sys.stderr)
            bar.update()

    # Agreement: IAE of both baselines vs jaxsim's scoring path on a few lanes (run
    # after the timed rows, so that no compile is hidden in a check).
    if pool is not None:
        from benchmark.perf import numba_loop

        for system in SYSTEMS:
            c = make_cases(system, 8, args.seed + 1)
            ref = jaxsim.simulate_metrics(*c.batches(), _eval_config(args, "float64", False))
            got, _ = pool.run(c)
            iae = got[:, numba_loop.FIELDS.index("iae")]
            rel = np.abs(iae - ref.iae) / np.maximum(np.abs(ref.iae), 1e-300)
            ok = bool(np.all(rel <= 1e-9))
            failed |= not ok
            checks.append(f"numba vs jaxsim IAE, {system}, 8 lanes: max relative difference "
                          f"{np.max(rel):.2e} ({'PASS' if ok else 'FAIL'}, tolerance 1e-9)")
            tqdm.write(checks[-1], file=sys.stderr)
        pool.close()
    if args.scan_max_lanes > 0 and lanes_small:
        for system in SYSTEMS:
            c = make_cases(system, 8, args.seed + 1)
            ref = jaxsim.simulate_metrics(*c.batches(), _eval_config(args, "float64", False))
            iae = scan_baseline(args.sim_time, args.n_samples, "float64")(c)
            rel = np.abs(iae - ref.iae) / np.maximum(np.abs(ref.iae), 1e-300)
            ok = bool(np.all(rel <= 1e-9))
            failed |= not ok
            checks.append(f"per-step lax.scan vs jaxsim IAE, {system}, 8 lanes: max relative "
                          f"difference {np.max(rel):.2e} ({'PASS' if ok else 'FAIL'}, tolerance 1e-9)")
            tqdm.write(checks[-1], file=sys.stderr)

    # 16-lane latency: half FOPDT, half SOPDT, after warm-up.
    latency = []
    mixed = make_cases("fopdt", 8, args.seed + 2)
    other = make_cases("sopdt", 8, args.seed + 2)
    mixed = Cases(**{k: np.concatenate([v, getattr(other, k)]) for k, v in mixed.columns().items()})
    for name, dtype in (("evaluate (reward)", "float64"), ("simulate_metrics (score)", "float64"),
                        ("simulate_metrics (score)", "float32")):
        if dtype not in args.dtypes and dtype not in args.reward_dtypes:
            continue
        fn = workload_fn("reward" if name.startswith("evaluate") else "score", mixed, args, dtype)
        fn()
        fn()
        ts = []
        for _ in range(args.latency_repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        latency.append((name, dtype, ts))
    bar.update()
    bar.close()

    order = {"score": 0, "reward": 1, "traj": 2, "scan": 3, "delay": 4, "numba": 5}
    rows.sort(key=lambda r: (order[r.workload], r.dtype != "float64", r.system, r.lanes))
    load1 = tuple(round(x, 2) for x in os.getloadavg())
    text = render(env, args, rows, numba_rows, numba_info, latency, checks, (load0, load1),
                  time.perf_counter() - t_start)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
