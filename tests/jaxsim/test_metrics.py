"""S1 metrics: scoring path (in-scan sums) == trajectory path == the NumPy reference.

The reference is ``tests/helpers.reference_metrics`` applied to the trajectories of
``tests/helpers.reference_simulate``; attenuation ratio and period follow
``scipy.signal.find_peaks`` with prominence 0.01 s_r (S1, eq. S3).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import jaxsim
from tests.helpers import (
    SHORT_N_SAMPLES,
    SHORT_SIM_TIME,
    concat_lanes,
    random_lanes,
    reference_columns,
    reference_metrics,
)

SIM = jaxsim.SimConfig(sim_time=SHORT_SIM_TIME, n_samples=SHORT_N_SAMPLES)
SCORING = jaxsim.EvalConfig(sim=SIM, max_theta=50.0, features=False)
TRAJECTORY = jaxsim.EvalConfig(sim=SIM, max_theta=50.0, features=True)
DECIMATED = jaxsim.EvalConfig(sim=SIM, max_theta=50.0, sample_interval=1.0)

# Float metrics are sums/means of samples that agree to ~1e-13 (test_simulate), so
# 1e-10 relative leaves room; discrete ones (indices, counts, flags) must be exact.
RTOL = 1e-10
FLOAT_FIELDS = {"iae": "iae", "overshoot_pct": "overshoot_pct", "sse_pct": "sse_pct",
                "control_rms": "control_rms", "y_max": "max", "y_min": "min",
                "y_final": "final"}
TIME_FIELDS = ("settling_time", "t63")  # s, NaN when unsettled / never reached
EXACT_FIELDS = ("settled", "crossings")


def _lanes() -> dict:
    base = random_lanes(31, 12, theta_max=20.0)
    odd = random_lanes(32, 12, theta_max=20.0)
    k = odd["k"]
    # 0-1: P only, K Kp = 0.3 / 0.8: y -> 0.23 / 0.44, never reaches 63.2 %, unsettled.
    odd["ki"][:2] = 0.0
    odd["kd"][:2] = 0.0
    odd["kp"][:2] = np.array([0.3, 0.8]) / k[:2]
    # 2-3: very slow integral action: unsettled at the end of the horizon.
    odd["ki"][2:4] = odd["kp"][2:4] / 2000.0
    # 4-7: aggressive Kp, short lags: oscillating (several prominent peaks).
    odd["kp"][4:8] = np.array([2.5, 3.0, 3.5, 4.0]) / k[4:8]
    odd["kd"][4:8] = 0.0
    odd["theta"][4:8] = [2.0, 3.1, 2.55, 4.0]
    odd["t"][4:8:2] = 10.0
    odd["tau1"][5:8:2] = 6.0
    odd["tau2"][5:8:2] = 4.0
    # 8-9: divergent (frozen after |y| > 3).
    odd["kp"][8:10] = 40.0 / k[8:10]
    odd["theta"][8:10] = [1.5, 2.5]
    # 10-11: no dead time / sub-sample dead time.
    odd["theta"][10:12] = [0.0, 0.04]
    return concat_lanes(base, odd)


def _plants_gains(cols):
    sopdt = np.asarray(cols["system"]) == "sopdt"
    plants = jaxsim.PlantBatch(np.asarray(cols["k"], float),
                               np.where(sopdt, cols["tau1"], cols["t"]).astype(float),
                               np.where(sopdt, cols["tau2"], 0.0).astype(float),
                               np.asarray(cols["theta"], float))
    return plants, jaxsim.Gains(*(np.asarray(cols[c], float) for c in ("kp", "ki", "kd")))


@pytest.fixture(scope="module")
def case():
    cols = _lanes()
    ref = reference_columns(cols, sim_time=SIM.sim_time, n_samples=SIM.n_samples)
    plants, gains = _plants_gains(cols)
    return cols, ref, plants, gains


def _reference_table(cols, ref, stride=1):
    rows = []
    for i in range(len(cols["k"])):
        sl = slice(None, None, stride)
        rows.append(reference_metrics(ref["time"][sl], ref["y"][i, sl], ref["u"][i, sl],
                                      ref["e"][i, sl], cols["theta"][i]))
    return {name: np.array([r[name] for r in rows]) for name in rows[0]}


def _assert_matches(m: jaxsim.ResponseMetrics, expected: dict, finite, features: bool):
    np.testing.assert_array_equal(m.finite, finite)
    for field, key in FLOAT_FIELDS.items():
        np.testing.assert_allclose(getattr(m, field), expected[key], rtol=RTOL, atol=1e-12,
                                   err_msg=field)
    for field in TIME_FIELDS:
        # Same sample index; the time values may differ in the last bit (k*dt products).
        np.testing.assert_allclose(getattr(m, field), expected[field], rtol=0, atol=1e-9,
                                   equal_nan=True, err_msg=field)
    for field in EXACT_FIELDS:
        np.testing.assert_array_equal(getattr(m, field), expected[field], err_msg=field)
    if features:
        np.testing.assert_allclose(m.attenuation_ratio, expected["attenuation_ratio"],
                                   rtol=RTOL, atol=1e-12, err_msg="attenuation_ratio")
        np.testing.assert_allclose(m.oscillation_period, expected["oscillation_period"],
                                   rtol=0, atol=1e-9, err_msg="oscillation_period")
    else:
        assert np.isnan(m.attenuation_ratio).all() and np.isnan(m.oscillation_period).all()


def test_lane_mix_covers_the_cases(case):
    cols, ref, _, _ = case
    exp = _reference_table(cols, ref)
    assert (~exp["settled"]).sum() >= 4
    assert np.isnan(exp["t63"]).sum() >= 2
    assert (exp["oscillation_period"] > 0).sum() >= 4
    assert (exp["crossings"] >= 2).sum() >= 4
    assert (~ref["finite"]).sum() >= 2


def test_scoring_path_matches_reference(case):
    cols, ref, plants, gains = case
    m = jaxsim.simulate_metrics(plants, gains, SCORING)
    _assert_matches(m, _reference_table(cols, ref), ref["finite"], features=False)


def test_trajectory_path_matches_reference(case):
    cols, ref, plants, gains = case
    m = jaxsim.simulate_metrics(plants, gains, TRAJECTORY)
    _assert_matches(m, _reference_table(cols, ref), ref["finite"], features=True)


def test_scoring_equals_trajectory_path(case):
    _, _, plants, gains = case
    a = jaxsim.simulate_metrics(plants, gains, SCORING)
    b = jaxsim.simulate_metrics(plants, gains, TRAJECTORY)
    for field in a._fields:
        if field in ("attenuation_ratio", "oscillation_period"):
            continue
        np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=1e-13,
                                   atol=1e-13, equal_nan=True, err_msg=field)


def test_sample_interval_matches_decimated_reference(case):
    cols, ref, plants, gains = case
    m = jaxsim.simulate_metrics(plants, gains, DECIMATED)
    stride = int(round(1.0 / SIM.dt))
    _assert_matches(m, _reference_table(cols, ref, stride=stride), ref["finite"], features=True)
    # and it is a different statistic from the full-resolution one
    full = jaxsim.simulate_metrics(plants, gains, SCORING)
    assert not np.allclose(m.iae, full.iae)


def test_evaluate_reports_the_same_metrics(case):
    cols, ref, _, _ = case
    out = jaxsim.evaluate(*(cols[c] for c in ("system", "k", "t", "tau1", "tau2", "theta",
                                                "kp", "ki", "kd")), config=TRAJECTORY)
    exp = _reference_table(cols, ref)
    np.testing.assert_array_equal(out["finite"], ref["finite"])
    for name in ("iae", "overshoot_pct", "sse_pct", "control_rms", "attenuation_ratio"):
        np.testing.assert_allclose(out[name], exp[name], rtol=RTOL, atol=1e-12, err_msg=name)
    for name in ("settling_time", "t63", "oscillation_period"):
        np.testing.assert_allclose(out[name], exp[name], rtol=0, atol=1e-9, equal_nan=True)
    np.testing.assert_array_equal(out["crossings"], exp["crossings"])
    np.testing.assert_array_equal(out["settled"], exp["settled"])


@pytest.mark.parametrize("tail", [1, 7, 8, 9, 17, SIM.n_samples - 1, SIM.n_samples, 5000])
def test_steady_state_tail_at_chunk_boundaries(case, tail):
    """The scoring scan runs the chunks before the steady-state tail apart from the rest
    (without the tail sum): tails ending inside, at and beyond chunk boundaries, and tails
    longer than the horizon (all samples), against the reference's mean of the last ones."""
    cols, ref, plants, gains = case
    criteria = dataclasses.replace(SCORING.criteria, tail_samples=tail)
    m = jaxsim.simulate_metrics(plants, gains, dataclasses.replace(SCORING, criteria=criteria))
    expected = np.array([
        reference_metrics(ref["time"], ref["y"][i], ref["u"][i], ref["e"][i], cols["theta"][i],
                          tail=tail)["sse_pct"] for i in range(len(cols["k"]))])
    np.testing.assert_allclose(m.sse_pct, expected, rtol=RTOL, atol=1e-10)
