"""Reward of S5 (S12-S32): every branch and boundary, worked by hand.

Each expected value is computed in the test from the paper's formula, with the
arithmetic written out; the code under test is never its own oracle.
"""

import dataclasses
import math

import numpy as np
import pytest

import jaxsim
from jaxsim import reward as R
from jaxsim.config import Criteria

ATOL = 1e-12  # float64 round-off of a handful of operations


def close(actual, expected, atol=ATOL):
    np.testing.assert_allclose(
        np.asarray(actual, dtype=np.float64), expected, rtol=0, atol=atol
    )


# ----------------------------------------------------------------- R_stab (S21)


@pytest.mark.parametrize(
    "routh, pm, expected",
    [
        (True, 60.0, 1.0),  # PM > 45
        (True, 45.0000001, 1.0),
        (True, 45.0, 0.5 + (45.0 - 30.0) / 30.0),  # = 1.0 at the boundary
        (True, 40.0, 0.5 + 10.0 / 30.0),  # 0.8333...
        (True, 30.0, 30.0 / 60.0),  # = 0.5, lower branch includes 30
        (True, 30.000003, 0.5 + 0.000003 / 30.0),  # continuous from above
        (True, 15.0, 15.0 / 60.0),  # 0.25
        (True, 1e-9, 1e-9 / 60.0),
        (True, 0.0, -1.0),  # PM <= 0 unsafe
        (True, -20.0, -1.0),
        (True, math.nan, 0.0),  # no crossover, Routh safe
        (False, math.nan, -1.0),  # Routh unsafe
        (False, 60.0, -1.0),
    ],
)
def test_r_stab(routh, pm, expected):
    close(R.r_stab(np.array([routh]), np.array([pm])), [expected])


# ------------------------------------------------------------- T_s,ref (S22)


def test_settling_reference():
    # theta = 20, Tc = 100: lambda = 2 max(20, 10) = 40; T_ref = 20 - ln(0.05) 40.
    close(R.settling_reference(20.0, 100.0), 20.0 - math.log(0.05) * 40.0)
    # theta = 5, Tc = 100: lambda = 2 max(5, 10) = 20; T_ref = 5 + 2.995732... * 20.
    close(R.settling_reference(5.0, 100.0), 5.0 + 2.995732273553991 * 20.0, 1e-9)


# ------------------------------------------------------------- R_perf (S23-S26)

TREF = 100.0


def perf(mp=0.0, ts=50.0, settled=True, ess=0.0, sim_time=4000.0):
    return float(
        R.r_perf(
            np.array([mp]),
            np.array([ts]),
            np.array([settled]),
            np.array([ess]),
            np.array([TREF]),
            np.array([sim_time]),
        )[0]
    )


@pytest.mark.parametrize(
    "mp, r_os",
    [
        (0.0, 1.0),
        (5.0, 1.0),  # M_p <= 5
        (10.0, 1.0 - (10.0 - 5.0) / 10.0),  # 0.5
        (15.0, 1.0 - (15.0 - 5.0) / 10.0),  # 0.0 at 15
        (20.0, -0.5 * (20.0 - 15.0) / 15.0),  # -1/6
        (30.0, -0.5 * (30.0 - 15.0) / 15.0),  # -0.5 at 30
        (45.0, -0.5),  # > 30
    ],
)
def test_r_perf_overshoot_branches(mp, r_os):
    # r_set = 1 (q_s = 0.5), r_ss = 1 (e_ss = 0): R = 5/12 r_os + 4/12 + 3/12.
    close(perf(mp=mp), 5.0 / 12.0 * r_os + 4.0 / 12.0 + 3.0 / 12.0)


