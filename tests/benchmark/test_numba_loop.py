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


def test_delay_line_floor_runs_the_kernels_delay_line():
    """The `delay` benchmark row moves the kernel's ring buffer for real: its checksum
    equals the same delay-line recurrence written out in NumPy."""
    from benchmark.perf import simulate as perf

    sim = jaxsim.SimConfig(sim_time=40.0, n_samples=401)
    # Lags 10 (interpolated), 30 (an integer delay, whose v[0] reaches the last
    # window), 34 (interpolated) samples: each at least one chunk of 8.
    theta = np.array([0.95, 3.0, 3.37])
    n = len(theta)
    cases = perf.Cases(system=np.full(n, "fopdt", dtype=object), k=np.ones(n), t=np.full(n, 50.0),
                       tau1=np.full(n, np.nan), tau2=np.full(n, np.nan), theta=theta,
                       kp=np.array([1.0, 2.0, 0.5]), ki=np.zeros(n), kd=np.zeros(n))
    config = jaxsim.EvalConfig(sim=sim, max_theta=10.0, features=False, lane_buckets=(16,))
    got = perf.delay_line_floor(config)(cases)

    chunk, dt = 8, sim.dt
    lag = np.ceil(theta / dt).astype(int)
    w1 = lag - theta / dt
    w0 = 1.0 - w1
    n_chunks = (sim.n_samples - 1) // chunk
    want = []
    for i in range(n):
        # The buffer holds the interpolated "controls" v; v[0] = Kp, v[<0] = 0.
        v = {0: cases.kp[i]}

        def window(n0, i=i, v=v):
            return [v.get(n0 - lag[i] + j, 0.0) for j in range(chunk)]

        u_last = cases.kp[i]
        for m in range(n_chunks):
            n0 = 1 + m * chunk
            u = [0.5 * x for x in window(n0)]  # the "control": half the delayed input
            for j in range(chunk):
                v[n0 + j] = w0[i] * (u[j - 1] if j else u_last) + w1[i] * u[j]
            u_last = u[-1]
        want.append(sum(window(1 + n_chunks * chunk)))
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert np.all(np.asarray(want) != 0)
