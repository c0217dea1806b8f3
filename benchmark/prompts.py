"""Prompts of the tuning benchmark: diagnosis rules, variants, styles, demonstrations.

Section 2.2 and S1 of the paper. Everything here is plain Python (no JAX, no I/O
except reading the packaged demonstration table), so training-data builders can
render the exact same text as the benchmark.

The wording is frozen under `PROMPT_VERSION`: training data and evaluations are
built from it, so any change of wording, number format or rule threshold must bump
the version.

Rendering rules (one way everywhere):
  * every number is written with 6 significant digits (`_num`), gains as the
    canonical reply `P:<v>; I:<v>; D:<v>` (the same string as
    `jaxsim.format_gains`);
  * the indicators are the full-resolution metrics of the simulator;
  * a diverged response is reported as diverged, never as a curve;
  * each diagnosis rule family partitions its input range into half-open bands
    [lower, next lower), so every value gets exactly one description.
"""

from __future__ import annotations

import bisect
import dataclasses
import functools
import json
import math
from collections.abc import Mapping, Sequence
from importlib import resources
from typing import Any

PROMPT_VERSION = "pidtune-prompt-v1"

VARIANTS = ("full", "kpi3", "numeric8")
STYLES = ("balanced", "aggressive", "conservative")
SYSTEMS = ("fopdt", "sopdt")

# Acceptance criteria of section 2.2.1, as stated to the model.
OVERSHOOT_LIMIT_PCT = 15.0
SSE_LIMIT_PCT = 1.0
BAND_PCT = 5.0

# ---------------------------------------------------------------------------
# Observation
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Observation:
    """What a plant engineer sees of one closed-loop step response.

    Attributes:
      system: "fopdt" or "sopdt" (the process class, not its parameters).
      theta: observed dead time, s.
      kp, ki, kd: the gains that produced the response (ki in 1/s, kd in s).
      iae: integral absolute error (S1), s.
      finite: False when the response diverged (|y| > bound or non-finite).
      overshoot_pct, sse_pct: overshoot and tail-mean steady-state error, %.
      settling_time: 5% settling time in s, None when unsettled.
      settled: the response ends inside and stays in the 5% band.
      crossings: significant setpoint crossings (S2 of S1).
      attenuation_ratio, oscillation_period: S3 of S1 (0 when < 2 peaks), -, s.
      t63: time to 63.2% after the dead time in s, None when never reached.
    """

    system: str
    theta: float
    kp: float
    ki: float
    kd: float
    iae: float
    finite: bool
    overshoot_pct: float
    sse_pct: float
    settling_time: float | None
    settled: bool
    crossings: int
    attenuation_ratio: float
    oscillation_period: float
    t63: float | None

    def __post_init__(self) -> None:
        if self.system not in SYSTEMS:
            raise ValueError(f"Observation.system must be one of {SYSTEMS}, got {self.system!r}")

    @property
    def accepted(self) -> bool:
        """The acceptance criteria of section 2.2.1 (strict limits)."""
        return bool(
            self.finite
            and self.settled
            and self.overshoot_pct < OVERSHOOT_LIMIT_PCT
            and self.sse_pct < SSE_LIMIT_PCT
        )


def _opt_float(x: Any) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


def observation_from_eval(out: Mapping[str, Any], i: int) -> Observation:
    """Row `i` of a `jaxsim.evaluate` output dict as an `Observation`."""
    return Observation(
        system=str(out["system"][i]).lower(),
        theta=float(out["theta"][i]),
        kp=float(out["kp"][i]),
        ki=float(out["ki"][i]),
        kd=float(out["kd"][i]),
        iae=float(out["iae"][i]),
        finite=bool(out["finite"][i]),
        overshoot_pct=float(out["overshoot_pct"][i]),
        sse_pct=float(out["sse_pct"][i]),
        settling_time=_opt_float(out["settling_time"][i]),
        settled=bool(out["settled"][i]),
        crossings=int(out["crossings"][i]),
        attenuation_ratio=float(out["attenuation_ratio"][i]),
        oscillation_period=float(out["oscillation_period"][i]),
        t63=_opt_float(out["t63"][i]),
    )


# ---------------------------------------------------------------------------
# Numbers
# ---------------------------------------------------------------------------


