r"""The physics-informed reward of S5 (eq. 3-5, S12-S32), vectorized and pure.

Every component function is written with ``jax.numpy`` on arrays of one common
shape (NumPy inputs are accepted), so it can run eagerly or inside a jitted
evaluation; :func:`score` assembles them and is jitted. The GRPO helper
:func:`group_advantages` is NumPy.

Gate (S12), in the order of the hard-fail codes (the first failing test wins)::

    code 0  ""                          safe
    code 1  "parse_error"               no finite (Kp, Ki, Kd) could be parsed
    code 2  "invalid_sign"              not (Kp > 0, Ki >= 0, Kd >= 0, all finite)
    code 3  "divergent"                 the trajectory is non-finite or left |y| <= 3
    code 4  "routh_unstable"            Padé/Routh-Hurwitz unsafe (S16-S19)
    code 5  "nonpositive_phase_margin"  an exact-delay PM exists and is <= 0 (S20)

    R = -1                      unsafe (code > 0)
    R = -1/2 + (Q + 1)/4        safe, not successful      (in [-0.5, 0])
    R = +1/2 + (Q + 1)/4        safe and successful       (in [0.5, 1])

    Q = clip(0.35 R_stab + 0.35 R_perf + 0.15 R_iae + 0.10 R_gain + 0.05 R_fmt, -1, 1)

Success S = finite ∧ settled ∧ overshoot < 15 % ∧ sse < 1 % (strict, thresholds from
:class:`jaxsim.config.Criteria`). ``success`` is reported as this property of the
response alone; the reward uses it only on safe lanes.

Unsafe lanes still report every component that can be computed from their inputs
(R_stab is -1 for codes 4 and 5), and ``q`` is S13 applied to those components: it
is a diagnostic that does not enter R, and it is NaN when a component is NaN (an
unparsed candidate has NaN gains, so R_gain and Q are NaN; a divergent one may have
NaN metrics). NaN metrics propagate to their component instead of falling into a
branch of the piecewise maps.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxsim.config import DEFAULT_CRITERIA, Criteria

__all__ = [
    "FAILURE_REASONS",
    "GAIN_EPS",
    "WEIGHTS",
    "RewardBreakdown",
    "RewardInputs",
    "gated_reward",
    "group_advantages",
    "quality",
    "r_gain",
    "r_iae",
    "r_perf",
    "r_stab",
    "score",
    "settling_reference",
]

FAILURE_REASONS = (
    "",
    "parse_error",
    "invalid_sign",
    "divergent",
    "routh_unstable",
    "nonpositive_phase_margin",
)
"""Failure reason per ``failure_code`` (index)."""

WEIGHTS = {"stab": 0.35, "perf": 0.35, "iae": 0.15, "gain": 0.10, "fmt": 0.05}
"""Quality-score weights of S13 (they sum to one)."""

GAIN_EPS = 1e-12  # ε of S32
_IAE_FLOOR = 1e-8  # max(|IAE_prev|, 1e-8) of S28
_GAIN_FLOOR = 0.01  # lower bound of each dimensionless reference, S30
_GAIN_LIMITS = (4.0, 4.0, 6.0)  # l_p, l_i, l_d multiples of the reference, S31
_LN_005 = math.log(0.05)


class RewardInputs(NamedTuple):
    """Per-candidate inputs of :func:`score`; all fields share one shape."""

    parsed: Bool[Array, "*b"]  # a finite (Kp, Ki, Kd) was parsed (S5.3)
    r_fmt: Float[Array, "*b"]  # format reward of S27
    kp: Float[Array, "*b"]  # proportional gain [-]
    ki: Float[Array, "*b"]  # integral gain [1/s]
    kd: Float[Array, "*b"]  # derivative gain [s]
    k: Float[Array, "*b"]  # process gain K [-]
    tc: Float[Array, "*b"]  # characteristic time Tc [s]: T or tau1 + tau2
    theta: Float[Array, "*b"]  # dead time [s]
    finite: Bool[Array, "*b"]  # trajectory finite and within |y| <= y_bound
    settled: Bool[Array, "*b"]  # stays in the 5 % band to the end (S1)
    overshoot_pct: Float[Array, "*b"]  # M_p [%]
    sse_pct: Float[Array, "*b"]  # e_ss [%], tail mean of S1
    settling_time: Float[Array, "*b"]  # T_s [s]; nan when unsettled
    iae: Float[Array, "*b"]  # IAE of the candidate (S1)
    prev_iae: Float[Array, "*b"]  # IAE of the previous controller; nan: none
    routh_stable: Bool[Array, "*b"]  # Padé/Routh-Hurwitz verdict (S16-S19)
    phase_margin_deg: Float[Array, "*b"]  # exact-delay PM [deg]; nan: no crossover
    kp_ref: Float[Array, "*b"]  # balanced IMC Kp, rounded to 6 digits (S30)
    ki_ref: Float[Array, "*b"]  # balanced IMC Ki [1/s]
    kd_ref: Float[Array, "*b"]  # balanced IMC Kd [s]
    sim_time: Float[Array, "*b"]  # simulation horizon [s], T_s of an unsettled run


class RewardBreakdown(NamedTuple):
    """Output of :func:`score`; all fields share the input shape."""

    reward: Float[Array, "*b"]  # R of S12
    r_stab: Float[Array, "*b"]  # S21
    r_perf: Float[Array, "*b"]  # S26
    r_iae: Float[Array, "*b"]  # S28
    r_gain: Float[Array, "*b"]  # S32
    r_fmt: Float[Array, "*b"]  # S27 (echoed)
    q: Float[Array, "*b"]  # S13 (diagnostic on unsafe lanes, see module docs)
    safe: Bool[Array, "*b"]  # failure_code == 0
    success: Bool[Array, "*b"]  # S of S12 (response criteria only)
    failure_code: Int[Array, "*b"]  # index into FAILURE_REASONS


def _float(x):
    """``x`` as a floating array (integers become the default float dtype)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(float)


