"""Run summaries and the comparison report (Pass@k, first-success round, final metrics).

Everything is computed from a run directory's `rounds.jsonl`; `summary.csv` is a
pure function of it (`summary_rows`). Pass@k is the percentage of a class's cases
whose first accepted controller came within the first k rounds (section 3.1).

Final overshoot and steady-state error are reported at the simulator's full
resolution. With `published=True` they are recomputed the way the published
statistics were: from the response sampled every 1 s, the steady-state error as
the mean of the last 100 of those samples (the last 100 s).
"""

from __future__ import annotations

import csv
import json
import math
import os
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

SUMMARY_COLUMNS = (
    "case_id", "case_hash", "system", "success", "first_success_round", "rounds_used",
    "final_kp", "final_ki", "final_kd", "final_iae", "final_overshoot_pct", "final_sse_pct",
    "final_settled", "init_iae", "init_overshoot_pct", "init_sse_pct", "iae_improvement_pct",
    "n_agent_errors", "n_parse_errors", "n_invalid_sign", "n_diverged", "latency_s",
    "prompt_tokens", "completion_tokens",
)  # fmt: skip

# The paper's numbers (section 4.1.1, 4.2.2, S8), percent of 100 cases per class.
PUBLISHED = {
    "DeepSeek-V4-Flash": {"pass8": (75, 79), "pass1": (None, None), "pass1_all": 56.5,
                          "mean_first": (1.37, 1.76), "median_os": (5.88, 9.24)},
    "Qwen3.7-Plus": {"pass8": (89, 77), "pass1": (None, None), "pass1_all": 71.0,
                     "mean_first": (1.21, 1.40), "median_os": (2.10, 9.29)},
    "Base-0.6B": {"pass8": (13, 18), "pass1": (13, 18), "pass1_all": 15.5,
                  "mean_first": (1.0, 1.0), "median_os": (None, None)},
    "SFT-0.6B": {"pass8": (None, None), "pass1": (94, 79), "pass1_all": 86.5,
                 "mean_first": (None, None), "median_os": (None, None)},
    "PI-GRPO-0.6B": {"pass8": (None, None), "pass1": (92, 96), "pass1_all": 94.0,
                     "mean_first": (None, None), "median_os": (None, None)},
}  # fmt: skip


def read_rounds(run_dir: str | os.PathLike) -> list[dict]:
    """All complete records of `rounds.jsonl` (a torn last line is skipped)."""
    from benchmark.loop import ROUNDS_FILE, _read_lines

    return _read_lines(Path(run_dir) / ROUNDS_FILE)


def summary_rows(records: Sequence[dict]) -> list[dict]:
    """One summary row per case that has a final record, in first-seen order."""
    by_case: dict[str, list[dict]] = {}
    for r in records:
        by_case.setdefault(r["case_id"], []).append(r)
    rows = []
    for cid, recs in by_case.items():
        recs = sorted(recs, key=lambda r: r["round"])
        if not recs[-1].get("final"):
            continue
        last = recs[-1]
        cur, init = last["current"], last["init"]
        first = next((r["round"] for r in recs if r["success"]), None)
        fi, ii = cur.get("iae"), init.get("iae")
        improv = (
            100.0 * (ii - fi) / ii if fi is not None and ii not in (None, 0) and cur["finite"]
            else None
        )

        def count(v: str, recs=recs) -> int:
            return sum(r["verdict"] == v for r in recs)

        def total(key: str, recs=recs):
            vals = [r.get(key) for r in recs if r.get(key) is not None]
            return sum(vals) if vals else None

        rows.append({
            "case_id": cid, "case_hash": last["case_hash"], "system": last["system"],
            "success": first is not None, "first_success_round": first,
            "rounds_used": len(recs), "final_kp": cur["kp"], "final_ki": cur["ki"],
            "final_kd": cur["kd"], "final_iae": fi, "final_overshoot_pct": cur.get("overshoot_pct"),
            "final_sse_pct": cur.get("sse_pct"), "final_settled": cur.get("settled"),
            "init_iae": ii, "init_overshoot_pct": init.get("overshoot_pct"),
            "init_sse_pct": init.get("sse_pct"), "iae_improvement_pct": improv,
            "n_agent_errors": count("agent_error"), "n_parse_errors": count("parse_error"),
            "n_invalid_sign": count("invalid_sign"), "n_diverged": count("diverged"),
            "latency_s": total("latency_s"), "prompt_tokens": total("prompt_tokens"),
            "completion_tokens": total("completion_tokens"),
        })  # fmt: skip
    return rows


def write_summary(run_dir: str | os.PathLike) -> Path:
    """Rebuild `summary.csv` from `rounds.jsonl`."""
    from benchmark.loop import SUMMARY_FILE

    path = Path(run_dir) / SUMMARY_FILE
    rows = summary_rows(read_rounds(run_dir))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SUMMARY_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in SUMMARY_COLUMNS})
    return path


def pass_at_k(rows: Sequence[dict], k: int) -> float:
    """Percent of rows whose first success came within the first k rounds."""
    if not rows:
        return math.nan
    hit = sum(1 for r in rows if r["first_success_round"] is not None and r["first_success_round"] <= k)
    return 100.0 * hit / len(rows)


def _median(vals) -> float:
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    return statistics.median(vals) if vals else math.nan


def _mean(vals) -> float:
    vals = [v for v in vals if v is not None]
    return statistics.fmean(vals) if vals else math.nan


