"""The S6 case generator: schedule, ranges, acceptance filter, exclusion, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from benchmark import generator as G
from benchmark.cases import load_cases, nearest_distance, process_coordinates


def test_schedule_quota_per_block_of_ten():
    bands, faults, sev = G._schedule(40, np.random.default_rng(1))
    for s in range(0, 40, 10):
        assert sorted(bands[s : s + 10]) == [0] * 4 + [1] * 3 + [2] * 2 + [3]
        assert sorted(faults[s : s + 10]) == sorted(G.FAULT_TYPES)
    _, _, sev = G._schedule(100, np.random.default_rng(1))
    assert (sev.count("mild"), sev.count("moderate"), sev.count("severe")) == (30, 50, 20)


def test_band_edges_reproduce_the_frozen_allocation():
    # 40/30/20/10 per 100 cases of each class in the published pool
    for system in ("fopdt", "sopdt"):
        rho = np.array([c.rho for c in load_cases("evaluation", system)])
        counts = [int(((rho >= lo) & (rho < hi)).sum()) for lo, hi in G.RHO_BANDS]
        assert counts == [40, 30, 20, 10]


def test_severity_thresholds():
    assert [G.severity_of(x) for x in (1.49, 1.5, 1.99, 2.0, 4.99, 5.0, 30.0)] == [
        "", "mild", "mild", "moderate", "moderate", "severe", "severe"]
    frozen = load_cases("evaluation")
    assert all(G.severity_of(c.reference["init_iae"] / c.reference["imc_iae"]) == c.severity for c in frozen)


def test_processes_stay_in_their_band_and_ranges():
    rng = np.random.default_rng(5)
    for system in ("fopdt", "sopdt"):
        for _ in range(300):
            band = int(rng.integers(4))
            p = G._process(system, rng.random(3 if system == "fopdt" else 4), band)
            if p is None:
                continue
            tc = p["t"] if system == "fopdt" else p["tau1"] + p["tau2"]
            lo, hi = G.RHO_BANDS[band]
            assert lo <= p["theta"] / tc < hi and 1.0 <= p["theta"] <= 200.0


@pytest.fixture(scope="module")
def pool():
    jaxsim = pytest.importorskip("jaxsim")
    if not hasattr(jaxsim, "evaluate"):
        pytest.skip("jaxsim.evaluate not available")
    exclude = load_cases("evaluation") + load_cases("demonstration")
    sim = G.SimSettings(sim_time=4000.0, n_samples=4001)  # dt = 1 s keeps the test fast
    cases = G.generate("sopdt", 10, seed=123, exclude=exclude, min_distance=0.05,
                       candidates=8, sim=sim, progress=False)
    return cases, exclude, sim


def test_generated_pool_meets_the_protocol(pool):
    import jaxsim
    from benchmark.cases import columns

    cases, exclude, sim = pool
    assert len(cases) == 10 and len({c.case_hash for c in cases}) == 10
    assert sorted(c.fault_type for c in cases) == sorted(G.FAULT_TYPES)
    bands = [next(b for b, (lo, hi) in enumerate(G.RHO_BANDS) if lo <= c.rho < hi) for c in cases]
    assert sorted(bands) == [0] * 4 + [1] * 3 + [2] * 2 + [3]
    for c in cases:
        assert 0.1 <= c.k <= 3.0 and 10 <= c.tau2 <= 100 and 0.1 <= c.tau1 / c.tau2 <= 1.0
        assert 1.0 <= c.theta <= 200.0
    # acceptance filter, re-checked by a fresh simulation
    cfg = sim.eval_config()
    col = columns(cases)
    init = jaxsim.evaluate(col["system"], col["k"], col["t"], col["tau1"], col["tau2"], col["theta"],
                           col["kp"], col["ki"], col["kd"], config=cfg)
    col = columns(cases, "imc")
    imc = jaxsim.evaluate(col["system"], col["k"], col["t"], col["tau1"], col["tau2"], col["theta"],
                          col["kp"], col["ki"], col["kd"], config=cfg)
    assert init["finite"].all() and not init["success"].any()
    ratio = init["iae"] / imc["iae"]
    assert (ratio >= 1.5).all()
    assert [G.severity_of(x) for x in ratio] == [c.severity for c in cases]
    # kept apart from the excluded pools, by hash and by process distance
    assert not {c.case_hash for c in cases} & {c.case_hash for c in exclude}
    d = nearest_distance(process_coordinates(cases, "sopdt"), process_coordinates(exclude, "sopdt"))
    assert (d >= 0.05).all()


def test_generation_is_seeded(pool, tmp_path):
    from benchmark.cases import read_cases, write_cases

    cases, exclude, sim = pool
    again = G.generate("sopdt", 10, seed=123, exclude=exclude, min_distance=0.05, candidates=8,
                       sim=sim, progress=False)
    assert [c.case_hash for c in again] == [c.case_hash for c in cases]
    write_cases(tmp_path / "pool.csv", cases)
    assert [c.case_hash for c in read_cases(tmp_path / "pool.csv")] == [c.case_hash for c in cases]


def test_generator_rejects_bad_arguments():
    with pytest.raises(ValueError, match="system"):
        G.generate("fopdt3", 10, seed=1)
    with pytest.raises(ValueError, match="n must be"):
        G.generate("fopdt", 0, seed=1)
