"""Benchmark cases: the frozen pools shipped in `benchmark/data/` and their hashes.

A case is a process (FOPDT or SOPDT), its perturbed initial controller and the
reference numbers the published simulator gave (S6, S10). Its identity is the
SHA-256 of its canonical content (`case_hash`): the process class, the process
parameters and the initial gains, each written with `repr(float)` (exact, round
trip) in a fixed key order. Labels (`case_id`, `group`, fault type, severity) and
reference metrics are not part of it: the same task under another name is the same
case, and a re-simulation does not change a case's identity.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Iterable, Sequence
from importlib import resources

import numpy as np

FROZEN_POOLS = {
    "evaluation": "evaluation_cases.csv",
    "demonstration": "demonstration_cases.csv",
}
CSV_COLUMNS = ["case_id", "system", "group", "k", "t", "tau1", "tau2", "theta", "rho", "fault_type", "severity", "init_kp", "init_ki", "init_kd", "imc_kp", "imc_ki", "imc_kd", "init_iae", "init_overshoot_pct", "init_sse_pct", "init_settling_time", "init_settled", "init_crossings", "init_t63", "init_max", "init_final", "init_control_rms", "imc_iae", "imc_overshoot_pct", "imc_sse_pct", "imc_settling_time", "imc_settled", "imc_crossings", "imc_t63", "imc_max", "imc_final", "imc_control_rms"]
METRIC_NAMES = (
    "iae", "overshoot_pct", "sse_pct", "settling_time", "settled", "crossings", "t63",
    "max", "final", "control_rms",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Case:
    """One tuning task.

    Attributes:
      case_id: label, unique within a pool.
      system: "fopdt" or "sopdt".
      k: process gain; t: FOPDT time constant, s (NaN for SOPDT); tau1, tau2: SOPDT
        time constants, s (NaN for FOPDT); theta: dead time, s.
      init_kp, init_ki, init_kd: the perturbed initial controller.
      imc_kp, imc_ki, imc_kd: the balanced IMC reference controller.
      group, rho, fault_type, severity: S6 labels.
      reference: metrics the published simulator gave, keys "init_<m>"/"imc_<m>".
    """

    case_id: str
    system: str
    k: float
    t: float
    tau1: float
    tau2: float
    theta: float
    init_kp: float
    init_ki: float
    init_kd: float
    imc_kp: float = math.nan
    imc_ki: float = math.nan
    imc_kd: float = math.nan
    group: int = 0
    rho: float = math.nan
    fault_type: str = ""
    severity: str = ""
    reference: dict = dataclasses.field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        if self.system not in ("fopdt", "sopdt"):
            raise ValueError(f"Case.system must be 'fopdt' or 'sopdt', got {self.system!r}")
        need = ("k", "t", "theta") if self.system == "fopdt" else ("k", "tau1", "tau2", "theta")
        for name in need:
            v = getattr(self, name)
            if not (math.isfinite(v) and (v > 0 or (name == "theta" and v >= 0))):
                raise ValueError(f"Case {self.case_id!r}: field {name} must be positive, got {v!r}")

    @property
    def tc(self) -> float:
        """Characteristic time Tc = T (FOPDT) or tau1 + tau2 (SOPDT), s."""
        return self.t if self.system == "fopdt" else self.tau1 + self.tau2

    @property
    def case_hash(self) -> str:
        return case_hash(self)

    def process_text(self) -> str:
        """The transfer function as text, for plot titles."""
        if self.system == "fopdt":
            return f"{self.k:.4g} e^(-{self.theta:.4g}s) / ({self.t:.4g}s + 1)"
        return f"{self.k:.4g} e^(-{self.theta:.4g}s) / (({self.tau1:.4g}s + 1)({self.tau2:.4g}s + 1))"


def canonical_content(case: Case) -> str:
    """The canonical text whose SHA-256 is the case's identity."""
    proc = ("k", "t", "theta") if case.system == "fopdt" else ("k", "tau1", "tau2", "theta")
    obj = {"system": case.system}
    obj.update({n: repr(float(getattr(case, n))) for n in proc})
    obj.update({n: repr(float(getattr(case, n))) for n in ("init_kp", "init_ki", "init_kd")})
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def case_hash(case: Case) -> str:
    """SHA-256 (hex) of `canonical_content(case)`."""
    return hashlib.sha256(canonical_content(case).encode()).hexdigest()


def _f(row: dict, name: str) -> float:
    v = row.get(name, "")
    return math.nan if v in ("", None) else float(v)


def _ref_value(name: str, v: str):
    if v == "":
        return None
    if name.endswith("settled"):
        return v == "True"
    if name.endswith("crossings"):
        return int(float(v))
    return float(v)


def _case_from_row(row: dict, where: str) -> Case:
    try:
        ref = {
            f"{p}_{m}": _ref_value(m, row[f"{p}_{m}"])
            for p in ("init", "imc")
            for m in METRIC_NAMES
            if f"{p}_{m}" in row
        }
        return Case(
            case_id=row["case_id"],
            system=row["system"].strip().lower(),
            k=_f(row, "k"),
            t=_f(row, "t"),
            tau1=_f(row, "tau1"),
            tau2=_f(row, "tau2"),
            theta=_f(row, "theta"),
            init_kp=_f(row, "init_kp"),
            init_ki=_f(row, "init_ki"),
            init_kd=_f(row, "init_kd"),
            imc_kp=_f(row, "imc_kp"),
            imc_ki=_f(row, "imc_ki"),
            imc_kd=_f(row, "imc_kd"),
            group=int(float(row.get("group") or 0)),
            rho=_f(row, "rho"),
            fault_type=row.get("fault_type", ""),
            severity=row.get("severity", ""),
            reference=ref,
        )
    except KeyError as e:
        raise ValueError(f"{where}: missing column {e.args[0]!r}") from None