@pytest.mark.parametrize(
    "ess, r_ss",
    [
        (0.0, 1.0),
        (0.1, 1.0),  # e_ss <= 0.1
        (0.55, 1.0 - (0.55 - 0.1) / 0.9),  # 0.5
        (1.0, 1.0 - (1.0 - 0.1) / 0.9),  # 0.0 at 1
        (1.5, -0.5 * (1.5 - 1.0)),  # -0.25
        (2.0, -0.5 * (2.0 - 1.0)),  # -0.5 at 2
        (7.0, -0.5),
    ],
)
def test_r_perf_steady_state_branches(ess, r_ss):
    close(perf(ess=ess), 5.0 / 12.0 + 4.0 / 12.0 + 3.0 / 12.0 * r_ss)


@pytest.mark.parametrize(
    "ts, r_set",
    [
        (50.0, 1.0),
        (100.0, 1.0),  # q_s <= 1
        (150.0, 1.0 - 1.3 * (1.5 - 1.0)),  # 0.35
        (200.0, 1.0 - 1.3 * (2.0 - 1.0)),  # -0.3 at q_s = 2
        (250.0, -0.3),
    ],
)
def test_r_perf_settling_branches(ts, r_set):
    close(perf(ts=ts), 5.0 / 12.0 + 4.0 / 12.0 * r_set + 3.0 / 12.0)


def test_r_perf_unsettled_uses_sim_time():
    # Unsettled: T_s = sim_time. sim_time = 150 -> q_s = 1.5 -> r_set = 0.35.
    expected = 5.0 / 12.0 + 4.0 / 12.0 * (1.0 - 1.3 * 0.5) + 3.0 / 12.0
    close(perf(ts=math.nan, settled=False, sim_time=150.0), expected)
    # A settling time reported with settled = False is ignored as well.
    close(perf(ts=10.0, settled=False, sim_time=150.0), expected)
    # With the paper's horizon q_s = 40 -> r_set = -0.3.
    close(perf(ts=math.nan, settled=False), 5.0 / 12.0 + 4.0 / 12.0 * -0.3 + 3.0 / 12.0)


def test_r_perf_worst_case_and_nan():
    close(
        perf(mp=80.0, ts=900.0, ess=9.0),
        5.0 / 12.0 * -0.5 + 4.0 / 12.0 * -0.3 + 3.0 / 12.0 * -0.5,
    )
    assert math.isnan(perf(mp=math.nan))


# ------------------------------------------------------------- R_iae (S28)


@pytest.mark.parametrize(
    "iae, prev, expected",
    [
        (50.0, 100.0, math.tanh(2 * (100.0 - 50.0) / 100.0)),  # tanh(1)
        (150.0, 100.0, math.tanh(2 * (100.0 - 150.0) / 100.0)),  # tanh(-1)
        (100.0, 100.0, 0.0),
        (1.0, math.nan, 0.0),  # no previous IAE
        (1e-9, 0.0, math.tanh(2 * (0.0 - 1e-9) / 1e-8)),  # floor 1e-8
        (2.0, -4.0, math.tanh(2 * (-4.0 - 2.0) / 4.0)),  # |IAE_prev|
    ],
)
def test_r_iae(iae, prev, expected):
    close(R.r_iae(np.array([iae]), np.array([prev])), [expected])


# ------------------------------------------------------------- R_gain (S29-S32)


def gain(kp, ki, kd, k=0.5, tc=200.0, ref=(2.0, 0.01, 40.0)):
    return float(
        R.r_gain(
            np.array([k]),
            np.array([tc]),
            np.array([kp]),
            np.array([ki]),
            np.array([kd]),
            np.array([ref[0]]),
            np.array([ref[1]]),
            np.array([ref[2]]),
        )[0]
    )


