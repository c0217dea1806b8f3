"""Parser and format reward of S5.3 (S27), table driven."""

import math

import pytest

from jaxsim.parsing import (
    FALLBACK_MAX_CHARS,
    ParsedCompletion,
    format_gains,
    is_canonical,
    parse_completion,
)

NAN = math.nan
LONG = "The response overshoots, so I reduce the proportional action a little. " * 2

# text, truncated, expected (kp, ki, kd) or None, parsed, canonical, r_fmt
CASES = [
    # canonical format B, ':' or '=' per field, any case, optional spaces
    ("P:1.2; I:0.01; D:30", False, (1.2, 0.01, 30.0), True, True, 1.0),
    ("P=1.2; I=0.01; D=30", False, (1.2, 0.01, 30.0), True, True, 1.0),
    ("p : 1.2 ;i= 0.01;  d :30", False, (1.2, 0.01, 30.0), True, True, 1.0),
    ("  P:2; I:3; D:4\n", False, (2.0, 3.0, 4.0), True, True, 1.0),
    ("P: 1e-3; I: 2E+1; D: .5", False, (1e-3, 20.0, 0.5), True, True, 1.0),
    ("P:+1.5e0; I:0; D:0", False, (1.5, 0.0, 0.0), True, True, 1.0),
    # signs are legal number syntax: canonical, the sign rule is checked later
    ("P:-1; I:0; D:0", False, (-1.0, 0.0, 0.0), True, True, 1.0),
    # canonical format A (only '=' there)
    ("Kp=0.845, Ki=0.0148, Kd=61.29", False, (0.845, 0.0148, 61.29), True, True, 1.0),
    ("KP = 1 ,ki=2,  kD = 3", False, (1.0, 2.0, 3.0), True, True, 1.0),
    # parseable but not canonical: labelled search, short reply -> 0.7
    ("Kp:1, Ki:2, Kd:3", False, (1.0, 2.0, 3.0), True, False, 0.7),
    ("P:1; I:2; D:3.", False, (1.0, 2.0, 3.0), True, False, 0.7),
    ("P:1, I:2, D:3", False, (1.0, 2.0, 3.0), True, False, 0.7),
    ("Kp = 1.2\nKi = 0.01\nKd = 30", False, (1.2, 0.01, 30.0), True, False, 0.7),
    (
        "$K_p$ = 1.2, $K_i$ = 0.01, $K_d$ = 30",
        False,
        (1.2, 0.01, 30.0),
        True,
        False,
        0.7,
    ),
    ("K_p=1, K_i=2, K_d=3", False, (1.0, 2.0, 3.0), True, False, 0.7),
    ("K_{p}=1, K_{i}=2, K_{d}=3", False, (1.0, 2.0, 3.0), True, False, 0.7),
    (
        r"K_{\rm p}=1, K_\mathrm{i}=2, K_{\mathrm{d}}=3",
        False,
        (1.0, 2.0, 3.0),
        True,
        False,
        0.7,
    ),
    (
        "**Kp**: 1.2, **Ki**: 0.01, **Kd**: 30",
        False,
        (1.2, 0.01, 30.0),
        True,
        False,
        0.7,
    ),
    ("D=3, I=2, P=1", False, (1.0, 2.0, 3.0), True, False, 0.7),
    # labels are whole tokens: the I and D of "PID", the d of "Td" are not labels
    ("PID: Kp=1, Ki=2, Kd=3 (Td=9)", False, (1.0, 2.0, 3.0), True, False, 0.7),
    # the first occurrence of each label wins
    ("Kp=1, Ki=2, Kd=3; earlier Kp=5", False, (1.0, 2.0, 3.0), True, False, 0.7),
    # long labelled reply -> 0.4
    (LONG + "P:1; I:2; D:3", False, (1.0, 2.0, 3.0), True, False, 0.4),
    # fallback: <= 120 chars with 3..5 numbers -> the first three
    ("1.2, 0.01, 30", False, (1.2, 0.01, 30.0), True, False, 0.7),
    ("PID: 1, 2, 3", False, (1.0, 2.0, 3.0), True, False, 0.7),
    ("gains 1 2 3 4 5", False, (1.0, 2.0, 3.0), True, False, 0.7),
    ("Proportional = 2, I think 3, D=4", False, (2.0, 3.0, 4.0), True, False, 0.7),
    # fallback refuses 2 or 6 numbers, and replies over 120 characters
    ("1.2, 0.01", False, None, False, False, 0.0),
    ("1 2 3 4 5 6", False, None, False, False, 0.0),
    (LONG + "1, 2, 3", False, None, False, False, 0.0),
    # an incomplete labelled triplet falls back to the numbers
    ("Kp=1, Ki=2 and 3", False, (1.0, 2.0, 3.0), True, False, 0.7),
    ("Kp=1, Ki=2", False, None, False, False, 0.0),
    # numbers inside words are not numbers ("Qwen3"), so only two remain here
    ("Qwen3 says 1, 2", False, None, False, False, 0.0),
    # non-finite values are not parsed
    ("P:inf; I:1; D:1", False, None, False, False, 0.0),
    ("P:nan; I:1; D:1", False, None, False, False, 0.0),
    ("P:1e999; I:1; D:1", False, None, False, True, 0.0),
    ("", False, None, False, False, 0.0),
    ("I cannot answer.", False, None, False, False, 0.0),
    # truncated: R_fmt = 0, but the gains are still parsed
    ("P:1.2; I:0.01; D:30", True, (1.2, 0.01, 30.0), True, True, 0.0),
    (LONG + "P:1; I:2; D:3", True, (1.0, 2.0, 3.0), True, False, 0.0),
    ("P:1; I:2", True, None, False, False, 0.0),
]


