r"""Stability screening of S5.1: Padé/Routh-Hurwitz test and exact-delay margins.

Plants are ``(k, tau1, tau2, theta)`` lanes, G(s) = K e^{-θs} / ((τ1 s + 1)(τ2 s + 1)),
with an FOPDT plant written as ``tau1 = T, tau2 = 0``. The controller is the ideal
parallel PID C(s) = Kp + Ki/s + Kd s (S14). Every public function is jitted, takes
arrays of one common (broadcast) shape, works lane by lane and keeps the input
floating dtype. The positive-gain processes of the paper (K > 0) are assumed: the
phase of a negative K would need another 180 degrees.

Characteristic polynomial (S16-S18)
-----------------------------------
With the [1/1] Padé approximant e^{-θs} ≈ (1 - ds)/(1 + ds), d = θ/2, the
characteristic equation 1 + C(s) G(s) = 0 multiplied by s (1 + ds)(τ1 s + 1)(τ2 s + 1)
is

    Δ(s) = s (1 + ds)(τ1 s + 1)(τ2 s + 1) + K (1 - ds)(Kd s² + Kp s + Ki)

and, with b2 = τ1 τ2 and b1 = τ1 + τ2, its coefficients are

    a4 = b2 d
    a3 = b2 + b1 d - K d Kd
    a2 = b1 + d + K (Kd - d Kp)
    a1 = 1 + K (Kp - d Ki)
    a0 = K Ki.

This is S18; for FOPDT (b2 = 0, b1 = T) a4 vanishes identically and a3..a0 are S17,
the cubic. For θ = 0 (d = 0) the same formulas are the exact no-delay polynomial.
Because Δ(s) = s Δ_PD(s) + K Ki (1 - ds), the P/PD polynomial without the controller
integrator is Δ_PD(s) = Σ_i a_{i+1} s^i evaluated with Ki = 0: when Ki is
numerically zero the coefficients are shifted down by one instead of keeping an
artificial root at s = 0.

The *actual degree* is structural, not read off the coefficient values:

    n = [Ki ≠ 0] + [θ > 0] + [τ1 > 0] + [τ2 > 0]      (at most 4)

so a coefficient a_n that cancels (e.g. FOPDT with K Kd = T, where a3 = d (T - K Kd))
is a *near-zero leading coefficient* and the lane is unsafe, as S19 requires, rather
than a silent drop to a lower degree.

Routh array and tolerances
--------------------------
Before the array is built the polynomial is made dimensionless with z = s Tc,
Tc = τ1 + τ2 (coefficient i divided by Tc^i), then divided by its largest absolute
coefficient, so the entries are O(1) whatever the time scale. The array of the
degree-n polynomial is built in a fixed 5-row table (rows above n are ignored).
A lane is Routh stable only when every first-column entry r_0..r_n is finite and
strictly positive beyond round-off. "Zero" is decided relative to the size of the
terms that produced the entry (a cancellation test): an entry x computed as
(p q - r t)/p, or a coefficient computed as a sum of terms, counts as zero when
|x| <= ``ROUTH_RTOL`` × (sum of the absolute values of its terms), with
``ROUTH_RTOL = 1000 eps`` of the dtype (2.2e-13 in float64, 1.2e-4 in float32).
This makes the exactly marginal cases (the ultimate gain, a vanishing leading
coefficient) unsafe while a stable lane keeps its verdict. The first-column test
covers every unsafe condition of S19: a non-positive or near-zero leading
coefficient is r_0, a zero entry or an all-zero row shows up as a zero r_k, and a
sign change as a negative r_k. Non-finite inputs give non-finite entries and so
False; so do plants outside the domain (τ1 <= 0, τ2 < 0, θ < 0).

Ki is "numerically zero" when the dimensionless integral gain |K Ki Tc| (S29's g_i)
is at most ``ki_zero_tol`` (default 1e-12).

Exact-delay margins (S20)
-------------------------
L(jω) = C(jω) G0(jω) e^{-jωθ} with phase

    ∠L = atan2(Kd ω - Ki/ω, Kp) - atan(τ1 ω) - atan(τ2 ω) - ωθ,

used as this continuous (unwrapped) sum, so PM = 180° + ∠L(ω_c) is not wrapped into
[-180°, 180°) as python-control and MATLAB report it; for the margins that decide
safety (0° < PM < 180°) the two agree. The rational part is evaluated with a single
atan2 of the product (Kp + j(Kd ω - Ki/ω)) (1 - jτ1ω)(1 - jτ2ω), mapped back to its
range (-3π/2, π/2); that equals the sum above whenever Kp > 0, which the sign rule
of the reward requires before a margin matters (for Kp <= 0 the branch may differ
by 2π). The grid is log-spaced from 1e-5/Tc to 1e5/Tc. On the grid, where the angle
only decides which cells hold a phase crossover, it is computed by
:func:`vector_atan2` (within 3 ulp of the C library's, measured over 4 million random
pairs); XLA:CPU lowers a float64 ``atan2`` to one scalar C-library call per element,
which made the grid's 2,048 angles per lane most of the margins' cost. The bisection
and every reported value use ``jnp.arctan2``.

Number of crossovers. With x = ω² and the dimensionless gains g_p = K Kp,
g_i = K Ki Tc, g_d = K Kd / Tc (and z = ω Tc, X = z²),

    |L|² = 1  ⇔  g_p² X + (g_d X - g_i)² - X (1 + τ̃1² X)(1 + τ̃2² X) = 0,   τ̃ = τ/Tc,

a polynomial of degree 3 in X (degree 2 for FOPDT). So there are at most three
unity-gain crossovers, and the grid shows at most three sign changes of log|L|:
``MAX_GAIN_CROSSOVERS = 3`` brackets per lane lose nothing. For the phase crossover,
dφ/dz = 0 clears to a polynomial of degree 4 in X, so the phase has at most five
monotone pieces and crosses -180° at most five times: ``MAX_PHASE_CROSSOVERS = 5``.
Each bracket is refined by bisection in log ω (on log|L| for a gain crossover, on
∠L + π for a phase crossover); 64 steps shrink a grid cell of ratio 10^(10/2047)
far below the float64 resolution.

Reported values (``Margins``): the minimum PM over the crossovers and its ω_c; the
delay margin is the minimum over crossovers of PM_k [rad] / ω_k (the extra delay
that first brings a crossover to -180°; it is PM/ω_c at the minimum-PM crossover
when there is one crossover, as MATLAB's ``allmargin`` lists it). The gain margin is
1/|L| at the crossings of ∠L through -180° on the principal branch (the unwrapped
phase equal to -π, not -π - 2πk), minimum over those crossings; it is +inf when the
phase never reaches -180° on the grid (MATLAB's convention), with
``phase_crossover_rad_s`` NaN. Without a unity-gain crossover PM, ω_c and the delay
margin are NaN and ``has_crossover`` is False.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

__all__ = [
    "MAX_GAIN_CROSSOVERS",
    "MAX_PHASE_CROSSOVERS",
    "Margins",
    "characteristic_polynomial",
    "margins",
    "routh_hurwitz_stable",
    "vector_atan2",
]

MAX_GAIN_CROSSOVERS = 3
MAX_PHASE_CROSSOVERS = 5
ROUTH_RTOL_EPS = 1000.0  # ROUTH_RTOL = 1000 eps(dtype)
DEFAULT_KI_ZERO_TOL = 1e-12
_BLOCK = 32  # grid cells per block when locating sign changes

# vector_atan2: atan t = t (1 + h(t²)) for |t| <= tan(π/8), h as a Chebyshev series
# in u = 2 t²/tan²(π/8) - 1. Its coefficients decay about 25-fold per term (atan's
# branch points t = ±i lie at u ≈ -12.7); 14 terms reach the float64 resolution.
# They are fitted here against NumPy's arctan at Chebyshev nodes.
_TAN_PI_8 = math.tan(math.pi / 8)
_ATAN_S_MAX = _TAN_PI_8**2


def _atan_series(n_terms: int = 14, n_nodes: int = 256) -> tuple[float, ...]:
    u = np.cos(np.pi * (np.arange(n_nodes) + 0.5) / n_nodes)
    t = np.sqrt((u + 1.0) * _ATAN_S_MAX / 2.0)
    coeffs = np.polynomial.chebyshev.chebfit(u, np.arctan(t) / t - 1.0, n_terms - 1)
    return tuple(float(c) for c in coeffs)


_ATAN_SERIES = _atan_series()


def vector_atan2(y, x):
    """atan2(y, x) from elementwise arithmetic only (so XLA vectorises it).

    Octant reduction to t = min/max of |x|, |y| in [0, 1], then to |t| <= tan(π/8)
    by atan t = π/4 + atan((t - 1)/(t + 1)), a Chebyshev series there, and the
    quadrant from the signs (signed zeros, infinities and NaN as the C library
    treats them). Within 3 ulp of ``np.arctan2`` in float64 (tested).
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    swap = ay > ax
    num = jnp.where(swap, ax, ay)
    den = jnp.where(swap, ay, ax)
    # den == 0 only when both are zero (or num is NaN): t = num keeps 0 or NaN.
    t = jnp.where(den == 0, num, num / jnp.where(den == 0, 1.0, den))
    t = jnp.where(jnp.isinf(ax) & jnp.isinf(ay), 1.0, t)
    upper = t > _TAN_PI_8
    t = jnp.where(upper, (t - 1.0) / (t + 1.0), t)
    u = (t * t) * (2.0 / _ATAN_S_MAX) - 1.0
    b1 = b2 = jnp.zeros_like(u)
    for c in _ATAN_SERIES[:0:-1]:  # Clenshaw
        b1, b2 = 2.0 * u * b1 - b2 + c, b1
    a = t + t * (u * b1 - b2 + _ATAN_SERIES[0])
    a = jnp.where(upper, math.pi / 4 + a, a)
    a = jnp.where(swap, math.pi / 2 - a, a)
    a = jnp.where(jnp.signbit(x), math.pi - a, a)
    return jnp.copysign(a, y)


