"""Speed of the stability gate: ``margins`` and ``routh_hurwitz_stable`` per lane.

Usage::

    python -m benchmark.perf.stability [--lanes 16 256 1024 4096] [--dtype float64]
                                       [--repeats 7]

Prints one row per (function, dtype, lanes): the first call (trace + compile +
run) apart from the steady state, the minimum over repeats, the mean excluding the
first timed run, and the cost per lane. Lanes are random FOPDT/SOPDT plants with
perturbed IMC-like gains, from a fixed seed.
"""

from __future__ import annotations

import argparse
import platform
import time


def _lanes(n, dtype, seed=0):
    import numpy as np

    rng = np.random.default_rng(seed)
    fo = rng.random(n) < 0.5
    k = rng.uniform(0.1, 3.0, n)
    tau1 = np.where(fo, rng.uniform(100.0, 600.0, n), rng.uniform(10.0, 100.0, n))
    tau2 = np.where(fo, 0.0, rng.uniform(0.1, 1.0, n) * tau1)
    theta = rng.uniform(1.0, 200.0, n)
    tc = tau1 + tau2
    lam = 2.0 * np.maximum(theta, 0.1 * tc)
    kp = tc / (k * (lam + theta)) * np.exp(rng.uniform(-1.0, 1.0, n))
    ki = kp / tc * np.exp(rng.uniform(-1.0, 1.0, n))
    kd = kp * np.where(fo, tau1 * theta / (2 * tau1 + theta), tau1 * tau2 / tc)
    return tuple(np.asarray(a, dtype=dtype) for a in (k, tau1, tau2, theta, kp, ki, kd))


def _time(fn, args, repeats):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    rest = runs[1:] or runs
    return first, min(runs), sum(rest) / len(rest)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description="Time jaxsim.stability.margins and routh_hurwitz_stable per lane "
        "(compile apart from steady state)."
    )
    parser.add_argument(
        "--lanes",
        type=int,
        nargs="+",
        default=[16, 256, 1024, 4096],
        help="batch sizes to time (default: 16 256 1024 4096)",
    )
    parser.add_argument(
        "--dtype",
        choices=["float32", "float64"],
        nargs="+",
        default=["float64", "float32"],
        help="input dtypes",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=7,
        help="timed runs after the first call (default: 7)",
    )
    args = parser.parse_args(argv)

    import jax

    if "float64" in args.dtype:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from jaxsim import stability

    print(
        f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), "
        f"jax {jax.__version__}, numpy {np.__version__}, "
        f"python {platform.python_version()}"
    )
    print("margins: n_grid=2048, n_bisect=64")
    header = (
        f"{'function':<22}{'dtype':<9}{'lanes':>7}{'first call s':>14}"
        f"{'min s':>11}{'mean s':>11}{'us/lane':>10}"
    )
    print(header)
    print("-" * len(header))
    fns = [
        ("margins", stability.margins),
        ("routh_hurwitz_stable", stability.routh_hurwitz_stable),
    ]
    for name, fn in fns:
        for dtype in args.dtype:
            for n in args.lanes:
                lanes = _lanes(n, np.dtype(dtype))
                first, best, mean = _time(fn, lanes, args.repeats)
                print(
                    f"{name:<22}{dtype:<9}{n:>7}{first:>14.3f}{best:>11.5f}"
                    f"{mean:>11.5f}{1e6 * best / n:>10.2f}"
                )


if __name__ == "__main__":
    main()
