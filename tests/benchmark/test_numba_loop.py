"""The numba per-trajectory baseline of benchmark/perf reproduces jaxsim's scoring path.

The numba loop is written directly from S2 (fractional index into the control
history, sample-by-sample sums), so agreement checks both implementations.
"""

import numpy as np
import pytest

import jaxsim

SIM = jaxsim.SimConfig(sim_time=400.0, n_samples=4001)
# FOPDT with a fractional delay (C1), SOPDT with an integer delay in samples, and a
# FOPDT loop with a far too high gain, which diverges and is frozen.
K = np.array([0.666602, 1.4, 0.666602])
TAU1 = np.array([204.269, 30.0, 204.269])
TAU2 = np.array([0.0, 12.0, 0.0])
THETA = np.array([84.06, 12.0, 84.06])
KP = np.array([1.75819, 1.1, 40.0])
KI = np.array([0.00713845, 0.02, 0.2])
KD = np.array([61.2866, 4.0, 61.2866])


def _reference():
    cfg = jaxsim.EvalConfig(sim=SIM, features=False)
    return jaxsim.simulate_metrics(jaxsim.PlantBatch(K, TAU1, TAU2, THETA),
                                   jaxsim.Gains(KP, KI, KD), cfg)


def test_numba_loop_matches_scoring_path():
    pytest.importorskip("numba")
    from benchmark.perf import numba_loop

    crit = jaxsim.Criteria()
    got = numba_loop.run(K, TAU1, TAU2, THETA, KP, KI, KD, sim_time=SIM.sim_time,
                         n_samples=SIM.n_samples, setpoint=SIM.setpoint, y_bound=SIM.y_bound,
                         band=crit.band, tail_samples=crit.tail_samples,
                         t63_level=crit.t63_level)
    ref = _reference()
    assert list(ref.finite) == [True, True, False]
    np.testing.assert_array_equal(got["finite"], ref.finite)
    np.testing.assert_array_equal(got["settled"], ref.settled)
    np.testing.assert_array_equal(got["crossings"], ref.crossings)
    np.testing.assert_allclose(got["iae"], ref.iae, rtol=1e-9)
    np.testing.assert_allclose(got["overshoot_pct"], ref.overshoot_pct, rtol=1e-9, atol=1e-9)
    # sse is |mean - r| (a cancellation): compare absolutely, in percent.
    np.testing.assert_allclose(got["sse_pct"], ref.sse_pct, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got["settling_time"], ref.settling_time, rtol=1e-12)
    np.testing.assert_allclose(got["t63"], ref.t63, rtol=1e-12)
    np.testing.assert_allclose(got["control_rms"], ref.control_rms, rtol=1e-9)


def test_per_step_scan_baseline_matches_scoring_path():
    from benchmark.perf import simulate as perf

    cases = perf.Cases(system=np.where(TAU2 > 0, "sopdt", "fopdt").astype(object), k=K,
                       t=np.where(TAU2 > 0, np.nan, TAU1), tau1=np.where(TAU2 > 0, TAU1, np.nan),
                       tau2=np.where(TAU2 > 0, TAU2, np.nan), theta=THETA, kp=KP, ki=KI, kd=KD)
    iae = perf.scan_baseline(SIM.sim_time, SIM.n_samples, "float64")(cases)
    np.testing.assert_allclose(iae, _reference().iae, rtol=1e-9)