@pytest.mark.parametrize("text, truncated, gains, parsed, canonical, r_fmt", CASES)
def test_parse_table(text, truncated, gains, parsed, canonical, r_fmt):
    out = parse_completion(text, truncated=truncated)
    assert isinstance(out, ParsedCompletion)
    assert out.parsed is parsed
    assert out.canonical is canonical
    assert out.r_fmt == r_fmt
    assert out.n_chars == len(text.strip())
    if gains is None:
        assert all(math.isnan(v) for v in (out.kp, out.ki, out.kd))
    else:
        assert (out.kp, out.ki, out.kd) == gains


def test_length_boundary_at_120_characters():
    # Labelled, not canonical (',' separators): 0.7 up to N = 120, 0.4 above.
    core = "P:1, I:2, D:3"
    at = core + " " + "x" * (FALLBACK_MAX_CHARS - len(core) - 1)
    over = at + "x"
    assert len(at) == 120 and len(over) == 121
    assert parse_completion(at).r_fmt == 0.7
    assert parse_completion(over).r_fmt == 0.4
    # The unlabelled fallback stops at the same boundary.
    nums = "1, 2, 3 "
    assert parse_completion(nums + "y" * (120 - len(nums))).parsed is True
    assert parse_completion(nums + "y" * (121 - len(nums))).parsed is False
    # Surrounding whitespace does not count.
    assert parse_completion("\n\n  " + at + "   \n").r_fmt == 0.7


@pytest.mark.parametrize(
    "kp, ki, kd, text",
    [
        (1.0, 0.01, 30.0, "P:1; I:0.01; D:30"),
        (0.845198, 0.014849, 61.2866, "P:0.845198; I:0.014849; D:61.2866"),
        (
            1.23456789,
            1.23456789e-5,
            1234567.89,
            "P:1.23457; I:1.23457e-05; D:1.23457e+06",
        ),
        (2, 0, 0, "P:2; I:0; D:0"),
    ],
)
def test_format_gains_round_trip(kp, ki, kd, text):
    out = format_gains(kp, ki, kd)
    assert out == text
    back = parse_completion(out)
    assert back.canonical and back.parsed and back.r_fmt == 1.0
    assert (back.kp, back.ki, back.kd) == tuple(float(f"{v:.6g}") for v in (kp, ki, kd))
    assert is_canonical(out)


@pytest.mark.parametrize("bad", [math.nan, math.inf, "x", None])
def test_format_gains_rejects_non_finite(bad):
    with pytest.raises(ValueError, match=r"ki must be a finite number"):
        format_gains(1.0, bad, 1.0)


def test_non_string_is_a_type_error():
    with pytest.raises(TypeError, match=r"text must be a str, got NoneType"):
        parse_completion(None)


def test_evaluate_returns_the_gains_it_scored_when_asked():
    """scored_gains: parsed gains on text rows (NaN where nothing parsed), the row's own
    kp/ki/kd elsewhere; without the flag the output keeps exactly its usual keys."""
    import numpy as np

    import jaxsim

    texts = ["P:1.2; I:0.01; D:3", "Kp = 0.8, Ki = 0.02, Kd = 0", "no gains here", None]
    cols = dict(system=["fopdt"] * 4, k=[1.0] * 4, t=[20.0] * 4, tau1=[NAN] * 4,
                tau2=[NAN] * 4, theta=[2.0] * 4, kp=[0.5, 0.5, 0.5, 0.7],
                ki=[0.05] * 4, kd=[0.0, 0.0, 0.0, 1.5], completion=texts)
    cfg = jaxsim.EvalConfig(sim=jaxsim.SimConfig(sim_time=100.0, n_samples=1001))
    plain = jaxsim.evaluate(**cols, config=cfg)
    with_gains = jaxsim.evaluate(**cols, config=cfg, scored_gains=True)
    assert not any(k.startswith("scored_") for k in plain)
    assert list(with_gains)[:len(plain)] == list(plain)
    for key in plain:
        np.testing.assert_array_equal(with_gains[key], plain[key], err_msg=key)
    for g in ("kp", "ki", "kd"):
        want = [getattr(parse_completion(t), g) for t in texts[:3]] + [cols[g][3]]
        np.testing.assert_array_equal(with_gains[f"scored_{g}"], want, err_msg=g)
    assert math.isnan(with_gains["scored_kp"][2])
