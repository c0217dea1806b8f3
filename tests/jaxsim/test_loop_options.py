"""The loop options beyond the paper (``SimConfig.actuator``, ``.load``, ``.noise``)
against the NumPy loop of ``tests/helpers.py``, which implements them from their
definitions, plus what must hold whatever the numbers: neutral options are the
paper's loop bit for bit, a row's noise does not depend on the batch, bad settings
are refused by name.
"""

from __future__ import annotations

import csv
import dataclasses
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import jaxsim
from jaxsim import kernel
from jaxsim.evaluate import INPUT_COLUMNS as COLUMNS
from tests import helpers as H
from tests.helpers import concat_lanes, random_lanes, reference_metrics, take_lanes

SHORT_SIM_TIME, SHORT_N_SAMPLES = H.SHORT_SIM_TIME, H.SHORT_N_SAMPLES
SIM = jaxsim.SimConfig(sim_time=SHORT_SIM_TIME, n_samples=SHORT_N_SAMPLES)
ATOL = 1e-12
RTOL, _ = H.TOL[np.dtype("float64")]


def _lanes() -> dict:
    """Mixed FOPDT/SOPDT lanes: short and long delays, one without, one divergent."""
    cols = random_lanes(21, 12, theta_max=20.0)
    cols["theta"][0] = 0.0
    cols["theta"][1] = 0.05
    cols["kp"][2] = 40.0 / cols["k"][2]  # diverges (|y| > 3) unless the actuator holds it
    return cols


def _config(**options) -> jaxsim.EvalConfig:
    return jaxsim.EvalConfig(sim=dataclasses.replace(SIM, **options), max_theta=50.0)


def _trajectories(cols: dict, config: jaxsim.EvalConfig, **kw):
    return jaxsim.simulate_trajectories(*(cols[c] for c in COLUMNS), config=config, **kw)


def _reference(cols: dict, **options) -> dict:
    return H.reference_columns(cols, sim_time=SHORT_SIM_TIME, n_samples=SHORT_N_SAMPLES, **options)


def _assert_matches_reference(cols: dict, config: jaxsim.EvalConfig, ref: dict):
    tr = _trajectories(cols, config)
    np.testing.assert_array_equal(tr.finite, ref["finite"])
    for name in ("y", "u", "e"):
        np.testing.assert_allclose(getattr(tr, name), ref[name], rtol=RTOL, atol=ATOL, err_msg=name)
    # The scoring path's metrics against the reference metrics of the same samples.
    out = jaxsim.evaluate(*(cols[c] for c in COLUMNS), config=config)
    for i in range(len(cols["k"])):
        m = reference_metrics(ref["time"], ref["y"][i], ref["u"][i], ref["e"][i], cols["theta"][i])
        for name in ("iae", "overshoot_pct", "sse_pct", "control_rms", "settling_time", "t63"):
            np.testing.assert_allclose(out[name][i], m[name], rtol=1e-10, atol=1e-10,
                                       err_msg=f"{name}, lane {i}")
        assert out["crossings"][i] == m["crossings"], i
        assert out["settled"][i] == m["settled"], i
    return tr


@pytest.mark.parametrize("anti_windup", ["clamp", "none"])
def test_actuator_limits_match_the_reference(anti_windup):
    cols = _lanes()
    act = jaxsim.Actuator(u_min=-0.2, u_max=1.5, anti_windup=anti_windup)
    ref = _reference(cols, u_min=act.u_min, u_max=act.u_max, anti_windup=anti_windup)
    tr = _assert_matches_reference(cols, _config(actuator=act), ref)
    # The limits bind (else this test would not exercise them) and are never exceeded.
    assert np.any(tr.u == act.u_max) and np.any(tr.u == act.u_min)
    assert np.all((tr.u >= act.u_min) & (tr.u <= act.u_max))
    # The lane that diverges without limits stays finite with them.
    assert tr.finite[2]


