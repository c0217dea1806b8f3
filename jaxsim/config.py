"""Static configuration: simulation settings, acceptance criteria, batching policy.

Everything here is a frozen, hashable dataclass. Anything that changes a compiled
shape (number of samples, buffer length, grid sizes) lives here and is passed to
jitted kernels as a static argument; everything that varies per candidate (gains,
time constants, dead time) travels as arrays.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Closed-loop simulation settings of S2 (defaults are the paper's).

    Attributes:
      sim_time: horizon in s (4000 s).
      n_samples: number of samples N including both end points (40,001),
        so dt = sim_time / (N - 1) = 0.1 s.
      setpoint: step setpoint r (1).
      y_bound: a lane is invalid once |y| exceeds this (3).
    """

    sim_time: float = 4000.0
    n_samples: int = 40001
    setpoint: float = 1.0
    y_bound: float = 3.0

    def __post_init__(self) -> None:
        if not self.sim_time > 0:
            raise ValueError(f"SimConfig.sim_time must be > 0, got {self.sim_time!r}")
        if self.n_samples < 2:
            raise ValueError(f"SimConfig.n_samples must be >= 2, got {self.n_samples!r}")
        if not self.y_bound > 0:
            raise ValueError(f"SimConfig.y_bound must be > 0, got {self.y_bound!r}")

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
