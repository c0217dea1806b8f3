"""Prompt rendering: numbers in the text equal the metrics, every rule fires at its threshold."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from benchmark import prompts as P

NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def _obs(**kw) -> P.Observation:
    base = dict(
        system="fopdt", theta=125.1, kp=1.1585, ki=0.00431562, kd=55.5792, iae=626.6783004599326,
        finite=True, overshoot_pct=24.436378672696748, sse_pct=0.3124999373802062,
        settling_time=2257.3, settled=True, crossings=2, attenuation_ratio=0.2134567891,
        oscillation_period=512.3456789, t63=373.80000000000007,
    )  # fmt: skip
    base.update(kw)
    return P.Observation(**base)


def _value(text: str, label: str) -> float:
    m = re.search(re.escape(label) + r": (" + NUM + r")", text)
    assert m is not None, f"{label!r} not in prompt"
    return float(m.group(1))


def _sig6(x: float) -> float:
    return float(f"{x:.6g}")


@pytest.mark.parametrize("variant", P.VARIANTS)
def test_numbers_in_text_equal_metrics(variant):
    o = _obs()
    text = P.initial_messages(o, variant=variant, n_demonstrations=0)[1]["content"]
    assert _value(text, "IAE") == _sig6(o.iae)
    assert _value(text, "Observed dead time") == _sig6(o.theta)
    assert _value(text, "Overshoot") == _sig6(o.overshoot_pct)
    assert _value(text, "Steady-state error") == _sig6(o.sse_pct)
    gains = re.search(r"Current gains: P:(" + NUM + r"); I:(" + NUM + r"); D:(" + NUM + r")", text)
    assert tuple(float(g) for g in gains.groups()) == (_sig6(o.kp), _sig6(o.ki), _sig6(o.kd))
    if variant == "kpi3":
        assert "Attenuation ratio" not in text and "Settling time" not in text
    else:
        assert _value(text, "Significant setpoint crossings") == o.crossings
        assert _value(text, "Attenuation ratio") == _sig6(o.attenuation_ratio)
        assert _value(text, "Oscillation period") == _sig6(o.oscillation_period)
        assert _value(text, "Time to 63.2% after the dead time") == _sig6(o.t63)
        assert _value(text, "Settling time (5% band)") == _sig6(o.settling_time)
    # Diagnoses only in the full variant.
    assert ("->" in text) == (variant == "full")


def test_small_gains_keep_six_significant_digits():
    # The published evaluation prompts rounded to 3 decimals (0.0048 -> 0.005).
    o = _obs(ki=0.00481234567)
    text = P.initial_messages(o, n_demonstrations=0)[1]["content"]
    assert "I:0.00481235;" in text
    assert P.canonical_reply(1.0, 0.00481234567, 0.0) == "P:1; I:0.00481235; D:0"


def test_canonical_reply_matches_jaxsim():
    jaxsim = pytest.importorskip("jaxsim")
    rng = np.random.default_rng(3)
    for kp, ki, kd in rng.lognormal(0, 3, size=(50, 3)):
        assert P.canonical_reply(kp, ki, kd) == jaxsim.format_gains(kp, ki, kd)
        p = jaxsim.parse_completion(P.canonical_reply(kp, ki, kd))
        assert p.canonical and p.parsed


def _band_for(bands, family, make, step=None):
    """Each band fires from its lower threshold on, the previous one just below it."""
    for j, b in enumerate(bands):
        if math.isinf(b.lower):
            continue
        at = P.diagnose(make(b.lower))[family]
        just_below = b.lower - step if step else np.nextafter(b.lower, -np.inf)
        below = P.diagnose(make(just_below))[family]
        assert at.band == b.name and at.text == b.text
        assert below.band == bands[j - 1].name


def test_overshoot_rule_thresholds():
    _band_for(P.OVERSHOOT_BANDS, "overshoot", lambda v: _obs(overshoot_pct=float(v)))
    # The published rule called 15.5% and 30.5% "extremely severe, 100% or more".
    assert P.diagnose(_obs(overshoot_pct=15.5))["overshoot"].band == "excessive"
    assert P.diagnose(_obs(overshoot_pct=30.5))["overshoot"].band == "severe"


def test_every_overshoot_value_gets_exactly_one_band():
    lowers = [b.lower for b in P.OVERSHOOT_BANDS]
    assert lowers == sorted(lowers) and len(set(lowers)) == len(lowers)
    for v in np.concatenate([np.linspace(0, 200, 4001), [0.0, 1e-12, 14.999999, 15.0, 1e6]]):
        d = P.diagnose(_obs(overshoot_pct=float(v)))["overshoot"]
        inside = [b for b, nxt in zip(P.OVERSHOOT_BANDS, lowers[1:] + [math.inf])
                  if b.lower <= v < nxt]
        assert [b.name for b in inside] == [d.band]


def test_crossing_attenuation_sse_thresholds():
    _band_for(P.CROSSING_BANDS, "crossings", lambda v: _obs(crossings=int(v)), step=1)
    _band_for(P.ATTENUATION_BANDS, "attenuation", lambda v: _obs(attenuation_ratio=float(v)))
    _band_for(P.SSE_BANDS, "sse", lambda v: _obs(sse_pct=float(v)))
    assert P.diagnose(_obs(oscillation_period=0.0, attenuation_ratio=0.0))["attenuation"].band == "no_peaks"


def test_settling_rule_thresholds():
    # ratio = Ts / (theta + t63); theta + t63 = 100 s here.
    def make(ratio):
        return _obs(theta=40.0, t63=60.0, settling_time=float(ratio) * 100.0)

    for j, b in enumerate(P.SETTLING_BANDS[1:], start=1):
        assert P.diagnose(make(b.lower))["settling"].band == b.name
        assert P.diagnose(make(b.lower * (1 - 1e-9)))["settling"].band == P.SETTLING_BANDS[j - 1].name
    assert P.diagnose(_obs(t63=None))["settling"].band == "t63_missing"
    assert P.diagnose(_obs(settled=False, settling_time=None, crossings=1))["settling"].band == "unsettled_slow"
    assert P.diagnose(_obs(settled=False, settling_time=None, crossings=6))["settling"].band == "unsettled_oscillating"


def test_diverged_response_is_reported_as_diverged():
    o = _obs(finite=False, iae=float("nan"))
    for variant in P.VARIANTS:
        text = P.feedback_message(o, variant)["content"]
        assert "DIVERGED" in text and "not available (diverged)" in text
        assert "Overshoot:" not in text  # no flat-lined curve numbers
    assert list(P.diagnose(o)) == ["diverged"]
    assert not o.accepted


def test_assessment_lists_failed_criteria():
    o = _obs(overshoot_pct=24.4, sse_pct=1.5, settled=False, settling_time=None)
    failed = P.failed_criteria(o)
    assert failed == ["not settled within the 5% band", "overshoot 24.4% is not below 15%",
                      "steady-state error 1.5% is not below 1%"]
    ok = _obs(overshoot_pct=3.0, sse_pct=0.01)
    assert P.failed_criteria(ok) == [] and ok.accepted
    assert "all acceptance criteria are met" in P.feedback_message(ok)["content"]
    # strict limits, as in section 2.2.1
    assert not _obs(overshoot_pct=15.0).accepted and not _obs(overshoot_pct=3.0, sse_pct=1.0).accepted


def test_feedback_has_no_demonstrations_and_states_iae_change():
    o = _obs()
    msg = P.feedback_message(o, previous_iae=700.0, note=P.PARSE_ERROR_NOTE)
    assert msg["role"] == "user"
    text = msg["content"]
    assert "Example" not in text and "Demonstration" not in text
    assert text.startswith(P.PARSE_ERROR_NOTE)
    assert _value(text, "IAE before the previous change") == 700.0
    change = float(re.search(r"change (" + NUM + r")%", text).group(1))
    assert change == _sig6(100 * (o.iae - 700.0) / 700.0)


def test_rendering_is_deterministic_and_styles_differ():
    o = _obs()
    a = P.initial_messages(o, "balanced", "full", 0)
    assert a == P.initial_messages(o, "balanced", "full", 0)
    assert a[0] == {"role": "system", "content": P.BACKGROUND}
    c = P.initial_messages(o, "conservative", "full", 0)
    assert a[1]["content"] != c[1]["content"]
    assert P.STYLE_TEXT["conservative"] in c[1]["content"]


def test_bad_arguments_name_the_field():
    with pytest.raises(ValueError, match="variant"):
        P.initial_messages(_obs(), variant="short", n_demonstrations=0)
    with pytest.raises(ValueError, match="style"):
        P.feedback_message(_obs(), style="fast")
    with pytest.raises(ValueError, match="system"):
        _obs(system="fopdt2")


def test_demonstrations_per_class_and_style():
    for system in P.SYSTEMS:
        demos = P.demonstrations(system)
        assert len(demos) == 10
        assert all(d.observation.system == system for d in demos)
        o = _obs(system=system)
        texts = {s: P.initial_messages(o, s, "full")[1]["content"] for s in P.STYLES}
        for s, text in texts.items():
            assert text.count("\nExample ") == 10
            for d in demos:
                assert f"Recommended: {P.canonical_reply(*d.targets[s])}" in text
        # aggressive targets have larger proportional gain than conservative ones
        for d in demos:
            assert d.targets["aggressive"][0] > d.targets["balanced"][0] > d.targets["conservative"][0]
    text = P.initial_messages(_obs(), "balanced", "full", 3)[1]["content"]
    assert text.count("\nExample ") == 3


def test_demonstration_table_matches_fresh_simulation():
    pytest.importorskip("jaxsim")
    import jaxsim

    if not hasattr(jaxsim, "evaluate"):
        pytest.skip("jaxsim.evaluate not available")
    from benchmark.demonstrations import build_table

    fresh = build_table()
    packed = [dataclasses.asdict(d.observation) for s in P.SYSTEMS for d in P.demonstrations(s)]
    got = [r["observation"] for r in fresh["cases"]]
    assert len(got) == len(packed) == 20
    for a, b in zip(got, packed):
        for k, v in a.items():
            if isinstance(v, float):
                # abs: near-zero errors (sse ~1e-12 %) are Euler round-off and vary with
                # the device split of the batch
                assert v == pytest.approx(b[k], rel=1e-9, abs=1e-9), k
            else:
                assert v == b[k], k


def test_rendering_needs_no_jax():
    # Training-data builders render prompts in processes that must not load JAX.
    import subprocess
    import sys

    code = ("import sys; from benchmark import prompts as P; "
            "o = P.demonstrations('sopdt')[0].observation; "
            "m = P.initial_messages(o); P.feedback_message(o); "
            "assert 'jax' not in sys.modules, 'jax imported'; print(len(m))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "2"