def test_relative_limits_and_load_scale_with_each_lanes_steady_state_input():
    cols = _lanes()
    relative = _config(actuator=jaxsim.Actuator(0.0, 1.3, relative=True),
                       load=jaxsim.LoadDisturbance(60.0, -0.25, relative=True))
    batch = _trajectories(cols, relative)
    u_hi = 1.3 * (SIM.setpoint / np.asarray(cols["k"]))
    assert np.any(batch.u == u_hi[:, None])  # the upper limit binds somewhere
    for i in (0, 3, 4, 9):
        u_ss = SIM.setpoint / cols["k"][i]
        absolute = _config(actuator=jaxsim.Actuator(0.0 * u_ss, 1.3 * u_ss),
                           load=jaxsim.LoadDisturbance(60.0, -0.25 * u_ss))
        one = _trajectories(take_lanes(cols, [i]), absolute)
        np.testing.assert_array_equal(one.u[0], batch.u[i])
        np.testing.assert_array_equal(one.y[0], batch.y[i])
        assert np.max(batch.u[i]) <= 1.3 * u_ss


def test_conditional_integration_reduces_the_overshoot_of_a_saturated_loop():
    # A PI loop that saturates for a long time: its integral winds up without
    # anti-windup and the output overshoots far more.
    cols = {"system": ["fopdt"], "k": [1.0], "t": [10.0], "tau1": [np.nan], "tau2": [np.nan],
            "theta": [1.0], "kp": [2.0], "ki": [0.5], "kd": [0.0]}
    over = {}
    for mode in ("clamp", "none"):
        out = jaxsim.evaluate(**cols, config=_config(actuator=jaxsim.Actuator(-1.2, 1.2, mode)))
        over[mode] = out["overshoot_pct"][0]
    assert over["clamp"] < 0.5 * over["none"], over


@pytest.mark.parametrize("time", [55.0, 55.03, 0.0])
def test_load_disturbance_matches_the_reference(time):
    cols = _lanes()
    load = jaxsim.LoadDisturbance(time=time, size=-0.4)
    ref = _reference(cols, load_time=load.time, load_size=load.size)
    tr = _assert_matches_reference(cols, _config(load=load), ref)
    # Before the disturbance the response is the paper's loop, sample for sample.
    paper = _trajectories(cols, _config())
    first = int(kernel.first_sample_index(time, SIM.dt)) + 1  # the first sample it reaches
    np.testing.assert_array_equal(tr.y[:, :first], paper.y[:, :first])
    assert np.all(np.abs(tr.y[tr.finite, first + 5] - paper.y[tr.finite, first + 5]) > 0)


def _noise(cols: dict, noise: jaxsim.MeasurementNoise, streams=None) -> np.ndarray:
    n = len(cols["k"])
    ids = np.arange(n) if streams is None else np.asarray(streams)
    return np.asarray(kernel.noise_samples(ids, np.arange(SHORT_N_SAMPLES), noise, jnp.float64)).T


def test_measurement_noise_matches_the_reference():
    cols = _lanes()
    noise = jaxsim.MeasurementNoise(std=0.02, seed=5)
    ref = _reference(cols, noise=_noise(cols, noise))
    tr = _assert_matches_reference(cols, _config(noise=noise), ref)
    # The recorded output is the process's, not the measurement: it differs from the
    # noise-free loop only through what the controller did.
    paper = _trajectories(cols, _config())
    np.testing.assert_array_equal(tr.y[:, 0], paper.y[:, 0])
    assert not np.allclose(tr.u[tr.finite], paper.u[tr.finite])