def _nan_guard(x, value):
    """``value`` where ``x`` is a number, NaN where ``x`` is NaN."""
    return jnp.where(jnp.isnan(x), jnp.nan, value)


def r_stab(routh_stable, pm_deg):
    """Graded stability reward R_stab of S21.

    ::

        -1                    Routh unsafe, or PM available and PM <= 0
         0                    Routh safe and no crossover (PM NaN)
         PM/60                0 < PM <= 30
         0.5 + (PM - 30)/30   30 < PM <= 45
         1                    PM > 45

    Args:
      routh_stable: bool, the Padé/Routh-Hurwitz verdict.
      pm_deg: exact-delay phase margin in degrees, NaN when there is no crossover.
    """
    pm = _float(pm_deg)
    graded = jnp.where(
        pm > 45.0, 1.0, jnp.where(pm > 30.0, 0.5 + (pm - 30.0) / 30.0, pm / 60.0)
    )
    available = ~jnp.isnan(pm)
    unsafe = ~jnp.asarray(routh_stable) | (available & (pm <= 0.0))
    return jnp.where(unsafe, -1.0, jnp.where(available, graded, 0.0))


def settling_reference(theta, tc):
    """Reference settling time of S22 in s.

    T_s,ref = θ - ln(0.05) λ_bal with λ_bal = 2 max(θ, 0.1 Tc), the balanced-IMC
    closed-loop time constant.
    """
    theta = _float(theta)
    lam = 2.0 * jnp.maximum(theta, 0.1 * _float(tc))
    return theta - _LN_005 * lam


def _r_os(mp):  # S23
    value = jnp.where(
        mp <= 5.0,
        1.0,
        jnp.where(
            mp <= 15.0,
            1.0 - (mp - 5.0) / 10.0,
            jnp.where(mp <= 30.0, -0.5 * (mp - 15.0) / 15.0, -0.5),
        ),
    )
    return _nan_guard(mp, value)


def _r_set(qs):  # S24
    value = jnp.where(
        qs <= 1.0, 1.0, jnp.where(qs <= 2.0, 1.0 - 1.3 * (qs - 1.0), -0.3)
    )
    return _nan_guard(qs, value)


def _r_ss(ess):  # S25
    value = jnp.where(
        ess <= 0.1,
        1.0,
        jnp.where(
            ess <= 1.0,
            1.0 - (ess - 0.1) / 0.9,
            jnp.where(ess <= 2.0, -0.5 * (ess - 1.0), -0.5),
        ),
    )
    return _nan_guard(ess, value)


