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
_TRUE = {"1", "true", "t", "yes", "y"}
_FALSE = {"", "0", "false", "f", "no", "n"}


def _float(path: str, row: int, name: str, text: str) -> float:
    text = text.strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{path}: row {row}: column {name!r}: not a number: {text!r}") from None


def read_input(path: str) -> dict[str, Any]:
    """Read the input columns; blank numeric cells are NaN, a blank completion is None.

    Raises:
      ValueError: a required column is missing or a cell is not a number (row named).
    """
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        rows = list(reader)
    missing = [c for c in convert.INPUT_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; have {header}")
    cols: dict[str, Any] = {"system": [r["system"].strip().lower() for r in rows]}
    for name in _FLOAT_INPUTS:
        cols[name] = np.array([_float(path, i, name, r[name] or "") for i, r in enumerate(rows)])
    if "prev_iae" in header:
        cols["prev_iae"] = np.array(
            [_float(path, i, "prev_iae", r["prev_iae"] or "") for i, r in enumerate(rows)]
        )
    if "completion" in header:
        cols["completion"] = [r["completion"] if r["completion"] else None for r in rows]
    if "truncated" in header:
        flags = []
        for i, r in enumerate(rows):
            text = (r["truncated"] or "").strip().lower()
            if text not in _TRUE | _FALSE:
                raise ValueError(f"{path}: row {i}: column 'truncated': not a boolean: {text!r}")
            flags.append(text in _TRUE)
        cols["truncated"] = np.array(flags, dtype=bool)
    return cols


def score_in_chunks(client: Any, cols: Mapping[str, Any], chunk: int) -> dict[str, np.ndarray]:
    """``client.score`` over slices of at most ``chunk`` rows, concatenated in order."""
    n = len(cols["system"])
    if n == 0:
        raise ValueError("the input CSV has no rows")
    parts = []
    with tqdm(total=n, unit="row", desc="scoring", disable=n <= chunk) as bar:
        for start in range(0, n, chunk):
            piece = {
                name: (None if v is None else v[start : start + chunk]) for name, v in cols.items()
            }
            parts.append(client.score(**piece))
            bar.update(len(piece["system"]))
    return {key: np.concatenate([np.asarray(p[key]) for p in parts]) for key in parts[0]}


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "True" if v else "False"
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return str(v)


def write_output(path: str, out: Mapping[str, np.ndarray]) -> None:
    """Write every column of ``out`` in order (the keys of ``jaxsim.evaluate``)."""
    names = list(out)
    n = len(out[names[0]])
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(names)
        for i in range(n):
            w.writerow([_cell(out[name][i]) for name in names])