def test_r_gain_limits():
    # K = 0.5, Tc = 200, reference (2, 0.01, 40):
    # g_ref = (0.5*2, 0.5*0.01*200, 0.5*40/200) = (1, 1, 0.1)
    # limits = (4, 4, 0.6) -> Kp limit 8, Ki limit 0.04, Kd limit 240.
    assert gain(2.0, 0.01, 40.0) == 0.0
    assert gain(8.0, 0.04, 240.0) == 0.0  # exactly at every soft limit
    # Kp twice the limit: xi_p = ln((8 + eps)/(4 + eps)) = ln 2.
    close(gain(16.0, 0.01, 40.0), -(math.log(2.0) ** 2))
    # All three e times their limit: sum = 3 (ln e)^2 = 3 -> capped at -1.
    close(gain(8 * math.e, 0.04 * math.e, 240 * math.e), -1.0)
    # Kd 1.5 x limit and Ki 1.2 x limit: -(ln 1.5^2 + ln 1.2^2).
    close(gain(2.0, 0.048, 360.0), -(math.log(1.5) ** 2 + math.log(1.2) ** 2))


def test_r_gain_reference_floor():
    # Reference Ki = 0 -> g_i,ref = max(0.01, 0) = 0.01 -> l_i = 0.04, i.e.
    # Ki limit = 0.04 / (K Tc) = 0.04 / 100 = 4e-4. At Ki = 8e-4: xi = ln 2.
    assert gain(2.0, 4e-4, 40.0, ref=(2.0, 0.0, 40.0)) == 0.0
    # With eps = 1e-12 in both terms: xi = ln((0.08 + eps)/(0.04 + eps)).
    eps = 1e-12
    close(
        gain(2.0, 8e-4, 40.0, ref=(2.0, 0.0, 40.0)),
        -(math.log((0.08 + eps) / (0.04 + eps)) ** 2),
    )


# ------------------------------------------------------------- Q and R (S12-S13)


def test_quality_weights_and_clip():
    close(R.quality(1.0, 1.0, 1.0, 0.0, 1.0), 0.35 + 0.35 + 0.15 + 0.0 + 0.05)
    close(
        R.quality(0.5, -0.2, 0.3, -0.4, 0.7),
        0.35 * 0.5 + 0.35 * -0.2 + 0.15 * 0.3 + 0.10 * -0.4 + 0.05 * 0.7,
    )
    close(R.quality(-1.0, -1.0, -1.0, -1.0, 0.0), -0.95)
    close(R.quality(3.0, 3.0, 3.0, 3.0, 3.0), 1.0)  # clip
    assert sum(R.WEIGHTS.values()) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "safe, success, q, expected",
    [
        (False, True, 0.9, -1.0),
        (False, False, -0.3, -1.0),
        (True, False, -1.0, -0.5 + 0.0 / 4),  # -0.5, bottom of the safe band
        (True, False, 1.0, -0.5 + 2.0 / 4),  # 0.0, top
        (True, False, 0.2, -0.5 + 1.2 / 4),  # -0.2
        (True, True, -1.0, 0.5 + 0.0 / 4),  # 0.5
        (True, True, 1.0, 0.5 + 2.0 / 4),  # 1.0
        (True, True, 0.6, 0.5 + 1.6 / 4),  # 0.9
    ],
)
def test_gated_reward(safe, success, q, expected):
    close(
        R.gated_reward(np.array([safe]), np.array([success]), np.array([q])), [expected]
    )


# ------------------------------------------------------------- score()

BASE = {
    "parsed": True,
    "r_fmt": 1.0,
    "kp": 2.0,
    "ki": 0.01,
    "kd": 40.0,
    "k": 0.5,
    "tc": 200.0,
    "theta": 20.0,
    "finite": True,
    "settled": True,
    "overshoot_pct": 3.0,
    "sse_pct": 0.05,
    "settling_time": 50.0,
    "iae": 80.0,
    "prev_iae": 100.0,
    "routh_stable": True,
    "phase_margin_deg": 60.0,
    "kp_ref": 2.0,
    "ki_ref": 0.01,
    "kd_ref": 40.0,
    "sim_time": 4000.0,
}
# T_s,ref for theta = 20, Tc = 200: lambda = 2 max(20, 20) = 40,
# T_ref = 20 - ln(0.05) 40 = 139.829...; T_s = 50 -> q_s < 1.


