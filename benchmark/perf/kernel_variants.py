"""The scoring kernel against variants of itself: ``python -m benchmark.perf.kernel_variants``.

One block of lanes (default 128 paper-range lanes of similar delay, as ``evaluate``
gives one core) on one device, the scoring kernel compiled as shipped and in a few
variants, all timed in the same process with interleaved repeats (this VM's speed
drifts between runs, so only ratios within one run mean much):

* ``fresh sample arrays``: the chunk loop writes into two new arrays per chunk
  instead of over the previous chunk's (the form before ``chunk_step(out=...)``);
* ``tail sum in every chunk``: no separate scan for the chunks before the
  steady-state tail;
* ``no validity check``: the step without the check and freeze of S2 (not S2: a
  bound on what any cheaper check could gain; identical here when no lane fails);
* ``unrolled steps``: ``KernelConfig(unroll=True)``, the accelerators' form;
* ``chunks of 16`` / ``chunks of 32``: longer chunks (fewer scan iterations);
* ``actuator limits`` / ``load disturbance`` / ``measurement noise``: the shipped
  kernel on a loop with one of the options beyond the paper (``SimConfig.actuator``,
  ``.load``, ``.noise``), i.e. what each option costs; other loops, so other
  results ("n/a").

The variants are built by substituting one function of ``jaxsim.kernel`` while the
kernel is traced (or, for the loop options, one field of the SimConfig), so each
differs from the shipped kernel in that one place only.
Prints a table (min over repeats, ns per lane-step, ratio to the shipped kernel,
whether the results are bit-identical); speed is printed, never asserted.
"""

from __future__ import annotations

import os

os.environ["JAX_ENABLE_X64"] = "1"  # before jax is imported anywhere

import argparse
import contextlib
import dataclasses
import sys
import time

import numpy as np

MAX_THETA = 200.0


def _args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--lanes", type=int, default=128, help="lanes in the block (default 128)")
    p.add_argument("--system", choices=("fopdt", "sopdt"), default="fopdt",
                   help="process class of the block's lanes")
    p.add_argument("--repeats", type=int, default=15, help="timed calls per variant (interleaved)")
    p.add_argument("--sim-time", type=float, default=4000.0, help="horizon in s (paper: 4000)")
    p.add_argument("--n-samples", type=int, default=40001, help="samples per response (paper: 40001)")
    p.add_argument("--seed", type=int, default=1, help="seed of the random processes and gains")
    p.add_argument("--out", default=None, help="also write the table (markdown) to this file")
    a = p.parse_args(argv)
    if a.lanes < 1 or a.repeats < 1:
        p.error(f"--lanes and --repeats must be positive, got {a.lanes} and {a.repeats}")
    return a


@contextlib.contextmanager
def _substituted(module, swap):
    """``swap`` = (name, fn): ``module.name`` replaced by ``fn`` while the block runs
    (tracing happens inside); None: nothing replaced."""
    if swap is None:
        yield
        return
    name, fn = swap
    old = getattr(module, name)
    setattr(module, name, fn)
    try:
        yield
    finally:
        setattr(module, name, old)


def variants(K, chunk: int):
    """(label, chunk, unroll, (function name, replacement) or None, SimConfig fields)
    per variant."""
    shipped_chunk_step, shipped_accumulate = K.chunk_step, K._accumulate

    def fresh_arrays(c, s, ud, sim, unroll=False, out=None, n0=None):
        return shipped_chunk_step(c, s, ud, sim, unroll=unroll, out=None, n0=n0)

    def tail_every_chunk(a, smp, n, c, cfg, with_tail_sum=True):
        return shipped_accumulate(a, smp, n, c, cfg, True)

    def unchecked(c, x1, integral, alive, y_keep, u_keep, ud, sim, load=None, noise=None, ym=None):
        x1, y, integral, u, _ = K.step(c, x1, y_keep, integral, y_keep, ud, sim)
        return x1, integral, alive, y, u, None

    import jaxsim

    same = {}
    return [
        ("shipped", chunk, False, None, same),
        ("fresh sample arrays", chunk, False, ("chunk_step", fresh_arrays), same),
        ("tail sum in every chunk", chunk, False, ("_accumulate", tail_every_chunk), same),
        ("no validity check", chunk, False, ("_checked_step", unchecked), same),
        ("unrolled steps", chunk, True, None, same),
        ("chunks of 16", 16, False, None, same),
        ("chunks of 32", 32, False, None, same),
        ("actuator limits", chunk, False, None,
         {"actuator": jaxsim.Actuator(u_min=0.0, u_max=1.5, relative=True)}),
        ("load disturbance", chunk, False, None,
         {"load": jaxsim.LoadDisturbance(time=0.5, size=-0.2, relative=True)}),
        ("measurement noise", chunk, False, None,
         {"noise": jaxsim.MeasurementNoise(std=0.01, seed=0)}),
    ]


