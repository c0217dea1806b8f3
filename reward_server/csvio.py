"""CSV in and out for ``python -m reward_server score``, in the format of ``jaxsim evaluate``.

Plain ``csv`` + numpy, so the scoring command never imports JAX.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from tqdm import tqdm

from reward_server import convert

_FLOAT_INPUTS = ("k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd")
REQUIRED = ("system", "k", "theta", "kp", "ki", "kd")
OPTIONAL = ("prev_iae", "completion", "truncated")


def _float(path: str, row: int, name: str, text: str | None) -> float:
    text = (text or "").strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ValueError(
            f"{path}: data row {row + 1} (line {row + 2}): column {name!r}: not a number: {text!r}"
        ) from None


def read_input(path: str) -> tuple[dict[str, list], dict[str, Any]]:
    """Read IN.csv as ``python -m jaxsim evaluate`` does.

    Returns the raw cells (echoed unchanged into OUT.csv) and the columns for
    :meth:`RewardClient.score` (numbers parsed, blank cells NaN, a blank completion
    None, i.e. scored from kp/ki/kd).

    Raises:
      ValueError: a required column is missing or a cell is not a number (row named).
    """
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None:
            raise ValueError(f"{path}: empty file (a header row is required)")
        header = [h.strip() for h in reader.fieldnames]
        rows = [{(k or "").strip(): v for k, v in row.items()} for row in reader]
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise ValueError(f"{path}: missing required column(s): {', '.join(missing)}")
    present = [c for c in convert.INPUT_COLUMNS if c in header] + [
        c for c in OPTIONAL if c in header
    ]
    raw = {c: [row.get(c) for row in rows] for c in present}
    cols: dict[str, Any] = {
        "system": [(v or "").strip().lower() for v in raw["system"]]
    }
    for name in _FLOAT_INPUTS:
        cells = raw.get(name, [None] * len(rows))
        cols[name] = np.array([_float(path, i, name, v) for i, v in enumerate(cells)])
    if "prev_iae" in raw:
        cols["prev_iae"] = np.array(
            [_float(path, i, "prev_iae", v) for i, v in enumerate(raw["prev_iae"])]
        )
    if "completion" in raw:
        cols["completion"] = [
            v if (v is not None and v.strip()) else None for v in raw["completion"]
        ]
    if "truncated" in raw:
        flags = []
        for i, v in enumerate(raw["truncated"]):
            try:
                flags.append(convert.as_bool(v))
            except ValueError as exc:
                raise ValueError(
                    f"{path}: data row {i + 1}: column 'truncated': {exc}"
                ) from None
        cols["truncated"] = np.array(flags, dtype=bool)
    return raw, cols


def score_in_chunks(
    client: Any, cols: Mapping[str, Any], chunk: int
) -> dict[str, np.ndarray]:
    """``client.score`` over slices of at most ``chunk`` rows, concatenated in order."""
    n = len(cols["system"])
    if n == 0:
        raise ValueError("the input CSV has no rows")
    if chunk < 1:
        raise ValueError(f"--chunk must be >= 1, got {chunk}")
    parts = []
    with tqdm(total=n, unit="row", desc="scoring", disable=n <= chunk) as bar:
        for start in range(0, n, chunk):
            piece = {name: v[start : start + chunk] for name, v in cols.items()}
            parts.append(client.score(**piece))
            bar.update(len(piece["system"]))
    return {
        key: np.concatenate([np.asarray(p[key]) for p in parts]) for key in parts[0]
    }


def _cell(v: Any) -> str:
    """A result cell as ``python -m jaxsim evaluate`` writes it (NaN as empty)."""
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "True" if v else "False"
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return "" if math.isnan(f) else repr(f)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return str(v)


def write_output(
    path: str, raw: Mapping[str, list], out: Mapping[str, np.ndarray]
) -> None:
    """Write OUT.csv: the inputs as given, the optional inputs present, then the results."""
    names = (
        list(convert.INPUT_COLUMNS)
        + [c for c in OPTIONAL if c in raw]
        + list(convert.METRIC_COLUMNS)
    )
    n = len(out["reward"])
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(names)
        for i in range(n):
            line = []
            for name in names:
                if name in convert.INPUT_COLUMNS or name in OPTIONAL:
                    cells = raw.get(name)
                    v = None if cells is None else cells[i]
                    line.append("" if v is None else v)
                else:
                    line.append(_cell(out[name][i]))
            w.writerow(line)