class Margins(NamedTuple):
    """Exact-delay loop margins per lane (S20); shapes follow the inputs."""

    phase_margin_deg: Float[Array, "*batch"]  # deg; min over crossovers; nan: none
    crossover_rad_s: Float[Array, "*batch"]  # rad/s at the min-PM crossover; nan: none
    gain_margin: Float[Array, "*batch"]  # ratio (not dB) at -180°; inf: no crossing
    phase_crossover_rad_s: Float[Array, "*batch"]  # rad/s; nan: no -180° crossing
    delay_margin_s: Float[Array, "*batch"]  # s; min_k PM_k[rad]/ω_k; nan: none
    has_crossover: Bool[Array, "*batch"]  # a unity-gain crossover was found


def _float_dtype(*args):
    dtype = jnp.result_type(*args)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return dtype


def _lanes(fn, args):
    """Broadcasts the arguments, maps ``fn`` over the flattened lanes, reshapes."""
    dtype = _float_dtype(*args)
    arrays = jnp.broadcast_arrays(*(jnp.asarray(a, dtype) for a in args))
    shape = arrays[0].shape
    out = jax.vmap(fn)(*(a.reshape(-1) for a in arrays))
    return jax.tree_util.tree_map(lambda x: x.reshape(shape + x.shape[1:]), out)