def test_all_options_together_and_the_unrolled_kernel():
    cols = _lanes()
    act = jaxsim.Actuator(u_min=-0.5, u_max=2.0)
    load = jaxsim.LoadDisturbance(time=120.0, size=0.3)
    noise = jaxsim.MeasurementNoise(std=0.01, seed=9)
    config = _config(actuator=act, load=load, noise=noise)
    ref = _reference(cols, u_min=act.u_min, u_max=act.u_max, load_time=load.time,
                     load_size=load.size, noise=_noise(cols, noise))
    looped = _assert_matches_reference(cols, config, ref)
    unrolled = _trajectories(cols, dataclasses.replace(config, unroll_steps=True))
    np.testing.assert_allclose(unrolled.y, looped.y, rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(unrolled.finite, looped.finite)


@pytest.mark.parametrize("options, exact", [
    ({"load": jaxsim.LoadDisturbance(10.0, 0.0)}, True),
    ({"noise": jaxsim.MeasurementNoise(0.0, seed=1)}, True),
    # Unbounded limits: the same numbers, but the held-integral branch is compiled
    # into the step and XLA contracts its products into other fused multiply-adds
    # (measured: 1e-15 relative on IAE).
    ({"actuator": jaxsim.Actuator()}, False),
])
def test_neutral_options_are_the_paper_loop(options, exact):
    cols = concat_lanes(_lanes(), random_lanes(4, 6))
    paper = jaxsim.evaluate(*(cols[c] for c in COLUMNS), config=_config())
    out = jaxsim.evaluate(*(cols[c] for c in COLUMNS), config=_config(**options))
    for name in ("crossings", "finite", "settled", "success", "settling_time", "t63"):
        np.testing.assert_array_equal(out[name], paper[name], err_msg=name)
    for name in ("iae", "overshoot_pct", "sse_pct", "control_rms", "reward"):
        if exact:
            np.testing.assert_array_equal(out[name], paper[name], err_msg=name)
        else:
            np.testing.assert_allclose(out[name], paper[name], rtol=1e-13, atol=1e-13, err_msg=name)


def test_a_rows_noise_does_not_depend_on_the_batch():
    cols = concat_lanes(random_lanes(31, 40, theta_max=40.0), random_lanes(32, 9, theta_max=0.3))
    config = _config(noise=jaxsim.MeasurementNoise(std=0.02, seed=2))
    whole = jaxsim.evaluate(*(cols[c] for c in COLUMNS), config=config)
    # Rows alone, in another order and in other blocks, with their own stream numbers.
    rows = np.array([45, 3, 17, 0])
    part = jaxsim.evaluate(*(take_lanes(cols, rows)[c] for c in COLUMNS), config=config,
                           noise_stream=rows)
    for name in ("iae", "sse_pct", "control_rms", "settling_time"):
        np.testing.assert_array_equal(part[name], whole[name][rows], err_msg=name)
    # Another stream (or seed) is other noise.
    other = jaxsim.evaluate(*(take_lanes(cols, rows)[c] for c in COLUMNS), config=config,
                            noise_stream=rows + 1)
    assert np.all(other["iae"] != part["iae"])


def test_noise_samples_are_standard_normal_and_independent():
    noise = jaxsim.MeasurementNoise(std=1.0, seed=0)
    w = np.asarray(kernel.noise_samples(np.arange(8), np.arange(20000), noise, jnp.float64))
    assert w.shape == (20000, 8)
    assert np.all(np.abs(w.mean(axis=0)) < 4 / np.sqrt(20000))
    assert np.all(np.abs(w.std(axis=0) - 1) < 0.03)
    corr = np.corrcoef(w.T)
    assert np.max(np.abs(corr - np.eye(8))) < 0.04  # across lanes
    lag1 = np.mean(w[1:] * w[:-1], axis=0)
    assert np.all(np.abs(lag1) < 0.04)  # across samples
    assert scipy.stats.kstest(w.ravel(), "norm").pvalue > 1e-3
    scaled = kernel.noise_samples(np.arange(8), np.arange(100), dataclasses.replace(noise, std=0.5),
                                  jnp.float64)
    np.testing.assert_array_equal(np.asarray(scaled), 0.5 * w[:100])
    # Another seed is another sequence.
    other = kernel.noise_samples(np.arange(8), np.arange(100), dataclasses.replace(noise, seed=1),
                                 jnp.float64)
    assert np.mean(np.asarray(other) == w[:100]) < 0.01


def test_the_extreme_bit_patterns_give_finite_symmetric_values():
    h = np.array([0, 511, 512, 2**31 - 1, 2**31, 2**32 - 512, 2**32 - 1], dtype=np.uint32)
    w = np.asarray(kernel.gaussian_from_bits(h), np.float64)
    assert np.all(np.isfinite(w)) and np.all(np.abs(w) < 5.5)
    # The levels are symmetric about zero: the lowest is minus the highest.
    assert w[0] == -w[-1] and w[0] == w[1] and w[2] > w[1] and w[3] == -w[4]


def test_one_lane_simulate_agrees_with_the_batched_path():
    cols = take_lanes(_lanes(), [4, 5])
    sim = dataclasses.replace(SIM, actuator=jaxsim.Actuator(-0.3, 1.4),
                              load=jaxsim.LoadDisturbance(80.0, 0.2),
                              noise=jaxsim.MeasurementNoise(0.01, seed=4))
    out = jaxsim.evaluate(*(cols[c] for c in COLUMNS), config=jaxsim.EvalConfig(sim=sim),
                          noise_stream=[7, 8])
    for i in range(2):
        sopdt = cols["system"][i] == "sopdt"
        tau1, tau2 = (cols["tau1"][i], cols["tau2"][i]) if sopdt else (cols["t"][i], 0.0)
        m = jaxsim.simulate(cols["k"][i], tau1, tau2, cols["theta"][i], cols["kp"][i],
                            cols["ki"][i], cols["kd"][i], sim=sim, max_theta=50.0,
                            noise_stream=7 + i)
        np.testing.assert_allclose(float(m.iae), out["iae"][i], rtol=1e-12)
        np.testing.assert_allclose(float(m.control_rms), out["control_rms"][i], rtol=1e-12)


@pytest.mark.parametrize("make, message", [
    (lambda: jaxsim.Actuator(u_min=1.0, u_max=0.5), "u_min < u_max"),
    (lambda: jaxsim.Actuator(u_min=np.nan), "u_min < u_max"),
    (lambda: jaxsim.Actuator(anti_windup="back"), "anti_windup"),
    (lambda: jaxsim.LoadDisturbance(time=-1.0, size=0.1), "LoadDisturbance.time"),
    (lambda: jaxsim.LoadDisturbance(time=1.0, size=np.inf), "LoadDisturbance.size"),
    (lambda: jaxsim.MeasurementNoise(std=-0.1), "MeasurementNoise.std"),
    (lambda: jaxsim.MeasurementNoise(std=0.1, seed=-3), "MeasurementNoise.seed"),
    (lambda: jaxsim.MeasurementNoise(std=0.1, seed=1.5), "MeasurementNoise.seed"),
])
def test_bad_options_are_refused_by_name(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_option_types_and_noise_streams_are_checked():
    with pytest.raises(TypeError, match="SimConfig.actuator"):
        jaxsim.SimConfig(actuator=(0.0, 1.0))
    cols = take_lanes(_lanes(), [0, 1])
    config = _config(noise=jaxsim.MeasurementNoise(0.01))
    with pytest.raises(ValueError, match="one entry per row"):
        jaxsim.evaluate(*(cols[c] for c in COLUMNS), config=config, noise_stream=[1])
    with pytest.raises(ValueError, match="at row 1"):
        jaxsim.evaluate(*(cols[c] for c in COLUMNS), config=config, noise_stream=[1, -2])


@pytest.mark.parametrize("relative", [False, True])
def test_cli_options_match_the_api_across_row_blocks(tmp_path, relative):
    cols = take_lanes(_lanes(), np.arange(5))
    path = tmp_path / "in.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for i in range(5):
            w.writerow(["" if (isinstance(cols[c][i], float) and np.isnan(cols[c][i])) else cols[c][i]
                        for c in COLUMNS])
    out_path = tmp_path / "out.csv"
    cmd = [sys.executable, "-m", "jaxsim", "evaluate", str(path), "-o", str(out_path), "-q",
           "--sim-time", str(SHORT_SIM_TIME), "--n-samples", str(SHORT_N_SAMPLES),
           "--u-min", "-0.2", "--u-max", "1.5", "--anti-windup", "none",
           "--load-time", "60", "--load-size", "0.25", "--noise-std", "0.01", "--noise-seed", "3",
           "--block-rows", "2"] + (["--relative"] if relative else [])
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    with open(out_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    sim = dataclasses.replace(SIM, actuator=jaxsim.Actuator(-0.2, 1.5, "none", relative=relative),
                              load=jaxsim.LoadDisturbance(60.0, 0.25, relative=relative),
                              noise=jaxsim.MeasurementNoise(0.01, seed=3))
    api = jaxsim.evaluate(*(cols[c] for c in COLUMNS), config=jaxsim.EvalConfig(sim=sim))
    np.testing.assert_allclose([float(r["iae"]) for r in rows], api["iae"], rtol=1e-12)
    np.testing.assert_allclose([float(r["control_rms"]) for r in rows], api["control_rms"], rtol=1e-12)
