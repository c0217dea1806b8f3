"""Response metrics of S1 (eq. 1, S1-S4), from scan sums or from trajectories.

Definitions (r = setpoint, s_r = max(|r|, 1e-12), dt the sampling interval):

* IAE = Σ_{k=0}^{N-1} |e_k| dt (rectangular sum, e_0 included).
* overshoot M_p = max(0, (max_k y_k - r)/r) · 100 (largest sample).
* steady-state error e_ss = |mean(y over the last min(100, N) samples) - r|/|r| · 100.
* settling time: the first sample after the last one outside |y - r| <= 0.05 s_r;
  unsettled (NaN) if the last sample is outside. (python-control's step_info uses a
  2 % band; ours is the paper's 5 %.)
* significant crossings: sign changes between consecutive samples outside the band.
* attenuation ratio |y_p2 - r| / max(|y_p1 - r|, 1e-12) and period t_p2 - t_p1 of the
  first two local maxima with prominence >= 0.01 s_r, prominence as
  ``scipy.signal.find_peaks`` defines it; both 0 with fewer than two peaks.
* t63 = max(0, t_k* - θ), k* the first sample with t_k >= θ and y_k >= 0.632 r; NaN
  when never reached (no interpolation).
* control RMS = sqrt(mean(u_k²)).

``finalize`` turns the in-scan sums of the scoring path into these numbers;
``from_trajectory`` computes them from [lanes, N] arrays, optionally on a coarser
sampling interval (the published statistics were computed from 1-second curves).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.signal

from .config import Criteria, SimConfig


class ResponseMetrics(NamedTuple):
    """S1 metrics per lane (NumPy arrays, float64 unless noted)."""

    finite: np.ndarray  # bool
    iae: np.ndarray
    overshoot_pct: np.ndarray
    sse_pct: np.ndarray
    settling_time: np.ndarray  # s, NaN when unsettled
    settled: np.ndarray  # bool
    crossings: np.ndarray  # int64
    t63: np.ndarray  # s, NaN when never reached
    attenuation_ratio: np.ndarray  # NaN when not computed (scoring path)
    oscillation_period: np.ndarray  # s, NaN when not computed
    control_rms: np.ndarray
    y_max: np.ndarray
    y_min: np.ndarray
    y_final: np.ndarray


def accepted(m: ResponseMetrics, criteria: Criteria) -> np.ndarray:
    """Acceptance of section 2.2.1: finite, settled, M_p < 15 %, e_ss < 1 % (strict)."""
    with np.errstate(invalid="ignore"):
        return (m.finite & m.settled & (m.overshoot_pct < criteria.overshoot_pct)
                & (m.sse_pct < criteria.sse_pct))


def _common(sim: SimConfig, y_max, tail_mean, last_outside, n, dt, t63_index, theta):
    r = sim.setpoint
    overshoot = np.maximum(0.0, (y_max - r) / r) * 100.0
    sse = np.abs(tail_mean - r) / abs(r) * 100.0
    settled = last_outside < n - 1
    settling = np.where(settled, (last_outside + 1) * dt, np.nan)
    t63 = np.where(t63_index >= 0, np.maximum(0.0, t63_index * dt - theta), np.nan)
    return overshoot, sse, settled, settling, t63


def finalize(acc, final, theta, sim: SimConfig, criteria: Criteria) -> ResponseMetrics:
    """Scan sums (simulate.Accumulators, LoopState) -> ResponseMetrics."""
    # NumPy copies of the device arrays, still as Accumulators (for its decoded fields).
    a = acc._replace(**{k: np.asarray(v) for k, v in acc._asdict().items()})
    f = {k: np.asarray(v) for k, v in final._asdict().items()}
    n, dt = sim.n_samples, sim.dt
    m = min(criteria.tail_samples, n)
    theta = np.asarray(theta, np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        y_max = a.y_max.astype(np.float64)
        overshoot, sse, settled, settling, t63 = _common(
            sim, y_max, a.tail.astype(np.float64) / m, a.last_outside, n, dt,
            a.t63_index, theta)
        nan = np.full(y_max.shape, np.nan)
        return ResponseMetrics(
            finite=f["alive"].astype(bool),
            iae=a.abs_e.astype(np.float64) * dt,
            overshoot_pct=overshoot, sse_pct=sse, settling_time=settling, settled=settled,
            crossings=a.crossings.astype(np.int64), t63=t63,
            attenuation_ratio=nan, oscillation_period=nan.copy(),
            control_rms=np.sqrt(a.u_sq.astype(np.float64) / n),
            y_max=y_max, y_min=a.y_min.astype(np.float64),
            y_final=f["y"].astype(np.float64),
        )


def peak_features(y: np.ndarray, dt: float, sim: SimConfig, criteria: Criteria):
    """Attenuation ratio and period from the first two prominent peaks, per lane."""
    y = np.asarray(y, np.float64)
    r, sr = sim.setpoint, sim.setpoint_scale
    att = np.zeros(y.shape[0])
    period = np.zeros(y.shape[0])
    for i in range(y.shape[0]):
        if not np.all(np.isfinite(y[i])):
            continue
        peaks, _ = scipy.signal.find_peaks(y[i], prominence=criteria.peak_prominence * sr)
        if len(peaks) >= 2:
            p1, p2 = peaks[0], peaks[1]
            att[i] = abs(y[i, p2] - r) / max(abs(y[i, p1] - r), 1e-12)
            period[i] = (p2 - p1) * dt
    return att, period


def from_trajectory(y, u, e, finite, theta, sim: SimConfig, criteria: Criteria,
                    stride: int = 1) -> ResponseMetrics:
    """S1 metrics from sampled signals [lanes, N], keeping every ``stride``-th sample.

    With stride 1 this equals the scoring path (plus the peak features); a stride of
    10 at dt = 0.1 s reproduces statistics computed from 1-second curves.
    """
    y = np.asarray(y, np.float64)[:, ::stride]
    u = np.asarray(u, np.float64)[:, ::stride]
    e = np.asarray(e, np.float64)[:, ::stride]
    n = y.shape[1]
    dt = sim.dt * stride
    theta = np.asarray(theta, np.float64)
    r, sr = sim.setpoint, sim.setpoint_scale
    m = min(criteria.tail_samples, n)
    outside = np.abs(y - r) > criteria.band * sr
    idx = np.arange(n)
    last_outside = np.max(np.where(outside, idx, -1), axis=1)
    # Crossings: sign of each significant sample vs the previous significant one.
    sign = np.where(y - r > 0, 1, -1)
    last_sig = np.maximum.accumulate(np.where(outside, idx, -1), axis=1)
    prev_sig = np.concatenate([np.full((y.shape[0], 1), -1), last_sig[:, :-1]], axis=1)
    prev_sign = np.take_along_axis(sign, np.maximum(prev_sig, 0), axis=1)
    crossings = np.sum(outside & (prev_sig >= 0) & (prev_sign != sign), axis=1)
    k_theta_ok = (idx[None, :] * dt) >= theta[:, None]
    reached = k_theta_ok & (y >= criteria.t63_level * r)
    t63_index = np.where(reached.any(axis=1), np.argmax(reached, axis=1), -1)
    with np.errstate(invalid="ignore", over="ignore"):
        overshoot, sse, settled, settling, t63 = _common(
            sim, y.max(axis=1), y[:, n - m:].mean(axis=1), last_outside, n, dt,
            t63_index, theta)
        att, period = peak_features(y, dt, sim, criteria)
        return ResponseMetrics(
            finite=np.asarray(finite, bool), iae=np.sum(np.abs(e), axis=1) * dt,
            overshoot_pct=overshoot, sse_pct=sse, settling_time=settling, settled=settled,
            crossings=crossings.astype(np.int64), t63=t63,
            attenuation_ratio=att, oscillation_period=period,
            control_rms=np.sqrt(np.mean(u * u, axis=1)),
            y_max=y.max(axis=1), y_min=y.min(axis=1), y_final=y[:, -1],
        )