# ------------------------------------------------------------------ Routh-Hurwitz


def _coefficients(k, tau1, tau2, theta, kp, ki, kd, ki_zero_tol):
    """Low-to-high coefficients, their term scales and the degree for one lane."""
    d = theta / 2
    b2 = tau1 * tau2
    b1 = tau1 + tau2
    integrator = jnp.abs(k * ki * b1) > ki_zero_tol
    kie = jnp.where(integrator, ki, 0.0)
    terms = [
        [k * kie],  # a0
        [1.0 + 0 * k, k * kp, -k * d * kie],  # a1
        [b1, d, k * kd, -k * d * kp],  # a2
        [b2, b1 * d, -k * d * kd],  # a3
        [b2 * d],  # a4
    ]
    a = jnp.stack([functools.reduce(jnp.add, t) for t in terms])
    s = jnp.stack([functools.reduce(jnp.add, [jnp.abs(x) for x in t]) for t in terms])
    zero = jnp.zeros((1,), a.dtype)
    a = jnp.where(integrator, a, jnp.concatenate([a[1:], zero]))
    s = jnp.where(integrator, s, jnp.concatenate([s[1:], zero]))
    degree = sum(
        flag.astype(jnp.int32) for flag in (integrator, theta > 0, tau1 > 0, tau2 > 0)
    )
    return a, s, degree


