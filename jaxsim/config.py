"""Static configuration: simulation settings, acceptance criteria, batching policy.

Everything here is a frozen, hashable dataclass. Anything that changes a compiled
shape (number of samples, buffer length, grid sizes) lives here and is passed to
jitted kernels as a static argument; everything that varies per candidate (gains,
time constants, dead time) travels as arrays.
"""

from __future__ import annotations

import dataclasses
import math

ANTI_WINDUP = ("clamp", "none")


@dataclasses.dataclass(frozen=True)
class Actuator:
    """Actuator limits: the plant (and the delay line) receive clip(u, u_min, u_max).

    The recorded control u and its RMS are the actuator's output. ``anti_windup``:
    "clamp" (conditional integration: the integral holds at a step where the
    unclipped control lies beyond a limit and the error drives it further out) or
    "none" (the integral winds up). ``relative``: the limits are in units of each
    lane's steady-state input r/K (u_max = 1.2: 20 % above what holds y at r), so
    one setting fits a batch of processes of any gain.
    """

    u_min: float = -math.inf
    u_max: float = math.inf
    anti_windup: str = "clamp"
    relative: bool = False

    def __post_init__(self) -> None:
        if math.isnan(self.u_min) or math.isnan(self.u_max) or not self.u_min < self.u_max:
            raise ValueError(f"Actuator needs u_min < u_max, got u_min={self.u_min!r}, "
                             f"u_max={self.u_max!r}")
        if self.anti_windup not in ANTI_WINDUP:
            raise ValueError(f"Actuator.anti_windup must be one of {ANTI_WINDUP}, "
                             f"got {self.anti_windup!r}")


@dataclasses.dataclass(frozen=True)
class LoadDisturbance:
    """A step load disturbance: ``size`` (in units of u, or with ``relative`` of each
    lane's steady-state input r/K) is added to the plant input of every Euler step
    that starts at or after ``time`` s (from t_{n-1} >= time on)."""

    time: float
    size: float
    relative: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time) and self.time >= 0):
            raise ValueError(f"LoadDisturbance.time must be finite and >= 0, got {self.time!r}")
        if not math.isfinite(self.size):
            raise ValueError(f"LoadDisturbance.size must be finite, got {self.size!r}")


@dataclasses.dataclass(frozen=True)
class MeasurementNoise:
    """White Gaussian noise on the output the controller measures: y_m[n] = y[n] + std w[n].

    The metrics are those of the process output y (the noise-free response). w[n] of
    lane i is a function of (seed, i, n) only (see ``jaxsim.kernel.noise_samples``),
    so a row's noise does not depend on how lanes are blocked or padded.
    """

    std: float
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.std) and self.std >= 0):
            raise ValueError(f"MeasurementNoise.std must be finite and >= 0, got {self.std!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**32):
            raise ValueError(f"MeasurementNoise.seed must be an integer in [0, 2**32), "
                             f"got {self.seed!r}")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Closed-loop simulation settings of S2 (defaults are the paper's).

    Attributes:
      sim_time: horizon in s (4000 s).
      n_samples: number of samples N including both end points (40,001),
        so dt = sim_time / (N - 1) = 0.1 s.
      setpoint: step setpoint r (1).
      y_bound: a lane is invalid once |y| exceeds this (3).
      actuator, load, noise: beyond the paper (None, the default, is the paper's
        loop): actuator limits with anti-windup (:class:`Actuator`), a step load
        disturbance (:class:`LoadDisturbance`) and measurement noise
        (:class:`MeasurementNoise`). They change the loop, not the S1 definitions.
    """

    sim_time: float = 4000.0
    n_samples: int = 40001
    setpoint: float = 1.0
    y_bound: float = 3.0
    actuator: Actuator | None = None
    load: LoadDisturbance | None = None
    noise: MeasurementNoise | None = None

    def __post_init__(self) -> None:
        if not self.sim_time > 0:
            raise ValueError(f"SimConfig.sim_time must be > 0, got {self.sim_time!r}")
        if self.n_samples < 2:
            raise ValueError(f"SimConfig.n_samples must be >= 2, got {self.n_samples!r}")
        if not self.y_bound > 0:
            raise ValueError(f"SimConfig.y_bound must be > 0, got {self.y_bound!r}")
        if not (math.isfinite(self.setpoint) and self.setpoint > 0):
            # S1's overshoot (from the largest sample), t63 (y >= 0.632 r) and e_ss
            # (relative to r) are defined for a positive step.
            raise ValueError(f"SimConfig.setpoint must be finite and > 0 (the S1 metrics assume "
                             f"a positive step), got {self.setpoint!r}")
        for name, kind in (("actuator", Actuator), ("load", LoadDisturbance),
                           ("noise", MeasurementNoise)):
            value = getattr(self, name)
            if value is not None and not isinstance(value, kind):
                raise TypeError(f"SimConfig.{name} must be a {kind.__name__} or None, "
                                f"got {value!r}")

    @property
    def dt(self) -> float:
        """Sampling interval in s."""
        return self.sim_time / (self.n_samples - 1)

    @property
    def setpoint_scale(self) -> float:
        """s_r = max(|r|, 1e-12) of S1."""
        return max(abs(self.setpoint), 1e-12)


@dataclasses.dataclass(frozen=True)
class Criteria:
    """Acceptance criteria of section 2.2.1 and the S1 feature settings.

    A response is accepted when it is finite, settled, overshoot < overshoot_pct
    and steady-state error < sse_pct (both strict).
    """

    overshoot_pct: float = 15.0
    sse_pct: float = 1.0
    band: float = 0.05  # settling band and significant-crossing band, fraction of s_r
    tail_samples: int = 100  # steady-state error uses the mean of the last min(100, N)
    peak_prominence: float = 0.01  # fraction of s_r, as scipy.signal.find_peaks defines it
    t63_level: float = 0.632


DEFAULT_SIM = SimConfig()
DEFAULT_CRITERIA = Criteria()
