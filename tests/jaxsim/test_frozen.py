"""The frozen cases of the paper (benchmark/data) and its Table 1, through jaxsim.evaluate.

``evaluation_cases.csv`` (200 rows) and ``demonstration_cases.csv`` (20 rows) carry, for
the perturbed initial controller and the balanced IMC controller, the metrics the
authors' simulator produced at the canonical settings (S2: setpoint 1, 4000 s, 40,001
samples, |y| bound 3). Table 1 prints IAE, overshoot and steady-state error of four
representative cases (C1-C4) rounded to two decimals.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

import jaxsim

DATA = Path(__file__).resolve().parents[2] / "benchmark" / "data"
# The paper horizon; max_theta fixes the delay buffer (largest frozen theta: 199.5 s).
CONFIG = jaxsim.EvalConfig(features=False, max_theta=200.0)
ONE_SECOND = jaxsim.EvalConfig(sample_interval=1.0, max_theta=200.0)
CONTROLLERS = ("init", "imc")
INPUTS = ("system", "k", "t", "tau1", "tau2", "theta")


def _read(name: str) -> dict[str, np.ndarray]:
    with open(DATA / name, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    cols = {}
    for key in rows[0]:
        values = [r[key] for r in rows]
        try:
            cols[key] = np.array([float(v) if v != "" else math.nan for v in values])
        except ValueError:
            cols[key] = np.array(values, dtype=object)
    return cols


@pytest.fixture(scope="module")
def frozen():
    parts = [_read("evaluation_cases.csv"), _read("demonstration_cases.csv")]
    assert [len(p["case_id"]) for p in parts] == [200, 20]
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    results = {}
    for pre in CONTROLLERS:
        gains = [cols[f"{pre}_{g}"] for g in ("kp", "ki", "kd")]
        out = jaxsim.evaluate(*(cols[c] for c in INPUTS), *gains, config=CONFIG)
        sopdt = cols["system"] == "sopdt"
        plants = jaxsim.PlantBatch(cols["k"], np.where(sopdt, cols["tau1"], cols["t"]),
                                   np.where(sopdt, cols["tau2"], 0.0), cols["theta"])
        m = jaxsim.simulate_metrics(plants, jaxsim.Gains(*gains), CONFIG)
        results[pre] = (out, m)
    return cols, results


def _bool(col) -> np.ndarray:
    assert set(col) <= {"True", "False"}
    return np.asarray(col) == "True"


@pytest.mark.parametrize("pre", CONTROLLERS)
def test_frozen_metrics(frozen, pre):
    cols, results = frozen
    out, m = results[pre]
    assert out["finite"].all()
    iae = cols[f"{pre}_iae"]
    np.testing.assert_array_less(np.abs(out["iae"] / iae - 1.0), 1e-9)
    np.testing.assert_allclose(out["overshoot_pct"], cols[f"{pre}_overshoot_pct"], rtol=0, atol=1e-7)
    np.testing.assert_allclose(out["sse_pct"], cols[f"{pre}_sse_pct"], rtol=0, atol=1e-7)
    # Sample-index quantities: exact (empty / NaN when unsettled or never reached).
    np.testing.assert_array_equal(out["settling_time"], cols[f"{pre}_settling_time"])
    np.testing.assert_array_equal(out["settled"], _bool(cols[f"{pre}_settled"]))
    np.testing.assert_array_equal(out["crossings"], cols[f"{pre}_crossings"].astype(np.int64))
    np.testing.assert_array_equal(out["t63"], cols[f"{pre}_t63"])
    np.testing.assert_allclose(out["control_rms"], cols[f"{pre}_control_rms"], rtol=1e-9)
    np.testing.assert_allclose(m.y_max, cols[f"{pre}_max"], rtol=1e-9)
    np.testing.assert_allclose(m.y_final, cols[f"{pre}_final"], rtol=1e-9)
    np.testing.assert_array_equal(m.iae, out["iae"])


def test_frozen_data_has_unsettled_cases(frozen):
    cols, results = frozen
    unsettled = np.isnan(cols["init_settling_time"])
    assert unsettled.sum() >= 1
    assert not results["init"][0]["settled"][unsettled].any()


# Table 1 of the paper, Initial and IMC rows: (Kp, Ki, Kd, IAE, Mp %, e_ss %).
TABLE1 = {
    "C1": {"init": (0.845, 0.015, 61.287, 437.56, 44.58, 0.06),
           "imc": (1.758, 0.007, 61.287, 214.58, 0.43, 0.00)},
    "C2": {"init": (5.179, 0.120, 186.774, 185.45, 54.16, 0.00),
           "imc": (5.179, 0.015, 65.660, 92.65, 1.20, 0.00)},
    "C3": {"init": (1.885, 0.004, 60.202, 625.89, 0.00, 1.11),
           "imc": (1.885, 0.014, 60.202, 176.05, 1.89, 0.00)},
    "C4": {"init": (0.913, 0.066, 10.776, 33.12, 27.57, 0.00),
           "imc": (2.133, 0.066, 10.776, 16.20, 7.74, 0.00)},
}
# Processes of Figure 3 / Table 1, as printed (3 decimals), to locate C2 and C4.
C2_PROCESS = {"k": 0.839, "t": 336.266, "theta": 26.35}
C4_PROCESS = {"k": 1.620, "tau1": 6.257, "tau2": 26.231, "theta": 2.903}
HALF_UNIT = 0.005 + 1e-9  # a value printed with two decimals is within half a unit


def _printed_as(value: float, printed: float) -> bool:
    """``value`` printed with two decimals gives ``printed``. The table was rounded
    from 3-decimal figures in at least one place (C3 IMC overshoot 1.88483 -> 1.885 ->
    "1.89"), so rounding the 3-decimal value counts too."""
    value = float(value)
    return abs(value - printed) <= HALF_UNIT or abs(round(value, 3) - printed) <= HALF_UNIT


def _match(cols, process: dict) -> int:
    hit = np.ones(len(cols["k"]), bool)
    for name, value in process.items():
        hit &= np.round(cols[name], 3) == value
    rows = np.flatnonzero(hit)
    assert len(rows) == 1, (process, rows)
    return int(rows[0])


@pytest.fixture(scope="module")
def table_rows(frozen):
    cols, _ = frozen
    ids = list(cols["case_id"][:200])
    rows = {"C1": ids.index("first_order_000018"), "C3": ids.index("second_order_000014"),
            "C2": _match(cols, C2_PROCESS), "C4": _match(cols, C4_PROCESS)}
    assert cols["case_id"][rows["C2"]] != cols["case_id"][rows["C1"]]
    return rows


@pytest.mark.parametrize("case", sorted(TABLE1))
@pytest.mark.parametrize("pre", CONTROLLERS)
def test_table1(frozen, table_rows, case, pre):
    cols, results = frozen
    out, _ = results[pre]
    i = table_rows[case]
    kp, ki, kd, iae, mp, ess = TABLE1[case][pre]
    # The printed gains are the full-precision frozen gains rounded to 3 decimals.
    for g, printed in zip(("kp", "ki", "kd"), (kp, ki, kd)):
        assert round(float(cols[f"{pre}_{g}"][i]), 3) == pytest.approx(printed, abs=1e-12)
    assert _printed_as(out["iae"][i], iae)
    assert _printed_as(out["overshoot_pct"][i], mp)
    if (case, pre) != ("C1", "init"):  # see test_table1_sse_resolution
        assert _printed_as(out["sse_pct"][i], ess)


def _one_second_sse(cols, i, pre):
    """The same S1 path evaluate uses (simulate_metrics), on 1-second samples."""
    sopdt = cols["system"][i] == "sopdt"
    plants = jaxsim.PlantBatch(*(np.array([v]) for v in (
        cols["k"][i], cols["tau1"][i] if sopdt else cols["t"][i],
        cols["tau2"][i] if sopdt else 0.0, cols["theta"][i])))
    gains = jaxsim.Gains(*(cols[f"{pre}_{g}"][i:i + 1] for g in ("kp", "ki", "kd")))
    return float(jaxsim.simulate_metrics(plants, gains, ONE_SECOND).sse_pct[0])


def test_table1_sse_resolution(frozen, table_rows):
    """C1's initial e_ss is printed as 0.06: the mean of the last 100 one-second
    samples; at full resolution (the last 10 s) S1 gives 0.074. C3's 1.11 is the
    full-resolution value."""
    cols, results = frozen
    out = results["init"][0]
    c1, c3 = table_rows["C1"], table_rows["C3"]
    assert round(float(out["sse_pct"][c1]), 3) == pytest.approx(0.074, abs=1e-12)
    assert _printed_as(_one_second_sse(cols, c1, "init"), 0.06)
    assert not _printed_as(out["sse_pct"][c1], 0.06)
    assert _printed_as(out["sse_pct"][c3], 1.11)