def _routh_lane(k, tau1, tau2, theta, kp, ki, kd, ki_zero_tol):
    a, s, n = _coefficients(k, tau1, tau2, theta, kp, ki, kd, ki_zero_tol)
    rtol = ROUTH_RTOL_EPS * jnp.finfo(a.dtype).eps
    tc = tau1 + tau2
    # z = s Tc: coefficient i scales by Tc^-i; then normalise by the largest one.
    tc_safe = jnp.where(tc > 0, tc, 1.0)
    scale = tc_safe ** -jnp.arange(5, dtype=a.dtype)
    a, s = a * scale, s * scale
    norm = jnp.max(jnp.abs(a))
    norm = jnp.where((norm > 0) & jnp.isfinite(norm), norm, 1.0)
    a, s = a / norm, s / norm
    # High-to-low, left aligned at the actual degree: hl[j] = a[n - j].
    j = jnp.arange(5, dtype=n.dtype)
    idx = jnp.clip(n - j, 0, 4)
    hl = jnp.where(j <= n, a[idx], 0.0)
    hs = jnp.where(j <= n, s[idx], 0.0)
    zero = jnp.zeros((), a.dtype)
    rows = [jnp.stack([hl[0], hl[2], hl[4]]), jnp.stack([hl[1], hl[3], zero])]
    srows = [jnp.stack([hs[0], hs[2], hs[4]]), jnp.stack([hs[1], hs[3], zero])]
    for _ in range(3):  # rows 2, 3, 4
        up, cur = rows[-2], rows[-1]
        sup, scur = srows[-2], srows[-1]
        p = cur[0]
        p_safe = jnp.where(p != 0, p, 1.0)
        nxt = p * jnp.append(up[1:], zero) - up[0] * jnp.append(cur[1:], zero)
        sc = jnp.abs(p) * jnp.append(jnp.abs(up[1:]), zero) + jnp.abs(
            up[0]
        ) * jnp.append(jnp.abs(cur[1:]), zero)
        rows.append(nxt / p_safe)
        srows.append(sc / jnp.abs(p_safe))
        del sup, scur
    table = jnp.stack(rows)  # (5, 3)
    tscale = jnp.stack(srows)
    used = jnp.arange(5, dtype=n.dtype) <= n
    first = table[:, 0]
    positive = first > rtol * tscale[:, 0]
    finite = jnp.all(jnp.isfinite(table), axis=1)
    ok = jnp.where(used, positive & finite, True)
    lane = jnp.stack([k, tau1, tau2, theta, kp, ki, kd])
    domain = (tau1 > 0) & (tau2 >= 0) & (theta >= 0) & jnp.all(jnp.isfinite(lane))
    return jnp.all(ok) & domain