def _num(x: float) -> str:
    """6 significant digits, the one number format of every prompt."""
    return f"{float(x):.6g}"


def canonical_reply(kp: float, ki: float, kd: float) -> str:
    """The canonical reply `P:<v>; I:<v>; D:<v>` (6 significant digits).

    Identical to `jaxsim.format_gains`; written here so that rendering a prompt
    needs no JAX. `tests/benchmark/test_prompts.py` checks the two agree.
    """
    return f"P:{_num(kp)}; I:{_num(ki)}; D:{_num(kd)}"


# ---------------------------------------------------------------------------
# Diagnosis rules (S1): each family is a partition into half-open bands
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Band:
    """Values in [lower, next band's lower) get `text`."""

    lower: float
    name: str
    text: str


def _pick(bands: Sequence[Band], value: float) -> Band:
    lowers = [b.lower for b in bands]
    j = bisect.bisect_right(lowers, value) - 1
    return bands[max(j, 0)]


OVERSHOOT_BANDS: tuple[Band, ...] = (
    Band(-math.inf, "none", "no overshoot: the output does not exceed the setpoint noticeably"),
    Band(0.5, "small", "small overshoot: well damped"),
    Band(5.0, "moderate", "moderate overshoot, still below the 15% limit"),
    Band(
        15.0,
        "excessive",
        "excessive overshoot (at or above the 15% limit): damping is insufficient; "
        "proportional or integral action is too aggressive",
    ),
    Band(
        30.0,
        "severe",
        "severe overshoot (30% or more): the loop is poorly damped; proportional and/or "
        "integral action must be reduced markedly",
    ),
    Band(
        60.0,
        "extreme",
        "extreme overshoot (60% or more): the loop is close to instability; reduce the "
        "gains substantially",
    ),
)

CROSSING_BANDS: tuple[Band, ...] = (
    Band(-math.inf, "none", "no significant setpoint crossing: the output approaches the setpoint from one side"),
    Band(1, "single", "one significant setpoint crossing: a single overshoot that returns without ringing"),
    Band(2, "few", "a few significant setpoint crossings: lightly damped, some ringing"),
    Band(
        4,
        "repeated",
        "repeated setpoint crossings: the response oscillates; the loop gain or integral "
        "action is too high, or derivative action is insufficient",
    ),
)

ATTENUATION_BANDS: tuple[Band, ...] = (
    Band(-math.inf, "strong", "strong attenuation: successive peaks decay quickly"),
    Band(0.1, "adequate", "adequate attenuation: quarter-decay or better"),
    Band(0.25, "weak", "weak attenuation: the oscillation decays slowly; damping is insufficient"),
    Band(
        0.5,
        "very_weak",
        "very weak attenuation: the oscillation barely decays; the loop is near its stability limit",
    ),
    Band(1.0, "growing", "no attenuation: the oscillation does not decay or grows"),
)
NO_PEAKS_TEXT = "fewer than two peaks: no oscillation detected"

# Settling ratio q = Ts / (theta + t63): a first-order-like closed loop with time
# constant lambda has Ts ~ theta + 3 lambda and theta + t63 ~ theta + lambda, so q <= 3;
# a long creeping tail or slow ringing drives q up. The ratio needs no process
# time constant, which the engineer does not see.
SETTLING_BANDS: tuple[Band, ...] = (
    Band(-math.inf, "prompt", "settles promptly relative to its rise"),
    Band(4.0, "slow", "slow response: settling takes long relative to the rise; the error is removed slowly"),
    Band(
        8.0,
        "very_slow",
        "very slow response: a long tail before settling; integral action is too weak or the "
        "response rings for a long time",
    ),
)
UNSETTLED_OSCILLATING_TEXT = (
    "not settled: the output keeps oscillating outside the 5% band until the end of the horizon"
)
UNSETTLED_SLOW_TEXT = (
    "slow response, not settled: the output has not entered and stayed within the 5% band by "
    "the end of the horizon; the response is too conservative"
)
T63_MISSING_TEXT = (
    "slow response: the output never reaches 63.2% of the setpoint within the horizon"
)