def r_perf(overshoot_pct, settling_time, settled, sse_pct, ts_ref, sim_time):
    """Performance reward R_perf of S23-S26.

    R_perf = clip(5/12 r_os + 4/12 r_set + 3/12 r_ss, -1, 1) with q_s = T_s/T_s,ref.
    An unsettled response (or one without a finite settling time) enters with
    T_s = sim_time.

    Args:
      overshoot_pct: M_p [%]. settling_time: T_s [s] (NaN when unsettled).
      settled: bool. sse_pct: e_ss [%]. ts_ref: T_s,ref [s] (S22).
      sim_time: horizon [s].
    """
    ts = _float(settling_time)
    use_ts = jnp.asarray(settled) & jnp.isfinite(ts)
    qs = jnp.where(use_ts, ts, _float(sim_time)) / _float(ts_ref)
    total = (
        5.0 * _r_os(_float(overshoot_pct))
        + 4.0 * _r_set(qs)
        + 3.0 * _r_ss(_float(sse_pct))
    ) / 12.0
    return jnp.clip(total, -1.0, 1.0)


def r_iae(iae, prev_iae):
    """IAE-improvement reward of S28, 0 when there is no previous IAE (NaN).

    R_iae = tanh(2 ρ), ρ = (IAE_prev - IAE_new) / max(|IAE_prev|, 1e-8).
    """
    iae = _float(iae)
    prev = _float(prev_iae)
    rho = (prev - iae) / jnp.maximum(jnp.abs(prev), _IAE_FLOOR)
    return jnp.where(jnp.isnan(prev), 0.0, jnp.tanh(2.0 * rho))


def r_gain(k, tc, kp, ki, kd, kp_ref, ki_ref, kd_ref):
    """Dimensionless-gain regulariser R_gain of S29-S32, in [-1, 0].

    g_p = K Kp, g_i = K Ki Tc, g_d = K Kd / Tc; g_j,ref = max(0.01, g_j(ref));
    l = (4, 4, 6) g_ref; ξ_j = max(0, log((g_j + ε)/(l_j + ε))), ε = 1e-12;
    R_gain = -min(1, Σ ξ_j²). The references are the balanced IMC gains rounded
    to 6 significant digits (``tuning.imc_gains(..., round_sig=6)``). Negative
    gains give NaN (the log of a negative ratio); they are unsafe anyway.
    """
    k, tc = _float(k), _float(tc)

    def dimensionless(p, i, d):
        return k * _float(p), k * _float(i) * tc, k * _float(d) / tc

    total = 0.0
    for g, g_ref, mult in zip(
        dimensionless(kp, ki, kd), dimensionless(kp_ref, ki_ref, kd_ref), _GAIN_LIMITS
    ):
        limit = mult * jnp.maximum(_GAIN_FLOOR, g_ref)
        xi = jnp.maximum(0.0, jnp.log((g + GAIN_EPS) / (limit + GAIN_EPS)))
        total = total + xi**2
    return 0.0 - jnp.minimum(1.0, total)  # 0.0 - x: no negative zero


def quality(r_stab, r_perf, r_iae, r_gain, r_fmt):
    """Quality score Q of S13: clip of the weighted components to [-1, 1]."""
    q = (
        WEIGHTS["stab"] * _float(r_stab)
        + WEIGHTS["perf"] * _float(r_perf)
        + WEIGHTS["iae"] * _float(r_iae)
        + WEIGHTS["gain"] * _float(r_gain)
        + WEIGHTS["fmt"] * _float(r_fmt)
    )
    return jnp.clip(q, -1.0, 1.0)


def gated_reward(safe, success, q):
    """Gated reward R of S12: -1 unsafe; -1/2 + (Q+1)/4 safe; 1/2 + (Q+1)/4 success."""
    q = _float(q)
    branch = jnp.where(jnp.asarray(success), 0.5, -0.5) + (q + 1.0) / 4.0
    return jnp.where(jnp.asarray(safe), branch, -1.0)