@functools.partial(jax.jit, static_argnames=("ki_zero_tol",))
def routh_hurwitz_stable(
    k, tau1, tau2, theta, kp, ki, kd, *, ki_zero_tol: float = DEFAULT_KI_ZERO_TOL
) -> Bool[Array, "*batch"]:
    """Routh-Hurwitz verdict on the [1/1] Padé characteristic polynomial (S16-S19).

    Args:
      k: process gain K [-]. tau1, tau2: lags [s] (tau2 = 0 for FOPDT, tau1 = T).
      theta: dead time [s]. kp [-], ki [1/s], kd [s]: ideal parallel PID gains.
      ki_zero_tol: |K Ki Tc| at or below which the integrator is removed (P/PD).

    Returns:
      bool per lane: True only when the Routh array at the actual degree has a
      strictly positive, finite first column (module docstring).
    """
    fn = functools.partial(_routh_lane, ki_zero_tol=ki_zero_tol)
    return _lanes(fn, (k, tau1, tau2, theta, kp, ki, kd))


@functools.partial(jax.jit, static_argnames=("ki_zero_tol",))
def characteristic_polynomial(
    k, tau1, tau2, theta, kp, ki, kd, *, ki_zero_tol: float = DEFAULT_KI_ZERO_TOL
) -> tuple[Float[Array, "*batch 5"], Array]:
    """Padé characteristic coefficients (low to high, s^0..s^4) and actual degree.

    With the P/PD reduction applied when Ki is numerically zero. For inspection and
    tests; :func:`routh_hurwitz_stable` uses the same construction.
    """

    def fn(*lane):
        a, _, n = _coefficients(*lane, ki_zero_tol)
        return a, n

    return _lanes(fn, (k, tau1, tau2, theta, kp, ki, kd))


# ------------------------------------------------------------------ margins


