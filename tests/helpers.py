"""Test oracles: a slow, obvious NumPy simulator and metric functions written from S1/S2.

Nothing here imports jaxsim: these are the independent implementations the JAX
kernels are checked against. The simulator loops over time and keeps the whole
control history, reading the delayed input exactly as S2 states it (fractional
index (n-1) - theta/dt, linear interpolation, zero before the history exists).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal

# (rtol, atol) by dtype. float64: round-off of 40,000 Euler steps stays ~1e-13;
# float32: the same loop accumulates ~1e-4 relative error in IAE.
TOL = {np.dtype("float64"): (1e-12, 1e-12), np.dtype("float32"): (2e-3, 2e-3)}


def reference_simulate(system, k, t, tau1, tau2, theta, kp, ki, kd, *,
                       sim_time=4000.0, n_samples=40001, r=1.0, y_bound=3.0):
    """Simulate lanes with the S2 equations; returns dict of [lanes, N] arrays."""
    system = np.asarray(system)
    lanes = len(system)
    k, t, tau1, tau2, theta, kp, ki, kd = (
        np.asarray(a, dtype=np.float64) for a in (k, t, tau1, tau2, theta, kp, ki, kd))
    n = n_samples
    dt = sim_time / (n - 1)
    y = np.zeros((lanes, n))
    u = np.zeros((lanes, n))
    e = np.zeros((lanes, n))
    finite = np.ones(lanes, dtype=bool)
    sopdt = system == "sopdt"
    x1 = np.zeros(lanes)
    integral = np.zeros(lanes)
    e[:, 0] = r - y[:, 0]
    u[:, 0] = kp * e[:, 0]
    delay_steps = theta / dt
    alive = np.ones(lanes, dtype=bool)
    with np.errstate(all="ignore"):
        for step in range(1, n):
            x = (step - 1) - delay_steps
            ud = np.zeros(lanes)
            for lane in range(lanes):
                xl = x[lane]
                if xl < 0:
                    ud[lane] = 0.0
                else:
                    i0 = int(math.floor(xl))
                    i1 = min(i0 + 1, step - 1)
                    frac = xl - i0
                    ud[lane] = u[lane, i0] * (1.0 - frac) + u[lane, i1] * frac
            y_prev = y[:, step - 1]
            y_f = y_prev + dt / np.where(sopdt, 1.0, t) * (k * ud - y_prev)
            x1_new = x1 + dt / np.where(sopdt, tau1, 1.0) * (k * ud - x1)
            y_s = y_prev + dt / np.where(sopdt, tau2, 1.0) * (x1_new - y_prev)
            y_new = np.where(sopdt, y_s, y_f)
            e_new = r - y_new
            i_new = integral + e_new * dt
            u_new = kp * e_new + ki * i_new + kd * (e_new - e[:, step - 1]) / dt
            ok = (np.isfinite(y_new) & np.isfinite(e_new) & np.isfinite(u_new)
                  & (np.abs(y_new) <= y_bound))
            newly_dead = alive & ~ok
            alive = alive & ok
            finite &= ~newly_dead
            # Invalid lanes: samples frozen at the last valid step.
            y[:, step] = np.where(alive, y_new, y[:, step - 1])
            e[:, step] = np.where(alive, e_new, e[:, step - 1])
            u[:, step] = np.where(alive, u_new, u[:, step - 1])
            x1 = np.where(alive, np.where(sopdt, x1_new, 0.0), x1)
            integral = np.where(alive, i_new, integral)
    time = np.arange(n) * dt
    return {"time": time, "y": y, "u": u, "e": e, "finite": finite, "dt": dt}


def reference_metrics(time, y, u, e, theta, *, r=1.0, band=0.05, tail=100,
                      prominence=0.01, level=0.632):
    """S1 metrics of one lane (1-D arrays), computed the obvious way."""
    n = len(y)
    dt = time[1] - time[0]
    sr = max(abs(r), 1e-12)
    iae = float(np.sum(np.abs(e)) * dt)
    overshoot = max(0.0, (float(np.max(y)) - r) / r) * 100.0
    m = min(tail, n)
    sse = abs(float(np.mean(y[n - m:])) - r) / abs(r) * 100.0
    outside = np.abs(y - r) > band * sr
    idx_out = np.flatnonzero(outside)
    if len(idx_out) == 0:
        settling, settled = float(time[0]), True
    elif idx_out[-1] == n - 1:
        settling, settled = float("nan"), False
    else:
        settling, settled = float(time[idx_out[-1] + 1]), True
    dev = (y - r)[outside]
    signs = np.sign(dev)
    crossings = int(np.sum(signs[1:] != signs[:-1])) if len(signs) >= 2 else 0
    peaks, _ = scipy.signal.find_peaks(y, prominence=prominence * sr)
    if len(peaks) >= 2:
        p1, p2 = peaks[0], peaks[1]
        attenuation = abs(y[p2] - r) / max(abs(y[p1] - r), 1e-12)
        period = float(time[p2] - time[p1])
    else:
        attenuation, period = 0.0, 0.0
    hit = np.flatnonzero((time >= theta) & (y >= level * r))
    t63 = max(0.0, float(time[hit[0]] - theta)) if len(hit) else float("nan")
    control_rms = float(np.sqrt(np.mean(u ** 2)))
    return {
        "iae": iae, "overshoot_pct": overshoot, "sse_pct": sse,
        "settling_time": settling, "settled": settled, "crossings": crossings,
        "attenuation_ratio": attenuation, "oscillation_period": period, "t63": t63,
        "control_rms": control_rms, "max": float(np.max(y)), "min": float(np.min(y)),
        "final": float(y[-1]),
    }