def run_statistics(rows: Sequence[dict], max_k: int = 8) -> dict[str, dict[str, Any]]:
    """Per class ("fopdt", "sopdt", "all"): Pass@1..max_k and the final-metric statistics."""
    out = {}
    for cls in ("fopdt", "sopdt", "all"):
        sel = [r for r in rows if cls == "all" or r["system"] == cls]
        if not sel:
            continue
        succ = [r for r in sel if r["success"]]
        out[cls] = {
            "n": len(sel),
            "pass": {k: pass_at_k(sel, k) for k in range(1, max_k + 1)},
            "mean_first_success_round": _mean([r["first_success_round"] for r in succ]),
            "median_final_overshoot_pct": _median([r["final_overshoot_pct"] for r in sel]),
            "median_final_sse_pct": _median([r["final_sse_pct"] for r in sel]),
            "median_iae_improvement_pct": _median([r["iae_improvement_pct"] for r in sel]),
            "agent_errors": sum(r["n_agent_errors"] for r in sel),
            "parse_errors": sum(r["n_parse_errors"] for r in sel),
        }
    return out


def published_final_metrics(run_dir: str | os.PathLike, rows: Sequence[dict]) -> dict[str, tuple]:
    """case_id -> (overshoot %, sse %) of the final gains from 1-s samples, sse over 100 s."""
    import numpy as np

    import jaxsim
    from benchmark.cases import read_cases
    from jaxsim.config import SimConfig

    meta = json.loads((Path(run_dir) / "run.json").read_text())
    cfg = meta["config"]
    cases = {c.case_id: c for c in read_cases(Path(run_dir) / "cases.csv")}
    sel = [r for r in rows if r["case_id"] in cases]
    if not sel:
        return {}
    sim = SimConfig(sim_time=cfg["sim_time"], n_samples=cfg["n_samples"])
    step = max(1, round(1.0 / sim.dt))
    cs = [cases[r["case_id"]] for r in sel]
    tr = jaxsim.simulate_trajectories(
        np.array([c.system for c in cs]), np.array([c.k for c in cs]), np.array([c.t for c in cs]),
        np.array([c.tau1 for c in cs]), np.array([c.tau2 for c in cs]),
        np.array([c.theta for c in cs]), np.array([r["final_kp"] for r in sel], float),
        np.array([r["final_ki"] for r in sel], float), np.array([r["final_kd"] for r in sel], float),
        config=sim, decimate=step,
    )  # fmt: skip
    y = np.asarray(tr.y)
    r0 = sim.setpoint
    os_pct = np.maximum(0.0, (y.max(axis=1) - r0) / r0) * 100.0
    sse = np.abs(y[:, -100:].mean(axis=1) - r0) / abs(r0) * 100.0
    fin = np.asarray(tr.finite)
    return {
        r["case_id"]: (float(os_pct[i]) if fin[i] else None, float(sse[i]) if fin[i] else None)
        for i, r in enumerate(sel)
    }


def _fmt(x, nd=1) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}"


def _label(run_dir: Path) -> str:
    try:
        meta = json.loads((run_dir / "run.json").read_text())
        a = meta["agent"]
        name = a.get("name", "?")
        if name == "openai" and a.get("model"):
            name += f":{a['model']}"
        elif name == "hf" and a.get("model_dir"):
            name += f":{Path(a['model_dir']).name}"
        elif name == "identify":
            name += f":{a.get('method', 'imc')}"
        return f"{run_dir.name} ({name})"
    except (OSError, KeyError, json.JSONDecodeError):
        return run_dir.name


def report(run_dirs: Sequence[str | os.PathLike], published: bool = False) -> str:
    """The comparison table of several runs plus the paper's numbers, as text."""
    lines = []
    ks = (1, 2, 3, 8)
    head = (f"{'run':<34} {'class':<6} {'n':>4} " + " ".join(f"{'P@' + str(k):>6}" for k in ks)
            + f" {'1st':>5} {'medOS%':>7} {'medSSE%':>8} {'medIAEimp%':>10} {'err':>4} {'unparsed':>8}")
    lines.append(head)
    lines.append("-" * len(head))
    for d in run_dirs:
        d = Path(d)
        rows = summary_rows(read_rounds(d))
        if published:
            pm = published_final_metrics(d, rows)
            rows = [dict(r, final_overshoot_pct=pm.get(r["case_id"], (None, None))[0],
                         final_sse_pct=pm.get(r["case_id"], (None, None))[1]) for r in rows]
        stats = run_statistics(rows)
        for cls, s in stats.items():
            lines.append(
                f"{_label(d)[:34]:<34} {cls:<6} {s['n']:>4} "
                + " ".join(f"{_fmt(s['pass'][k]):>6}" for k in ks)
                + f" {_fmt(s['mean_first_success_round'], 2):>5}"
                f" {_fmt(s['median_final_overshoot_pct'], 2):>7} {_fmt(s['median_final_sse_pct'], 3):>8}"
                f" {_fmt(s['median_iae_improvement_pct']):>10} {s['agent_errors']:>4} {s['parse_errors']:>8}"
            )
    lines.append("")
    lines.append("Published (paper, 100 FOPDT / 100 SOPDT cases, Pass in %):")
    lines.append(f"{'model':<20} {'P@1 F/S':>12} {'P@1 all':>8} {'P@8 F/S':>12} {'1st F/S':>12} {'medOS% F/S':>12}")
    for name, p in PUBLISHED.items():
        def pair(v, nd=0):
            return "/".join(_fmt(x, nd) if x is not None else "-" for x in v)

        lines.append(
            f"{name:<20} {pair(p['pass1']):>12} {_fmt(p['pass1_all']):>8} {pair(p['pass8']):>12}"
            f" {pair(p['mean_first'], 2):>12} {pair(p['median_os'], 2):>12}"
        )
    stat = "1-s samples, sse over the last 100 s (published way)" if published else "full resolution"
    lines.append(f"Final overshoot/sse statistics: {stat}.")
    return "\n".join(lines)
