"""Completion text -> PID gains, and the format reward R_fmt of S5.3 (plain Python).

Grammar (case-insensitive, ``<num>`` is an integer, decimal or scientific literal
with an optional sign, e.g. ``2``, ``-0.5``, ``.5``, ``1e-3``, ``+2.5E+02``; a
trailing dot as in ``3.`` is read as punctuation, not as part of the number)::

    canonical A:  Kp = <num> , Ki = <num> , Kd = <num>
    canonical B:  P [:=] <num> ; I [:=] <num> ; D [:=] <num>

Whitespace is optional around every separator. The whole stripped completion must
match for C(y) = 1; anything extra (a trailing period, a second line, a code
fence) makes the reply non-canonical. In format B each field may use ``:`` or
``=`` on its own.

Parsing, in order:

1. Labelled search. Aliases ``K_p | Kp | P``, ``K_i | Ki | I``, ``K_d | Kd | D``;
   the LaTeX spellings ``K_{p}``, ``K_\\mathrm{p}`` and ``K_{\\rm p}`` are read too.
   A label counts only as a whole token: it must not follow a letter, digit
   or underscore (so the ``I`` and ``D`` of "PID" and the ``d`` of "Td" are not
   labels) and, after optional decoration (spaces, ``$``, ``*``, backticks, ``}``),
   it must be followed by ``:`` or ``=`` and then a number. So "PID: 1, 2, 3",
   "Proportional = 2" and "I think" never yield a gain through a label, while
   "**Kp**: 1.2", "$K_p$ = 1.2" and "P: 1e-3" do. The first occurrence of each
   label wins. When all three labels are found, their values decide.
2. Fallback, only when no complete labelled triplet exists: a reply of at most
   120 characters (after strip) containing 3 to 5 numbers gives the first three
   as (Kp, Ki, Kd). A number here must not continue a word ("Qwen3" holds none).

All three values must be finite (``1e999`` overflows to inf and fails), else
``parsed`` is False and the gains are NaN.

R_fmt (S27), with N = len(text.strip()): 0 when truncated; 0 when not parsed;
1 when canonical; 0.7 when parsed and N <= 120; 0.4 when N > 120.
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

__all__ = [
    "FALLBACK_MAX_CHARS",
    "ParsedCompletion",
    "format_gains",
    "is_canonical",
    "parse_completion",
]

FALLBACK_MAX_CHARS = 120
"""Longest stripped reply for the unlabelled fallback, and the R_fmt 0.7/0.4 split."""

_NUM = r"[+-]?(?:\d+(?:\.\d+)?|\.\d+)(?:[eE][+-]?\d+)?"

_CANONICAL_A = re.compile(
    rf"Kp\s*=\s*(?P<kp>{_NUM})\s*,\s*Ki\s*=\s*(?P<ki>{_NUM})\s*,\s*"
    rf"Kd\s*=\s*(?P<kd>{_NUM})",
    re.IGNORECASE,
)
_CANONICAL_B = re.compile(
    rf"P\s*[:=]\s*(?P<kp>{_NUM})\s*;\s*I\s*[:=]\s*(?P<ki>{_NUM})\s*;\s*"
    rf"D\s*[:=]\s*(?P<kd>{_NUM})",
    re.IGNORECASE,
)


def _label(letter: str) -> re.Pattern[str]:
    roman = r"\\(?:mathrm|rm|text)"
    sub = (
        rf"(?:{letter}"  # K_p
        rf"|\{{\s*{letter}\s*\}}"  # K_{p}
        rf"|\{{\s*{roman}\s*\{{?\s*{letter}\s*\}}?\s*\}}"  # K_{\rm p}, K_{\mathrm{p}}
        rf"|{roman}\s*\{{\s*{letter}\s*\}})"  # K_\mathrm{p}
    )
    return re.compile(
        rf"(?<![A-Za-z0-9_])(?:K_?{sub}|{letter})"  # K_p, Kp, K_{p}, ..., P
        r"(?![A-Za-z0-9_])"  # whole token: not "PID", not "Kpx"
        r"[\s$*`}]*[:=][\s$*`]*"  # decoration, then ':' or '='
        rf"(?P<num>{_NUM})",
        re.IGNORECASE,
    )


_LABELS = {
    name: _label(letter) for name, letter in (("kp", "p"), ("ki", "i"), ("kd", "d"))
}
_NUMBER = re.compile(rf"(?<![A-Za-z0-9_.]){_NUM}")


class ParsedCompletion(NamedTuple):
    """Result of :func:`parse_completion` (S5.3)."""

    kp: float  # proportional gain [-]; nan when not parsed
    ki: float  # integral gain [1/s]; nan when not parsed
    kd: float  # derivative gain [s]; nan when not parsed
    parsed: bool  # P(y): a finite (Kp, Ki, Kd) was extracted
    canonical: bool  # C(y): the stripped text matches a canonical format
    r_fmt: float  # format reward of S27
    n_chars: int  # N(y) = len(text.strip())


def _finite_triplet(values: tuple[str, str, str]) -> tuple[float, float, float] | None:
    try:
        out = tuple(float(v) for v in values)
    except (OverflowError, ValueError):
        return None
    if all(math.isfinite(v) for v in out):
        return out  # type: ignore[return-value]
    return None


def _labelled(text: str) -> tuple[str, str, str] | None:
    found = []
    for pattern in _LABELS.values():
        m = pattern.search(text)
        if m is None:
            return None
        found.append(m.group("num"))
    return found[0], found[1], found[2]


def _fallback(text: str) -> tuple[str, str, str] | None:
    if len(text) > FALLBACK_MAX_CHARS:
        return None
    numbers = _NUMBER.findall(text)
    if 3 <= len(numbers) <= 5:
        return numbers[0], numbers[1], numbers[2]
    return None


def is_canonical(text: str) -> bool:
    """C(y) of S5.3: the whole stripped text matches a canonical format."""
    stripped = text.strip()
    return bool(_CANONICAL_A.fullmatch(stripped) or _CANONICAL_B.fullmatch(stripped))


def parse_completion(text: str, truncated: bool = False) -> ParsedCompletion:
    """Extracts (Kp, Ki, Kd) from a completion and scores its format (S5.3, S27).

    Args:
      text: the raw completion.
      truncated: L(y), the completion hit the token limit without an end of
        sequence. It zeroes R_fmt but the gains are still returned, so the
        controller remains eligible for simulation.

    Returns:
      A :class:`ParsedCompletion`.
    """
    if not isinstance(text, str):
        raise TypeError(f"text must be a str, got {type(text).__name__}: {text!r}")
    stripped = text.strip()
    n_chars = len(stripped)
    canonical = is_canonical(stripped)

    raw = _labelled(stripped)
    if raw is None:
        raw = _fallback(stripped)
    gains = _finite_triplet(raw) if raw is not None else None
    parsed = gains is not None
    kp, ki, kd = gains if gains is not None else (math.nan, math.nan, math.nan)

    if truncated or not parsed:
        r_fmt = 0.0
    elif canonical:
        r_fmt = 1.0
    elif n_chars <= FALLBACK_MAX_CHARS:
        r_fmt = 0.7
    else:
        r_fmt = 0.4
    return ParsedCompletion(kp, ki, kd, parsed, canonical, r_fmt, n_chars)


def format_gains(kp: float, ki: float, kd: float) -> str:
    """The canonical reply ``P:<Kp>; I:<Ki>; D:<Kd>`` with 6 significant digits.

    The text parses back as canonical, to the gains rounded by ``{:.6g}``.
    """
    values = []
    for name, v in (("kp", kp), ("ki", ki), ("kd", kd)):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a finite number, got {v!r}") from None
        if not math.isfinite(f):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
        values.append(f)
    return "P:{:.6g}; I:{:.6g}; D:{:.6g}".format(*values)