def inputs(rows):
    cols = {
        f: np.array([{**BASE, **r}[f] for r in rows]) for f in R.RewardInputs._fields
    }
    return R.RewardInputs(**cols)


def test_score_successful_case_by_hand():
    out = R.score(inputs([{}]))
    r_stab = 1.0  # PM 60 > 45
    r_perf = 5 / 12 * 1 + 4 / 12 * 1 + 3 / 12 * 1  # Mp 3 <= 5, q_s < 1, e 0.05
    r_iae = math.tanh(2 * (100 - 80) / 100)  # tanh(0.4)
    r_gain = 0.0  # at the reference
    q = 0.35 * r_stab + 0.35 * r_perf + 0.15 * r_iae + 0.10 * r_gain + 0.05 * 1.0
    close(out.q, [q])
    close(out.reward, [0.5 + (q + 1) / 4])
    close(out.r_iae, [r_iae])
    assert bool(out.safe[0]) and bool(out.success[0]) and int(out.failure_code[0]) == 0


def test_score_safe_unsuccessful_case_by_hand():
    # Overshoot exactly 15: not successful (strict <), r_os = 1 - 10/10 = 0.
    # PM exactly 30 -> r_stab = 0.5. No previous IAE -> r_iae = 0. Long reply 0.4.
    out = R.score(
        inputs(
            [
                {
                    "overshoot_pct": 15.0,
                    "phase_margin_deg": 30.0,
                    "prev_iae": math.nan,
                    "r_fmt": 0.4,
                }
            ]
        )
    )
    r_perf = 5 / 12 * 0.0 + 4 / 12 * 1.0 + 3 / 12 * 1.0
    q = 0.35 * 0.5 + 0.35 * r_perf + 0.15 * 0.0 + 0.10 * 0.0 + 0.05 * 0.4
    close(out.q, [q])
    close(out.reward, [-0.5 + (q + 1) / 4])
    assert bool(out.safe[0]) and not bool(out.success[0])


@pytest.mark.parametrize(
    "change, success",
    [
        ({"overshoot_pct": 14.999}, True),
        ({"overshoot_pct": 15.0}, False),
        ({"sse_pct": 0.999}, True),
        ({"sse_pct": 1.0}, False),
        ({"settled": False, "settling_time": math.nan}, False),
        ({"finite": False}, False),
    ],
)
def test_success_thresholds_are_strict(change, success):
    out = R.score(inputs([change]))
    assert bool(out.success[0]) is success


def test_success_thresholds_follow_criteria():
    out = R.score(inputs([{"overshoot_pct": 18.0}]), Criteria(overshoot_pct=20.0))
    assert bool(out.success[0])


@pytest.mark.parametrize(
    "change, code, reason",
    [
        (
            {
                "parsed": False,
                "kp": math.nan,
                "ki": math.nan,
                "kd": math.nan,
                "r_fmt": 0.0,
            },
            1,
            "parse_error",
        ),
        ({"kp": 0.0}, 2, "invalid_sign"),
        ({"kp": -1.0}, 2, "invalid_sign"),
        ({"ki": -1e-9}, 2, "invalid_sign"),
        ({"kd": -0.5}, 2, "invalid_sign"),
        ({"kd": math.inf}, 2, "invalid_sign"),
        ({"finite": False}, 3, "divergent"),
        ({"routh_stable": False}, 4, "routh_unstable"),
        ({"phase_margin_deg": 0.0}, 5, "nonpositive_phase_margin"),
        ({"phase_margin_deg": -12.0}, 5, "nonpositive_phase_margin"),
        # order: the first failing test wins
        (
            {"parsed": False, "kp": -1.0, "finite": False, "routh_stable": False},
            1,
            "parse_error",
        ),
        ({"kp": -1.0, "finite": False, "routh_stable": False}, 2, "invalid_sign"),
        (
            {"finite": False, "routh_stable": False, "phase_margin_deg": -5.0},
            3,
            "divergent",
        ),
        ({"routh_stable": False, "phase_margin_deg": -5.0}, 4, "routh_unstable"),
    ],
)
def test_hard_failures(change, code, reason):
    out = R.score(inputs([change]))
    assert int(out.failure_code[0]) == code
    assert R.FAILURE_REASONS[code] == reason
    assert float(out.reward[0]) == -1.0
    assert not bool(out.safe[0])