SSE_BANDS: tuple[Band, ...] = (
    Band(-math.inf, "negligible", "negligible steady-state error"),
    Band(0.1, "small", "small residual error, below the 1% limit"),
    Band(
        1.0,
        "persistent",
        "persistent steady-state error (at or above the 1% limit): integral action is too weak "
        "or the response is too slow to remove the error within the horizon",
    ),
    Band(
        5.0,
        "large",
        "large persistent error (5% or more): integral action is missing or far too weak",
    ),
)

DIVERGED_TEXT = (
    "the response diverged: the output left the |y| <= 3 bound or became non-finite, so the "
    "loop is unstable with these gains and no response indicators are available; reduce the "
    "gains substantially"
)


@dataclasses.dataclass(frozen=True)
class Diagnosis:
    """One rule outcome: the family, the band it fell into and its sentence."""

    family: str
    band: str
    text: str


def diagnose(obs: Observation) -> dict[str, Diagnosis]:
    """The deterministic diagnosis of every rule family for one response.

    Families: overshoot, crossings, attenuation, settling, sse; a diverged
    response gets a single family "diverged".
    """
    if not obs.finite:
        return {"diverged": Diagnosis("diverged", "diverged", DIVERGED_TEXT)}
    out: dict[str, Diagnosis] = {}
    b = _pick(OVERSHOOT_BANDS, obs.overshoot_pct)
    out["overshoot"] = Diagnosis("overshoot", b.name, b.text)
    b = _pick(CROSSING_BANDS, obs.crossings)
    out["crossings"] = Diagnosis("crossings", b.name, b.text)
    if obs.oscillation_period > 0:
        b = _pick(ATTENUATION_BANDS, obs.attenuation_ratio)
        out["attenuation"] = Diagnosis("attenuation", b.name, b.text)
    else:
        out["attenuation"] = Diagnosis("attenuation", "no_peaks", NO_PEAKS_TEXT)
    out["settling"] = _settling_diagnosis(obs)
    b = _pick(SSE_BANDS, obs.sse_pct)
    out["sse"] = Diagnosis("sse", b.name, b.text)
    return out


def _settling_diagnosis(obs: Observation) -> Diagnosis:
    if obs.t63 is None:
        return Diagnosis("settling", "t63_missing", T63_MISSING_TEXT)
    if not obs.settled or obs.settling_time is None:
        if obs.crossings >= CROSSING_BANDS[-1].lower:
            return Diagnosis("settling", "unsettled_oscillating", UNSETTLED_OSCILLATING_TEXT)
        return Diagnosis("settling", "unsettled_slow", UNSETTLED_SLOW_TEXT)
    ratio = obs.settling_time / max(obs.theta + obs.t63, 1e-12)
    b = _pick(SETTLING_BANDS, ratio)
    return Diagnosis("settling", b.name, b.text)


def failed_criteria(obs: Observation) -> list[str]:
    """The acceptance criteria the response misses, as short phrases with numbers."""
    if not obs.finite:
        return ["the response diverged"]
    out = []
    if not obs.settled:
        out.append("not settled within the 5% band")
    if not obs.overshoot_pct < OVERSHOOT_LIMIT_PCT:
        out.append(f"overshoot {_num(obs.overshoot_pct)}% is not below 15%")
    if not obs.sse_pct < SSE_LIMIT_PCT:
        out.append(f"steady-state error {_num(obs.sse_pct)}% is not below 1%")
    return out


# ---------------------------------------------------------------------------
# Text blocks
# ---------------------------------------------------------------------------

_CLASS_NAME = {
    "fopdt": "FOPDT (first-order plus dead time, K e^(-theta s) / (T s + 1))",
    "sopdt": "SOPDT (second-order plus dead time, K e^(-theta s) / ((tau1 s + 1)(tau2 s + 1)))",
}

STYLE_TEXT = {
    "balanced": "balanced: a compromise between tracking speed and robustness",
    "aggressive": "aggressive: fast setpoint tracking is preferred; more overshoot is acceptable "
    "within the limits",
    "conservative": "conservative: robustness and smooth, well-damped operation are preferred "
    "over speed",
}

