"""Report numbers recomputed from rounds.jsonl by an independent path (pandas)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pandas as pd
import pytest

from benchmark import report


def _fake_run(tmp_path, n_cases=40, rounds=8, seed=0):
    """A run directory with seeded random outcomes in the loop's record format."""
    rng = np.random.default_rng(seed)
    lines = []
    for i in range(n_cases):
        system = "fopdt" if i % 2 == 0 else "sopdt"
        first = int(rng.integers(1, rounds + 1)) if rng.random() < 0.7 else None
        n_rounds = first if first is not None else rounds
        init = {"kp": 1.0, "ki": 0.01, "kd": 5.0, "iae": float(rng.uniform(100, 900)),
                "overshoot_pct": float(rng.uniform(20, 60)), "sse_pct": 0.1}
        for r in range(1, n_rounds + 1):
            success = r == first
            verdict = "success" if success else str(rng.choice(["fail", "parse_error", "agent_error", "diverged"]))
            cur = {"kp": float(rng.uniform(0.5, 3)), "ki": float(rng.uniform(0, 0.05)),
                   "kd": float(rng.uniform(0, 50)), "iae": float(rng.uniform(50, 900)),
                   "overshoot_pct": float(rng.uniform(0, 40)), "sse_pct": float(10 ** rng.uniform(-8, 0.5)),
                   "settled": True, "finite": True}
            lines.append({
                "session": "s", "case_id": f"c{i:03d}", "case_hash": f"h{i}", "system": system,
                "round": r, "final": r == n_rounds, "verdict": verdict, "success": success,
                "latency_s": float(rng.uniform(0.1, 2)), "prompt_tokens": int(rng.integers(100, 900)),
                "completion_tokens": int(rng.integers(5, 20)), "current": cur, "init": init,
            })  # fmt: skip
    order = rng.permutation(len(lines))  # concurrency: lines of cases interleave
    with open(tmp_path / "rounds.jsonl", "w") as f:
        f.writelines(json.dumps(lines[j]) + "\n" for j in order)
    (tmp_path / "run.json").write_text(json.dumps({"agent": {"name": "fake"}, "config": {}}))
    return tmp_path


def _independent(path):
    df = pd.read_json(path / "rounds.jsonl", lines=True)
    first = df[df.verdict == "success"].groupby("case_id")["round"].min()
    cases = df.groupby("case_id").agg(system=("system", "first"))
    cases["first"] = first.reindex(cases.index)
    last = df.sort_values("round").groupby("case_id").tail(1).set_index("case_id")
    cases["os"] = last["current"].map(lambda c: c["overshoot_pct"])
    cases["sse"] = last["current"].map(lambda c: c["sse_pct"])
    cases["iae"] = last["current"].map(lambda c: c["iae"])
    cases["init_iae"] = last["init"].map(lambda c: c["iae"])
    return cases


def test_pass_at_k_and_statistics_recomputed_from_jsonl(tmp_path):
    run = _fake_run(tmp_path)
    report.write_summary(run)
    stats = report.run_statistics(report.summary_rows(report.read_rounds(run)))
    ind = _independent(run)
    for cls in ("fopdt", "sopdt", "all"):
        sel = ind if cls == "all" else ind[ind.system == cls]
        for k in range(1, 9):
            assert stats[cls]["pass"][k] == pytest.approx(100.0 * (sel["first"] <= k).sum() / len(sel))
        assert stats[cls]["mean_first_success_round"] == pytest.approx(sel["first"].dropna().mean())
        assert stats[cls]["median_final_overshoot_pct"] == pytest.approx(sel["os"].median())
        assert stats[cls]["median_final_sse_pct"] == pytest.approx(sel["sse"].median())
        imp = 100 * (sel["init_iae"] - sel["iae"]) / sel["init_iae"]
        assert stats[cls]["median_iae_improvement_pct"] == pytest.approx(imp.median())