def test_zero_gains_where_allowed_and_no_crossover_is_safe():
    # Ki = 0 and Kd = 0 pass the sign rule; no crossover (PM NaN) -> r_stab = 0.
    out = R.score(inputs([{"ki": 0.0, "kd": 0.0, "phase_margin_deg": math.nan}]))
    assert int(out.failure_code[0]) == 0
    close(out.r_stab, [0.0])


def test_unsafe_lane_reports_components():
    # Routh unsafe, everything else fine: R = -1, r_stab = -1, Q still reported:
    # Q = 0.35 (-1) + 0.35 (1) + 0.15 tanh(0.4) + 0 + 0.05 (1).
    out = R.score(inputs([{"routh_stable": False}]))
    q = -0.35 + 0.35 + 0.15 * math.tanh(0.4) + 0.05
    close(out.q, [q])
    close(out.r_stab, [-1.0])
    assert float(out.reward[0]) == -1.0
    # Unparsed: no gains, so R_gain and Q are NaN; reward is still exactly -1.
    out = R.score(
        inputs(
            [
                {
                    "parsed": False,
                    "kp": math.nan,
                    "ki": math.nan,
                    "kd": math.nan,
                    "r_fmt": 0.0,
                }
            ]
        )
    )
    assert math.isnan(float(out.r_gain[0])) and math.isnan(float(out.q[0]))
    assert float(out.reward[0]) == -1.0


def test_gain_penalty_enters_q():
    # Kp at 2x its soft limit (limit 8 -> 16): r_gain = -(ln 2)^2.
    out = R.score(inputs([{"kp": 16.0}]))
    base = R.score(inputs([{}]))
    close(out.r_gain, [-(math.log(2.0) ** 2)])
    close(np.asarray(base.q) - np.asarray(out.q), [0.10 * math.log(2.0) ** 2])


def test_score_batch_and_bands():
    rng = np.random.default_rng(3)
    rows = [
        {
            "overshoot_pct": float(rng.uniform(0, 40)),
            "sse_pct": float(rng.uniform(0, 3)),
            "phase_margin_deg": float(rng.uniform(-10, 90)),
            "routh_stable": bool(rng.random() < 0.8),
            "r_fmt": float(rng.choice([0.4, 0.7, 1.0])),
            "kp": float(rng.uniform(0.5, 30)),
            "iae": float(rng.uniform(10, 300)),
        }
        for _ in range(64)
    ]
    out = R.score(inputs(rows))
    r = np.asarray(out.reward)
    safe, success = np.asarray(out.safe), np.asarray(out.success)
    assert np.all(r[~safe] == -1.0)
    assert np.all((r[safe & ~success] >= -0.5) & (r[safe & ~success] <= 0.0))
    assert np.all((r[safe & success] >= 0.5) & (r[safe & success] <= 1.0))
    one = [float(R.score(inputs([row])).reward[0]) for row in rows[:8]]
    close(r[:8], one)


def test_score_float32_keeps_dtype():
    x = inputs([{}])
    x32 = R.RewardInputs(
        *[a.astype(np.float32) if a.dtype == np.float64 else a for a in x]
    )
    out = R.score(x32)
    assert out.reward.dtype == np.float32 and out.q.dtype == np.float32
    close(out.reward, np.asarray(R.score(x).reward), atol=1e-6)


# ------------------------------------------------------------- advantages (S11)