def read_cases(path: str | os.PathLike) -> list[Case]:
    """Read a case pool CSV (the columns of `evaluation_cases.csv`)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return _checked([_case_from_row(r, f"{path}:{i + 2}") for i, r in enumerate(rows)], str(path))


def _checked(cases: list[Case], where: str) -> list[Case]:
    seen: set[str] = set()
    for c in cases:
        if c.case_id in seen:
            raise ValueError(f"{where}: duplicate case_id {c.case_id!r}")
        seen.add(c.case_id)
    return cases


def load_cases(pool: str = "evaluation", systems: str | Sequence[str] = "all") -> list[Case]:
    """A frozen pool ("evaluation" or "demonstration") or a CSV path, filtered by class.

    Args:
      pool: "evaluation" (200 cases), "demonstration" (20 cases) or a CSV path.
      systems: "all", "fopdt", "sopdt" or a sequence of those.
    """
    if pool in FROZEN_POOLS:
        ref = resources.files("benchmark").joinpath("data", FROZEN_POOLS[pool])
        with resources.as_file(ref) as p:
            cases = read_cases(p)
    elif os.path.exists(pool):
        cases = read_cases(pool)
    else:
        raise ValueError(
            f"cases: pool must be one of {sorted(FROZEN_POOLS)} or an existing CSV path, got {pool!r}"
        )
    wanted = _systems(systems)
    return [c for c in cases if c.system in wanted]


def _systems(systems: str | Sequence[str]) -> set[str]:
    if isinstance(systems, str):
        systems = ("fopdt", "sopdt") if systems == "all" else (systems,)
    bad = [s for s in systems if s not in ("fopdt", "sopdt")]
    if bad:
        raise ValueError(f"cases: systems must be 'all', 'fopdt' or 'sopdt', got {bad[0]!r}")
    return set(systems)


def write_cases(path: str | os.PathLike, cases: Iterable[Case]) -> None:
    """Write cases with the columns of `evaluation_cases.csv` (empty = unavailable)."""

    def cell(v) -> str:
        if v is None:
            return ""
        if isinstance(v, float):
            return "" if math.isnan(v) else repr(v)
        return str(v)

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for c in cases:
            row = {n: getattr(c, n) for n in CSV_COLUMNS if hasattr(c, n)}
            row.update(c.reference)
            w.writerow([cell(row.get(n)) for n in CSV_COLUMNS])


def columns(cases: Sequence[Case], gains: str = "init") -> dict[str, np.ndarray]:
    """Columnar process (and gain) arrays for `jaxsim.evaluate`.

    Args:
      gains: "init", "imc" or "none" (no kp/ki/kd keys).
    """
    out = {
        "system": np.array([c.system for c in cases]),
        "k": np.array([c.k for c in cases], dtype=np.float64),
        "t": np.array([c.t for c in cases], dtype=np.float64),
        "tau1": np.array([c.tau1 for c in cases], dtype=np.float64),
        "tau2": np.array([c.tau2 for c in cases], dtype=np.float64),
        "theta": np.array([c.theta for c in cases], dtype=np.float64),
    }
    if gains != "none":
        for g in ("kp", "ki", "kd"):
            out[g] = np.array([getattr(c, f"{gains}_{g}") for c in cases], dtype=np.float64)
    return out


# ---------------------------------------------------------------------------
# Process distance (used by the generator to keep pools apart)
# ---------------------------------------------------------------------------

# Each coordinate is mapped to [0, 1] over its S3.1 sampling range, on a log scale
# (ranges span up to a factor 200, and tuning depends on ratios): FOPDT uses
# (log K, log T, log theta); SOPDT uses (log K, log tau_slow, log tau_fast/tau_slow,
# log theta). A distance of 0.01 is 1% of every range, e.g. K 0.5 vs 0.5075.
PROCESS_RANGES = {
    "fopdt": ((0.2, 0.9), (100.0, 600.0), (1.0, 200.0)),
    "sopdt": ((0.1, 3.0), (10.0, 100.0), (0.1, 1.0), (1.0, 200.0)),
}


def process_coordinates(cases: Sequence[Case], system: str) -> np.ndarray:
    """[n, d] normalised log coordinates of the cases of one class."""
    sel = [c for c in cases if c.system == system]
    if system == "fopdt":
        raw = np.array([[c.k, c.t, c.theta] for c in sel], dtype=np.float64).reshape(-1, 3)
    else:
        raw = np.array(
            [[c.k, max(c.tau1, c.tau2), min(c.tau1, c.tau2) / max(c.tau1, c.tau2), c.theta] for c in sel],
            dtype=np.float64,
        ).reshape(-1, 4)
    return normalise_process(raw, system)


def normalise_process(raw: np.ndarray, system: str) -> np.ndarray:
    """Map raw process columns (see `PROCESS_RANGES`) to normalised log coordinates."""
    lo = np.log(np.array([r[0] for r in PROCESS_RANGES[system]]))
    hi = np.log(np.array([r[1] for r in PROCESS_RANGES[system]]))
    return (np.log(np.maximum(raw, 1e-300)) - lo) / (hi - lo)


def nearest_distance(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Euclidean distance from each row of x [n, d] to its nearest row of ref [m, d]."""
    if ref.shape[0] == 0:
        return np.full(x.shape[0], np.inf)
    d2 = ((x[:, None, :] - ref[None, :, :]) ** 2).sum(-1)
    return np.sqrt(d2.min(axis=1))
