"""The batched simulator (``jaxsim.simulate_trajectories`` and friends) against the plain
NumPy loop of ``tests/helpers.py``, plus the transformation consistencies of STYLE F.3:
batched == looped, padding and lane buckets, float32 vs float64, sharding, the one-lane
differentiable ``jaxsim.simulate``, ``jax.grad``/``jax.vmap`` and no recompilation.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib

import jax
import jax.numpy as jnp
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
    take_lanes,
)

SIM = jaxsim.SimConfig(sim_time=SHORT_SIM_TIME, n_samples=SHORT_N_SAMPLES)
# max_theta fixes the delay buffer, so every test of this module reuses the same kernels.
CFG = jaxsim.EvalConfig(sim=SIM, max_theta=50.0)
# float64 reference vs kernel: identical equations, different association of a few
# products (Kd/dt precomputed, dt/tau reused); the measured gap over 2000 steps is ~5e-14.
ATOL64 = 1e-12
# The paper horizon (40,000 steps) lets the same round-off grow ~20x further.
ATOL64_LONG = 1e-11

# The module (the package attribute of the same name is the function).
_evaluate = importlib.import_module("jaxsim.evaluate")

COLUMNS = ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd")


def _special_lanes() -> dict:
    """Lanes that exercise every branch of the delay line, the gains and the bound."""
    cols = random_lanes(7, 14)
    # lane: (theta, overrides); FOPDT on even lanes, SOPDT on odd ones (random_lanes).
    cases = [
        (0.0, {}),                        # no dead time (lag 0, chunk 1)
        (0.05, {}),                       # 0 < theta < dt (lag 1, interpolated)
        (0.15, {"ki": 0.0}),              # non-integer, lag 2; PD controller
        (0.35, {"kd": 0.0}),              # non-integer (3.4999... samples), lag 4; PI
        (1.0, {}),                        # integer delay (10 samples)
        (2.0, {"ki": 0.0, "kd": 0.0}),    # integer delay, P only
        (0.7, {"kp": 30.0, "t": 5.0}),    # divergent: |y| > 3, frozen afterwards
        (3.3, {"kp": 25.0, "kd": 0.0, "tau1": 3.0, "tau2": 2.0}),  # divergent SOPDT
        (5.0, {"kp": np.nan}),            # NaN gain
        (4.2, {"ki": np.inf}),            # inf gain
        (0.0, {"kd": -np.inf}),           # -inf gain with no dead time
        (12.34, {"kp": np.inf}),          # inf Kp, long delay
        (27.77, {}),
        (44.4, {}),
    ]
    for i, (theta, over) in enumerate(cases):
        cols["theta"][i] = theta
        for name, value in over.items():
            if name == "kp" and np.isfinite(value):
                value = value / cols["k"][i]
            cols[name][i] = value
    return concat_lanes(cols, random_lanes(11, 10))


DIVERGENT = (6, 7)
NONFINITE_GAINS = (8, 9, 10, 11)


def _traj(cols: dict, config=CFG):
    return jaxsim.simulate_trajectories(*(cols[c] for c in COLUMNS), config=config)


def _assert_same(tr, ref, atol=ATOL64):
    np.testing.assert_array_equal(tr.finite, ref["finite"])
    for name in ("y", "u", "e"):
        np.testing.assert_allclose(getattr(tr, name), ref[name], rtol=0, atol=atol,
                                   equal_nan=True, err_msg=name)


@pytest.fixture(scope="module")
def mixed():
    cols = _special_lanes()
    ref = reference_columns(cols, sim_time=SIM.sim_time, n_samples=SIM.n_samples)
    return cols, ref, _traj(cols)


def test_trajectories_match_reference(mixed):
    cols, ref, tr = mixed
    np.testing.assert_allclose(tr.time, ref["time"], rtol=0, atol=1e-12)
    _assert_same(tr, ref)


def test_divergent_lanes_are_frozen(mixed):
    cols, ref, tr = mixed
    for lane in DIVERGENT:
        assert not ref["finite"][lane] and not tr.finite[lane]
        y = ref["y"][lane]
        assert np.all(np.abs(y) <= SIM.y_bound)
        # The reference stops at the last valid sample; the kernel repeats it to the end.
        last = int(np.flatnonzero(np.diff(y) != 0)[-1]) + 1
        assert last < SIM.n_samples - 1
        for name in ("y", "u", "e"):
            series = getattr(tr, name)[lane]
            np.testing.assert_array_equal(series[last:], series[last])


def test_nonfinite_gains_are_flagged(mixed):
    cols, ref, tr = mixed
    for lane in NONFINITE_GAINS:
        assert not ref["finite"][lane] and not tr.finite[lane]
    # The delay/gain edge cases with finite gains stay finite.
    assert tr.finite[:6].all() and ref["finite"][:6].all()


def test_remainder_chunk_matches_reference():
    """2003 steps: chunk classes 2, 4 and 8 end with a partial chunk of 1, 3 and 3 steps."""
    sim = jaxsim.SimConfig(sim_time=200.3, n_samples=2004)
    cols = take_lanes(_special_lanes(), [2, 4, 5, 6, 7, 8, 9, 11, 12, 13])
    ref = reference_columns(cols, sim_time=sim.sim_time, n_samples=sim.n_samples)
    _assert_same(_traj(cols, jaxsim.EvalConfig(sim=sim, max_theta=50.0)), ref)


def test_paper_horizon_matches_reference():
    cols = random_lanes(3, 3, theta=[0.85, 17.3, 84.0])
    cols["kp"][1] *= 3.0  # an oscillatory lane
    ref = reference_columns(cols)
    tr = _traj(cols, jaxsim.EvalConfig(max_theta=200.0))
    assert tr.y.shape == (3, 40001)
    _assert_same(tr, ref, atol=ATOL64_LONG)


def test_batched_equals_looped(mixed):
    cols, _, tr = mixed
    for i in range(len(cols["k"])):
        one = _traj(take_lanes(cols, [i]))
        assert one.finite[0] == tr.finite[i]
        for name in ("y", "u", "e"):
            np.testing.assert_array_equal(getattr(one, name)[0], getattr(tr, name)[i],
                                          err_msg=f"lane {i} {name}")


def _chunk8_lanes(n=10):
    """Lanes that all fall into one chunk class (lag >= 8), so one kernel per config."""
    return random_lanes(21, n, theta=np.linspace(0.85, 40.0, n))


def test_lane_buckets_do_not_change_results():
    cols = _chunk8_lanes()
    small = _traj(cols, jaxsim.EvalConfig(sim=SIM, max_theta=50.0, lane_buckets=(4,)))
    large = _traj(cols, jaxsim.EvalConfig(sim=SIM, max_theta=50.0, lane_buckets=(64,)))
    for name in ("y", "u", "e", "finite"):
        np.testing.assert_array_equal(getattr(small, name), getattr(large, name))


def test_buffer_size_does_not_change_results():
    cols = _chunk8_lanes()
    fixed = _traj(cols)  # buffer from max_theta = 50 s
    fitted = _traj(cols, jaxsim.EvalConfig(sim=SIM))  # buffer from this batch's delays
    for name in ("y", "u", "e"):
        np.testing.assert_array_equal(getattr(fixed, name), getattr(fitted, name))


def test_kernel_config_needs_a_power_of_two_buffer():
    from jaxsim.kernel import KernelConfig, buffer_length

    crit = jaxsim.EvalConfig().criteria
    for max_lag in (0, 7, 31, 32, 33, 500, 2000):
        n = buffer_length(max_lag, 8)
        assert n > max_lag and n & (n - 1) == 0
        KernelConfig(SIM, crit, chunk=8, buffer_len=n)
    # The read masks row indices with buffer_len - 1: any other length must be refused.
    with pytest.raises(ValueError, match="buffer_len 48 must be a power of two"):
        KernelConfig(SIM, crit, chunk=8, buffer_len=48)
    with pytest.raises(ValueError, match="multiple of chunk"):
        KernelConfig(SIM, crit, chunk=8, buffer_len=4)


@pytest.mark.skipif(jax.local_device_count() < 2, reason="needs 2 host devices (conftest)")
def test_sharded_equals_single_device(mixed):
    cols = _chunk8_lanes()
    sharded = _traj(cols)
    single = _traj(cols, jaxsim.EvalConfig(sim=SIM, max_theta=50.0, shard=False))
    for name in ("y", "u", "e", "finite"):
        np.testing.assert_array_equal(getattr(sharded, name), getattr(single, name))


def _plants_gains(cols):
    sopdt = np.asarray(cols["system"]) == "sopdt"
    plants = jaxsim.PlantBatch(np.asarray(cols["k"], float),
                               np.where(sopdt, cols["tau1"], cols["t"]).astype(float),
                               np.where(sopdt, cols["tau2"], 0.0).astype(float),
                               np.asarray(cols["theta"], float))
    return plants, jaxsim.Gains(*(np.asarray(cols[c], float) for c in ("kp", "ki", "kd")))


# float32 vs float64 IAE. The scan accumulates sum |e_k| over N samples in the kernel
# dtype, so the worst-case relative error of that sum is ~N eps32 (recursive summation
# bound); N = 2001 gives 2.4e-4. Measured: ~3e-6 here; on the 200 frozen cases at the
# paper horizon (N = 40001) 1.5e-3 at worst, 5e-6 median (bound N eps32 = 4.8e-3).
F32_IAE_RTOL = SHORT_N_SAMPLES * float(np.finfo(np.float32).eps)


def test_float32_iae_close_to_float64():
    plants, gains = _plants_gains(_chunk8_lanes(12))
    base = jaxsim.EvalConfig(sim=SIM, max_theta=50.0, features=False)
    m64 = jaxsim.simulate_metrics(plants, gains, base)
    m32 = jaxsim.simulate_metrics(plants, gains, jaxsim.EvalConfig(
        sim=SIM, max_theta=50.0, features=False, dtype="float32"))
    np.testing.assert_array_equal(m32.finite, m64.finite)
    ok = m64.finite
    assert ok.sum() >= 8
    rel = np.abs(m32.iae[ok] / m64.iae[ok] - 1.0)
    assert rel.max() < F32_IAE_RTOL
    assert rel.max() > 0  # really computed in float32


# ------------------------------------------------------------------ one-lane simulate

SINGLE = functools.partial(jaxsim.simulate, sim=SIM, max_theta=50.0)


def _single_args(cols, i):
    sopdt = cols["system"][i] == "sopdt"
    tau1 = cols["tau1"][i] if sopdt else cols["t"][i]
    tau2 = cols["tau2"][i] if sopdt else 0.0
    return tuple(float(v) for v in (cols["k"][i], tau1, tau2, cols["theta"][i],
                                    cols["kp"][i], cols["ki"][i], cols["kd"][i]))


def test_single_lane_equals_batched(mixed):
    cols, ref, _ = mixed
    lanes = [0, 1, 2, 3, 4, 5, 6, 7, 12, 13, 14, 15]
    sub = take_lanes(cols, lanes)
    batch = jaxsim.simulate_metrics(*_plants_gains(sub), jaxsim.EvalConfig(
        sim=SIM, max_theta=50.0, features=False))
    for j, i in enumerate(lanes):
        one = SINGLE(*_single_args(cols, i))
        assert bool(one.finite) == batch.finite[j] == ref["finite"][i]
        assert int(one.crossings) == batch.crossings[j]
        assert bool(one.settled) == batch.settled[j]
        for name, other in (("iae", batch.iae), ("overshoot_pct", batch.overshoot_pct),
                            ("sse_pct", batch.sse_pct), ("settling_time", batch.settling_time),
                            ("t63", batch.t63), ("control_rms", batch.control_rms),
                            ("y_max", batch.y_max), ("y_final", batch.y_final)):
            np.testing.assert_allclose(float(getattr(one, name)), other[j], rtol=1e-12,
                                       atol=1e-12, equal_nan=True, err_msg=f"lane {i} {name}")
        # and against the reference loop directly
        iae_ref = np.sum(np.abs(ref["e"][i])) * ref["dt"]
        np.testing.assert_allclose(float(one.iae), iae_ref, rtol=1e-12)


# Central differences with h = 1e-5 x value: truncation O(h^2 f''') ~ 1e-10 relative,
# round-off eps IAE / h ~ 1e-10; |e| has kinks at the zero crossings of e, which move
# the quotient by at most ~h |de/dgain| per crossing sample. Measured: <= 2e-9;
# 1e-6 covers all three.
FD_RTOL = 1e-6


@pytest.mark.parametrize("lane", [(1.0, 20.0, 0.0, 2.0, 1.5, 0.05, 2.0),
                                  (1.3, 12.0, 7.0, 4.35, 0.9, 0.03, 3.0)])
def test_grad_of_iae_matches_finite_difference(lane):
    args = jnp.asarray(lane)
    iae = lambda kp, ki: SINGLE(*args[:4], kp, ki, args[6]).iae
    g_kp, g_ki = jax.grad(iae, argnums=(0, 1))(args[4], args[5])
    assert np.isfinite(float(g_kp)) and np.isfinite(float(g_ki))
    for g, idx in ((g_kp, 4), (g_ki, 5)):
        h = 1e-5 * float(args[idx])
        plus = [*lane]
        minus = [*lane]
        plus[idx] += h
        minus[idx] -= h
        fd = (float(SINGLE(*plus).iae) - float(SINGLE(*minus).iae)) / (2 * h)
        np.testing.assert_allclose(float(g), fd, rtol=FD_RTOL)
        assert abs(fd) > 1e-3  # a real sensitivity, not 0 == 0


def test_vmap_over_gain_grid():
    k, tau1, tau2, theta = 1.0, 20.0, 0.0, 2.0
    kps = jnp.linspace(0.5, 3.0, 5)
    kis = jnp.linspace(0.01, 0.2, 5)
    out = jax.vmap(SINGLE, in_axes=(None,) * 4 + (0, 0, None))(k, tau1, tau2, theta, kps, kis, 1.0)
    assert out.iae.shape == (5,)
    for i in range(5):
        one = SINGLE(k, tau1, tau2, theta, float(kps[i]), float(kis[i]), 1.0)
        np.testing.assert_allclose(float(out.iae[i]), float(one.iae), rtol=1e-12)
        assert bool(out.finite[i]) == bool(one.finite)


# ------------------------------------------------------------------ no recompilation

_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"


class _CompileCounter:
    def __init__(self):
        self.count = 0

    def __call__(self, name, duration, **kwargs):
        if name == _BACKEND_COMPILE:
            self.count += 1


@pytest.fixture
def compiles():
    counter = _CompileCounter()
    jax.monitoring.register_event_duration_secs_listener(counter)
    try:
        yield counter
    finally:
        jax.monitoring.unregister_event_duration_listener(counter)


def test_no_recompilation_within_a_bucket(compiles):
    # A bucket size no other test uses, so the first call must compile (the counter works).
    cfg = jaxsim.EvalConfig(sim=SIM, max_theta=50.0, lane_buckets=(6,), features=False)
    first = _chunk8_lanes(5)
    plants, gains = _plants_gains(first)
    jaxsim.simulate_metrics(plants, gains, cfg)
    assert compiles.count >= 1
    after_first = compiles.count
    misses = _evaluate._runner.cache_info().misses
    # Other values, other delays (same chunk class, theta <= max_theta), fewer lanes.
    for seed, n in ((5, 6), (6, 3), (8, 1)):
        cols = random_lanes(seed, n, theta=np.linspace(1.0, 49.0, n))
        jaxsim.simulate_metrics(*_plants_gains(cols), cfg)
    assert compiles.count == after_first
    assert _evaluate._runner.cache_info().misses == misses


def test_single_lane_simulate_traces_once(compiles):
    SINGLE(1.0, 20.0, 0.0, 2.0, 1.0, 0.05, 1.0)
    before = compiles.count
    for kp in (0.7, 1.1, 2.3):
        SINGLE(1.0, 15.0, 3.0, 7.5, kp, 0.02, 0.5)
    assert compiles.count == before


def test_small_blocks_are_not_spread_over_many_devices():
    """Every device of a block gets >= MIN_LANES_PER_DEVICE lanes (a 16-lane call on a
    64-core host stays on 2 devices); large blocks use them all."""
    ev = _evaluate
    per = ev.MIN_LANES_PER_DEVICE
    assert ev._block_devices(16, 64) == 16 // per
    assert ev._block_devices(512, 64) == 64
    assert ev._block_devices(1, 2) == 1
    assert ev._block_devices(4 * per, 2) == 2


def test_lanes_per_device_are_padded_to_whole_vectors():
    """Per device: a power of two up to VECTOR_LANES (8), a multiple of it beyond."""
    ev = _evaluate
    assert ev.VECTOR_LANES == 8
    assert ev._block_shape(16, 2) == (2, 16)
    assert ev._block_shape(80, 2) == (2, 80)  # 40 per device: five vectors
    assert ev._block_shape(40, 2) == (2, 48)  # 20 -> 24
    assert ev._block_shape(24, 1) == (1, 24)
    assert ev._block_shape(256, 2) == (2, 256)
    assert ev._block_shape(300, 2) == (2, 304)  # 150 -> 152
    assert ev._block_shape(1, 2) == (1, 1)
    assert ev._block_shape(6, 1) == (1, 8)
    assert ev._block_shape(12, 1) == (1, 16)
    for lanes in range(1, 700, 7):
        for n_dev in (1, 2, 3, 16):
            dev, size = ev._block_shape(lanes, n_dev)
            per = size // dev
            assert size % dev == 0 and size >= lanes and dev == ev._block_devices(lanes, n_dev)
            vec = ev.VECTOR_LANES
            assert (per & (per - 1) == 0) if per <= vec else per % vec == 0


def test_padding_to_vector_groups_does_not_change_results():
    """A 75-lane batch (run as 2 x 40 lanes) equals the same lanes run one by one."""
    rng = np.random.default_rng(7)
    n = 75
    plants = jaxsim.PlantBatch(rng.uniform(0.5, 2.0, n), rng.uniform(5.0, 30.0, n),
                               np.where(rng.random(n) < 0.5, rng.uniform(1.0, 5.0, n), 0.0),
                               rng.uniform(0.0, 5.0, n))
    gains = jaxsim.Gains(rng.uniform(0.1, 2.0, n), rng.uniform(0.0, 0.2, n), rng.uniform(0.0, 1.0, n))
    cfg = jaxsim.EvalConfig(sim=jaxsim.SimConfig(sim_time=60.0, n_samples=601), features=False,
                            lane_buckets=(1, 75))
    assert _evaluate._block_shape(75, 2) == (2, 80)  # 5 padding lanes
    batched = jaxsim.simulate_metrics(plants, gains, cfg)
    for i in (0, 37, 38, 74):
        one = jaxsim.simulate_metrics(jaxsim.PlantBatch(*(a[i:i + 1] for a in plants)),
                                      jaxsim.Gains(*(a[i:i + 1] for a in gains)), cfg)
        for name in ("iae", "overshoot_pct", "settling_time", "control_rms", "y_final"):
            np.testing.assert_array_equal(getattr(batched, name)[i], getattr(one, name)[0], err_msg=name)


# --------------------------------------------------------------------------- platforms


UNROLLED = jaxsim.EvalConfig(sim=SIM, max_theta=50.0, unroll_steps=True)


def test_unrolled_steps_match_reference(mixed):
    """The accelerators' kernel (a chunk's steps as straight-line code) against the NumPy
    loop: every delay class, the remainder chunk, divergent and non-finite lanes."""
    cols, ref, looped = mixed
    assert not CFG.unroll and UNROLLED.unroll  # the CPU default is the loop
    unrolled = _traj(cols, UNROLLED)
    _assert_same(unrolled, ref)
    for name in ("y", "u", "e"):
        np.testing.assert_allclose(getattr(unrolled, name), getattr(looped, name),
                                   rtol=0, atol=ATOL64, err_msg=name)
    sim = jaxsim.SimConfig(sim_time=200.3, n_samples=2004)  # partial last chunks
    part = take_lanes(_special_lanes(), [2, 4, 5, 6, 7, 8, 9, 11, 12, 13])
    _assert_same(_traj(part, jaxsim.EvalConfig(sim=sim, max_theta=50.0, unroll_steps=True)),
                 reference_columns(part, sim_time=sim.sim_time, n_samples=sim.n_samples))


def test_unrolled_scoring_matches_the_loop():
    """Scoring-path metrics (the S1 sums in the scan) agree between the two step forms."""
    plants, gains = _plants_gains(_special_lanes())
    loop = jaxsim.simulate_metrics(plants, gains, jaxsim.EvalConfig(sim=SIM, max_theta=50.0,
                                                                    features=False))
    unrolled = jaxsim.simulate_metrics(plants, gains, jaxsim.EvalConfig(
        sim=SIM, max_theta=50.0, features=False, unroll_steps=True))
    for name in ("finite", "settled", "crossings", "settling_time", "t63"):
        np.testing.assert_array_equal(getattr(unrolled, name), getattr(loop, name), err_msg=name)
    for name in ("iae", "overshoot_pct", "control_rms", "y_final"):
        np.testing.assert_allclose(getattr(unrolled, name), getattr(loop, name), rtol=1e-12,
                                   equal_nan=True, err_msg=name)
    # sse is |mean - r| / r: near a settled response a rounding of the tail sum is a
    # large relative change, so it is compared in percentage points.
    np.testing.assert_allclose(unrolled.sse_pct, loop.sse_pct, rtol=0, atol=1e-10,
                               equal_nan=True, err_msg="sse_pct")


def test_default_lane_buckets_follow_the_platform(monkeypatch):
    ev = _evaluate
    assert jaxsim.EvalConfig().lane_buckets is None
    assert jaxsim.EvalConfig().buckets == ev.CPU_LANE_BUCKETS  # the tests run on a CPU
    assert jaxsim.EvalConfig(lane_buckets=(64, 8)).buckets == (8, 64)
    monkeypatch.setattr(ev.jax, "default_backend", lambda: "gpu")
    assert jaxsim.EvalConfig().buckets == ev.ACCELERATOR_LANE_BUCKETS
    assert jaxsim.EvalConfig().unroll and not jaxsim.EvalConfig(unroll_steps=False).unroll
    with pytest.raises(ValueError, match="lane_buckets must be positive"):
        jaxsim.EvalConfig(lane_buckets=(0, 16))


def test_recording_kernels_keep_blocks_within_the_byte_budget(monkeypatch):
    """Kernels that keep every sample skip lane buckets whose samples exceed
    RECORDED_BLOCK_BYTES; the scoring kernel uses them all; results do not change."""
    ev = _evaluate
    per_lane = SIM.n_samples * 8 * 3  # y, u, e in float64
    cfg = jaxsim.EvalConfig(sim=SIM, max_theta=50.0, lane_buckets=(4, 16, 64))
    monkeypatch.setattr(ev, "RECORDED_BLOCK_BYTES", 16 * per_lane)
    assert ev._mode_buckets(cfg, "features") == (4, 16)
    assert ev._mode_buckets(cfg, "trajectory") == (4, 16)
    assert ev._mode_buckets(cfg, "score") == (4, 16, 64)
    monkeypatch.setattr(ev, "RECORDED_BLOCK_BYTES", 1)
    assert ev._mode_buckets(cfg, "features") == (4,)  # at least the smallest bucket
    cols = random_lanes(5, 40)
    capped = _traj(cols, cfg)
    monkeypatch.setattr(ev, "RECORDED_BLOCK_BYTES", 1 << 40)
    whole = _traj(cols, cfg)
    for name in ("y", "u", "e", "finite"):
        np.testing.assert_array_equal(getattr(capped, name), getattr(whole, name))


def test_longer_chunk_classes_match_reference(mixed):
    """Chunks of 16 and 32 steps (fewer scan iterations, for accelerators), looped and
    unrolled: the same trajectories as the NumPy loop; lanes whose delay is shorter
    than a chunk fall back to the classes below."""
    cols, ref, _ = mixed
    lag = np.ceil(np.asarray(cols["theta"], float) / SIM.dt)
    classes = (1, 2, 4, 8, 16, 32)
    assert {16, 32} <= set(np.unique(jaxsim.kernel.chunk_class(lag, classes)).tolist())
    for unroll in (False, True):
        cfg = jaxsim.EvalConfig(sim=SIM, max_theta=50.0, chunk_classes=classes[::-1],
                                unroll_steps=unroll)
        assert cfg.chunk_classes == classes
        _assert_same(_traj(cols, cfg), ref)
    with pytest.raises(ValueError, match="chunk_classes must be powers of two starting at 1"):
        jaxsim.EvalConfig(chunk_classes=(2, 4))
    with pytest.raises(ValueError, match="chunk_classes must be powers of two starting at 1"):
        jaxsim.EvalConfig(chunk_classes=(1, 6))


def test_one_lane_simulate_refuses_delays_its_delay_line_cannot_hold():
    sim = jaxsim.SimConfig(sim_time=SHORT_SIM_TIME, n_samples=SHORT_N_SAMPLES)
    args = (1.0, 10.0, 0.0)
    gains = (0.3, 0.01, 0.0)
    with pytest.raises(ValueError, match=r"theta = 60.0 .*max_theta = 50.0"):
        jaxsim.simulate(*args, 60.0, *gains, sim=sim, max_theta=50.0)
    with pytest.raises(ValueError, match=r"theta = 0.0 .*chunk = 8"):
        jaxsim.simulate(*args, 0.0, *gains, sim=sim, max_theta=50.0, chunk=8)
    # Traced delays cannot be checked on the host: out of range is NaN, not a number
    # read from the wrong end of the ring buffer.
    iae = jax.vmap(lambda th: jaxsim.simulate(*args, th, *gains, sim=sim, max_theta=50.0))(
        jnp.array([5.0, 60.0]))
    direct = jaxsim.simulate(*args, 5.0, *gains, sim=sim, max_theta=50.0)
    assert float(iae.iae[0]) == float(direct.iae)
    assert np.isnan(float(iae.iae[1])) and not bool(iae.finite[1]) and not bool(iae.settled[1])


@pytest.mark.parametrize("r", [2.0, 0.5])
def test_a_non_unit_setpoint_matches_the_reference(r):
    cols = random_lanes(41, 10, theta_max=20.0)
    config = jaxsim.EvalConfig(sim=dataclasses.replace(SIM, setpoint=r, y_bound=3.0 * r),
                               max_theta=50.0)
    ref = reference_columns(cols, sim_time=SIM.sim_time, n_samples=SIM.n_samples, r=r,
                            y_bound=3.0 * r)
    _assert_same(_traj(cols, config), ref)
    out = jaxsim.evaluate(*(cols[c] for c in COLUMNS), config=config)
    for i in range(len(cols["k"])):
        m = reference_metrics(ref["time"], ref["y"][i], ref["u"][i], ref["e"][i],
                              cols["theta"][i], r=r)
        for name in ("iae", "overshoot_pct", "sse_pct", "settling_time", "t63", "control_rms"):
            np.testing.assert_allclose(out[name][i], m[name], rtol=1e-10, atol=1e-10,
                                       err_msg=f"{name}, lane {i}")
        assert out["crossings"][i] == m["crossings"]


@pytest.mark.parametrize("r", [0.0, -1.0, np.inf, np.nan])
def test_a_setpoint_the_metrics_are_not_defined_for_is_refused(r):
    with pytest.raises(ValueError, match="SimConfig.setpoint must be finite and > 0"):
        jaxsim.SimConfig(setpoint=r)


@pytest.fixture
def fresh_kernels():
    """Clears the compile caches (keyed by kernel settings, not by XLA options) before
    and after the test; the test gets the function to clear them in between."""
    def clear():
        _evaluate._runner.cache_clear()
        _evaluate._COMPILED.clear()
    clear()
    yield clear
    clear()


def test_fast_min_max_leaves_every_metric_unchanged(monkeypatch, fresh_kernels):
    """The simulation kernels of actuator-free loops compile with min/max that do not
    propagate NaN; on lanes that go NaN, infinite or beyond the bound every metric
    (scoring and feature paths) is bit for bit what IEEE min/max give."""
    on_cpu = jax.default_backend() == "cpu"
    assert _evaluate.kernel_compiler_options(SIM).get("xla_cpu_enable_fast_min_max", False) == on_cpu
    clipped = dataclasses.replace(SIM, actuator=jaxsim.Actuator(u_min=0.0, u_max=2.0))
    assert "xla_cpu_enable_fast_min_max" not in _evaluate.kernel_compiler_options(clipped)
    plants, gains = _plants_gains(_special_lanes())
    configs = [jaxsim.EvalConfig(sim=SIM, max_theta=50.0, features=f) for f in (False, True)]
    fast = [jaxsim.simulate_metrics(plants, gains, c) for c in configs]
    monkeypatch.setattr(_evaluate, "kernel_compiler_options", lambda sim: _evaluate._compiler_options())
    fresh_kernels()
    ieee = [jaxsim.simulate_metrics(plants, gains, c) for c in configs]
    assert not fast[0].finite[list(DIVERGENT + NONFINITE_GAINS)].any()
    for f, i in zip(fast, ieee, strict=True):
        for name in f._fields:
            np.testing.assert_array_equal(getattr(f, name), getattr(i, name), err_msg=name)