def test_group_advantages_by_hand():
    # Group [1, 2, 3, 4]: mean 2.5, population std sqrt(1.25).
    s = math.sqrt((1.5**2 + 0.5**2 + 0.5**2 + 1.5**2) / 4)
    a = R.group_advantages([1.0, 2.0, 3.0, 4.0, -1.0, -1.0, -1.0, -1.0], 4)
    close(a[:4], [-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s])
    close(a[4:], [0.0] * 4)  # std 0 <= 1e-6
    # std just under the threshold: zeros; just over: normalized.
    tiny = R.group_advantages([0.0, 1.9e-6], 2)  # std = 0.95e-6
    close(tiny, [0.0, 0.0])
    small = R.group_advantages([0.0, 2.2e-6], 2)  # std = 1.1e-6
    close(small, [-1.0, 1.0], 1e-9)


@pytest.mark.parametrize(
    "rewards, g, message",
    [
        ([1.0, 2.0, 3.0], 2, r"not a multiple of group_size"),
        ([1.0, math.nan], 2, r"rewards must be finite, got nan at index 1"),
        ([1.0, 2.0], 0, r"group_size must be a positive integer"),
    ],
)
def test_group_advantages_validation(rewards, g, message):
    with pytest.raises(ValueError, match=message):
        R.group_advantages(rewards, g)


@pytest.mark.parametrize(
    "text, truncated, r_fmt",
    [
        ("P:2; I:0.01; D:40", False, 1.0),  # canonical
        ("P:2; I:0.01; D:40", True, 0.0),  # hit the token limit
        ("Kp: 2, Ki: 0.01, Kd: 40", False, 0.7),  # short, non-canonical
        ("I would keep the gains as they are. " * 4 + "P:2; I:0.01; D:40", False, 0.4),
    ],
)
def test_format_reward_enters_q(text, truncated, r_fmt):
    from jaxsim.parsing import parse_completion

    p = parse_completion(text, truncated=truncated)
    assert p.parsed and p.r_fmt == r_fmt
    out = R.score(inputs([{"kp": p.kp, "ki": p.ki, "kd": p.kd, "r_fmt": p.r_fmt}]))
    best = R.score(inputs([{"r_fmt": 1.0}]))
    # Only the 0.05-weighted format term differs: dQ = 0.05 (1 - r_fmt), and the
    # successful branch maps it to dR = dQ / 4.
    close(np.asarray(best.q) - np.asarray(out.q), [0.05 * (1.0 - r_fmt)])
    close(np.asarray(best.reward) - np.asarray(out.reward), [0.05 * (1.0 - r_fmt) / 4])
    assert int(out.failure_code[0]) == 0


def test_integer_inputs_give_float_results():
    # 0.5 + (40 - 30)/30 and 0.5 + (0 + 1)/4: an int PM or Q must not truncate.
    close(R.r_stab(True, 40), 0.5 + 10 / 30)
    close(R.gated_reward(True, True, 0), 0.5 + 1 / 4)
    close(R.r_iae(50, 100), math.tanh(1.0))


# ------------------------------------------------------------- inputs of evaluate


ROW = {"system": ["fopdt"], "k": [1.0], "t": [10.0], "tau1": [np.nan], "tau2": [np.nan],
       "theta": [2.0], "kp": [1.5], "ki": [0.1], "kd": [0.5]}
SHORT_CONFIG = jaxsim.EvalConfig(sim=jaxsim.SimConfig(sim_time=200.0, n_samples=2001),
                                 features=False)


def test_an_infinite_previous_iae_is_an_input_error_not_a_nan_reward():
    ok = jaxsim.evaluate(**ROW, prev_iae=[20.0], config=SHORT_CONFIG)
    assert -1.0 <= ok["reward"][0] <= 1.0 and ok["failure_reason"][0] == ""
    with pytest.raises(ValueError, match=r"row 0: column 'prev_iae': must be finite"):
        jaxsim.evaluate(**ROW, prev_iae=[math.inf], config=SHORT_CONFIG)
    marked = jaxsim.evaluate(**ROW, prev_iae=np.array([math.inf]), config=SHORT_CONFIG,
                             errors="mark")
    assert marked["failure_reason"][0].startswith("invalid_input: ")
    assert "prev_iae" in marked["failure_reason"][0] and np.isnan(marked["reward"][0])


