"""Tuning rules: IMC against the frozen cases, SIMC against Skogestad's formulas."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from jaxsim import tuning

DATA = Path(__file__).resolve().parents[2] / "benchmark" / "data"


def _read(name):
    with open(DATA / name, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {key: [r[key] for r in rows] for key in rows[0]}

    def num(key):
        return np.array([float(v) if v != "" else np.nan for v in cols[key]])

    return cols["system"], {
        key: num(key)
        for key in (
            "k",
            "t",
            "tau1",
            "tau2",
            "theta",
            "imc_kp",
            "imc_ki",
            "imc_kd",
            "rho",
        )
    }


@pytest.mark.parametrize("name", ["evaluation_cases.csv", "demonstration_cases.csv"])
def test_imc_balanced_reproduces_frozen_gains_exactly(name):
    system, c = _read(name)
    kp, ki, kd = tuning.imc_gains(
        system,
        c["k"],
        c["t"],
        c["tau1"],
        c["tau2"],
        c["theta"],
        style="balanced",
        round_sig=6,
    )
    assert len(kp) == len(system) and len(system) in (200, 20)
    np.testing.assert_array_equal(kp, c["imc_kp"])
    np.testing.assert_array_equal(ki, c["imc_ki"])
    np.testing.assert_array_equal(kd, c["imc_kd"])


def test_characteristic_time_matches_rho_column():
    system, c = _read("evaluation_cases.csv")
    tc = tuning.characteristic_time(system, c["t"], c["tau1"], c["tau2"])
    np.testing.assert_allclose(c["theta"] / tc, c["rho"], rtol=1e-12)


def test_imc_hand_worked_fopdt_and_sopdt():
    # FOPDT K=0.5, T=100, theta=20, balanced: lambda = 2 max(20, 10) = 40.
    # Kc = (100 + 10)/(0.5 (40 + 10)) = 110/25 = 4.4; tauI = 110; tauD = 2000/220.
    kp, ki, kd = tuning.imc_gains(
        "fopdt", 0.5, 100.0, np.nan, np.nan, 20.0, round_sig=None
    )
    assert kp[0] == pytest.approx(4.4, rel=1e-15)
    assert ki[0] == pytest.approx(4.4 / 110.0, rel=1e-15)
    assert kd[0] == pytest.approx(4.4 * 2000.0 / 220.0, rel=1e-15)
    # SOPDT K=2, tau1=30, tau2=10, theta=2, aggressive: Tc = 40, lambda =
    # 0.8 max(2, 4) = 3.2; Kc = 40/(2 (3.2 + 2)) = 40/10.4; tauI = 40; tauD = 300/40.
    kp, ki, kd = tuning.imc_gains(
        "sopdt", 2.0, np.nan, 30.0, 10.0, 2.0, style="aggressive", round_sig=None
    )
    kc = 40.0 / 10.4
    np.testing.assert_allclose(
        [kp[0], ki[0], kd[0]], [kc, kc / 40.0, kc * 7.5], rtol=1e-15
    )


@pytest.mark.parametrize(
    "style, m", [("aggressive", 0.8), ("balanced", 2.0), ("conservative", 5.0)]
)
def test_lambda_and_styles(style, m):
    assert tuning.IMC_MULTIPLIERS[style] == m
    lam = tuning.lambda_imc(
        ["fopdt", "sopdt"],
        [100.0, np.nan],
        [np.nan, 30.0],
        [np.nan, 20.0],
        [5.0, 8.0],
        style=style,
    )
    np.testing.assert_allclose(lam, [m * 10.0, m * 8.0])
    # A larger lambda gives a smaller gain: aggressive > balanced > conservative.
    kps = [
        tuning.imc_gains("fopdt", 1.0, 100.0, 0, 0, 5.0, style=s)[0][0]
        for s in ("aggressive", "balanced", "conservative")
    ]
    assert kps[0] > kps[1] > kps[2]


def test_rounding_option():
    full = tuning.imc_gains("fopdt", 0.7, 123.456, 0, 0, 7.89, round_sig=None)
    six = tuning.imc_gains("fopdt", 0.7, 123.456, 0, 0, 7.89)
    for f, r in zip(full, six):
        assert r[0] == float(f"{f[0]:.6g}")
    three = tuning.imc_gains("fopdt", 0.7, 123.456, 0, 0, 7.89, round_sig=3)
    assert three[0][0] == float(f"{full[0][0]:.3g}")
    assert tuning.round_significant([123456789.0, 1.23456789e-7], 6).tolist() == [
        123457000.0,
        1.23457e-07,
    ]


def test_simc_fopdt_pi_and_sopdt_series_to_parallel():
    # FOPDT K=2, tau1=100, theta=10, tau_c = theta: Kc = 100/(2*20) = 2.5,
    # tauI = min(100, 80) = 80 -> Kp 2.5, Ki 2.5/80, Kd 0.
    kp, ki, kd = tuning.simc_gains("fopdt", 2.0, 100.0, np.nan, np.nan, 10.0)
    np.testing.assert_allclose([kp[0], ki[0], kd[0]], [2.5, 2.5 / 80.0, 0.0])
    # SOPDT K=1, lags 20 and 50 (dominant 50), theta=5, tau_c=10:
    # Kc = 50/15, tauI = min(50, 60) = 50, tauD = 20; parallel:
    # Kp = Kc (1 + 20/50), Ki = Kc/50, Kd = 20 Kc.
    kp, ki, kd = tuning.simc_gains("sopdt", 1.0, np.nan, 20.0, 50.0, 5.0, tau_c=10.0)
    kc = 50.0 / 15.0
    np.testing.assert_allclose([kp[0], ki[0], kd[0]], [kc * 1.4, kc / 50.0, 20 * kc])


def test_simc_series_form_equals_parallel_response():
    # Kc (1 + 1/(tauI s)) (tauD s + 1) == Kp + Ki/s + Kd s at a few s = j w.
    kp, ki, kd = tuning.simc_gains("sopdt", 1.3, np.nan, 40.0, 12.0, 6.0)
    kc, ti, td = 40.0 / (1.3 * 12.0), min(40.0, 4 * 12.0), 12.0
    for w in (1e-3, 0.05, 2.0):
        s = 1j * w
        series = kc * (1 + 1 / (ti * s)) * (td * s + 1)
        parallel = kp[0] + ki[0] / s + kd[0] * s
        assert abs(series - parallel) <= 1e-12 * abs(series)


def test_simc_needs_tau_c_without_delay():
    with pytest.raises(ValueError, match=r"tau_c must be > 0 where theta == 0"):
        tuning.simc_gains("fopdt", 1.0, 100.0, 0, 0, 0.0)
    kp, _, _ = tuning.simc_gains("fopdt", 1.0, 100.0, 0, 0, 0.0, tau_c=10.0)
    assert kp[0] == pytest.approx(10.0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"k": [1.0, 1.0, 1.0, -1.0]}, r"k must be finite and > 0, got -1.0 at row 3"),
        (
            {"k": [1.0, math.nan, 1.0, 1.0]},
            r"k must be finite and > 0, got nan at row 1",
        ),
        (
            {"theta": [1.0, 1.0, -2.0, 1.0]},
            r"theta must be finite and >= 0, got -2.0 at row 2",
        ),
        (
            {"t": [0.0, 1.0, 1.0, 1.0]},
            r"t must be finite and > 0 for an FOPDT row, got 0.0 at row 0",
        ),
        (
            {"tau2": [1.0, np.inf, 1.0, 1.0]},
            r"tau2 must be finite and > 0 for an SOPDT row, got inf at row 1",
        ),
        (
            {"system": ["fopdt", "sopdt", "xopdt", "fopdt"]},
            r"system must be 'fopdt' or 'sopdt', got 'xopdt' at row 2",
        ),
        ({"k": [1.0, 1.0]}, r"columns have different lengths"),
    ],
)
def test_validation_names_field_value_and_row(kwargs, message):
    args = {
        "system": ["fopdt", "sopdt", "sopdt", "fopdt"],
        "k": [1.0] * 4,
        "t": [100.0, np.nan, np.nan, 50.0],
        "tau1": [np.nan, 10.0, 10.0, np.nan],
        "tau2": [np.nan, 5.0, 5.0, np.nan],
        "theta": [1.0] * 4,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        tuning.imc_gains(**args)


def test_bad_style_and_round_sig():
    with pytest.raises(ValueError, match=r"style must be one of .* got 'fast'"):
        tuning.imc_gains("fopdt", 1.0, 100.0, 0, 0, 1.0, style="fast")
    with pytest.raises(ValueError, match=r"round_sig must be a positive integer"):
        tuning.imc_gains("fopdt", 1.0, 100.0, 0, 0, 1.0, round_sig=0)


def test_unused_columns_may_be_nan_and_system_is_case_insensitive():
    a = tuning.imc_gains(
        ["FOPDT", " sopdt"],
        [1.0, 1.0],
        [100.0, np.nan],
        [np.nan, 10.0],
        [np.nan, 5.0],
        [3.0, 3.0],
    )
    assert all(np.all(np.isfinite(g)) for g in a)


def test_row_errors_list_each_rows_problems_in_column_order():
    """plants_from_columns checks column by column but reports row by row: a row's
    errors come in the order k, theta, then t (FOPDT) or tau1, tau2 (SOPDT), after the
    non-numeric entries it found while parsing."""
    from jaxsim.plants import plants_from_columns

    nan = np.nan
    plants, sopdt, errors = plants_from_columns(
        system=["fopdt", "sopdt", "bogus", "sopdt", "fopdt"],
        k=np.array([-1.0, 1.0, 1.0, 1.0, 1.0]),
        t=np.array([0.0, nan, 1.0, nan, 10.0]),
        tau1=[nan, "x", nan, -2.0, nan],
        tau2=[nan, 0.0, nan, 1.0, nan],
        theta=np.array([-3.0, 1.0, 1.0, nan, 2.0]))
    got = [(e.row, e.column) for e in errors]
    assert got == [(0, "k"), (0, "theta"), (0, "t"), (1, "tau1"), (1, "tau2"), (2, "system"),
                   (3, "theta"), (3, "tau1")]
    assert "not a number" in errors[3].message and "missing value" in errors[6].message
    assert "must be > 0, got -1.0" in errors[0].message and "must be >= 0" in errors[1].message
    # Bad rows are NaN; the good one is kept as given (FOPDT: tau1 = T, tau2 = 0).
    assert np.isnan(plants.k[:4]).all()
    assert (plants.k[4], plants.tau1[4], plants.tau2[4], plants.theta[4]) == (1.0, 10.0, 0.0, 2.0)
    assert sopdt.tolist() == [False, True, False, True, False]


def test_a_column_of_the_wrong_length_is_refused_by_name():
    """Lists and numeric arrays alike: the message names the column and both lengths."""
    import jaxsim
    from jaxsim.plants import gains_from_columns, plants_from_columns

    one = dict(system=["fopdt", "fopdt"], k=[1.0, 1.0], t=np.array([10.0, 10.0]), tau1=None,
               tau2=None, theta=[1.0, 1.0])
    with pytest.raises(ValueError, match=r"column 't' has 3 values, expected 2 \(the length of 'system'\)"):
        plants_from_columns(**{**one, "t": np.array([10.0, 10.0, 10.0])})
    with pytest.raises(ValueError, match=r"column 'k' has 1 values, expected 2 \(the length"):
        plants_from_columns(**{**one, "k": [1.0]})
    with pytest.raises(ValueError, match=r"^column 'ki' has 1 values, expected 2$"):
        gains_from_columns([1.0, 1.0], np.array([0.1]), [0.0, 0.0], 2)
    cols = dict(one, kp=[1.0, 1.0], ki=[0.1, 0.1], kd=[0.0, 0.0])
    with pytest.raises(ValueError, match=r"^column 'prev_iae' has 3 values, expected 2$"):
        jaxsim.evaluate(**cols, prev_iae=np.ones(3))