BACKGROUND = (
    "You are a control-engineering assistant for PID tuning of chemical-process loops.\n"
    "The loop is an ideal parallel PID controller u = Kp e + Ki integral(e) dt + Kd de/dt "
    "acting on a stable process with a pure dead time, under unity negative feedback. "
    "Its response to a unit setpoint step is simulated over a fixed horizon.\n"
    "A controller is accepted when the response stays finite, enters and stays within the "
    "+-5% band around the setpoint, its overshoot is below 15% and its steady-state error "
    "(mean of the last 100 samples) is below 1%.\n"
    "Gains: P is Kp, I is Ki in 1/s, D is Kd in s. All gains must satisfy Kp > 0, Ki >= 0, "
    "Kd >= 0."
)

TASK = (
    "Task: propose new PID gains for this loop. Reply with exactly one line of the form "
    "P:<value>; I:<value>; D:<value> and nothing else."
)

FEEDBACK_TASK = (
    "Task: correct the gains using this measured outcome. Reply with exactly one line of the "
    "form P:<value>; I:<value>; D:<value> and nothing else."
)

PARSE_ERROR_NOTE = (
    "Your previous reply could not be read as a PID triplet of the form "
    "P:<value>; I:<value>; D:<value>, so no new gains were applied. The loop still runs "
    "the gains below."
)
INVALID_SIGN_NOTE = (
    "Your previous gains violate Kp > 0, Ki >= 0, Kd >= 0 and are not acceptable."
)
AGENT_ERROR_NOTE = (
    "No reply was received for the previous request, so no new gains were applied. The loop "
    "still runs the gains below."
)


