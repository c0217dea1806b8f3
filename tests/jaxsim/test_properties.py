"""Seeded, parametrized properties of the simulator and the reward (STYLE F.4, F.5)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import jaxsim
from tests.helpers import SHORT_N_SAMPLES, SHORT_SIM_TIME, random_lanes

SIM = jaxsim.SimConfig(sim_time=SHORT_SIM_TIME, n_samples=SHORT_N_SAMPLES)
# The paper horizon (4000 s), scoring path; max_theta fixes the buffer (shared kernels).
LONG = jaxsim.EvalConfig(features=False, max_theta=200.0)
SHORT = jaxsim.EvalConfig(sim=SIM, max_theta=50.0, features=False)
# The slowest closed-loop mode decays at a rate that shrinks with the phase margin: with a
# margin of a few degrees the error envelope still has percent-level amplitude after
# 4000 s (observed: PM 1.1 deg -> e_ss 28 %), so convergence is asserted from 10 deg on.
PM_CONVERGED_DEG = 10.0
SSE_CONVERGED_PCT = 1e-2


def _loops(seed: int, n: int = 64):
    cols = random_lanes(seed, n, theta=np.random.default_rng(seed + 100).uniform(1.0, 40.0, n))
    cols["kp"] = cols["kp"] * np.random.default_rng(seed + 200).uniform(0.5, 3.0, n)
    sopdt = cols["system"] == "sopdt"
    plants = jaxsim.PlantBatch(cols["k"], np.where(sopdt, cols["tau1"], cols["t"]),
                               np.where(sopdt, cols["tau2"], 0.0), cols["theta"])
    gains = jaxsim.Gains(cols["kp"], cols["ki"], cols["kd"])
    return cols, plants, gains


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_stable_loop_is_bounded_and_converges(seed):
    _, plants, gains = _loops(seed)
    args = [jnp.asarray(a) for a in (*plants, *gains)]
    routh = np.asarray(jaxsim.routh_hurwitz_stable(*args))
    pm = np.asarray(jaxsim.margins(*args).phase_margin_deg)
    stable = routh & (pm > 0) & (gains.ki > 0)
    assert stable.sum() >= 30 and (~stable).sum() >= 5  # both kinds are present
    m = jaxsim.simulate_metrics(plants, gains, LONG)
    assert m.finite[stable].all()
    assert (np.abs(m.y_max[stable]) < LONG.sim.y_bound).all()
    assert (np.abs(m.y_min[stable]) < LONG.sim.y_bound).all()
    converged = stable & (pm >= PM_CONVERGED_DEG)
    assert converged.sum() >= 25
    np.testing.assert_array_less(m.sse_pct[converged], SSE_CONVERGED_PCT)
    assert m.settled[converged].all()


def _reward_mix(seed: int):
    cols, _, _ = _loops(seed, 40)
    n = len(cols["k"])
    completion = np.full(n, None, dtype=object)
    cols["kp"][0:3] = -np.abs(cols["kp"][0:3])      # invalid sign
    cols["ki"][3:5] = -0.01
    cols["kp"][5:8] = np.array([40.0, 60.0, 80.0]) / cols["k"][5:8]  # divergent / unstable
    cols["kp"][8] = np.nan
    cols["kd"][9] = np.inf
    completion[10] = "no gains here"
    completion[11] = "P: abc; I: ?; D: -"
    completion[12] = jaxsim.format_gains(cols["kp"][12], cols["ki"][12], cols["kd"][12])
    return cols, completion


@pytest.mark.parametrize("seed", [4, 5])
def test_reward_is_minus_one_on_every_unsafe_lane(seed):
    cols, completion = _reward_mix(seed)
    out = jaxsim.evaluate(*(cols[c] for c in ("system", "k", "t", "tau1", "tau2", "theta",
                                                "kp", "ki", "kd")),
                          prev_iae=np.full(len(cols["k"]), 200.0), completion=completion,
                          config=SHORT)
    reason = out["failure_reason"]
    unsafe = reason != ""
    assert set(reason[unsafe]) <= set(jaxsim.FAILURE_REASONS[1:])
    assert {"parse_error", "invalid_sign", "divergent"} <= set(reason[unsafe])
    assert (reason[10:12] == "parse_error").all()
    assert (reason[:5] == "invalid_sign").all()
    np.testing.assert_array_equal(out["reward"][unsafe], -1.0)
    assert (out["reward"][~unsafe] > -1.0).all() and (~unsafe).sum() >= 10
    assert not out["success"][unsafe].any()


# ------------------------------------------------------------------ dtype preservation

LANE = (1.0, 20.0, 0.0, 2.0, 1.0, 0.05, 0.5)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_simulate_keeps_input_dtype(dtype):
    m = jaxsim.simulate(*(jnp.asarray(v, dtype) for v in LANE), sim=SIM, max_theta=50.0)
    for name in ("iae", "overshoot_pct", "sse_pct", "settling_time", "t63", "control_rms",
                 "y_max", "y_final"):
        assert getattr(m, name).dtype == dtype, name
    assert m.finite.dtype == jnp.bool_ and m.settled.dtype == jnp.bool_
    assert jnp.issubdtype(m.crossings.dtype, jnp.integer)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_stability_keeps_input_dtype(dtype):
    args = [jnp.full((3,), v, dtype) for v in LANE]
    assert jaxsim.routh_hurwitz_stable(*args).dtype == jnp.bool_
    marg = jaxsim.margins(*args)
    for name in ("phase_margin_deg", "crossover_rad_s", "gain_margin", "delay_margin_s"):
        assert getattr(marg, name).dtype == dtype, name


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_numpy_entry_points_return_documented_dtypes(dtype):
    """evaluate / simulate_metrics / simulate_trajectories: NumPy out, float64 columns
    whatever the kernel dtype, bool flags, integer counts, str reasons."""
    cols = random_lanes(9, 4, theta=[1.0, 2.5, 7.0, 12.0])
    cfg = jaxsim.EvalConfig(sim=SIM, max_theta=50.0, dtype=dtype, features=False)
    out = jaxsim.evaluate(*(cols[c] for c in ("system", "k", "t", "tau1", "tau2", "theta",
                                                "kp", "ki", "kd")), config=cfg)
    for name in ("iae", "overshoot_pct", "sse_pct", "settling_time", "t63", "control_rms",
                 "phase_margin_deg", "reward"):
        assert out[name].dtype == np.float64, name
    for name in ("finite", "settled", "success", "routh_stable"):
        assert out[name].dtype == np.bool_, name
    assert np.issubdtype(out["crossings"].dtype, np.integer)
    assert all(isinstance(v, str) for v in out["failure_reason"])
    sopdt = cols["system"] == "sopdt"
    m = jaxsim.simulate_metrics(
        jaxsim.PlantBatch(cols["k"], np.where(sopdt, cols["tau1"], cols["t"]),
                          np.where(sopdt, cols["tau2"], 0.0), cols["theta"]),
        jaxsim.Gains(cols["kp"], cols["ki"], cols["kd"]), cfg)
    for name in ("iae", "overshoot_pct", "sse_pct", "control_rms", "y_max", "y_final"):
        assert getattr(m, name).dtype == np.float64, name
    assert m.finite.dtype == m.settled.dtype == np.bool_ and m.crossings.dtype == np.int64
    if dtype == "float32":
        return  # trajectories: float64 case only (no float32 trajectory kernels compiled)
    tr = jaxsim.simulate_trajectories(*(cols[c] for c in ("system", "k", "t", "tau1", "tau2",
                                                          "theta", "kp", "ki", "kd")),
                                      config=cfg)
    assert tr.y.dtype == tr.u.dtype == tr.e.dtype == np.float64
    assert tr.finite.dtype == np.bool_
    assert tr.y.shape == (4, SIM.n_samples)
