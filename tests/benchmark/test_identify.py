"""The model-free baseline: identification from a clean closed-loop response, retuning."""

from __future__ import annotations

import numpy as np
import pytest

from benchmark.agents.identify import Experiment, FitResult, fit_model, imc_gains_m
from benchmark.cases import load_cases
from tests.helpers import reference_simulate


def _experiment(case, kp, ki, kd, sim_time=800.0, n=8001, noise=0.0, seed=0):
    """The closed-loop response from the test suite's plain NumPy S2 simulator."""
    out = reference_simulate([case.system], [case.k], [case.t], [case.tau1], [case.tau2],
                             [case.theta], [kp], [ki], [kd], sim_time=sim_time, n_samples=n)
    y = out["y"][0] + noise * np.random.default_rng(seed).standard_normal(n)
    return Experiment(out["time"], out["u"][0], y)


def _case(cid):
    return next(c for c in load_cases("evaluation") if c.case_id == cid)


# Tolerance: the fit's forward model is the S2 discretisation itself, so on a clean
# response only optimiser and round-off error remain: 1e-6 relative is stated.
CLEAN_RTOL = 1e-6


@pytest.mark.parametrize("cid", ["first_order_000018", "first_order_000055"])
def test_fopdt_recovered_from_clean_response(cid):
    c = _case(cid)
    fit = fit_model("fopdt", [_experiment(c, c.init_kp, c.init_ki, c.init_kd)], c.theta)
    assert fit.k == pytest.approx(c.k, rel=CLEAN_RTOL)
    assert fit.t == pytest.approx(c.t, rel=CLEAN_RTOL)
    assert fit.rel_rms < 1e-6


@pytest.mark.parametrize("cid", ["second_order_000014", "second_order_000052"])
def test_sopdt_recovered_from_clean_response(cid):
    c = _case(cid)
    fit = fit_model("sopdt", [_experiment(c, c.init_kp, c.init_ki, c.init_kd, sim_time=600.0, n=6001)],
                    c.theta)
    # the discrete S8 model is symmetric in the two lags: the fit returns tau1 <= tau2
    lo, hi = sorted((c.tau1, c.tau2))
    assert fit.tau1 == pytest.approx(lo, rel=CLEAN_RTOL)
    assert fit.tau2 == pytest.approx(hi, rel=CLEAN_RTOL)
    assert fit.k == pytest.approx(c.k, rel=CLEAN_RTOL)


def test_noisy_response_within_five_percent():
    c = _case("first_order_000018")
    fit = fit_model("fopdt", [_experiment(c, c.init_kp, c.init_ki, c.init_kd, noise=0.01)], c.theta)
    assert fit.k == pytest.approx(c.k, rel=0.05)
    assert fit.t == pytest.approx(c.t, rel=0.05)


def test_several_experiments_are_fitted_jointly():
    c = _case("first_order_000055")
    e1 = _experiment(c, c.init_kp, c.init_ki, c.init_kd, noise=0.02, seed=1)
    e2 = _experiment(c, c.imc_kp, c.imc_ki, c.imc_kd, noise=0.02, seed=2)
    one = fit_model("fopdt", [e1], c.theta)
    both = fit_model("fopdt", [e1, e2], c.theta)
    err = lambda f: abs(f.t / c.t - 1) + abs(f.k / c.k - 1)
    assert err(both) < 0.05
    assert err(both) <= err(one) * 1.5  # more data does not make the fit worse


def test_imc_with_multiplier_equals_jaxsim_at_the_styles():
    jaxsim = pytest.importorskip("jaxsim")
    if not hasattr(jaxsim, "imc_gains"):
        pytest.skip("jaxsim.imc_gains not available")
    for c in load_cases("evaluation")[::17]:
        fit = FitResult(c.system, c.k, c.t, c.tau1, c.tau2, 0.0)
        for style, m in jaxsim.IMC_MULTIPLIERS.items():
            want = jaxsim.imc_gains([c.system], [c.k], [c.t], [c.tau1], [c.tau2], [c.theta],
                                    style=style, round_sig=None)
            np.testing.assert_allclose(imc_gains_m(fit, c.theta, m), [w[0] for w in want], rtol=1e-13)


def test_agent_retunes_to_imc_through_the_loop(tmp_path):
    jaxsim = pytest.importorskip("jaxsim")
    if not hasattr(jaxsim, "evaluate"):
        pytest.skip("jaxsim.evaluate not available")
    from benchmark import loop
    from benchmark.agents.identify import IdentifyAgent
    from benchmark.report import read_rounds, summary_rows

    cases = [_case("second_order_000052"), _case("second_order_000041")]
    config = loop.RunConfig(rounds=3, n_demonstrations=0, sim_time=600.0, n_samples=6001)
    agent = IdentifyAgent(sim=config.eval_config().sim)
    loop.run(cases, agent, tmp_path, config, progress=False)
    rows = summary_rows(read_rounds(tmp_path))
    assert all(r["success"] for r in rows)
    for c in cases:
        fit = agent.fitted(c.case_id)
        assert fit.k == pytest.approx(c.k, rel=1e-4)
    first = [r for r in rows if r["first_success_round"] == 1]
    for r in first:  # first-round gains are balanced IMC of a near-exact model
        c = next(c for c in cases if c.case_id == r["case_id"])
        np.testing.assert_allclose([r["final_kp"], r["final_ki"], r["final_kd"]],
                                   [c.imc_kp, c.imc_ki, c.imc_kd], rtol=1e-3)
