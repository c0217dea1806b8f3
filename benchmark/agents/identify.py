"""The model-free engineer baseline: identify a model from the observed loop, retune by IMC.

It sees only what the LLM sees plus the recorded signals of the loop it is tuning:
the output y(t) and controller output u(t) of every controller it has applied
(the plant experiment), the known gains and the observed dead time. It never reads
the case's process parameters.

Identification. With the dead time known, the process input is the delayed
controller output u_d(t) = u(t - theta) (linear interpolation, zero before the
first sample, as in S2). The fit's forward model is the simulator's own Euler
discretisation (S8) written as IIR filters:

    FOPDT: x[n+1] = x[n] + (dt/T)(K u_d[n] - x[n])
    SOPDT: x1[n+1] = x1[n] + (dt/tau1)(K u_d[n] - x1[n]),
           x2[n+1] = x2[n] + (dt/tau2)(x1[n+1] - x2[n]),   y = x

so one candidate costs one or two `scipy.signal.lfilter` passes. The output is
linear in K, so K is eliminated in closed form (variable projection) and the search
runs over the time constants only: a log grid (all candidates of a case at once),
then `scipy.optimize.least_squares` on log time constants from the best grid point.
Every observed response (all controllers applied so far) enters the residual.

Retuning. Balanced IMC (S9) of the fitted model in the first round; when the
validated gains still fail, the closed-loop time constant multiplier is raised
(overshoot, oscillation, divergence) or lowered (slow, persistent error) and the
model is refitted on all responses. `method="simc"` uses SIMC instead.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np
import scipy.optimize
import scipy.signal

import jaxsim
from benchmark.agents.base import Agent, Reply, TurnRequest
from benchmark.prompts import Observation, canonical_reply
from jaxsim.config import SimConfig


@dataclasses.dataclass(frozen=True)
class Experiment:
    """One recorded closed-loop response: time [N] s, u [N], y [N]."""

    time: np.ndarray
    u: np.ndarray
    y: np.ndarray


@dataclasses.dataclass(frozen=True)
class FitResult:
    """A fitted model: system, K, T (FOPDT) or tau1, tau2 (SOPDT), relative RMS residual."""

    system: str
    k: float
    t: float
    tau1: float
    tau2: float
    rel_rms: float


def _delayed(exp: Experiment, theta: float) -> np.ndarray:
    return np.interp(exp.time - theta, exp.time, exp.u, left=0.0)


def _unit_response(system: str, ud: np.ndarray, dt: float, taus: np.ndarray) -> np.ndarray:
    """Response of the Euler model with K = 1 to the delayed input, y[0] = 0.

    FOPDT: Y/U = a z^-1 / (1 - (1-a) z^-1), a = dt/T. SOPDT (S8, the second lag
    driven by the first lag's updated state): a1 a2 z^-1 / ((1-(1-a1) z^-1)(1-(1-a2) z^-1)).
    """
    if system == "fopdt":
        a = dt / taus[0]
        return scipy.signal.lfilter([0.0, a], [1.0, a - 1.0], ud)
    a1, a2 = dt / taus[0], dt / taus[1]
    den = np.convolve([1.0, a1 - 1.0], [1.0, a2 - 1.0])
    return scipy.signal.lfilter([0.0, a1 * a2], den, ud)


def _projected(system, uds, ys, dt, taus):
    """Best K for the time constants and the stacked residual."""
    zs = [_unit_response(system, ud, dt, taus) for ud in uds]
    z = np.concatenate(zs)
    y = np.concatenate(ys)
    zz = float(z @ z)
    k = float(z @ y) / zz if zz > 0 else 0.0
    return k, y - k * z


def fit_model(system: str, experiments: Sequence[Experiment], theta: float,
              tau_range: tuple[float, float] = (0.5, 5000.0), grid: int = 40) -> FitResult:
    """Least-squares FOPDT or SOPDT fit, dead time known (see module docstring).

    Args:
      system: "fopdt" or "sopdt".
      experiments: recorded responses of the same loop (different controllers).
      theta: the known dead time, s.
      tau_range: search range of each time constant, s.
      grid: grid points per time-constant axis.
    """
    if not experiments:
        raise ValueError("fit_model: experiments must not be empty")
    dt = float(experiments[0].time[1] - experiments[0].time[0])
    lo = max(tau_range[0], 1.01 * dt)  # Euler needs dt / tau < 1
    uds = [_delayed(e, theta) for e in experiments]
    ys = [np.asarray(e.y, np.float64) for e in experiments]
    scale = float(np.sqrt(np.mean(np.concatenate(ys) ** 2))) or 1.0

    def cost(log_taus):
        return _projected(system, uds, ys, dt, np.maximum(np.exp(log_taus), lo))[1]

    g = np.linspace(np.log(lo), np.log(tau_range[1]), grid)
    if system == "fopdt":
        cands = g[:, None]
    else:
        # SOPDT: the total lag from an FOPDT fit, then a grid over total and split.
        # The discrete transfer function of S8 is symmetric in the two lags, so only
        # the unordered pair is identifiable: search tau1 <= tau2.
        t_f = fit_model("fopdt", experiments, theta, tau_range, grid).t
        total = np.log(t_f) + np.log(np.geomspace(0.5, 2.0, 9))
        split = np.linspace(0.02, 0.5, 13)
        cands = np.array([
            [tt + np.log(sp), tt + np.log(1 - sp)] for tt in total for sp in split
            if np.exp(tt) * sp > lo
        ])  # fmt: skip
    costs = []
    for c in cands:
        r = cost(c)
        costs.append(float(r @ r))
    # Levenberg-Marquardt from the three best grid points (the SOPDT valley along
    # tau1 + tau2 = const is long and flat); the best end point wins.
    best_sol = None
    for j in np.argsort(costs)[: 1 if system == "fopdt" else 3]:
        sol = scipy.optimize.least_squares(cost, cands[j], method="lm", xtol=1e-10, ftol=1e-12,
                                           gtol=1e-12, max_nfev=100)
        if best_sol is None or sol.cost < best_sol.cost:
            best_sol = sol
    sol = best_sol
    taus = np.maximum(np.exp(sol.x), lo)
    k, res = _projected(system, uds, ys, dt, taus)
    rel = float(np.sqrt(np.mean(res**2))) / scale
    if system == "fopdt":
        return FitResult("fopdt", k, float(taus[0]), np.nan, np.nan, rel)
    t1, t2 = sorted(float(x) for x in taus)
    return FitResult("sopdt", k, np.nan, t1, t2, rel)


def imc_gains_m(fit: FitResult, theta: float, m: float) -> tuple[float, float, float]:
    """IMC PID (S9) with an arbitrary multiplier m: lambda = m max(theta, 0.1 Tc).

    The formulas are those of `jaxsim.imc_gains` (tests check both agree at the
    style multipliers); jaxsim only exposes the three named styles.
    """
    if fit.system == "fopdt":
        t = fit.t
        lam = m * max(theta, 0.1 * t)
        kc = (t + theta / 2) / (fit.k * (lam + theta / 2))
        return kc, kc / (t + theta / 2), kc * t * theta / (2 * t + theta)
    t1, t2 = fit.tau1, fit.tau2
    lam = m * max(theta, 0.1 * (t1 + t2))
    kc = (t1 + t2) / (fit.k * (lam + theta))
    return kc, kc / (t1 + t2), kc * t1 * t2 / (t1 + t2)


def _adjust(obs: Observation) -> float:
    """Multiplier change after a failed controller: >1 more robust, <1 faster."""
    if not obs.finite or obs.overshoot_pct >= 15.0 or obs.crossings >= 4:
        return 1.6
    if obs.sse_pct >= 1.0 or not obs.settled:
        return 1 / 1.5
    return 1.25


@dataclasses.dataclass
class _State:
    m: float
    experiments: dict = dataclasses.field(default_factory=dict)  # gains -> Experiment
    fit: FitResult | None = None


class IdentifyAgent(Agent):
    """Identify-then-retune baseline (see module docstring).

    Args:
      sim: the simulation settings of the loop (the plant experiment).
      method: "imc" (default) or "simc".
      model: "class" fits the process class the prompt names; "fopdt" forces FOPDT.
      noise: standard deviation of white measurement noise added to the recorded
        output (0: the clean simulated response), seeded per case for reproducibility.
      seed: base seed of the measurement noise.
    """

    name = "identify"
    batch_size = 50  # bounds the recorded signals held in memory

    def __init__(self, sim=None, method: str = "imc", model: str = "class", noise: float = 0.0,
                 seed: int = 0):
        if method not in ("imc", "simc"):
            raise ValueError(f"method must be 'imc' or 'simc', got {method!r}")
        if model not in ("class", "fopdt"):
            raise ValueError(f"model must be 'class' or 'fopdt', got {model!r}")
        if not noise >= 0:
            raise ValueError(f"noise must be >= 0, got {noise!r}")
        self.sim = sim if sim is not None else SimConfig()
        self.noise = float(noise)
        self.seed = int(seed)
        self.method = method
        self.model = model
        self._states: dict[str, _State] = {}

    def describe(self) -> dict:
        return {"name": self.name, "method": self.method, "model": self.model,
                "noise": self.noise, "seed": self.seed}

    def _record(self, reqs: Sequence[TurnRequest]) -> None:
        """Run the plant experiments not yet recorded (one batched simulation)."""
        todo = []
        for r in reqs:
            st = self._states[r.case.case_id]
            for kp, ki, kd, obs in r.history:
                key = (kp, ki, kd)
                if key not in st.experiments and obs.finite:
                    todo.append((r.case, key))
        if not todo:
            return
        cs = [c for c, _ in todo]
        g = np.array([key for _, key in todo], dtype=np.float64)
        tr = jaxsim.simulate_trajectories(
            np.array([c.system for c in cs]), np.array([c.k for c in cs]),
            np.array([c.t for c in cs]), np.array([c.tau1 for c in cs]),
            np.array([c.tau2 for c in cs]), np.array([c.theta for c in cs]),
            g[:, 0], g[:, 1], g[:, 2], config=self.sim,
        )  # fmt: skip
        time_ = np.asarray(tr.time, np.float64)
        for i, (c, key) in enumerate(todo):
            if bool(np.asarray(tr.finite)[i]):
                y = np.asarray(tr.y[i], np.float64)
                if self.noise > 0:
                    st = self._states[c.case_id]
                    rng = np.random.default_rng([self.seed, len(st.experiments), *c.case_id.encode()])
                    y = y + self.noise * rng.standard_normal(y.shape)
                exp = Experiment(time_, np.asarray(tr.u[i], np.float64), y)
                self._states[c.case_id].experiments[key] = exp

    def propose(self, requests: Sequence[TurnRequest]) -> list[Reply]:
        if all(r.round == 1 for r in requests):  # a new batch: forget finished cases
            self._states = {}
        for r in requests:
            if r.case.case_id not in self._states or r.round == 1:
                self._states[r.case.case_id] = _State(m=jaxsim.IMC_MULTIPLIERS[r.style])
        self._record(requests)
        out = []
        for r in requests:
            t0 = time.perf_counter()
            st = self._states[r.case.case_id]
            if r.round > 1:
                st.m *= _adjust(r.observation)
            system = r.observation.system if self.model == "class" else "fopdt"
            exps = list(st.experiments.values())
            if not exps:
                out.append(Reply("", error="no_finite_response", latency_s=time.perf_counter() - t0))
                continue
            st.fit = fit_model(system, exps, r.observation.theta)
            kp, ki, kd = self._gains(st, r.observation.theta)
            out.append(Reply(canonical_reply(kp, ki, kd), latency_s=time.perf_counter() - t0))
        return out

    def _gains(self, st: _State, theta: float) -> tuple[float, float, float]:
        fit = st.fit
        if self.method == "imc":
            return imc_gains_m(fit, theta, st.m)
        base = jaxsim.IMC_MULTIPLIERS["balanced"]
        tau_c = max(theta, 0.1 * (fit.t if fit.system == "fopdt" else fit.tau1 + fit.tau2))
        kp, ki, kd = jaxsim.simc_gains(
            np.array([fit.system]), np.array([fit.k]), np.array([fit.t]), np.array([fit.tau1]),
            np.array([fit.tau2]), np.array([theta]), tau_c=tau_c * st.m / base,
        )  # fmt: skip
        return float(kp[0]), float(ki[0]), float(kd[0])

    def fitted(self, case_id: str) -> FitResult | None:
        """The last model fitted for a case."""
        st = self._states.get(case_id)
        return st.fit if st else None
