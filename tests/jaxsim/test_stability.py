"""Padé/Routh-Hurwitz screening and exact-delay margins (S16-S20).

Oracles: python-control (``pade``, ``tf``, ``stability_margins`` on frequency data
with the exact -ωθ phase), closed-loop poles from numpy ``roots``, the closed-form
conditions S19a/S19b, hand-derived ultimate gains and the paper's Figure 8/9.
"""

import csv
import math
from pathlib import Path

import control as ct
import jax
import numpy as np
import pytest

from jaxsim import stability as S

DATA = Path(__file__).resolve().parents[2] / "benchmark" / "data"

# Margins from python-control's FRD path: it interpolates the complex response with
# a spline and refines with brentq, so on a 10001-point grid its PM carries ~1e-6 deg
# of interpolation error; 1e-4 deg / 1e-6 relative leaves a margin over that.
PM_ATOL_DEG = 1e-4
W_RTOL = 1e-6
# float32 against float64: bisection stops at float32 resolution of log ω
# (~1e-7 relative) and the phase sum is O(10) rad, so ~1e-5 rad of round-off.
TOL32 = {"pm_atol_deg": 1e-2, "rtol": 1e-4}


def _cases():
    with open(DATA / "evaluation_cases.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        fo = r["system"] == "fopdt"
        tau1 = float(r["t"]) if fo else float(r["tau1"])
        tau2 = 0.0 if fo else float(r["tau2"])
        plant = (float(r["k"]), tau1, tau2, float(r["theta"]))
        for prefix in ("init_", "imc_"):
            gains = tuple(float(r[prefix + g]) for g in ("kp", "ki", "kd"))
            out.append((r["case_id"] + ":" + prefix[:-1], plant + gains))
    return out


CASES = _cases()


def _arrays(rows, dtype=np.float64):
    cols = np.asarray(rows, dtype=dtype).T
    return tuple(cols)


# ----------------------------------------------------------------- Routh oracles


def _pade_closed_loop_poly(k, tau1, tau2, theta, kp, ki, kd):
    """Characteristic polynomial (high to low) built with python-control."""
    ctrl = ct.tf([kd, kp, ki], [1.0, 0.0]) if ki != 0 else ct.tf([kd, kp], [1.0])
    plant = ct.tf(
        [k], np.polymul([tau1, 1.0], [tau2, 1.0]) if tau2 > 0 else [tau1, 1.0]
    )
    loop = ctrl * plant * ct.tf(*ct.pade(theta, 1))
    (num,), (den,) = ct.tfdata(loop)
    num, den = num[0], den[0]
    poly = np.polyadd(den, num)
    return np.trim_zeros(poly, "f")


def _random_lanes(rng, n):
    fo = rng.random(n) < 0.5
    k = rng.uniform(0.1, 3.0, n)
    tau1 = rng.uniform(10.0, 600.0, n)
    tau2 = np.where(fo, 0.0, rng.uniform(0.05, 1.0, n) * tau1)
    theta = rng.uniform(1.0, 200.0, n) * (rng.random(n) < 0.85)  # some theta = 0
    kp = np.exp(rng.uniform(-3.0, 2.5, n))
    ki = kp / np.exp(rng.uniform(2.0, 7.0, n)) * (rng.random(n) < 0.8)  # some P/PD
    kd = kp * np.exp(rng.uniform(0.0, 5.0, n)) * (rng.random(n) < 0.8)
    return k, tau1, tau2, theta, kp, ki, kd


def test_routh_matches_pade_closed_loop_poles():
    rng = np.random.default_rng(20260512)
    lanes = _random_lanes(rng, 400)
    got = np.asarray(S.routh_hurwitz_stable(*lanes))
    compared = 0
    for i in range(len(got)):
        args = [float(a[i]) for a in lanes]
        roots = np.roots(_pade_closed_loop_poly(*args))
        scale = np.max(np.abs(roots))
        if np.min(np.abs(roots.real)) <= 1e-9 * scale:
            continue  # numerically marginal: no reliable oracle verdict
        assert got[i] == bool(np.all(roots.real < 0)), (i, args, roots)
        compared += 1
    assert compared >= 390
    assert 0.2 < got.mean() < 0.9  # both verdicts are exercised


def test_coefficients_match_python_control():
    rng = np.random.default_rng(7)
    lanes = _random_lanes(rng, 60)
    coef, degree = S.characteristic_polynomial(*lanes)
    coef, degree = np.asarray(coef), np.asarray(degree)
    for i in range(60):
        args = [float(a[i]) for a in lanes]
        ref = _pade_closed_loop_poly(*args)[::-1]  # low to high
        n = int(degree[i])
        assert n == len(ref) - 1
        # python-control's Padé is monic in s: same polynomial up to a factor d.
        ours = coef[i, : n + 1]
        np.testing.assert_allclose(ours / ours[-1], ref / ref[-1], rtol=1e-10)
        assert np.all(coef[i, n + 1 :] == 0)


def test_closed_form_cubic_and_quartic_conditions():
    """S19a/S19b, written out from the paper, agree with the general Routh array."""
    rng = np.random.default_rng(11)
    k, tau1, tau2, theta, kp, ki, kd = _random_lanes(rng, 600)
    theta = np.maximum(theta, 1.0)
    ki = np.maximum(ki, 1e-4 * kp)  # active integrator: full degree
    d = theta / 2
    b2, b1 = tau1 * tau2, tau1 + tau2
    a4 = b2 * d
    a3 = b2 + b1 * d - k * d * kd
    a2 = b1 + d + k * (kd - d * kp)
    a1 = 1 + k * (kp - d * ki)
    a0 = k * ki
    fo = tau2 == 0
    cubic = (a3 > 0) & (a2 > 0) & (a1 > 0) & (a0 > 0) & (a2 * a1 - a3 * a0 > 0)
    quartic = (
        (a4 > 0)
        & (a3 > 0)
        & (a2 > 0)
        & (a1 > 0)
        & (a0 > 0)
        & (a3 * a2 - a4 * a1 > 0)
        & (a3 * a2 * a1 - a4 * a1**2 - a3**2 * a0 > 0)
    )
    expected = np.where(fo, cubic, quartic)
    got = np.asarray(S.routh_hurwitz_stable(k, tau1, tau2, theta, kp, ki, kd))
    np.testing.assert_array_equal(got, expected)


def test_ultimate_gain_fopdt_p_control():
    # P control of K/(Ts+1) (1-ds)/(1+ds): (1+ds)(Ts+1) + K Kp (1-ds) =
    # T d s^2 + (T + d - K Kp d) s + (1 + K Kp): marginal at Kp_u = (T + d)/(K d).
    k, t, theta = 0.8, 120.0, 30.0
    d = theta / 2
    kp_u = (t + d) / (k * d)  # = 135 / 12 = 11.25
    assert kp_u == pytest.approx(11.25)
    gains = np.array([kp_u * (1 - 1e-6), kp_u, kp_u * (1 + 1e-6)])
    got = S.routh_hurwitz_stable(k, t, 0.0, theta, gains, 0.0, 0.0)
    assert np.asarray(got).tolist() == [True, False, False]


def test_ultimate_gain_sopdt_p_control():
    # (1+ds)(t1 s+1)(t2 s+1) + K Kp (1-ds): a3 = b2 d, a2 = b2 + b1 d,
    # a1 = b1 + d - K Kp d, a0 = 1 + K Kp. The cubic condition a2 a1 = a3 a0 gives
    # Kp_u = ((b2 + b1 d)(b1 + d) - b2 d) / (K d (b2 + b1 d + b2)).
    k, t1, t2, theta = 1.5, 40.0, 10.0, 8.0
    d, b1, b2 = theta / 2, t1 + t2, t1 * t2
    kp_u = ((b2 + b1 * d) * (b1 + d) - b2 * d) / (k * d * (2 * b2 + b1 * d))
    gains = np.array([kp_u * (1 - 1e-6), kp_u * (1 + 1e-6)])
    got = S.routh_hurwitz_stable(k, t1, t2, theta, gains, 0.0, 0.0)
    assert np.asarray(got).tolist() == [True, False]


def test_fopdt_derivative_leading_coefficient():
    # a3 = d (T - K Kd): zero when K Kd = T (near-zero leading coefficient) and
    # negative beyond: both unsafe even though the lower coefficients are positive.
    k, t, theta, kp, ki = 0.5, 100.0, 10.0, 1.0, 0.01
    kd = np.array([0.5 * t / k, t / k, 1.01 * t / k])
    got = S.routh_hurwitz_stable(k, t, 0.0, theta, kp, ki, kd)
    assert np.asarray(got).tolist() == [True, False, False]


def test_ki_zero_reduction():
    # Ki = 0 would leave a root at s = 0 (marginal); the reduced P/PD polynomial
    # decides instead. Below the ultimate gain of the P loop: stable.
    k, t, theta = 0.8, 120.0, 30.0
    kp = 5.0
    for ki in (0.0, 1e-20, -1e-20):
        assert bool(S.routh_hurwitz_stable(k, t, 0.0, theta, kp, ki, 0.0))
    coef, deg = S.characteristic_polynomial(k, t, 0.0, theta, kp, 0.0, 0.0)
    # T d s^2 + (T + d - K Kp d) s + (1 + K Kp) = 1800 s^2 + 75 s + 5.
    np.testing.assert_allclose(np.asarray(coef), [5.0, 75.0, 1800.0, 0.0, 0.0])
    assert int(deg) == 2
    # A negative Ki above the tolerance keeps the integrator: a0 < 0, unstable.
    assert not bool(S.routh_hurwitz_stable(k, t, 0.0, theta, kp, -1e-6, 0.0))
    # The tolerance is a keyword: with a large one, Ki = 1e-6 is dropped too.
    assert bool(
        S.routh_hurwitz_stable(k, t, 0.0, theta, kp, -1e-6, 0.0, ki_zero_tol=1e-3)
    )


@pytest.mark.parametrize(
    "tau2, theta, ki, degree",
    [
        (0.0, 0.0, 0.0, 1),
        (0.0, 0.0, 0.01, 2),
        (0.0, 5.0, 0.0, 2),
        (0.0, 5.0, 0.01, 3),
        (20.0, 0.0, 0.0, 2),
        (20.0, 0.0, 0.01, 3),
        (20.0, 5.0, 0.0, 3),
        (20.0, 5.0, 0.01, 4),
    ],
)
def test_actual_degree(tau2, theta, ki, degree):
    _, deg = S.characteristic_polynomial(1.0, 50.0, tau2, theta, 1.0, ki, 5.0)
    assert int(deg) == degree


def test_no_delay_polynomials():
    # FOPDT PI(D) without delay: (T + K Kd) s^2 + (1 + K Kp) s + K Ki: stable for
    # any positive gains.
    assert bool(S.routh_hurwitz_stable(0.5, 100.0, 0.0, 0.0, 50.0, 5.0, 400.0))
    # SOPDT without delay: s^3 b2 + (b1 + K Kd) s^2 + (1 + K Kp) s + K Ki is
    # unstable when K Ki b2 > (b1 + K Kd)(1 + K Kp): 1*Ki*200 > 30*2 -> Ki > 0.3.
    got = S.routh_hurwitz_stable(1.0, 20.0, 10.0, 0.0, 1.0, np.array([0.29, 0.31]), 0.0)
    assert np.asarray(got).tolist() == [True, False]


def test_invalid_inputs_are_unsafe_not_errors():
    got = S.routh_hurwitz_stable(
        np.array([np.nan, 1.0, 1.0, 1.0, 1.0]),
        np.array([50.0, 0.0, 50.0, 50.0, 50.0]),
        np.array([0.0, 0.0, -1.0, 0.0, 0.0]),
        np.array([5.0, 5.0, 5.0, -2.0, 5.0]),
        np.array([1.0, 1.0, 1.0, 1.0, np.inf]),
        0.01,
        0.0,
    )
    assert np.asarray(got).tolist() == [False] * 5
    # A NaN Ki must not pass as "numerically zero" into the P/PD reduction.
    assert not bool(S.routh_hurwitz_stable(0.8, 120.0, 0.0, 30.0, 5.0, np.nan, 0.0))


# ----------------------------------------------------------------- margins


def _frd(k, tau1, tau2, theta, kp, ki, kd, n=10001):
    """(mag, phase_deg, omega) with the exact -ωθ phase, unwrapped.

    From 1e-5/Tc up to 1e3/Tc or ωθ = 4π, whichever is lower: every principal
    -180° crossing lies below ωθ = 3π/2, and the cap keeps the delay's rotation
    between grid points small enough for python-control's spline.
    """
    tc = tau1 + tau2
    w_max = 1e3 / tc if theta == 0 else min(1e3 / tc, 4 * np.pi / theta)
    w = np.logspace(-5.0, np.log10(w_max * tc), n) / tc
    s = 1j * w
    rational = (kp + ki / s + kd * s) * k / ((tau1 * s + 1) * (tau2 * s + 1))
    phase = np.unwrap(np.angle(rational)) - w * theta
    return np.abs(rational), np.degrees(phase), w


# 12 frozen cases (initial and IMC controllers, FOPDT and SOPDT), plus C1/C3 below.
ORACLE = CASES[::34]


@pytest.mark.parametrize("case_id, lane", ORACLE, ids=[c[0] for c in ORACLE])
def test_margins_match_python_control_frd(case_id, lane):
    m = S.margins(*[np.array([v]) for v in lane])
    gm, pm, _, wpc, wgc, _ = ct.stability_margins(_frd(*lane), returnall=True)
    assert bool(m.has_crossover[0]) == (len(pm) > 0)
    assert len(pm) >= 1
    i = int(np.argmin(pm))  # python-control wraps into [-180, 180); these are inside
    np.testing.assert_allclose(float(m.phase_margin_deg[0]), pm[i], atol=PM_ATOL_DEG)
    np.testing.assert_allclose(float(m.crossover_rad_s[0]), wgc[i], rtol=W_RTOL)
    expected_dm = np.min(np.radians(pm) / wgc)
    np.testing.assert_allclose(float(m.delay_margin_s[0]), expected_dm, rtol=1e-5)
    # The lowest-frequency -180° crossing is the principal one (the phase starts at
    # -90° or 0° and is continuous); these controllers cross it once.
    j = int(np.argmin(wpc))
    np.testing.assert_allclose(float(m.phase_crossover_rad_s[0]), wpc[j], rtol=W_RTOL)
    np.testing.assert_allclose(float(m.gain_margin[0]), gm[j], rtol=1e-5)


def _find(k, tau1_or_t, theta):
    for case_id, lane in CASES:
        if (round(lane[0], 3), round(lane[1], 3), round(lane[3], 2)) == (
            k,
            tau1_or_t,
            theta,
        ) and case_id.endswith(":init"):
            return case_id, lane
    raise LookupError((k, tau1_or_t, theta))


def test_paper_figure_8_fopdt_c1():
    # C1: K = 0.667, T = 204.269, theta = 84.06; the initial controller has
    # PM 32.94 deg at 0.00585 rad/s (section 4.2.3).
    _, lane = _find(0.667, 204.269, 84.06)
    assert lane[2] == 0.0
    np.testing.assert_allclose(lane[4:], [0.845, 0.015, 61.287], atol=5e-4)
    m = S.margins(*[np.array([v]) for v in lane])
    assert round(float(m.phase_margin_deg[0]), 2) == 32.94
    assert round(float(m.crossover_rad_s[0]), 5) == 0.00585
    assert bool(S.routh_hurwitz_stable(*lane))


def test_paper_figure_9_sopdt_c3():
    # C3: 0.418 e^{-55.63 s}/((54.645 s + 1)(76.887 s + 1)); the initial controller
    # (IAE 625.89) has PM 116.76 deg at 0.00222 rad/s.
    matches = [
        (c, lane)
        for c, lane in CASES
        if c.endswith(":init")
        and round(lane[0], 3) == 0.418
        and round(lane[1], 3) == 54.645
        and round(lane[2], 3) == 76.887
    ]
    # Two frozen cases share this plant; C3 is the one with PM 116.76.
    pms = {c: S.margins(*[np.array([v]) for v in lane]) for c, lane in matches}
    c3 = [c for c, m in pms.items() if round(float(m.phase_margin_deg[0]), 2) == 116.76]
    assert len(c3) == 1
    assert round(float(pms[c3[0]].crossover_rad_s[0]), 5) == 0.00222


def test_three_crossovers_minimum_margin():
    # Dimensionless g_p = 0.3, g_i = 1e-3, g_d = 2 on tau1 = tau2 = 0.5 Tc, rho = 0.1:
    # |L| falls below 1, the derivative lifts it above 1, then it falls again:
    # three unity-gain crossovers, the most the cubic in ω² allows.
    tc, k = 100.0, 1.0
    gp, gi, gd, rho = 0.3, 1e-3, 2.0, 0.1
    lane = (k, 50.0, 50.0, rho * tc, gp / k, gi / (k * tc), gd * tc / k)
    m = S.margins(*[np.array([v]) for v in lane])
    _, pm, _, _, wgc, _ = ct.stability_margins(_frd(*lane), returnall=True)
    assert len(wgc) == 3
    # Independent roots of the cubic in X = (ω Tc)²:
    # g_p² X + (g_d X - g_i)² - X (1 + X/4)² = 0.
    cubic = np.polysub(
        [gd**2, gp**2 - 2 * gd * gi, gi**2],
        np.polymul([1.0, 0.0], np.polymul([0.25, 1.0], [0.25, 1.0])),
    )
    roots = np.roots(cubic)
    x = np.sort(roots.real[(np.abs(roots.imag) < 1e-12) & (roots.real > 0)])
    np.testing.assert_allclose(np.sort(wgc), np.sqrt(x) / tc, rtol=1e-6)
    # The exact unwrapped PM at each crossover, by hand from S20; python-control
    # reports the same angles wrapped into [-180, 180).
    z = wgc * tc
    phase = np.arctan2(gd * z - gi / z, gp) - 2 * np.arctan(0.5 * z) - z * rho
    unwrapped = 180 + np.degrees(phase)
    np.testing.assert_allclose(
        np.remainder(unwrapped + 180, 360) - 180, pm, atol=PM_ATOL_DEG
    )
    assert unwrapped.max() > 180  # the derivative-lifted crossover leads by > 0°
    i = int(np.argmin(unwrapped))
    np.testing.assert_allclose(
        float(m.phase_margin_deg[0]), unwrapped[i], atol=PM_ATOL_DEG
    )
    np.testing.assert_allclose(float(m.crossover_rad_s[0]), wgc[i], rtol=W_RTOL)
    np.testing.assert_allclose(
        float(m.delay_margin_s[0]), np.min(np.radians(unwrapped) / wgc), rtol=1e-6
    )


def test_no_crossover_and_no_phase_crossover():
    # P control with K Kp < 1, no integrator: |L| < 1 everywhere -> no crossover.
    # The phase -atan(Tω) - ωθ still reaches -180°: GM = 1/|L(ω180)|.
    k, t, theta, kp = 0.5, 100.0, 20.0, 1.2
    m = S.margins(np.array([k]), t, 0.0, theta, kp, 0.0, 0.0)
    assert not bool(m.has_crossover[0])
    for f in (m.phase_margin_deg, m.crossover_rad_s, m.delay_margin_s):
        assert math.isnan(float(f[0]))
    w180 = float(m.phase_crossover_rad_s[0])
    assert math.atan(t * w180) + w180 * theta == pytest.approx(math.pi, abs=1e-12)
    expected_gm = math.sqrt(1 + (t * w180) ** 2) / (k * kp)
    assert float(m.gain_margin[0]) == pytest.approx(expected_gm, rel=1e-12)
    # FOPDT PI without delay: phase in (-180°, 0°) -> GM = inf, ω180 = NaN.
    m = S.margins(np.array([k]), t, 0.0, 0.0, 2.0, 0.02, 0.0)
    assert math.isinf(float(m.gain_margin[0]))
    assert math.isnan(float(m.phase_crossover_rad_s[0]))
    # Crossover of the no-delay loop, by hand: PM = 180 + atan2(-Ki/ω, Kp) - atan(Tω).
    wc = float(m.crossover_rad_s[0])
    mag = k * math.hypot(2.0, 0.02 / wc) / math.hypot(1.0, t * wc)
    assert mag == pytest.approx(1.0, rel=1e-12)
    pm = 180 + math.degrees(math.atan2(-0.02 / wc, 2.0) - math.atan(t * wc))
    assert float(m.phase_margin_deg[0]) == pytest.approx(pm, abs=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_no_delay_margins_match_python_control_polynomial_method(seed):
    # Without delay the loop is rational, so python-control's exact polynomial
    # method applies directly to the transfer function.
    rng = np.random.default_rng(100 + seed)
    k, t1 = rng.uniform(0.2, 3.0), rng.uniform(10.0, 300.0)
    t2 = 0.0 if seed % 2 == 0 else rng.uniform(0.1, 1.0) * t1
    kp = rng.uniform(0.5, 20.0) / k
    ki, kd = kp / rng.uniform(5.0, 200.0), kp * rng.uniform(0.0, 0.5) * t1
    den = np.polymul([t1, 1.0], [t2, 1.0]) if t2 > 0 else [t1, 1.0]
    loop = ct.tf([kd, kp, ki], [1.0, 0.0]) * ct.tf([k], den)
    gm, pm, _, wpc, wgc, _ = ct.stability_margins(loop, returnall=True)
    m = S.margins(*[np.array([v]) for v in (k, t1, t2, 0.0, kp, ki, kd)])
    # FOPDT with K Kd > T keeps |L| > 1 up to infinite frequency: no crossover.
    assert bool(m.has_crossover[0]) == (len(pm) > 0)
    if len(pm) == 0:
        assert k * kd > t1 and t2 == 0.0
        assert math.isnan(float(m.phase_margin_deg[0]))
        return
    i = int(np.argmin(pm))
    np.testing.assert_allclose(float(m.phase_margin_deg[0]), pm[i], atol=1e-7)
    np.testing.assert_allclose(float(m.crossover_rad_s[0]), wgc[i], rtol=1e-9)
    if len(gm) == 0:
        assert math.isinf(float(m.gain_margin[0]))
    else:  # SOPDT with PID: the phase may reach -180° at finite frequency
        j = int(np.argmin(gm))
        np.testing.assert_allclose(float(m.gain_margin[0]), gm[j], rtol=1e-9)
        np.testing.assert_allclose(float(m.phase_crossover_rad_s[0]), wpc[j], rtol=1e-9)


def test_unwrapped_phase_margin_below_minus_180():
    # A strongly unstable loop: PM is the unwrapped 180 + ∠L, not wrapped back.
    m = S.margins(np.array([1.0]), 10.0, 0.0, 100.0, 20.0, 0.0, 0.0)
    wc = float(m.crossover_rad_s[0])
    expected = 180 + math.degrees(-math.atan(10.0 * wc) - 100.0 * wc)
    assert expected < -180
    assert float(m.phase_margin_deg[0]) == pytest.approx(expected, abs=1e-9)
    assert float(m.delay_margin_s[0]) < 0


def test_batched_equals_looped_and_shapes():
    rows = [lane for _, lane in CASES[:16]]
    batched = S.margins(*_arrays(rows))
    routh = np.asarray(S.routh_hurwitz_stable(*_arrays(rows)))
    for i, lane in enumerate(rows):
        one = S.margins(*[np.array([v]) for v in lane])
        # XLA may vectorize a batch of 16 and a batch of 1 differently: last bit.
        for f in S.Margins._fields:
            np.testing.assert_allclose(
                np.asarray(getattr(batched, f))[i],
                np.asarray(getattr(one, f))[0],
                rtol=1e-13,
            )
        assert routh[i] == bool(S.routh_hurwitz_stable(*lane))
    # Broadcasting and arbitrary batch shapes: a (4, 4) grid of lanes.
    grid = S.margins(*[a.reshape(4, 4) for a in _arrays(rows)])
    assert grid.phase_margin_deg.shape == (4, 4)
    np.testing.assert_array_equal(
        np.asarray(grid.phase_margin_deg).ravel(), np.asarray(batched.phase_margin_deg)
    )


def test_float32_agrees_with_float64_and_keeps_dtype():
    rows = [lane for _, lane in CASES[:16]]  # the shape compiled above
    m64 = S.margins(*_arrays(rows, np.float64))
    m32 = S.margins(*_arrays(rows, np.float32))
    assert m32.phase_margin_deg.dtype == np.float32
    assert m64.phase_margin_deg.dtype == np.float64
    assert m32.has_crossover.dtype == bool
    np.testing.assert_array_equal(
        np.asarray(m32.has_crossover), np.asarray(m64.has_crossover)
    )
    np.testing.assert_allclose(
        np.asarray(m32.phase_margin_deg),
        np.asarray(m64.phase_margin_deg),
        atol=TOL32["pm_atol_deg"],
    )
    for f in (
        "crossover_rad_s",
        "gain_margin",
        "phase_crossover_rad_s",
        "delay_margin_s",
    ):
        np.testing.assert_allclose(
            np.asarray(getattr(m32, f)), np.asarray(getattr(m64, f)), rtol=TOL32["rtol"]
        )
    r32 = S.routh_hurwitz_stable(*_arrays(rows, np.float32))
    r64 = S.routh_hurwitz_stable(*_arrays(rows, np.float64))
    np.testing.assert_array_equal(np.asarray(r32), np.asarray(r64))


def test_frozen_initial_controllers_are_safe():
    # Every frozen initial and IMC controller was simulated finite and bounded; the
    # gate must accept them: Routh stable with a positive margin.
    lanes = _arrays([lane for _, lane in CASES])
    routh = np.asarray(S.routh_hurwitz_stable(*lanes))
    m = S.margins(*lanes)
    assert routh.all()
    assert np.all(np.asarray(m.phase_margin_deg) > 0)


def test_margins_trace_once_per_shape():
    before = S.margins._cache_size()
    args = [np.full(8, v) for v in CASES[0][1]]
    S.margins(*args)
    S.margins(*[a * 1.01 for a in args])
    assert S.margins._cache_size() - before <= 1


def test_margins_argument_checks():
    with pytest.raises(ValueError, match="n_grid must be >= 2"):
        S.margins(1.0, 10.0, 0.0, 1.0, 1.0, 0.1, 0.0, n_grid=1)
    jax.block_until_ready(
        S.margins(1.0, 10.0, 0.0, 1.0, 1.0, 0.1, 0.0, n_grid=64, n_bisect=8)
    )


# ------------------------------------------------------------ vector_atan2


def _ulps(got, ref):
    got, ref = np.asarray(got), np.asarray(ref)
    return np.abs(got.astype(np.float64) - ref) / np.spacing(np.abs(ref).astype(got.dtype))


def test_vector_atan2_within_3_ulp_of_the_c_library():
    rng = np.random.default_rng(11)
    n = 1 << 20
    y = rng.standard_normal(n) * 10.0 ** rng.uniform(-150, 150, n)
    x = rng.standard_normal(n) * 10.0 ** rng.uniform(-150, 150, n)
    # Ratios near the reduction points tan(pi/8) and 1, where errors would show.
    y[:4096] = x[:4096] * np.tan(np.pi / 8) * (1 + rng.uniform(-1e-6, 1e-6, 4096))
    y[4096:8192] = x[4096:8192] * (1 + rng.uniform(-1e-6, 1e-6, 4096))
    got = np.asarray(jax.jit(S.vector_atan2)(y, x))
    assert _ulps(got, np.arctan2(y, x)).max() <= 3
    # float32 with every ratio inside its normal range (XLA:CPU flushes subnormals).
    y32, x32 = (np.float32(a / np.abs(a) * 10.0 ** rng.uniform(-15, 15, n)) for a in (y, x))
    got32 = np.asarray(jax.jit(S.vector_atan2)(y32, x32))
    assert got32.dtype == np.float32
    ref32 = np.arctan2(y32.astype(np.float64), x32.astype(np.float64)).astype(np.float32)
    assert _ulps(got32, ref32.astype(np.float64)).max() <= 3


def test_vector_atan2_special_values_as_the_c_library():
    # (No subnormals: XLA:CPU flushes them to zero.)
    v = np.array([0.0, -0.0, 1e-300, -1e-300, 1.0, -2.5, 1e300, np.inf, -np.inf, np.nan])
    y, x = (a.ravel() for a in np.meshgrid(v, v))
    got = np.asarray(jax.jit(S.vector_atan2)(y, x))
    ref = np.arctan2(y, x)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    ok = ~np.isnan(ref)
    assert _ulps(got[ok], ref[ok]).max() <= 1
    np.testing.assert_array_equal(np.signbit(got[ok]), np.signbit(ref[ok]))  # signed zeros


def test_margins_with_vector_atan2_grid_equal_the_exact_grid():
    # The vectorised angle only chooses the phase-crossover cells; with the C
    # library's atan2 on the grid every margin must come out the same.
    rng = np.random.default_rng(12)
    lanes = tuple(np.asarray(a) for a in _random_lanes(rng, 512))
    exact = jax.jit(lambda *a: S._lanes(
        lambda *lane: S._margins_lane(*lane, n_grid=2048, n_bisect=64,
                                      grid_atan2=jax.numpy.arctan2), a))(*lanes)
    fast = S.margins(*lanes)
    for f in S.Margins._fields:
        np.testing.assert_array_equal(np.asarray(getattr(fast, f)), np.asarray(getattr(exact, f)),
                                      err_msg=f)
