"""``python -m jaxsim evaluate IN.csv -o OUT.csv`` in a subprocess."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxsim
from tests.helpers import SHORT_N_SAMPLES, SHORT_SIM_TIME

DATA = Path(__file__).resolve().parents[2] / "benchmark" / "data"
INPUTS = ["system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd"]
# The output columns as the contract documents them: the inputs (then the optional
# completion/truncated columns when present), then these, in this order.
RESULTS = [
    "finite", "iae", "overshoot_pct", "sse_pct", "settling_time", "settled", "success",
    "crossings", "t63", "attenuation_ratio", "oscillation_period", "control_rms",
    "routh_stable", "phase_margin_deg", "crossover_rad_s", "gain_margin",
    "delay_margin_s", "reward", "r_stab", "r_perf", "r_iae", "r_gain", "r_fmt", "q",
    "failure_reason",
]
# Short horizon and no peak features (no trajectory kernels): the CLI's wiring is the
# point here; the simulation itself is checked in test_simulate/test_metrics.
SHORT = ["--sim-time", str(SHORT_SIM_TIME), "--n-samples", str(SHORT_N_SAMPLES),
         "--no-features"]
CONFIG = jaxsim.EvalConfig(sim=jaxsim.SimConfig(sim_time=SHORT_SIM_TIME,
                                                n_samples=SHORT_N_SAMPLES), features=False)


def _frozen_rows():
    with open(DATA / "evaluation_cases.csv", newline="", encoding="utf-8") as fh:
        ev = list(csv.DictReader(fh))
    with open(DATA / "demonstration_cases.csv", newline="", encoding="utf-8") as fh:
        demo = list(csv.DictReader(fh))
    rows = []
    for src in (ev[0], ev[150], demo[13]):
        row = {c: src[c] for c in INPUTS[:6]}
        row.update(kp=src["init_kp"], ki=src["init_ki"], kd=src["init_kd"])
        rows.append(row)
    return rows


GOOD = {"system": "fopdt", "k": "1.2", "t": "20", "tau1": "", "tau2": "", "theta": "3.5",
        "kp": "0.9", "ki": "0.04", "kd": "2"}
# (row overrides, column the error must name)
BAD = [({"k": ""}, "k"), ({"theta": "abc"}, "theta"), ({"t": "-5"}, "t"),
       ({"system": "thirdorder"}, "system"), ({"ki": ""}, "ki")]
COMPLETIONS = [("P:1.1; I:0.05; D:3", ""), ("I would increase the gain.", ""),
               ("P:1.1; I:0.05; D:3", "true")]


def _input_rows():
    rows = [dict(r, completion="", truncated="") for r in _frozen_rows()]
    for over, _ in BAD:
        rows.append(dict(GOOD, **over, completion="", truncated=""))
    for text, trunc in COMPLETIONS:
        rows.append(dict(GOOD, completion=text, truncated=trunc))
    return rows


def _write(path: Path, rows, columns):
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def _run(*args):
    return subprocess.run([sys.executable, "-m", "jaxsim", *args], capture_output=True,
                          text=True, timeout=300)


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    rows = _input_rows()
    columns = INPUTS + ["completion", "truncated"]
    _write(tmp / "in.csv", rows, columns)
    proc = _run("evaluate", str(tmp / "in.csv"), "-o", str(tmp / "out.csv"), *SHORT)
    with open(tmp / "out.csv", newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        body = list(reader)
    return rows, proc, header, body


def test_exit_code_and_columns(cli):
    rows, proc, header, body = cli
    assert proc.returncode == 0, proc.stderr
    assert header == INPUTS + ["completion", "truncated"] + RESULTS
    assert len(body) == len(rows)
    assert all(len(line) == len(header) for line in body)


def test_inputs_echoed_in_order(cli):
    rows, _, header, body = cli
    for row, line in zip(rows, body):
        for c in INPUTS + ["completion", "truncated"]:
            assert line[header.index(c)] == row[c]


def _as_expected(value):
    """An in-process value as the CSV cell would read back (NaN -> empty)."""
    if isinstance(value, (bool, np.bool_)):
        return "True" if value else "False"
    if isinstance(value, str):
        return value
    v = float(value)
    return "" if math.isnan(v) else v


def test_numbers_equal_in_process_evaluate(cli):
    rows, _, header, body = cli
    cols = {c: [r[c] for r in rows] for c in INPUTS}
    completion = [r["completion"] or None for r in rows]
    out = jaxsim.evaluate(**cols, completion=completion,
                          truncated=[r["truncated"] for r in rows], config=CONFIG,
                          errors="mark")
    n_checked = 0
    for i, line in enumerate(body):
        for c in RESULTS:
            cell, expected = line[header.index(c)], _as_expected(out[c][i])
            if isinstance(expected, float):
                assert float(cell) == expected, (i, c)  # repr round-trips exactly
                n_checked += 1
            else:
                assert cell == expected, (i, c)
    assert n_checked > 60
    # The frozen rows really were simulated.
    for i in range(3):
        assert line_value(header, body[i], "finite") == "True"
        assert float(line_value(header, body[i], "iae")) > 0


def line_value(header, line, column):
    return line[header.index(column)]


def test_bad_rows_are_reported(cli):
    rows, proc, header, body = cli
    first_bad = 3
    for j, (_, column) in enumerate(BAD):
        i = first_bad + j
        reason = line_value(header, body[i], "failure_reason")
        assert reason.startswith("invalid_input"), reason
        assert f"'{column}'" in reason or f" {column}" in reason, reason
        assert line_value(header, body[i], "iae") == ""
        assert f"data row {i + 1} " in proc.stderr or f"row {i + 1}:" in proc.stderr, proc.stderr
    good = [i for i in range(len(rows)) if not first_bad <= i < first_bad + len(BAD)]
    for i in good:
        assert not line_value(header, body[i], "failure_reason").startswith("invalid_input")


def test_completions_are_parsed(cli):
    _, _, header, body = cli
    canonical, unparseable, truncated = body[-3:]
    assert line_value(header, canonical, "r_fmt") == "1.0"
    assert line_value(header, canonical, "finite") == "True"
    assert line_value(header, unparseable, "failure_reason") == "parse_error"
    assert float(line_value(header, unparseable, "reward")) == -1.0
    assert float(line_value(header, truncated, "r_fmt")) == 0.0
    # Same gains as the canonical reply: same simulation.
    assert line_value(header, truncated, "iae") == line_value(header, canonical, "iae")


def test_help_lists_every_output_column():
    proc = _run("evaluate", "--help")
    assert proc.returncode == 0
    for c in INPUTS + RESULTS:
        assert c in proc.stdout, c


def test_missing_required_column(tmp_path):
    rows = [dict(GOOD)]
    columns = [c for c in INPUTS if c != "kp"]
    _write(tmp_path / "in.csv", rows, columns)
    proc = _run("evaluate", str(tmp_path / "in.csv"), "-o", str(tmp_path / "out.csv"), *SHORT)
    assert proc.returncode != 0
    assert "kp" in proc.stderr
    assert not (tmp_path / "out.csv").exists()
