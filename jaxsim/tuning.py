"""Model-based PID tuning rules for FOPDT and SOPDT plants (vectorized NumPy).

Two rules, both returning gains of the ideal parallel PID of S7,
``u = Kp e + Ki ∫e dt + Kd de/dt``:

* IMC (S3, eq. S9), the reference controller of the paper: its balanced style
  builds the frozen benchmark cases, the SFT targets and the gain reference of
  the reward (S30).
* SIMC, Skogestad's rule (S. Skogestad, "Simple analytic rules for model
  reduction and PID controller tuning", J. Process Control 13 (2003) 291-309),
  as an independent second rule.

Inputs are columnar: ``system`` holds ``"fopdt"`` or ``"sopdt"`` per row, ``t`` is
read for FOPDT rows and ``tau1``/``tau2`` for SOPDT rows (the unused columns may be
NaN). Scalars broadcast against the other columns.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "IMC_MULTIPLIERS",
    "characteristic_time",
    "imc_gains",
    "lambda_imc",
    "round_significant",
    "simc_gains",
]

IMC_MULTIPLIERS: dict[str, float] = {
    "aggressive": 0.8,
    "balanced": 2.0,
    "conservative": 5.0,
}
"""Closed-loop time-constant multipliers m of S9: lambda = m max(theta, 0.1 Tc)."""

_SYSTEMS = ("fopdt", "sopdt")


# --------------------------------------------------------------------------- inputs


def _columns(system: Any, **columns: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Broadcasts the columns to one 1-D length and checks the system labels."""
    sys_arr = np.atleast_1d(np.asarray(system, dtype=object))
    if sys_arr.ndim != 1:
        raise ValueError(f"system must be 1-D, got shape {sys_arr.shape}")
    floats = {}
    for name, value in columns.items():
        arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
        if arr.ndim != 1:
            raise ValueError(f"{name} must be a scalar or 1-D, got shape {arr.shape}")
        floats[name] = arr
    lengths = {len(sys_arr), *(len(a) for a in floats.values())} - {1}
    if len(lengths) > 1:
        shapes = {"system": len(sys_arr), **{n: len(a) for n, a in floats.items()}}
        raise ValueError(f"columns have different lengths: {shapes}")
    n = lengths.pop() if lengths else 1
    sys_arr = np.broadcast_to(sys_arr, (n,))
    labels = np.empty(n, dtype=object)
    for i, s in enumerate(sys_arr):
        label = s.strip().lower() if isinstance(s, str) else s
        if label not in _SYSTEMS:
            raise ValueError(f"system must be 'fopdt' or 'sopdt', got {s!r} at row {i}")
        labels[i] = label
    return labels, {name: np.broadcast_to(a, (n,)) for name, a in floats.items()}


def _require(
    name: str, values: np.ndarray, mask: np.ndarray, ok: np.ndarray, what: str
) -> None:
    """Raises a ValueError naming the first row of ``mask`` where ``ok`` fails."""
    bad = np.flatnonzero(mask & ~ok)
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{name} must be {what}, got {float(values[i])!r} at row {i}")


