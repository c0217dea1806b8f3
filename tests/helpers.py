"""Test oracles: a slow, obvious NumPy simulator and metric functions written from S1/S2.

Nothing here imports jaxsim: these are the independent implementations the JAX
kernels are checked against. The simulator loops over time and keeps the whole
control history, reading the delayed input exactly as S2 states it (fractional
index (n-1) - theta/dt, linear interpolation, zero before the history exists).
"""

from __future__ import annotations

import numpy as np
import scipy.signal

# (rtol, atol) by dtype. float64: round-off of 40,000 Euler steps stays ~1e-13;
# float32: the same loop accumulates ~1e-4 relative error in IAE.
TOL = {np.dtype("float64"): (1e-12, 1e-12), np.dtype("float32"): (2e-3, 2e-3)}


def reference_simulate(system, k, t, tau1, tau2, theta, kp, ki, kd, *,
                       sim_time=4000.0, n_samples=40001, r=1.0, y_bound=3.0,
                       u_min=-np.inf, u_max=np.inf, anti_windup="clamp",
                       load_time=None, load_size=0.0, noise=None):
    """Simulate lanes with the S2 equations; returns dict of [lanes, N] arrays.

    Beyond the paper (defaults: the paper's loop): the actuator passes
    clip(u, u_min, u_max) to the plant; with anti_windup="clamp" the integral keeps
    its old value at a step where the unclipped u is beyond a limit and the
    controller's error points further out. ``load_size`` is added to the plant input
    of every Euler step n-1 -> n with t_{n-1} >= load_time. ``noise`` [lanes, N] is
    added to y to give the output the controller measures. y, e = r - y and the
    (clipped) u are recorded.
    """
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
    noise = np.zeros((lanes, n)) if noise is None else np.asarray(noise, np.float64)
    e[:, 0] = r - y[:, 0]
    ec = np.zeros((lanes, n))  # the controller's error r - (y + noise)
    ec[:, 0] = r - (y[:, 0] + noise[:, 0])
    u[:, 0] = np.clip(kp * ec[:, 0], u_min, u_max)
    delay_steps = theta / dt
    alive = np.ones(lanes, dtype=bool)
    rows = np.arange(lanes)
    with np.errstate(all="ignore"):
        for step in range(1, n):
            # Fractional index into the control history, as S2 states it.
            x = (step - 1) - delay_steps
            available = x >= 0
            xs = np.where(available, x, 0.0)
            i0 = np.floor(xs).astype(np.int64)
            i1 = np.minimum(i0 + 1, step - 1)
            frac = xs - i0
            # Interpolate only when frac > 0, so that an integer delay reads exactly
            # one stored sample (0 * inf would be NaN).
            u0_, u1_ = u[rows, i0], u[rows, i1]
            interp = np.where(frac > 0, u0_ * (1.0 - frac) + u1_ * frac, u0_)
            ud = np.where(available, interp, 0.0)
            y_prev = y[:, step - 1]
            if load_time is not None and (step - 1) * dt >= load_time:
                ud = ud + load_size
            y_f = y_prev + dt / np.where(sopdt, 1.0, t) * (k * ud - y_prev)
            x1_new = x1 + dt / np.where(sopdt, tau1, 1.0) * (k * ud - x1)
            y_s = y_prev + dt / np.where(sopdt, tau2, 1.0) * (x1_new - y_prev)
            y_new = np.where(sopdt, y_s, y_f)
            e_new = r - y_new
            ec_new = r - (y_new + noise[:, step])
            i_new = integral + ec_new * dt
            u_new = kp * ec_new + ki * i_new + kd * (ec_new - ec[:, step - 1]) / dt
            if anti_windup == "clamp":
                hold = ((u_new > u_max) & (ec_new > 0)) | ((u_new < u_min) & (ec_new < 0))
                i_new = np.where(hold, integral, i_new)
                u_new = kp * ec_new + ki * i_new + kd * (ec_new - ec[:, step - 1]) / dt
            u_new = np.clip(u_new, u_min, u_max)
            ok = (np.isfinite(y_new) & np.isfinite(e_new) & np.isfinite(u_new)
                  & (np.abs(y_new) <= y_bound))
            newly_dead = alive & ~ok
            alive = alive & ok
            finite &= ~newly_dead
            # Invalid lanes: samples frozen at the last valid step.
            y[:, step] = np.where(alive, y_new, y[:, step - 1])
            e[:, step] = np.where(alive, e_new, e[:, step - 1])
            u[:, step] = np.where(alive, u_new, u[:, step - 1])
            ec[:, step] = np.where(alive, ec_new, ec[:, step - 1])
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


# Short horizon shared by the simulator tests (dt = 0.1 s as in the paper), so that the
# kernels compile once per test session.
SHORT_SIM_TIME = 200.0
SHORT_N_SAMPLES = 2001


def random_lanes(seed: int, n: int, *, theta=None, theta_max: float = 30.0) -> dict:
    """Seeded random FOPDT/SOPDT processes (mixed) with moderately tuned PID gains.

    Columns as ``jaxsim.evaluate`` takes them: FOPDT rows carry ``t`` (tau1/tau2
    NaN), SOPDT rows ``tau1``/``tau2`` (t NaN). Gains: Kp K in [0.3, 1.5], integral
    time in [0.3, 1.5] Tc, derivative time in [0, 0.3] Tc.
    """
    rng = np.random.default_rng(seed)
    system = np.where(np.arange(n) % 2 == 0, "fopdt", "sopdt")
    sopdt = system == "sopdt"
    k = rng.uniform(0.3, 2.5, n)
    t = np.where(sopdt, np.nan, rng.uniform(5.0, 60.0, n))
    tau1 = np.where(sopdt, rng.uniform(2.0, 40.0, n), np.nan)
    tau2 = np.where(sopdt, rng.uniform(1.0, 30.0, n), np.nan)
    tc = np.where(sopdt, tau1 + tau2, t)
    th = rng.uniform(0.0, theta_max, n) if theta is None else np.asarray(theta, np.float64)
    kp = rng.uniform(0.3, 1.5, n) / k
    ki = kp / (rng.uniform(0.3, 1.5, n) * tc)
    kd = kp * rng.uniform(0.0, 0.3, n) * tc
    return {"system": system, "k": k, "t": t, "tau1": tau1, "tau2": tau2, "theta": th,
            "kp": kp, "ki": ki, "kd": kd}


def concat_lanes(*parts: dict) -> dict:
    """Row-wise concatenation of column dicts."""
    return {name: np.concatenate([np.asarray(p[name]) for p in parts]) for name in parts[0]}


def take_lanes(cols: dict, rows) -> dict:
    return {name: np.asarray(v)[rows] for name, v in cols.items()}


def reference_columns(cols: dict, **kwargs) -> dict:
    """``reference_simulate`` on a column dict (NaN t/tau replaced for the unused branch)."""
    sopdt = np.asarray(cols["system"]) == "sopdt"
    t = np.where(sopdt, 1.0, cols["t"])
    tau1 = np.where(sopdt, cols["tau1"], 1.0)
    tau2 = np.where(sopdt, cols["tau2"], 1.0)
    return reference_simulate(cols["system"], cols["k"], t, tau1, tau2, cols["theta"],
                              cols["kp"], cols["ki"], cols["kd"], **kwargs)


def load_example(name: str):
    """``examples/<name>.py`` imported as a module (the examples are scripts, not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"{name}_example", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
