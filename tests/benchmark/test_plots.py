"""Exact-delay margins against the paper's numbers, and the figures being written."""

from __future__ import annotations

import pytest

from benchmark import plots
from benchmark.cases import load_cases


def _case(cid):
    return next(c for c in load_cases("evaluation") if c.case_id == cid)


@pytest.mark.parametrize(
    "cid, pm, wc",
    [
        # section 4.2.3: initial controllers of C1 and C3 (two decimals / three digits published)
        ("first_order_000018", 32.94, 0.00585),
        ("second_order_000014", 116.76, 0.00222),
    ],
)
def test_margins_reproduce_published_values(cid, pm, wc):
    c = _case(cid)
    got_pm, got_wc = plots.margins(c, c.init_kp, c.init_ki, c.init_kd)
    assert got_pm == pytest.approx(pm, abs=0.005)
    assert got_wc == pytest.approx(wc, abs=0.000005)


def test_margins_against_python_control():
    control = pytest.importorskip("control")
    import numpy as np

    c = _case("first_order_000055")
    w = np.logspace(-3, 1, 20000) / c.tc
    mag, ph = plots.loop_response(c, c.imc_kp, c.imc_ki, c.imc_kd, w)
    _, pm, _, _, wp, _ = control.stability_margins((mag, ph, w))
    got_pm, got_wc = plots.margins(c, c.imc_kp, c.imc_ki, c.imc_kd)
    # python-control interpolates on the grid: agreement to the grid's resolution
    assert got_pm == pytest.approx(pm, abs=1e-3)
    assert got_wc == pytest.approx(wp, rel=1e-4)


def test_figures_are_written(tmp_path):
    jaxsim = pytest.importorskip("jaxsim")
    if not hasattr(jaxsim, "simulate_trajectories"):
        pytest.skip("jaxsim.simulate_trajectories not available")
    from benchmark import loop
    from benchmark.agents.imc import IMCAgent

    cases = [_case("first_order_000018"), _case("second_order_000014")]
    config = loop.RunConfig(rounds=1, n_demonstrations=0, sim_time=1000.0, n_samples=2001)
    loop.run(cases, IMCAgent(), tmp_path / "imc", config, progress=False)
    paths = plots.write_all([tmp_path / "imc"], tmp_path / "figs")
    names = sorted(p.name for p in paths)
    assert names == sorted(["pass_at_k.png", "distributions.png", "step_responses.png",
                            "bode_nyquist_first_order_000018.png", "bode_nyquist_second_order_000014.png"])
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
