"""Case pools of the data command: the training sampler, the case generator, exclusion checks.

Part of ``python -m trainer data`` (it simulates through jaxsim, imported lazily like in
:mod:`trainer.data`); the training processes never import it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from trainer.data import SEEDS, STYLE, evaluate, round6


def generate_pool(kind: str, n_fopdt: int, n_sopdt: int, exclude: list, min_distance: float, sim_time: float,
                  n_samples: int, seeds: tuple[int, int] | None = None, candidates: int = 4,
                  chunk: int = 2000, log: list | None = None) -> list:
    """Cases of one pool from the benchmark's case generator, apart from ``exclude``.

    Large pools are generated in chunks of ``chunk`` cases (chunk j of a class uses seed
    ``seed + 100_000 * j``), each an independent stratified draw; a chunk whose rarest
    slots find no accepted controller is redrawn with the next seed and four times the
    candidates, so one hard slot never loses the whole pool. ``log`` receives one entry
    per chunk with the seed and candidates that produced it.
    """
    from benchmark import generator

    seeds = seeds or SEEDS[kind]
    settings = generator.SimSettings(sim_time, n_samples)
    out = []
    for system, n, seed in (("fopdt", n_fopdt, seeds[0]), ("sopdt", n_sopdt, seeds[1])):
        for j, start in enumerate(range(0, n, chunk)):
            size = min(chunk, n - start)
            prefix = f"{kind}_{system}_{j:02d}_" if n > chunk else f"{kind}_{system}_"
            for retry, factor in enumerate((1, 4, 4, 16)):
                chunk_seed = seed + 100_000 * j + retry
                try:
                    out += generator.generate(system, size, chunk_seed, exclude=exclude,
                                              min_distance=min_distance, candidates=candidates * factor,
                                              sim=settings, id_prefix=prefix)
                except RuntimeError as err:
                    if retry == 3:
                        raise
                    print(f"{kind} {system} chunk {j} (seed {chunk_seed}): {err}; redrawing", flush=True)
                    continue
                if log is not None:
                    log.append({"system": system, "chunk": j, "cases": size, "seed": chunk_seed,
                                "candidates": candidates * factor})
                break
    return out


THETA_RANGE = (1.0, 200.0)
PROCESS_RANGES = {"fopdt": ((0.2, 0.9), (100.0, 600.0)), "sopdt": ((0.1, 3.0), (10.0, 100.0), (0.1, 1.0))}
RHO_BANDS = ((0.0, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 0.8))
BAND_WEIGHTS = (0.4, 0.3, 0.2, 0.1)
SEVERITY_WEIGHTS = {"mild": 0.3, "moderate": 0.5, "severe": 0.2}


def _draw_processes(system: str, m: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """m processes over the S3.1 ranges (uniform), theta from a rho band drawn 4:3:2:1."""
    from scipy.stats import qmc

    r = PROCESS_RANGES[system]
    u = qmc.LatinHypercube(d=len(r) + 1, seed=rng).random(m)
    k = r[0][0] + u[:, 0] * (r[0][1] - r[0][0])
    if system == "fopdt":
        t = r[1][0] + u[:, 1] * (r[1][1] - r[1][0])
        tau1 = tau2 = np.full(m, np.nan)
        tc = t
    else:
        slow = r[1][0] + u[:, 1] * (r[1][1] - r[1][0])
        tau1, tau2, t = round6((r[2][0] + u[:, 2] * (r[2][1] - r[2][0])) * slow), round6(slow), np.full(m, np.nan)
        tc = tau1 + tau2
    band = rng.choice(len(RHO_BANDS), size=m, p=BAND_WEIGHTS)
    lo = np.maximum(np.array([RHO_BANDS[b][0] for b in band]), THETA_RANGE[0] / tc)
    hi = np.minimum(np.array([RHO_BANDS[b][1] for b in band]), THETA_RANGE[1] / tc)
    rho = lo + u[:, -1] * np.maximum(hi - lo, 0.0)
    theta = np.array([float(f"{x:.4g}") for x in rho * tc])
    ok = (hi > lo) & (theta >= THETA_RANGE[0]) & (theta <= THETA_RANGE[1])
    return {"system": np.array([system] * m), "k": round6(k), "t": round6(t), "tau1": tau1, "tau2": tau2,
            "theta": theta, "ok": ok}


def _fault_factors(generator, fault: str, severity: str, rng: np.random.Generator) -> dict[str, float]:
    """Multiplicative gain factors of one fault pattern (the generator's tables, S6)."""
    up, down = generator.FACTOR_RANGES[severity]
    out = {}
    for g, direction in generator.FAULT_GAINS[fault].items():
        lo, hi = up if direction > 0 else down
        out[g] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        if fault == "i_low_or_off" and severity != "mild" and rng.random() < generator.OFF_PROBABILITY:
            out[g] = 0.0
    return out


def sample_cases(system: str, n: int, seed: int, exclude: list, min_distance: float, config,
                 kind: str = "train", oversample: float = 1.5, max_rounds: int = 20):
    """Training cases by the S6 recipe without its per-slot schedule, tolerant of hard draws.

    Processes by Latin hypercube over the S3.1 ranges with the 4:3:2:1 relative-delay
    bands; the initial controller is the balanced IMC controller perturbed by one of the
    ten fault patterns of ``benchmark.generator`` (factors from its severity ranges,
    severity drawn 30/50/20, 6 significant digits). A candidate is kept when its process
    is at least ``min_distance`` from every excluded case and its initial response is
    finite, fails the acceptance criteria and has IAE >= 1.5 x the balanced IMC IAE (S6).
    Rounds of over-sampled, batched candidates continue until ``n`` are kept.

    Returns:
      (cases, out_init, out_imc): the cases and the ``jaxsim.evaluate`` outputs of their
      initial and balanced-IMC controllers (row-aligned), so no case is simulated twice.
    """
    import jaxsim
    from benchmark import generator
    from benchmark.cases import (
        Case,
        nearest_distance,
        normalise_process,
        process_coordinates,
    )

    rng = np.random.default_rng(seed)
    ex_coords = process_coordinates(list(exclude), system)
    ex_hashes = {c.case_hash for c in exclude}
    severities = list(SEVERITY_WEIGHTS)
    kept_cases: list = []
    kept_init: list[dict] = []
    kept_imc: list[dict] = []
    for _ in range(max_rounds):
        need = n - len(kept_cases)
        if need <= 0:
            break
        m = max(int(need * oversample) + 8, 16)
        p = _draw_processes(system, m, rng)
        raw = (np.stack([p["k"], p["t"], p["theta"]], 1) if system == "fopdt" else
               np.stack([p["k"], np.maximum(p["tau1"], p["tau2"]),
                         np.minimum(p["tau1"], p["tau2"]) / np.maximum(p["tau1"], p["tau2"]), p["theta"]], 1))
        far = nearest_distance(normalise_process(np.nan_to_num(raw, nan=1.0), system), ex_coords) >= min_distance
        idx = np.flatnonzero(p["ok"] & far)
        proc = {c: p[c][idx] for c in ("system", "k", "t", "tau1", "tau2", "theta")}
        imc = np.stack(jaxsim.imc_gains(proc["system"], proc["k"], proc["t"], proc["tau1"], proc["tau2"],
                                        proc["theta"], style=STYLE, round_sig=6), axis=1)
        faults = rng.choice(generator.FAULT_TYPES, size=len(idx))
        sev = rng.choice(severities, size=len(idx), p=list(SEVERITY_WEIGHTS.values()))
        init = imc.copy()
        for r in range(len(idx)):
            for g, f in _fault_factors(generator, str(faults[r]), str(sev[r]), rng).items():
                init[r, ("kp", "ki", "kd").index(g)] = imc[r, ("kp", "ki", "kd").index(g)] * f
        init = round6(init)
        rows = np.arange(len(idx))
        # The target's own response is never shown in a prompt: no peak features needed.
        o_imc = evaluate(proc, rows, *imc.T, dataclasses.replace(config, features=False),
                         desc=f"{kind} {system} IMC")
        o_init = evaluate(proc, rows, *init.T, config, desc=f"{kind} {system} initial")
        good = (o_init["finite"].astype(bool) & ~o_init["success"].astype(bool)
                & (o_init["iae"] >= 1.5 * o_imc["iae"]) & o_imc["finite"].astype(bool))
        for r in np.flatnonzero(good):
            if len(kept_cases) >= n:
                break
            i = len(kept_cases)
            case = Case(case_id=f"{kind}_{system}_{i + 1:06d}", system=system, k=float(proc["k"][r]),
                        t=float(proc["t"][r]), tau1=float(proc["tau1"][r]), tau2=float(proc["tau2"][r]),
                        theta=float(proc["theta"][r]), init_kp=float(init[r, 0]), init_ki=float(init[r, 1]),
                        init_kd=float(init[r, 2]), imc_kp=float(imc[r, 0]), imc_ki=float(imc[r, 1]),
                        imc_kd=float(imc[r, 2]), group=i + 1, rho=float(proc["theta"][r]) / float(
                            proc["t"][r] if system == "fopdt" else proc["tau1"][r] + proc["tau2"][r]),
                        fault_type=str(faults[r]),
                        severity=generator.severity_of(float(o_init["iae"][r] / o_imc["iae"][r])))
            if case.case_hash in ex_hashes:
                continue
            kept_cases.append(case)
            kept_init.append({k: v[r] for k, v in o_init.items()})
            kept_imc.append({k: v[r] for k, v in o_imc.items()})
    if len(kept_cases) < n:
        raise RuntimeError(f"sample_cases: only {len(kept_cases)} of {n} {system} cases after {max_rounds} rounds")

    def stack(rows):
        return {k: np.array([r[k] for r in rows]) for k in rows[0]}

    return kept_cases, stack(kept_init), stack(kept_imc)


def _concat(outs: list[dict]) -> dict:
    outs = [o for o in outs if o]
    return {k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in outs[0]}


def training_pool(kind: str, n_fopdt: int, n_sopdt: int, exclude: list, min_distance: float, config,
                  seeds: tuple[int, int] | None = None):
    """Both classes of a training pool from :func:`sample_cases` (FOPDT first)."""
    seeds = seeds or SEEDS[kind]
    cases, o_init, o_imc = [], [], []
    for system, n, seed in (("fopdt", n_fopdt, seeds[0]), ("sopdt", n_sopdt, seeds[1])):
        if n > 0:
            c, a, b = sample_cases(system, n, seed, exclude, min_distance, config, kind=kind)
            cases += c
            o_init.append(a)
            o_imc.append(b)
    return cases, _concat(o_init), _concat(o_imc)


def exclusion_report(pool: list, references: dict[str, list], min_distance: float) -> dict[str, Any]:
    """Hash overlaps and nearest normalised process distance from ``pool`` to each reference pool."""
    from benchmark.cases import nearest_distance, process_coordinates

    hashes = {c.case_hash for c in pool}
    report: dict[str, Any] = {"min_distance_required": min_distance, "pools": {}}
    ok = True
    for name, ref in references.items():
        row: dict[str, Any] = {"cases": len(ref), "shared_hashes": len(hashes & {c.case_hash for c in ref})}
        for system in ("fopdt", "sopdt"):
            x, r = process_coordinates(pool, system), process_coordinates(ref, system)
            d = nearest_distance(x, r) if len(x) else np.array([np.inf])
            row[f"{system}_min_distance"] = float(d.min()) if len(d) else math.inf
        row["ok"] = row["shared_hashes"] == 0 and min(row["fopdt_min_distance"], row["sopdt_min_distance"]) >= min_distance
        ok &= row["ok"]
        report["pools"][name] = row
    report["ok"] = bool(ok)
    return report


def distinct_processes(cases) -> int:
    return len({(c.system, c.k, c.t if c.system == "fopdt" else (c.tau1, c.tau2), c.theta) for c in cases})