def test_an_empty_gain_cell_is_missing_input_but_a_nan_gain_is_a_candidate():
    empty = dict(ROW, ki=[""])
    with pytest.raises(ValueError, match=r"row 0: column 'ki': missing value"):
        jaxsim.evaluate(**empty, config=SHORT_CONFIG)
    # The same row with a completion is scored from the completion.
    text = jaxsim.evaluate(**empty, completion=["P:1.5; I:0.1; D:0.5"], config=SHORT_CONFIG)
    full = jaxsim.evaluate(**ROW, config=SHORT_CONFIG)
    assert text["iae"][0] == full["iae"][0]
    # NaN is a number: an invalid candidate, scored -1 by the sign rule.
    nan = jaxsim.evaluate(**dict(ROW, ki=[math.nan]), config=SHORT_CONFIG)
    assert nan["reward"][0] == -1.0 and nan["failure_reason"][0] == "invalid_sign"


# ------------------------------------------- R_iae against the current controller (S28)


def _reference_iae(cols: dict) -> np.ndarray:
    """IAE of each row's kp/ki/kd from the NumPy loop of tests/helpers (S2, S1)."""
    from tests.helpers import reference_columns

    ref = reference_columns(cols, sim_time=200.0, n_samples=2001)
    return np.sum(np.abs(ref["e"]), axis=1) * ref["dt"]


def test_a_completion_without_prev_iae_is_scored_against_its_current_controller():
    from tests.helpers import random_lanes

    cols = random_lanes(7, 6, theta_max=20.0)
    # Rows 0-2 and 3-5 are two groups of three replies to one prompt each: one process
    # and one current controller per group, as GRPO sends them.
    for name in ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd"):
        cols[name] = np.repeat(np.asarray(cols[name])[[0, 3]], 3)
    # Full-precision numbers, so that the scale-1 replies are the current gains exactly.
    replies = [f"P:{kp * s!r}; I:{ki * s!r}; D:{kd!r}" for kp, ki, kd, s in
               zip(cols["kp"], cols["ki"], cols["kd"], (0.6, 1.0, 1.4) * 2)]
    out = jaxsim.evaluate(**cols, completion=replies, config=SHORT_CONFIG)
    prev = _reference_iae(cols)
    new = out["iae"]
    rho = (prev - new) / np.maximum(np.abs(prev), 1e-8)
    np.testing.assert_allclose(out["r_iae"], np.tanh(2 * rho), rtol=0, atol=1e-9)
    assert np.all(np.abs(out["r_iae"][[0, 2, 3, 5]]) > 1e-3)  # the comparison is not void
    # The reply equal to the current gains (scale 1.0) ties with it.
    np.testing.assert_allclose(out["r_iae"][[1, 4]], 0.0, atol=1e-12)
    # The same as passing that controller's IAE, for every output column.
    given = jaxsim.evaluate(**cols, prev_iae=jaxsim.controller_iae(
        *_plants_and_gains(cols), SHORT_CONFIG), completion=replies, config=SHORT_CONFIG)
    for key in ("reward", "r_iae", "q", "r_stab", "r_perf", "r_gain", "r_fmt", "iae"):
        np.testing.assert_array_equal(out[key], given[key], err_msg=key)


def _plants_and_gains(cols: dict):
    from jaxsim.plants import plants_from_columns

    plants, _, errors = plants_from_columns(*(cols[c] for c in (
        "system", "k", "t", "tau1", "tau2", "theta")))
    assert not errors
    return plants, jaxsim.Gains(*(np.asarray(cols[c], np.float64) for c in ("kp", "ki", "kd")))