def _indicator_lines(obs: Observation, variant: str) -> list[str]:
    """The response-indicator lines of one variant (IAE is in the gains line)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    if not obs.finite:
        return ["- Response: DIVERGED. " + DIVERGED_TEXT[0].upper() + DIVERGED_TEXT[1:] + "."]
    diag = diagnose(obs) if variant == "full" else {}

    def line(label: str, value: str, family: str | None = None) -> str:
        s = f"- {label}: {value}"
        if family is not None and family in diag:
            s += f" -> {diag[family].text}"
        return s

    settling = (
        f"{_num(obs.settling_time)} s" if obs.settled and obs.settling_time is not None
        else "not settled"
    )
    t63 = f"{_num(obs.t63)} s" if obs.t63 is not None else "not reached"
    overshoot = line("Overshoot", f"{_num(obs.overshoot_pct)}%", "overshoot")
    sse = line("Steady-state error", f"{_num(obs.sse_pct)}%", "sse")
    if variant == "kpi3":
        return [overshoot, sse]
    return [
        overshoot,
        line("Significant setpoint crossings", str(int(obs.crossings)), "crossings"),
        line("Attenuation ratio", _num(obs.attenuation_ratio), "attenuation"),
        line("Oscillation period", f"{_num(obs.oscillation_period)} s"),
        line("Time to 63.2% after the dead time", t63),
        line("Settling time (5% band)", settling, "settling"),
        sse,
    ]


def _assessment(obs: Observation) -> str:
    failed = failed_criteria(obs)
    if not failed:
        return "- Assessment: all acceptance criteria are met."
    return "- Assessment: not accepted: " + "; ".join(failed) + "."


def _iae_text(obs: Observation) -> str:
    return _num(obs.iae) if obs.finite else "not available (diverged)"


def _state_block(obs: Observation, style: str, variant: str, title: str) -> list[str]:
    lines = [
        title,
        f"- Process class: {_CLASS_NAME[obs.system]}",
        f"- Current gains: {canonical_reply(obs.kp, obs.ki, obs.kd)}",
        f"- IAE: {_iae_text(obs)}",
        f"- Observed dead time: {_num(obs.theta)} s",
        f"- Desired control style: {STYLE_TEXT[style]}",
    ]
    if obs.finite:
        lines.append("- Response indicators:")
        lines += ["  " + s for s in _indicator_lines(obs, variant)]
    else:
        lines += _indicator_lines(obs, variant)
    lines.append(_assessment(obs))
    return lines


# ---------------------------------------------------------------------------
# Demonstrations (S3)
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Demonstration:
    """A demonstration source case: its initial response and IMC targets per style."""

    case_id: str
    observation: Observation
    targets: Mapping[str, tuple[float, float, float]]  # style -> (kp, ki, kd)


DEMONSTRATIONS_FILE = "demonstrations.json"


@functools.cache
def demonstrations(system: str) -> tuple[Demonstration, ...]:
    """The frozen demonstration cases of one process class (packaged data).

    `benchmark/data/demonstrations.json` is built by
    `python -m benchmark demonstrations` from `demonstration_cases.csv` with
    jaxsim (the initial response of each source case and its IMC gains per style).
    """
    if system not in SYSTEMS:
        raise ValueError(f"system must be one of {SYSTEMS}, got {system!r}")
    text = resources.files("benchmark").joinpath("data", DEMONSTRATIONS_FILE).read_text()
    table = json.loads(text)
    return tuple(
        Demonstration(
            case_id=row["case_id"],
            observation=Observation(**row["observation"]),
            targets={s: tuple(row["targets"][s]) for s in STYLES},
        )
        for row in table["cases"]
        if row["observation"]["system"] == system
    )


def _demonstration_block(system: str, style: str, variant: str, n: int) -> list[str]:
    if n == 0:
        return []
    demos = demonstrations(system)[:n]
    if not demos:
        return []
    lines = [
        (f"Demonstration cases ({len(demos)} {system.upper()} examples, {style} style): "
         "each shows an initial response and the recommended gains.")
    ]
    for j, d in enumerate(demos, start=1):
        o = d.observation
        lines.append("")
        lines.append(f"Example {j}")
        lines.append(f"- Current gains: {canonical_reply(o.kp, o.ki, o.kd)}")
        lines.append(f"- IAE: {_iae_text(o)}")
        lines.append(f"- Observed dead time: {_num(o.theta)} s")
        lines += _indicator_lines(o, variant)
        lines.append(f"- Recommended: {canonical_reply(*d.targets[style])}")
    return lines


# ---------------------------------------------------------------------------
# Public rendering
# ---------------------------------------------------------------------------


def _check(style: str, variant: str) -> None:
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")


def initial_messages(
    obs: Observation,
    style: str = "balanced",
    variant: str = "full",
    n_demonstrations: int = 10,
) -> list[dict[str, str]]:
    """The initial prompt: background, demonstrations, current state and task.

    Returns a chat: a system message (background) and one user message.
    """
    _check(style, variant)
    if n_demonstrations < 0:
        raise ValueError(f"n_demonstrations must be >= 0, got {n_demonstrations!r}")
    parts: list[str] = []
    demo = _demonstration_block(obs.system, style, variant, n_demonstrations)
    if demo:
        parts.append("\n".join(demo))
    parts.append("\n".join(_state_block(obs, style, variant, "Current state")))
    parts.append(TASK)
    return [
        {"role": "system", "content": BACKGROUND},
        {"role": "user", "content": "\n\n".join(parts)},
    ]


def feedback_message(
    obs: Observation,
    variant: str = "full",
    *,
    style: str = "balanced",
    previous_iae: float | None = None,
    note: str | None = None,
) -> dict[str, str]:
    """The feedback prompt: the measured outcome of the previous gains.

    Args:
      obs: the response of the gains now in the loop (normally the previous reply).
      variant: full | kpi3 | numeric8.
      style: the requested style, restated.
      previous_iae: IAE of the gains before the previous reply, to state the change.
      note: an extra first paragraph (e.g. `PARSE_ERROR_NOTE`).
    """
    _check(style, variant)
    lines = _state_block(obs, style, variant, "Measured outcome of the gains now in the loop")
    if previous_iae is not None and obs.finite and math.isfinite(previous_iae):
        change = 100.0 * (obs.iae - previous_iae) / max(abs(previous_iae), 1e-12)
        lines.insert(
            4, f"- IAE before the previous change: {_num(previous_iae)} (change {_num(change)}%)"
        )
    parts = ([note] if note else []) + ["\n".join(lines), FEEDBACK_TASK]
    return {"role": "user", "content": "\n\n".join(parts)}


__all__ = [
    "PROMPT_VERSION",
    "STYLES",
    "VARIANTS",
    "Band",
    "Diagnosis",
    "Observation",
    "canonical_reply",
    "demonstrations",
    "diagnose",
    "failed_criteria",
    "feedback_message",
    "initial_messages",
    "observation_from_eval",
]