def _validated_plants(
    system: Any, k: Any, t: Any, tau1: Any, tau2: Any, theta: Any
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    labels, c = _columns(system, k=k, t=t, tau1=tau1, tau2=tau2, theta=theta)
    everywhere = np.ones(len(labels), dtype=bool)
    fo = labels == "fopdt"
    with np.errstate(invalid="ignore"):
        _require(
            "k",
            c["k"],
            everywhere,
            np.isfinite(c["k"]) & (c["k"] > 0),
            "finite and > 0",
        )
        _require(
            "theta",
            c["theta"],
            everywhere,
            np.isfinite(c["theta"]) & (c["theta"] >= 0),
            "finite and >= 0",
        )
        _require(
            "t",
            c["t"],
            fo,
            np.isfinite(c["t"]) & (c["t"] > 0),
            "finite and > 0 for an FOPDT row",
        )
        for name in ("tau1", "tau2"):
            _require(
                name,
                c[name],
                ~fo,
                np.isfinite(c[name]) & (c[name] > 0),
                "finite and > 0 for an SOPDT row",
            )
    return labels, c


def _validated_times(system: Any, t: Any, tau1: Any, tau2: Any):
    labels, c = _columns(system, t=t, tau1=tau1, tau2=tau2)
    fo = labels == "fopdt"
    with np.errstate(invalid="ignore"):
        _require(
            "t",
            c["t"],
            fo,
            np.isfinite(c["t"]) & (c["t"] > 0),
            "finite and > 0 for an FOPDT row",
        )
        for name in ("tau1", "tau2"):
            _require(
                name,
                c[name],
                ~fo,
                np.isfinite(c[name]) & (c[name] > 0),
                "finite and > 0 for an SOPDT row",
            )
    return labels, c


def _multiplier(style: str) -> float:
    try:
        return IMC_MULTIPLIERS[style]
    except (KeyError, TypeError):
        raise ValueError(
            f"style must be one of {sorted(IMC_MULTIPLIERS)}, got {style!r}"
        ) from None


# --------------------------------------------------------------------------- rounding


def round_significant(x: Any, sig: int = 6) -> np.ndarray:
    """Rounds to ``sig`` significant digits exactly as ``float(f"{v:.{sig}g}")``.

    String formatting (correctly rounded decimal conversion) is what produced the
    frozen ``imc_*`` columns, so it is used here rather than ``np.round`` with a
    per-element decimal count, which can differ in the last digit.
    """
    if not isinstance(sig, (int, np.integer)) or sig < 1:
        raise ValueError(f"round_sig must be a positive integer or None, got {sig!r}")
    arr = np.asarray(x, dtype=np.float64)
    flat = [float(f"{v:.{int(sig)}g}") for v in arr.ravel().tolist()]
    return np.asarray(flat, dtype=np.float64).reshape(arr.shape)


def _rounded(gains: Sequence[np.ndarray], round_sig: int | None):
    if round_sig is None:
        return tuple(np.asarray(g, dtype=np.float64) for g in gains)
    return tuple(round_significant(g, round_sig) for g in gains)


# --------------------------------------------------------------------------- IMC


def characteristic_time(system: Any, t: Any, tau1: Any, tau2: Any) -> np.ndarray:
    """Characteristic time Tc in s: T for FOPDT rows, tau1 + tau2 for SOPDT rows."""
    labels, c = _validated_times(system, t, tau1, tau2)
    return np.where(labels == "fopdt", c["t"], c["tau1"] + c["tau2"])


def lambda_imc(
    system: Any, t: Any, tau1: Any, tau2: Any, theta: Any, style: str = "balanced"
) -> np.ndarray:
    """IMC closed-loop time constant of S9 in s: lambda = m max(theta, 0.1 Tc).

    m is ``IMC_MULTIPLIERS[style]`` (0.8 aggressive, 2 balanced, 5 conservative).
    """
    m = _multiplier(style)
    tc = characteristic_time(system, t, tau1, tau2)
    theta = np.broadcast_to(np.asarray(theta, dtype=np.float64), tc.shape)
    with np.errstate(invalid="ignore"):
        _require(
            "theta",
            theta,
            np.ones(tc.shape, bool),
            np.isfinite(theta) & (theta >= 0),
            "finite and >= 0",
        )
    return m * np.maximum(theta, 0.1 * tc)


def imc_gains(
    system: Any,
    k: Any,
    t: Any,
    tau1: Any,
    tau2: Any,
    theta: Any,
    style: str = "balanced",
    round_sig: int | None = 6,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IMC PID gains of S3 (eq. S9), ideal parallel form.

    FOPDT K e^{-θs}/(Ts+1)::

        Kc = (T + θ/2) / (K (λ + θ/2)),  τI = T + θ/2,  τD = T θ / (2T + θ)

    SOPDT K e^{-θs}/((τ1 s+1)(τ2 s+1))::

        Kc = (τ1 + τ2) / (K (λ + θ)),   τI = τ1 + τ2,  τD = τ1 τ2 / (τ1 + τ2)

    with λ = m max(θ, 0.1 Tc) and Kp = Kc, Ki = Kc/τI, Kd = Kc τD. Rounding (when
    ``round_sig`` is set) is applied to each final gain, computed from unrounded
    intermediates; with the default 6 digits this reproduces the ``imc_kp/ki/kd``
    columns of the frozen cases exactly.

    Args:
      system: "fopdt"/"sopdt" per row.
      k: process gain K [-], > 0.
      t: FOPDT time constant T [s] (read on FOPDT rows).
      tau1, tau2: SOPDT time constants [s] (read on SOPDT rows).
      theta: dead time θ [s], >= 0.
      style: "aggressive" | "balanced" | "conservative".
      round_sig: significant digits of the returned gains, or None for full
        precision.

    Returns:
      (kp [-], ki [1/s], kd [s]) as float64 arrays of the common row count.
    """
    m = _multiplier(style)
    labels, c = _validated_plants(system, k, t, tau1, tau2, theta)
    fo = labels == "fopdt"
    k, th = c["k"], c["theta"]
    # Unused columns may hold NaN; substitute harmless values before the formulas.
    t_ = np.where(fo, c["t"], 1.0)
    t1 = np.where(fo, 1.0, c["tau1"])
    t2 = np.where(fo, 1.0, c["tau2"])
    tc = np.where(fo, t_, t1 + t2)
    lam = m * np.maximum(th, 0.1 * tc)

    kc_f = (t_ + th / 2) / (k * (lam + th / 2))
    ti_f = t_ + th / 2
    td_f = t_ * th / (2 * t_ + th)
    kc_s = (t1 + t2) / (k * (lam + th))
    ti_s = t1 + t2
    td_s = t1 * t2 / (t1 + t2)

    kc = np.where(fo, kc_f, kc_s)
    ti = np.where(fo, ti_f, ti_s)
    td = np.where(fo, td_f, td_s)
    return _rounded((kc, kc / ti, kc * td), round_sig)


# --------------------------------------------------------------------------- SIMC


def simc_gains(
    system: Any,
    k: Any,
    t: Any,
    tau1: Any,
    tau2: Any,
    theta: Any,
    tau_c: Any = None,
    round_sig: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Skogestad's SIMC gains (J. Process Control 13 (2003) 291-309), parallel form.

    FOPDT, PI control (Skogestad's Table 3, first-order row)::

        Kc = τ1 / (K (τc + θ)),  τI = min(τ1, 4 (τc + θ)),  τD = 0

    SOPDT, PID in the series (cascade) form Kc (1 + 1/(τI s)) (τD s + 1) with the
    dominant lag τ1 = max(tau1, tau2) and τ2 = min(tau1, tau2)::

        Kc = τ1 / (K (τc + θ)),  τI = min(τ1, 4 (τc + θ)),  τD = τ2

    The series form is expanded into the ideal parallel PID of S7:
    Kp = Kc (1 + τD/τI), Ki = Kc/τI, Kd = Kc τD.

    Args:
      system, k, t, tau1, tau2, theta: as for :func:`imc_gains`.
      tau_c: desired closed-loop time constant τc [s], scalar or per row. The
        default is Skogestad's "tight control" choice τc = θ; rows with θ = 0
        then need an explicit τc > 0.
      round_sig: significant digits of the returned gains, or None (default).

    Returns:
      (kp [-], ki [1/s], kd [s]) as float64 arrays.
    """
    labels, c = _validated_plants(system, k, t, tau1, tau2, theta)
    fo = labels == "fopdt"
    k, th = c["k"], c["theta"]
    if tau_c is None:
        tau_c = th
    tau_c = np.broadcast_to(np.asarray(tau_c, dtype=np.float64), th.shape)
    with np.errstate(invalid="ignore"):
        _require(
            "tau_c",
            tau_c,
            np.ones(th.shape, bool),
            np.isfinite(tau_c) & (tau_c >= 0),
            "finite and >= 0",
        )
        _require(
            "tau_c",
            tau_c,
            np.ones(th.shape, bool),
            tau_c + th > 0,
            "> 0 where theta == 0 (the default tau_c = theta is 0 there)",
        )
    lag1 = np.where(fo, c["t"], np.fmax(c["tau1"], c["tau2"]))
    lag2 = np.where(fo, 0.0, np.fmin(c["tau1"], c["tau2"]))
    kc = lag1 / (k * (tau_c + th))
    ti = np.minimum(lag1, 4.0 * (tau_c + th))
    td = lag2
    return _rounded((kc * (1.0 + td / ti), kc / ti, kc * td), round_sig)