def _margins_lane(k, tau1, tau2, theta, kp, ki, kd, n_grid, n_bisect, grid_atan2=vector_atan2):
    dtype = k.dtype
    tc = tau1 + tau2
    t1, t2, rho = tau1 / tc, tau2 / tc, theta / tc  # dimensionless, z = ω Tc
    gp, gi, gd = k * kp, k * ki * tc, k * kd / tc
    pi = jnp.asarray(jnp.pi, dtype)

    def log_mag2(z):  # log |L|², z > 0
        num = gp**2 * z**2 + (gd * z**2 - gi) ** 2
        return (
            jnp.log(num)
            - 2 * jnp.log(z)
            - jnp.log1p((t1 * z) ** 2)
            - jnp.log1p((t2 * z) ** 2)
        )

    def phase(z, atan2=jnp.arctan2):  # unwrapped ∠L in rad, one atan2 per point (see below)
        # (gp + j(gd z - gi/z)) (1 + j τ̃1 z)^* (1 + j τ̃2 z)^*: its angle is the
        # rational part of ∠L modulo 2π. For Kp > 0 that part lies in (-3π/2, π/2),
        # so an atan2 value above π/2 stands for itself minus 2π.
        y = gd * z - gi / z
        re_p = 1.0 - t1 * t2 * z * z
        im_p = -(t1 + t2) * z
        r = atan2(gp * im_p + y * re_p, gp * re_p - y * im_p)
        return jnp.where(r > 0.5 * pi, r - 2.0 * pi, r) - z * rho

    lz = jnp.linspace(-5.0, 5.0, n_grid, dtype=dtype) * jnp.log(
        jnp.asarray(10.0, dtype)
    )
    z = jnp.exp(lz)
    zz = z * z
    # |L|² - 1 times z² (1 + τ̃1² z²)(1 + τ̃2² z²): a polynomial, sign only.
    excess = gp**2 * zz + (gd * zz - gi) ** 2 - zz * (1 + t1**2 * zz) * (1 + t2**2 * zz)
    above = excess > 0
    behind = phase(z, grid_atan2) + pi > 0  # brackets only (module docstring)

    def brackets(flag, count):
        # The first `count` sign changes in two levels: counts per block of
        # _BLOCK cells (one pass over the grid), then the rank inside the chosen
        # block. Repeated argmax passes or a full-length cumsum cost several
        # times more on CPU.
        change = flag[1:] != flag[:-1]
        n_cells = change.shape[0]
        n_blocks = -(-n_cells // _BLOCK)
        padded = jnp.concatenate([change, jnp.zeros(n_blocks * _BLOCK - n_cells, bool)])
        blocks = padded.reshape(n_blocks, _BLOCK)
        per_block = jnp.sum(blocks, axis=1, dtype=jnp.int32)
        before = jnp.cumsum(per_block) - per_block  # changes before each block
        total = jnp.sum(per_block)
        rank = jnp.arange(count, dtype=jnp.int32)
        # block holding change number `rank` (0-based): last block with before <= rank
        block = jnp.sum(before[None, :] <= rank[:, None], axis=1) - 1
        block = jnp.clip(block, 0, n_blocks - 1)
        cells = blocks[block]  # (count, _BLOCK)
        inner = jnp.cumsum(cells, axis=1, dtype=jnp.int32)
        target = (rank - before[block] + 1)[:, None]
        offset = jnp.argmax(cells & (inner == target), axis=1)
        idx = jnp.clip(block * _BLOCK + offset, 0, n_cells - 1)
        return idx, rank < total

    def bisect(fn, idx):
        lo, hi = lz[idx], lz[idx + 1]
        f_lo = fn(jnp.exp(lo)) > 0

        def body(_, bounds):
            lo, hi = bounds
            mid = 0.5 * (lo + hi)
            same = (fn(jnp.exp(mid)) > 0) == f_lo
            return jnp.where(same, mid, lo), jnp.where(same, hi, mid)

        lo, hi = jax.lax.fori_loop(0, n_bisect, body, (lo, hi))
        return jnp.exp(0.5 * (lo + hi))

    nan = jnp.asarray(jnp.nan, dtype)
    inf = jnp.asarray(jnp.inf, dtype)

    gidx, gvalid = brackets(above, MAX_GAIN_CROSSOVERS)
    zc = bisect(log_mag2, gidx)
    pm = 180.0 + jnp.rad2deg(phase(zc))
    pm_k = jnp.where(gvalid, pm, inf)
    best = jnp.argmin(pm_k)
    has = jnp.any(gvalid)
    wc_k = zc / tc
    dm_k = jnp.where(gvalid, jnp.deg2rad(pm) / wc_k, inf)
    pm_min = jnp.where(has, pm_k[best], nan)
    wc = jnp.where(has, wc_k[best], nan)
    dm = jnp.where(has, jnp.min(dm_k), nan)

    pidx, pvalid = brackets(behind, MAX_PHASE_CROSSOVERS)
    zp = bisect(lambda z: phase(z) + pi, pidx)
    gm_k = jnp.where(pvalid, jnp.exp(-0.5 * log_mag2(zp)), inf)
    pbest = jnp.argmin(gm_k)
    hasp = jnp.any(pvalid)
    gm = jnp.where(hasp, gm_k[pbest], inf)
    wpc = jnp.where(hasp, zp[pbest] / tc, nan)
    return Margins(pm_min, wc, gm, wpc, dm, has)


@functools.partial(jax.jit, static_argnames=("n_grid", "n_bisect"))
def margins(
    k, tau1, tau2, theta, kp, ki, kd, *, n_grid: int = 2048, n_bisect: int = 64
) -> Margins:
    """Exact-delay phase, gain and delay margins of the PID loop (S20).

    Args:
      k: process gain K [-], > 0. tau1, tau2: lags [s] (tau2 = 0 for FOPDT).
      theta: dead time [s]. kp [-], ki [1/s], kd [s]: ideal parallel PID gains.
      n_grid: points of the log-spaced ω grid from 1e-5/Tc to 1e5/Tc.
      n_bisect: bisection steps per crossover bracket.

    Returns:
      :class:`Margins`, each field shaped like the broadcast inputs.
    """
    if n_grid < 2:
        raise ValueError(f"n_grid must be >= 2, got {n_grid!r}")
    if n_bisect < 0:
        raise ValueError(f"n_bisect must be >= 0, got {n_bisect!r}")
    fn = functools.partial(_margins_lane, n_grid=n_grid, n_bisect=n_bisect)
    return _lanes(fn, (k, tau1, tau2, theta, kp, ki, kd))