def test_summary_csv_columns_and_values(tmp_path):
    run = _fake_run(tmp_path, n_cases=12)
    report.write_summary(run)
    with open(run / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    need = ["case_id", "system", "success", "first_success_round", "final_kp", "final_ki",
            "final_kd", "final_iae", "final_overshoot_pct", "final_sse_pct"]
    assert all(c in rows[0] for c in need)
    ind = _independent(run)
    assert len(rows) == len(ind) == 12
    for r in rows:
        want = ind.loc[r["case_id"]]
        assert (r["success"] == "True") == (not math.isnan(want["first"]))
        if r["success"] == "True":
            assert int(r["first_success_round"]) == int(want["first"])
        assert float(r["final_overshoot_pct"]) == pytest.approx(want["os"], rel=1e-15)
    lines = [json.loads(x) for x in (run / "rounds.jsonl").read_text().splitlines()]
    agent_errors = sum(x["verdict"] == "agent_error" for x in lines)
    assert sum(int(r["n_agent_errors"]) for r in rows) == agent_errors


def test_report_text_holds_ours_and_the_published_numbers(tmp_path):
    run = _fake_run(tmp_path, n_cases=10)
    text = report.report([run])
    stats = report.run_statistics(report.summary_rows(report.read_rounds(run)))
    row = next(line for line in text.splitlines() if " fopdt " in line)
    assert f"{stats['fopdt']['pass'][1]:.1f}" in row and f"{stats['fopdt']['pass'][8]:.1f}" in row
    assert "75/79" in text and "89/77" in text and "13/18" in text  # Pass@8 of the paper
    assert "86.5" in text and "94.0" in text  # Pass@1 of SFT and PI-GRPO


def test_unfinished_cases_are_not_summarised(tmp_path):
    run = _fake_run(tmp_path, n_cases=4)
    lines = [json.loads(x) for x in (run / "rounds.jsonl").read_text().splitlines()]
    lines = [x for x in lines if not (x["case_id"] == "c000" and x["final"])]
    with open(run / "rounds.jsonl", "w") as f:
        f.writelines(json.dumps(x) + "\n" for x in lines)
    assert {r["case_id"] for r in report.summary_rows(report.read_rounds(run))} == {"c001", "c002", "c003"}


def test_published_way_statistics_from_one_second_samples(tmp_path):
    jaxsim = pytest.importorskip("jaxsim")
    if not hasattr(jaxsim, "simulate_trajectories"):
        pytest.skip("jaxsim.simulate_trajectories not available")
    from benchmark import loop
    from benchmark.agents.imc import IMCAgent
    from benchmark.cases import load_cases
    from tests.helpers import reference_simulate

    cases = [c for c in load_cases("evaluation") if c.case_id in ("first_order_000055", "second_order_000052")]
    config = loop.RunConfig(rounds=1, n_demonstrations=0, sim_time=900.0, n_samples=9001)
    loop.run(cases, IMCAgent(), tmp_path, config, progress=False)
    rows = report.summary_rows(report.read_rounds(tmp_path))
    got = report.published_final_metrics(tmp_path, rows)
    for r in rows:
        c = next(c for c in cases if c.case_id == r["case_id"])
        ref = reference_simulate([c.system], [c.k], [c.t], [c.tau1], [c.tau2], [c.theta],
                                 [r["final_kp"]], [r["final_ki"]], [r["final_kd"]],
                                 sim_time=900.0, n_samples=9001)
        y1 = ref["y"][0][::10]  # 1-s samples
        os_ = max(0.0, y1.max() - 1.0) * 100
        sse = abs(y1[-100:].mean() - 1.0) * 100
        assert got[r["case_id"]][0] == pytest.approx(os_, rel=1e-9, abs=1e-9)
        assert got[r["case_id"]][1] == pytest.approx(sse, rel=1e-9, abs=1e-12)
        # and the full-resolution summary numbers are the simulator's
        assert r["final_sse_pct"] == pytest.approx(abs(ref["y"][0][-100:].mean() - 1) * 100, rel=1e-9, abs=1e-12)