def main(argv=None) -> int:
    args = _args(argv)
    import jaxsim.host

    jaxsim.host.use_host_devices()
    import jax

    import jaxsim
    from benchmark.perf.simulate import make_cases
    from jaxsim import kernel as K

    ev = sys.modules["jaxsim.evaluate"]
    config = jaxsim.EvalConfig(sim=jaxsim.SimConfig(sim_time=args.sim_time, n_samples=args.n_samples),
                               features=False, max_theta=MAX_THETA)
    sim = config.sim
    # A block of lanes with neighbouring delays, as evaluate forms them (sorted by delay).
    pool = max(4096, 2 * args.lanes)
    plants, gains = make_cases(args.system, pool, args.seed).batches()
    lag = K.delay_lag(plants.theta, sim)
    start = pool // 4
    idx = np.argsort(lag, kind="stable")[start:start + args.lanes]
    block = (ev._padded(plants, idx, args.lanes), ev._padded(gains, idx, args.lanes))
    c = K.lane_coeffs(*block, sim, np.float64)
    max_lag = int(K.delay_lag(np.array([MAX_THETA]), sim)[0])
    lag_min = int(lag[idx].min())

    compiled = {}
    for label, chunk, unroll, swap, options in variants(K, K.CHUNK_CLASSES[-1]):
        if chunk > lag_min:
            print(f"{label}: skipped (chunk {chunk} > the block's smallest delay, {lag_min} samples)")
            continue
        sim_v = dataclasses.replace(sim, **options)
        cfg = K.KernelConfig(sim_v, config.criteria, chunk=chunk,
                             buffer_len=K.buffer_length(max_lag, chunk), unroll=unroll)
        coeffs = c if sim_v == sim else K.lane_coeffs(*block, sim_v, np.float64)
        with _substituted(K, swap):
            t0 = time.perf_counter()
            exe = jax.jit(lambda c, cfg=cfg: K.score_kernel.__wrapped__(c, cfg),
                          compiler_options=ev.kernel_compiler_options(sim_v)
                          ).lower(coeffs).compile()
            compile_s = time.perf_counter() - t0
        compiled[label] = (exe, coeffs, compile_s, sim_v == sim)

    ref = jax.tree.map(np.asarray, compiled["shipped"][0](c))
    same = {}
    for label, (exe, coeffs, _, same_loop) in compiled.items():
        out = jax.tree.map(np.asarray, exe(coeffs))
        same[label] = ("n/a" if not same_loop else "yes" if jax.tree.all(jax.tree.map(
            lambda x, y: np.array_equal(x, y, equal_nan=True), ref, out)) else "no")
    times = {label: [] for label in compiled}
    for _ in range(args.repeats):
        for label, (exe, coeffs, _, _) in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(exe(coeffs))
            times[label].append(time.perf_counter() - t0)

    steps = sim.n_samples - 1
    base = min(times["shipped"])
    lines = [
        (f"# Scoring kernel variants: {args.lanes} {args.system.upper()} lanes (delays "
         f"{lag_min}-{int(lag[idx].max())} samples) on one device, {sim.n_samples} samples, "
         f"float64, min of {args.repeats} interleaved calls"),
        "",
        "| variant | min ms | ns per lane-step | speed vs shipped | results identical | compile s |",
        "|---|---:|---:|---:|---|---:|",
    ]
    for label, ts in times.items():
        t = min(ts)
        lines.append(f"| {label} | {t * 1e3:.2f} | {t / (steps * args.lanes) * 1e9:.2f} | "
                     f"{base / t:.3f}x | {same[label]} | {compiled[label][2]:.2f} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
