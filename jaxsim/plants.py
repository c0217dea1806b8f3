"""Process models of eq. 6: FOPDT K e^{-θs}/(Ts+1) and SOPDT K e^{-θs}/((τ1 s+1)(τ2 s+1)).

One representation covers both: a plant with ``tau2 == 0`` is FOPDT with
``tau1 = T``. Columnar inputs (the CSV/``evaluate`` shape: ``system``, ``k``,
``t``, ``tau1``, ``tau2``, ``theta``) are converted here, with validation that
names the row and the column of every bad value.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

SYSTEMS = ("fopdt", "sopdt")


class PlantBatch(NamedTuple):
    """FOPDT/SOPDT plants; ``tau2 == 0`` means FOPDT (then ``tau1`` is T)."""

    k: np.ndarray  # [batch], process gain [-], finite and > 0
    tau1: np.ndarray  # [batch], s, > 0 (T for FOPDT)
    tau2: np.ndarray  # [batch], s, >= 0 (0 for FOPDT)
    theta: np.ndarray  # [batch], dead time in s, >= 0


class Gains(NamedTuple):
    """Ideal parallel PID gains of S7: u = Kp e + Ki ∫e dt + Kd de/dt."""

    kp: np.ndarray  # [batch], [-]
    ki: np.ndarray  # [batch], 1/s
    kd: np.ndarray  # [batch], s


class RowError(NamedTuple):
    row: int
    column: str
    message: str

    def __str__(self) -> str:
        return f"row {self.row}: column {self.column!r}: {self.message}"


def characteristic_time(plants: PlantBatch) -> np.ndarray:
    """T_c = T for FOPDT and τ1 + τ2 for SOPDT (S5.5, S20)."""
    return plants.tau1 + plants.tau2


def plants_from_columns(system, k, t, tau1, tau2, theta):
    """Columnar process description -> (PlantBatch, is_sopdt, list[RowError]).

    Rows with errors get NaN parameters; the caller decides whether to raise or to
    report them per row. ``t`` is read for FOPDT rows, ``tau1``/``tau2`` for SOPDT
    rows; the unused columns may hold anything (NaN, empty).
    """
    system = np.asarray(system, dtype=object).reshape(-1)
    n = system.shape[0]
    given = {"k": k, "t": t, "tau1": tau1, "tau2": tau2, "theta": theta}
    raw = {name: column_values(name, v, n, " (the length of 'system')") if v is not None else None
           for name, v in given.items()}
    errors: list[RowError] = []
    kind = np.array([str(s).strip().lower() for s in system], dtype=object)
    sopdt = kind == "sopdt"
    values = {name: _parse_numbers(name, arr, n, errors) for name, arr in raw.items()}
    non_numeric = {name: np.zeros(n, dtype=bool) for name in raw}
    for e in errors:
        non_numeric[e.column][e.row] = True

    def problem(name: str, row: int, value: float, positive: bool) -> str:
        """Why a value that failed the column check is bad."""
        if np.isnan(value) and (raw[name] is None or _is_blank(raw[name][row])):
            return "missing value"
        if not np.isfinite(value):
            return f"must be finite, got {float(value)!r}"
        return f"must be {'>' if positive else '>='} 0, got {float(value)!r}"

    known = np.isin(kind, list(SYSTEMS))
    for row in np.flatnonzero(~known):
        errors.append(RowError(int(row), "system", f"must be 'fopdt' or 'sopdt', got {system[row]!r}"))
    bad = ~known
    # Checked column by column; the messages (rare) row by row. Errors are sorted by
    # row at the end, so each row lists its problems in the order k, theta, t/tau1, tau2.
    for name, positive, applies in (("k", True, known), ("theta", False, known),
                                    ("t", True, known & ~sopdt), ("tau1", True, known & sopdt),
                                    ("tau2", True, known & sopdt)):
        v = values[name]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(v) & ((v > 0) if positive else (v >= 0))
        bad = bad | (applies & non_numeric[name])
        failing = applies & ~non_numeric[name] & ~ok
        for row in np.flatnonzero(failing):
            errors.append(RowError(int(row), name, problem(name, int(row), v[row], positive)))
        bad = bad | failing
    nan = np.full(n, np.nan)
    tau1_v = np.where(sopdt, values["tau1"], values["t"])
    tau2_v = np.where(sopdt, values["tau2"], 0.0)
    plants = PlantBatch(
        k=np.where(bad, nan, values["k"]),
        tau1=np.where(bad, nan, tau1_v),
        tau2=np.where(bad, nan, tau2_v),
        theta=np.where(bad, nan, values["theta"]),
    )
    errors.sort(key=lambda e: e.row)
    return plants, sopdt, errors


def _is_blank(v) -> bool:
    if v is None:
        return True
    if isinstance(v, str):
        return not v.strip()
    try:
        return bool(np.isnan(float(v)))
    except (TypeError, ValueError):
        return False


def column_values(name: str, values, n: int, expected: str = "") -> np.ndarray:
    """One input column as a 1-D array of ``n`` entries: a numeric array as it is (no
    copy), anything else as objects. A wrong length is a ValueError naming the column."""
    if isinstance(values, np.ndarray) and values.dtype.kind in "fiub":
        arr = values.reshape(-1)
    else:
        arr = np.asarray(values, dtype=object).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f"column {name!r} has {arr.shape[0]} values, expected {n}{expected}")
    return arr


def _parse_numbers(name: str, arr: np.ndarray | None, n: int, errors: list[RowError]) -> np.ndarray:
    """A column from ``column_values`` (or None) -> float64; non-numeric entries are
    reported and become NaN. A numeric array is converted in one step, objects one by one."""
    out = np.full(n, np.nan)
    if arr is None:
        return out
    if arr.dtype.kind in "fiub":
        return arr.astype(np.float64)
    for i, v in enumerate(arr):
        if _is_blank(v):
            continue
        try:
            out[i] = float(v)
        except (TypeError, ValueError):
            errors.append(RowError(i, name, f"not a number: {v!r}"))
    return out


def gains_from_columns(kp, ki, kd, n: int, errors: list[RowError] | None = None) -> Gains:
    """Columnar gains -> Gains (float64). Non-numeric entries are reported as errors.

    Non-finite and negative gains are *not* input errors: they are candidates the
    reward scores (sign rule, divergence), so they pass through unchanged.
    """
    errs: list[RowError] = [] if errors is None else errors
    cols = []
    for name, v in (("kp", kp), ("ki", ki), ("kd", kd)):
        arr = column_values(name, v, n) if v is not None else None
        cols.append(_parse_numbers(name, arr, n, errs))
    return Gains(*cols)