def test_controller_iae_simulates_each_distinct_controller_once_and_equals_the_loop():
    from tests.helpers import random_lanes, take_lanes

    cols = take_lanes(random_lanes(11, 4, theta_max=20.0), [0, 1, 0, 2, 3, 1, 0])
    plants, gains = _plants_and_gains(cols)
    iae = jaxsim.controller_iae(plants, gains, SHORT_CONFIG)
    np.testing.assert_allclose(iae, _reference_iae(cols), rtol=1e-9)
    assert iae[0] == iae[2] == iae[6] and iae[1] == iae[5]
    one = jaxsim.controller_iae(*_plants_and_gains(take_lanes(cols, [3])), SHORT_CONFIG)
    assert one[0] == iae[3]
    # With measurement noise a row's stream is part of its controller's response.
    noisy = dataclasses.replace(SHORT_CONFIG, sim=dataclasses.replace(
        SHORT_CONFIG.sim, noise=jaxsim.MeasurementNoise(std=0.02, seed=3)))
    same = take_lanes(cols, [0, 0])
    streams = jaxsim.controller_iae(*_plants_and_gains(same), noisy, lane_ids=np.array([5, 9]))
    assert streams[0] != streams[1]
    again = jaxsim.controller_iae(*_plants_and_gains(same), noisy, lane_ids=np.array([9, 9]))
    assert again[0] == again[1] == streams[1]


def test_without_prev_iae_r_iae_is_zero_only_when_there_is_no_other_controller():
    reply = ["P:2.0; I:0.15; D:0.5"]
    # No completion: the candidate is the current controller.
    assert jaxsim.evaluate(**ROW, config=SHORT_CONFIG)["r_iae"][0] == 0.0
    # A completion with unknown (empty) current gains: nothing to compare with.
    unknown = dict(ROW, kp=[""], ki=[""], kd=[""])
    assert jaxsim.evaluate(**unknown, completion=reply, config=SHORT_CONFIG)["r_iae"][0] == 0.0
    # A completion with known current gains: compared with them.
    scored = jaxsim.evaluate(**ROW, completion=reply, config=SHORT_CONFIG)
    prev = _reference_iae(ROW)[0]
    rho = (prev - scored["iae"][0]) / prev
    assert abs(scored["r_iae"][0] - math.tanh(2 * rho)) < 1e-9 and abs(rho) > 1e-3
    # A given prev_iae wins over the simulated one.
    given = jaxsim.evaluate(**ROW, prev_iae=[2 * prev], completion=reply, config=SHORT_CONFIG)
    rho = (2 * prev - scored["iae"][0]) / (2 * prev)
    assert abs(given["r_iae"][0] - math.tanh(2 * rho)) < 1e-12


def test_current_gains_apart_from_the_candidate_are_the_r_iae_reference():
    cur = ([2.0], [0.15], [0.5])
    out = jaxsim.evaluate(**ROW, current=cur, config=SHORT_CONFIG)
    plants, _ = _plants_and_gains(ROW)
    prev = jaxsim.controller_iae(plants, jaxsim.Gains(*map(np.asarray, cur)), SHORT_CONFIG)
    given = jaxsim.evaluate(**ROW, prev_iae=prev, config=SHORT_CONFIG)
    assert out["r_iae"][0] == given["r_iae"][0] and abs(out["r_iae"][0]) > 1e-3
    assert out["reward"][0] == given["reward"][0]
    # The candidate's own gains as the current controller: a tie.
    same = jaxsim.evaluate(**ROW, current=(ROW["kp"], ROW["ki"], ROW["kd"]), config=SHORT_CONFIG)
    assert same["r_iae"][0] == 0.0
    with pytest.raises(ValueError, match=r"row 0: column 'current_ki'"):
        jaxsim.evaluate(**ROW, current=([2.0], ["x"], [0.5]), config=SHORT_CONFIG)