@functools.partial(jax.jit, static_argnames=("criteria",))
def score(
    inputs: RewardInputs, criteria: Criteria = DEFAULT_CRITERIA
) -> RewardBreakdown:
    """Assembles the reward of S5 for a batch of candidates.

    Args:
      inputs: :class:`RewardInputs`; arrays of one shape.
      criteria: success thresholds (static; overshoot < 15 %, sse < 1 %).

    Returns:
      :class:`RewardBreakdown` with every component, the gate and the failure code.
    """
    x = inputs
    kp, ki, kd = _float(x.kp), _float(x.ki), _float(x.kd)
    parsed = jnp.asarray(x.parsed)
    finite = jnp.asarray(x.finite)
    routh = jnp.asarray(x.routh_stable)
    pm = _float(x.phase_margin_deg)

    sign_ok = (
        jnp.isfinite(kp)
        & jnp.isfinite(ki)
        & jnp.isfinite(kd)
        & (kp > 0)
        & (ki >= 0)
        & (kd >= 0)
    )
    pm_bad = ~jnp.isnan(pm) & (pm <= 0.0)
    code = jnp.select(
        [~parsed, ~sign_ok, ~finite, ~routh, pm_bad],
        [jnp.int32(c) for c in range(1, 6)],
        jnp.int32(0),
    )
    safe = code == 0
    success = (
        finite
        & jnp.asarray(x.settled)
        & (_float(x.overshoot_pct) < criteria.overshoot_pct)
        & (_float(x.sse_pct) < criteria.sse_pct)
    )

    rs = r_stab(routh, pm)
    ts_ref = settling_reference(x.theta, x.tc)
    rp = r_perf(
        x.overshoot_pct, x.settling_time, x.settled, x.sse_pct, ts_ref, x.sim_time
    )
    ri = r_iae(x.iae, x.prev_iae)
    rg = r_gain(x.k, x.tc, kp, ki, kd, x.kp_ref, x.ki_ref, x.kd_ref)
    rf = _float(x.r_fmt)
    q = quality(rs, rp, ri, rg, rf)
    reward = gated_reward(safe, success, q)
    shape = jnp.shape(reward)
    return RewardBreakdown(
        reward=reward,
        r_stab=jnp.broadcast_to(rs, shape),
        r_perf=jnp.broadcast_to(rp, shape),
        r_iae=jnp.broadcast_to(ri, shape),
        r_gain=jnp.broadcast_to(rg, shape),
        r_fmt=jnp.broadcast_to(rf, shape).astype(reward.dtype),
        q=q,
        safe=jnp.broadcast_to(safe, shape),
        success=jnp.broadcast_to(success, shape),
        failure_code=jnp.broadcast_to(code, shape),
    )


def group_advantages(rewards, group_size: int = 4) -> np.ndarray:
    """Group-relative advantages of S11 (NumPy).

    Consecutive blocks of ``group_size`` rewards form a group;
    A_i = (R_i - mean) / std with the population std, and A = 0 for every member of
    a group whose std <= 1e-6.

    Args:
      rewards: 1-D rewards, length a multiple of ``group_size``.
      group_size: G (4 in the paper).

    Returns:
      float64 array shaped like ``rewards``.
    """
    if not isinstance(group_size, (int, np.integer)) or group_size < 1:
        raise ValueError(f"group_size must be a positive integer, got {group_size!r}")
    r = np.asarray(rewards, dtype=np.float64)
    if r.ndim != 1:
        raise ValueError(f"rewards must be 1-D, got shape {r.shape}")
    if r.size % group_size:
        raise ValueError(
            f"len(rewards) = {r.size} is not a multiple of group_size = {group_size}"
        )
    if not np.all(np.isfinite(r)):
        bad = int(np.flatnonzero(~np.isfinite(r))[0])
        raise ValueError(
            f"rewards must be finite, got {float(r[bad])!r} at index {bad}"
        )
    g = r.reshape(-1, group_size)
    mean = g.mean(axis=1, keepdims=True)
    std = g.std(axis=1, keepdims=True)  # ddof=0: population std
    safe_std = np.where(std > 1e-6, std, 1.0)
    return np.where(std > 1e-6, (g - mean) / safe_std, 0.0).reshape(r.shape)
