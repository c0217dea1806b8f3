"""Per-trajectory reference loop of S2 compiled with numba (the CPU baseline).

One closed-loop step response is simulated sample by sample, exactly as S2 states
it, and the S1 scoring statistics are accumulated on the fly (no [N] arrays), as
the scoring path of ``jaxsim`` does. With r the setpoint and dt = sim_time/(N-1)::

    y_0 = 0, e_0 = r, I_0 = 0, u_0 = Kp r            (no derivative kick at k = 0)
    for n = 1 .. N-1:
        x      = (n-1) - θ/dt                          fractional history index
        u_d    = 0                                      if x < 0
               = (1-f) u[⌊x⌋] + f u[min(⌊x⌋+1, n-1)]    f = x - ⌊x⌋    (S2, S8)
        FOPDT:  y_n = y_{n-1} + dt/T (K u_d - y_{n-1})                  (S5)
        SOPDT:  x1 += dt/τ1 (K u_d - x1);  x2 += dt/τ2 (x1 - x2);  y_n = x2  (S8)
        e_n = r - y_n;  I_n = I_{n-1} + e_n dt
        u_n = Kp e_n + Ki I_n + Kd (e_n - e_{n-1}) / dt                  (S7)

A trajectory is invalid from the first n with |y_n| > y_bound or a non-finite y_n
or u_n; from then on every sample repeats sample n-1 (the convention of
``jaxsim.simulate``), and the sums keep accumulating those frozen samples.

The delay is evaluated from the formula above (a fractional index into the whole
control history), not from the integer-lag/weight form the JAX kernel uses, so the
two implementations agree only if both follow S2.

This module imports numba but never jax: ``multiprocessing`` workers load it alone.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

#: Column order of the array returned by :func:`simulate_batch`.
FIELDS = (
    "iae", "overshoot_pct", "sse_pct", "settling_time", "settled", "crossings",
    "t63", "control_rms", "finite",
)


@njit(cache=False)
def simulate_one(k, tau1, tau2, theta, kp, ki, kd, sim_time, n_samples, setpoint,
                 y_bound, band, tail_samples, t63_level, u_hist):
    """One step response of S2 with its S1 scoring statistics.

    Args:
      k: process gain. tau1: T (FOPDT) or τ1 (SOPDT), s. tau2: τ2 in s, 0 for
        FOPDT. theta: dead time, s. kp, ki [1/s], kd [s]: ideal parallel PID gains.
      sim_time: horizon, s. n_samples: N, samples including both end points.
      setpoint: r. y_bound: validity bound on |y|. band: settling/crossing band as
        a fraction of s_r = max(|r|, 1e-12). tail_samples: m of the steady-state
        mean (min(m, N) used). t63_level: 0.632.
      u_hist: float64 scratch array of at least N entries (control history).

    Returns:
      Tuple in the order of FIELDS: IAE = Σ|e_k| dt, overshoot %, steady-state
      error %, settling time (s, NaN if unsettled), settled (0/1), significant
      crossings, t63 (s, NaN if never reached), control RMS, finite (0/1).
    """
    n = n_samples
    dt = sim_time / (n - 1)
    r = setpoint
    sr = max(abs(r), 1e-12)
    tol = band * sr
    delay = theta / dt
    sopdt = tau2 > 0.0
    a1 = dt / tau1
    a2 = dt / tau2 if sopdt else 0.0
    m_tail = min(tail_samples, n)
    first_tail = n - m_tail

    # Sample 0.
    x1 = 0.0
    y = 0.0
    e = r
    integral = 0.0
    u = kp * r
    u_hist[0] = u
    alive = True
    abs_e = abs(e)
    y_max = y
    tail = y if first_tail <= 0 else 0.0
    u_sq = u * u
    dev = y - r
    last_outside = 0 if abs(dev) > tol else -1
    last_sign = 0
    if abs(dev) > tol:
        last_sign = 1 if dev > 0 else -1
    crossings = 0
    t63_index = -1
    if 0.0 >= theta and y >= t63_level * r:
        t63_index = 0

    for i in range(1, n):
        if alive:
            x = (i - 1) - delay
            if x < 0.0:
                ud = 0.0
            else:
                fl = math.floor(x)
                f = x - fl
                j0 = int(fl)
                j1 = min(j0 + 1, i - 1)
                ud = (1.0 - f) * u_hist[j0] + f * u_hist[j1]
            nx1 = x1 + a1 * (k * ud - x1)
            ny = y + a2 * (nx1 - y) if sopdt else nx1
            ne = r - ny
            nint = integral + ne * dt
            nu = kp * ne + ki * nint + kd * (ne - e) / dt
            if abs(ny) <= y_bound and abs(nu) < math.inf:
                x1, y, e, integral, u = nx1, ny, ne, nint, nu
            else:
                alive = False  # freeze: y, e, u keep the values of sample i-1
        u_hist[i] = u
        # S1 sums over sample i.
        abs_e += abs(e)
        y_max = max(y_max, y)
        if i >= first_tail:
            tail += y
        u_sq += u * u
        dev = y - r
        if abs(dev) > tol:
            last_outside = i
            sign = 1 if dev > 0 else -1
            if last_sign != 0 and sign != last_sign:
                crossings += 1
            last_sign = sign
        if t63_index < 0 and i * dt >= theta and y >= t63_level * r:
            t63_index = i

    iae = abs_e * dt
    overshoot = max(0.0, (y_max - r) / r) * 100.0
    sse = abs(tail / m_tail - r) / abs(r) * 100.0
    settled = last_outside < n - 1
    settling = (last_outside + 1) * dt if settled else math.nan
    t63 = max(0.0, t63_index * dt - theta) if t63_index >= 0 else math.nan
    rms = math.sqrt(u_sq / n)
    return (iae, overshoot, sse, settling, 1.0 if settled else 0.0, float(crossings),
            t63, rms, 1.0 if alive else 0.0)


@njit(cache=False)
def simulate_batch(k, tau1, tau2, theta, kp, ki, kd, sim_time, n_samples, setpoint,
                   y_bound, band, tail_samples, t63_level):
    """:func:`simulate_one` over lanes (1-D float64 arrays); returns [lanes, len(FIELDS)]."""
    lanes = k.shape[0]
    out = np.empty((lanes, 9))
    u_hist = np.empty(n_samples)
    for i in range(lanes):
        res = simulate_one(k[i], tau1[i], tau2[i], theta[i], kp[i], ki[i], kd[i],
                           sim_time, n_samples, setpoint, y_bound, band, tail_samples,
                           t63_level, u_hist)
        for j in range(9):
            out[i, j] = res[j]
    return out


def run(k, tau1, tau2, theta, kp, ki, kd, sim_time=4000.0, n_samples=40001,
        setpoint=1.0, y_bound=3.0, band=0.05, tail_samples=100, t63_level=0.632):
    """NumPy-friendly wrapper of :func:`simulate_batch`: dict of FIELDS -> [lanes]."""
    arrays = [np.ascontiguousarray(np.asarray(a, np.float64).reshape(-1))
              for a in (k, tau1, tau2, theta, kp, ki, kd)]
    out = simulate_batch(*arrays, float(sim_time), int(n_samples), float(setpoint),
                         float(y_bound), float(band), int(tail_samples), float(t63_level))
    res = {name: out[:, j] for j, name in enumerate(FIELDS)}
    for name in ("settled", "finite"):
        res[name] = res[name].astype(bool)
    res["crossings"] = res["crossings"].astype(np.int64)
    return res


def compile_now() -> float:
    """Compile :func:`simulate_batch` for float64 inputs; returns the seconds it took."""
    t0 = time.perf_counter()
    one = np.ones(1)
    run(one, one * 10.0, one * 0.0, one, one, one * 0.01, one * 0.0, sim_time=1.0,
        n_samples=11)
    return time.perf_counter() - t0


def timed_chunk(args):
    """Pool worker: (arrays tuple, sim kwargs) -> (result array, seconds in the loop)."""
    arrays, sim = args
    t0 = time.perf_counter()
    out = simulate_batch(*arrays, sim["sim_time"], sim["n_samples"], sim["setpoint"],
                         sim["y_bound"], sim["band"], sim["tail_samples"], sim["t63_level"])
    return out, time.perf_counter() - t0
