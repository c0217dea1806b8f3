"""New case pools by the S6 protocol (validation, training), kept apart from other pools.

Protocol, per process class:
  * process parameters by Latin hypercube over the ranges of section 3.1
    (FOPDT: K in [0.2, 0.9], T in [100, 600] s; SOPDT: K in [0.1, 3], slower time
    constant tau2 in [10, 100] s, ratio tau1/tau2 in [0.1, 1]), one LHS row per case;
  * the dead time from the relative delay rho = theta / Tc, drawn inside the case's
    band, with theta kept in [1, 200] s. The four bands and their edges are those of
    the frozen pool (low [0, 0.05), medium [0.05, 0.2), delay-dominant [0.2, 0.5),
    strong [0.5, 0.8)), allocated 4:3:2:1 in every block of ten cases;
  * one of the ten fault types per case, each once in every block of ten;
  * a severity target by position (first 30% mild, next 50% moderate, last 20%
    severe: 30/50/20 per hundred, as in S6), severity being the initial IAE over the
    balanced-IMC IAE: mild [1.5, 2), moderate [2, 5), severe >= 5;
  * perturbation factors drawn log-uniformly from the range of the target severity
    (`FACTOR_RANGES`), applied to the balanced IMC gains (rounded to 6 digits);
  * acceptance: finite (|y| <= 3 throughout), failing the acceptance criteria,
    IAE >= 1.5 x balanced IMC, and the target severity (relaxed to any severity in the
    last passes for fault types that rarely reach it).
A process within `min_distance` (normalised log space, `benchmark.cases`) of any
excluded process, or a case whose hash is excluded, is refused and its LHS cell
redrawn. Candidates are screened in large batches through `jaxsim.evaluate`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from scipy.stats import qmc

import jaxsim
from benchmark.cases import (
    Case,
    nearest_distance,
    normalise_process,
    process_coordinates,
)
from jaxsim.config import SimConfig

RHO_BANDS = ((0.0, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 0.8))
BAND_QUOTA = (4, 3, 2, 1)
FAULT_TYPES = (
    "p_high", "p_low", "i_high", "i_low_or_off", "i_high_d_high", "p_high_d_low",
    "p_high_i_high", "p_low_i_high", "i_high_d_low", "p_low_i_high_d_low",
)  # fmt: skip
# gain -> direction (+1 raised, -1 lowered) for each fault type
FAULT_GAINS = {
    "p_high": {"kp": 1}, "p_low": {"kp": -1}, "i_high": {"ki": 1}, "i_low_or_off": {"ki": -1},
    "i_high_d_high": {"ki": 1, "kd": 1}, "p_high_d_low": {"kp": 1, "kd": -1},
    "p_high_i_high": {"kp": 1, "ki": 1}, "p_low_i_high": {"kp": -1, "ki": 1},
    "i_high_d_low": {"ki": 1, "kd": -1}, "p_low_i_high_d_low": {"kp": -1, "ki": 1, "kd": -1},
}  # fmt: skip
SEVERITIES = ("mild", "moderate", "severe")
SEVERITY_EDGES = (1.5, 2.0, 5.0)
# (raise range, lower range) of the multiplicative factor, per severity target
FACTOR_RANGES = {
    "mild": ((1.4, 4.0), (0.35, 0.75)),
    "moderate": ((2.0, 20.0), (0.1, 0.6)),
    "severe": ((5.0, 50.0), (0.02, 0.3)),
}
OFF_PROBABILITY = 0.2  # i_low_or_off switches integral action off (moderate/severe)
RANGES = {
    "fopdt": {"k": (0.2, 0.9), "t": (100.0, 600.0)},
    "sopdt": {"k": (0.1, 3.0), "slow": (10.0, 100.0), "ratio": (0.1, 1.0)},
}
THETA_RANGE = (1.0, 200.0)


@dataclasses.dataclass(frozen=True)
class SimSettings:
    """Horizon (s) and samples of the screening simulations (paper: 4000 s, 40001)."""

    sim_time: float = 4000.0
    n_samples: int = 40001

    def eval_config(self):
        # max_theta fixes the delay buffer, so every screening pass reuses the same kernels
        # and two lane buckets keep the number of compiled kernels small.
        return jaxsim.EvalConfig(sim=SimConfig(sim_time=self.sim_time, n_samples=self.n_samples),
                                 max_theta=THETA_RANGE[1], lane_buckets=(256, 4096))


def severity_of(ratio: float) -> str:
    """S6 severity of an initial-over-IMC IAE ratio ('' below 1.5)."""
    if not ratio >= SEVERITY_EDGES[0]:
        return ""
    return SEVERITIES[int(np.searchsorted(SEVERITY_EDGES, ratio, side="right")) - 1]


def _schedule(n: int, rng: np.random.Generator):
    bands, faults, sev = [], [], []
    for start in range(0, n, 10):
        block = [b for b, q in enumerate(BAND_QUOTA) for _ in range(q)]
        bands += list(rng.permutation(block))
        faults += [FAULT_TYPES[j] for j in rng.permutation(10)]
    for i in range(n):
        f = i / n
        sev.append("mild" if f < 0.3 else ("moderate" if f < 0.8 else "severe"))
    return bands[:n], faults[:n], sev


def _process(system: str, u: np.ndarray, band: int):
    """Process from one LHS row; None when the band cannot hold theta in [1, 200] s."""
    r = RANGES[system]
    if system == "fopdt":
        k = r["k"][0] + u[0] * (r["k"][1] - r["k"][0])
        t = r["t"][0] + u[1] * (r["t"][1] - r["t"][0])
        tau1 = tau2 = math.nan
        tc = t
    else:
        k = r["k"][0] + u[0] * (r["k"][1] - r["k"][0])
        slow = r["slow"][0] + u[1] * (r["slow"][1] - r["slow"][0])
        ratio = r["ratio"][0] + u[2] * (r["ratio"][1] - r["ratio"][0])
        t, tau1, tau2 = math.nan, ratio * slow, slow
        tc = tau1 + tau2
    lo, hi = RHO_BANDS[band]
    lo = max(lo, THETA_RANGE[0] / tc)
    hi = min(hi, THETA_RANGE[1] / tc)
    if not lo < hi:
        return None
    rho = lo + u[-1] * (hi - lo)
    theta = float(f"{rho * tc:.4g}")  # 4 significant digits, as in the frozen pools
    rnd = lambda x: math.nan if math.isnan(x) else float(f"{x:.6g}")
    proc = {"k": rnd(k), "t": rnd(t), "tau1": rnd(tau1), "tau2": rnd(tau2), "theta": theta}
    tc_r = proc["t"] if system == "fopdt" else proc["tau1"] + proc["tau2"]
    if not (RHO_BANDS[band][0] <= theta / tc_r < RHO_BANDS[band][1]
            and THETA_RANGE[0] <= theta <= THETA_RANGE[1]):
        return None  # rounding moved the case out of its band
    return proc


def _raw(system: str, p: dict) -> np.ndarray:
    if system == "fopdt":
        return np.array([[p["k"], p["t"], p["theta"]]])
    return np.array([[p["k"], max(p["tau1"], p["tau2"]), min(p["tau1"], p["tau2"]) / max(p["tau1"], p["tau2"]), p["theta"]]])


def _factors(fault: str, severity: str, rng: np.random.Generator) -> dict[str, float]:
    up, down = FACTOR_RANGES[severity]
    out = {}
    for g, d in FAULT_GAINS[fault].items():
        lo, hi = up if d > 0 else down
        out[g] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        if fault == "i_low_or_off" and severity != "mild" and rng.random() < OFF_PROBABILITY:
            out[g] = 0.0
    return out


def _evaluate(system, procs, gains, config, chunk=4096):
    """jaxsim.evaluate in chunks; returns dict of arrays."""
    outs = []
    for s in range(0, len(procs), chunk):
        p, g = procs[s : s + chunk], gains[s : s + chunk]
        outs.append(jaxsim.evaluate(
            np.array([system] * len(p)), np.array([q["k"] for q in p]), np.array([q["t"] for q in p]),
            np.array([q["tau1"] for q in p]), np.array([q["tau2"] for q in p]),
            np.array([q["theta"] for q in p]), g[:, 0], g[:, 1], g[:, 2], config=config,
        ))  # fmt: skip
    return {k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in ("finite", "success", "iae",
            "overshoot_pct", "sse_pct", "settling_time", "settled", "crossings", "t63", "control_rms")}


def _imc(system, procs):
    col = lambda n: np.array([q[n] for q in procs])
    return np.stack(jaxsim.imc_gains(np.array([system] * len(procs)), col("k"), col("t"), col("tau1"),
                                     col("tau2"), col("theta"), style="balanced", round_sig=6), axis=1)


def generate(
    system: str,
    n: int,
    seed: int,
    *,
    exclude: Sequence[Case] = (),
    min_distance: float = 0.02,
    candidates: int = 16,
    sim: SimSettings = SimSettings(),
    id_prefix: str | None = None,
    max_passes: int = 6,
    progress: bool = True,
) -> list[Case]:
    """Generate `n` accepted cases of one class (see module docstring)."""
    from tqdm.auto import tqdm

    if system not in ("fopdt", "sopdt"):
        raise ValueError(f"system must be 'fopdt' or 'sopdt', got {system!r}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n!r}")
    if candidates < 1:
        raise ValueError(f"candidates must be >= 1, got {candidates!r}")
    rng = np.random.default_rng(seed)
    config = sim.eval_config()
    bands, faults, targets = _schedule(n, rng)
    dim = 3 if system == "fopdt" else 4
    lhs = qmc.LatinHypercube(d=dim, seed=rng).random(n)
    ex_coords = process_coordinates(list(exclude), system)
    ex_hashes = {c.case_hash for c in exclude}
    prefix = id_prefix if id_prefix is not None else f"{system}_{seed}_"

    def draw(i: int, fresh: bool):
        for _ in range(200):
            u = lhs[i]
            if fresh:  # a new point inside the same LHS cell keeps the stratification
                u = (np.floor(u * n) + rng.random(dim)) / n
            p = _process(system, u, bands[i])
            if p is None:
                fresh = True
                continue
            if nearest_distance(normalise_process(_raw(system, p), system), ex_coords)[0] < min_distance:
                fresh = True
                continue
            return p
        raise RuntimeError(f"generate: no admissible process for slot {i} (band {bands[i]})")

    procs = [draw(i, False) for i in range(n)]
    accepted: dict[int, Case] = {}
    bar = tqdm(total=n, desc=f"generate {system}", disable=not progress)
    for attempt in range(4 * max_passes):
        todo = [i for i in range(n) if i not in accepted]
        if not todo:
            break
        if attempt and attempt % max_passes == 0:  # a slot that never fits gets a new process
            for i in todo:
                procs[i] = draw(i, True)
        relax = attempt % max_passes >= max_passes - 2
        imc = _imc(system, [procs[i] for i in todo])
        rows, meta = [], []
        for j, i in enumerate(todo):
            for _ in range(candidates):
                f = _factors(faults[i], targets[i], rng)
                g = np.array([float(f"{imc[j, m] * f.get(name, 1.0):.6g}")
                              for m, name in enumerate(("kp", "ki", "kd"))])
                rows.append(g)
                meta.append((j, i))
        # One batched simulation per pass: the IMC references, then every candidate.
        both = _evaluate(system, [procs[i] for i in todo] + [procs[i] for _, i in meta],
                         np.concatenate([imc, np.array(rows)]), config)
        k0 = len(todo)
        imc_out = {key: v[:k0] for key, v in both.items()}
        out = {key: v[k0:] for key, v in both.items()}
        for r, (j, i) in enumerate(meta):
            if i in accepted or not out["finite"][r] or out["success"][r]:
                continue
            ratio = out["iae"][r] / imc_out["iae"][j]
            sev = severity_of(ratio)
            if not sev or (sev != targets[i] and not relax):
                continue
            case = _case(system, prefix, i, procs[i], rows[r], imc[j], faults[i], sev, out, r, imc_out, j)
            if case.case_hash in ex_hashes:
                continue
            accepted[i] = case
            bar.update(1)
    bar.close()
    missing = [i for i in range(n) if i not in accepted]
    if missing:
        raise RuntimeError(f"generate: {len(missing)} slots found no accepted case; raise candidates")
    return [accepted[i] for i in range(n)]


def _case(system, prefix, i, p, g, imc, fault, sev, out, r, imc_out, j) -> Case:
    def ref(prefix_, o, row):
        return {
            f"{prefix_}_iae": float(o["iae"][row]), f"{prefix_}_overshoot_pct": float(o["overshoot_pct"][row]),
            f"{prefix_}_sse_pct": float(o["sse_pct"][row]),
            f"{prefix_}_settling_time": None if not o["settled"][row] else float(o["settling_time"][row]),
            f"{prefix_}_settled": bool(o["settled"][row]), f"{prefix_}_crossings": int(o["crossings"][row]),
            f"{prefix_}_t63": None if not np.isfinite(o["t63"][row]) else float(o["t63"][row]),
            f"{prefix_}_control_rms": float(o["control_rms"][row]),
        }  # fmt: skip

    tc = p["t"] if system == "fopdt" else p["tau1"] + p["tau2"]
    return Case(
        case_id=f"{prefix}{i + 1:06d}", system=system, k=p["k"], t=p["t"], tau1=p["tau1"],
        tau2=p["tau2"], theta=p["theta"], init_kp=float(g[0]), init_ki=float(g[1]),
        init_kd=float(g[2]), imc_kp=float(imc[0]), imc_ki=float(imc[1]), imc_kd=float(imc[2]),
        group=i + 1, rho=p["theta"] / tc, fault_type=fault, severity=sev,
        reference={**ref("init", out, r), **ref("imc", imc_out, j)},
    )  # fmt: skip
