"""The loop: resume after a kill, refusal of incompatible resumes, torn lines."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.benchmark.scripted_server import Action, ScriptedServer, completion

ROOT = Path(__file__).resolve().parents[2]
ROUNDS = 3


def _lines(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return out


def _cmd(base_url: str, out: Path) -> list[str]:
    return [
        sys.executable, "-m", "benchmark", "run", "--agent", "openai", "--model", "scripted",
        "--base-url", base_url, "--limit", "3", "--rounds", str(ROUNDS), "--batch-size", "1",
        "--sim-time", "400", "--n-samples", "4001", "--demonstrations", "0", "--no-progress",
        "--max-retries", "0", "-o", str(out),
    ]  # fmt: skip


def test_resume_after_kill_redoes_no_finished_case(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # Unparseable replies: every case runs all rounds, slowly enough to be killed mid-run.
    slow = lambda body, n: Action(completion("no idea"), delay=0.3)
    with ScriptedServer(slow) as srv:
        proc = subprocess.Popen(_cmd(srv.base_url, out), cwd=ROOT, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.time() + 120
        while time.time() < deadline:
            if sum(r["final"] for r in _lines(out / "rounds.jsonl")) >= 2 or proc.poll() is not None:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    first = _lines(out / "rounds.jsonl")
    done_first = {r["case_id"] for r in first if r["final"]}
    assert 2 <= len(done_first) < 6
    kept = [r for r in first if r["case_id"] in done_first]

    with ScriptedServer(lambda body, n: Action(completion("still no idea"))) as srv2:
        res = subprocess.run(_cmd(srv2.base_url, out), cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=300, check=False)
        assert res.returncode == 0, res.stderr[-2000:]
        n_requests = len(srv2.requests)
    final = _lines(out / "rounds.jsonl")
    # the finished cases' records survive unchanged, from the first session only
    assert [r for r in final if r["case_id"] in done_first] == kept
    assert len({r["session"] for r in kept}) == 1
    # every case has rounds 1..ROUNDS exactly once, and only unfinished cases were asked again
    by_case: dict[str, list[int]] = {}
    for r in final:
        by_case.setdefault(r["case_id"], []).append(r["round"])
    assert len(by_case) == 6 and all(sorted(v) == list(range(1, ROUNDS + 1)) for v in by_case.values())
    assert n_requests == ROUNDS * (6 - len(done_first))
    summary = (out / "summary.csv").read_text().splitlines()
    assert len(summary) == 7 and summary[0].startswith("case_id,case_hash,system,success,first_success_round")


def _imc_run(out, rounds=1):
    from benchmark import loop
    from benchmark.agents.imc import IMCAgent
    from benchmark.cases import load_cases

    cases = [c for c in load_cases("evaluation", "sopdt") if c.case_id == "second_order_000052"]
    config = loop.RunConfig(rounds=rounds, n_demonstrations=0, sim_time=400.0, n_samples=4001)
    return loop.run(cases, IMCAgent(), out, config, progress=False)


def test_resume_refuses_a_different_configuration(tmp_path):
    _imc_run(tmp_path, rounds=1)
    with pytest.raises(ValueError, match="'config'"):
        _imc_run(tmp_path, rounds=2)


def test_torn_last_line_is_dropped_and_the_case_rerun(tmp_path):
    _imc_run(tmp_path)
    path = tmp_path / "rounds.jsonl"
    good = path.read_text()
    rec = json.loads(good.splitlines()[0])
    assert rec["verdict"] == "success" and rec["final"]
    path.write_text(good[: len(good) // 2])  # a kill in the middle of the write
    _imc_run(tmp_path)
    again = _lines(path)
    assert len(again) == 1 and again[0]["success"]
    assert again[0]["session"] != rec["session"]


def test_recorded_metrics_match_the_frozen_reference(tmp_path):
    """Initial and IMC rows of the run equal the published simulator's numbers (S10 data)."""
    from benchmark import loop
    from benchmark.agents.imc import IMCAgent
    from benchmark.cases import load_cases
    from benchmark.report import read_rounds, summary_rows

    ids = ("first_order_000018", "second_order_000014")
    cases = [c for c in load_cases("evaluation") if c.case_id in ids]
    loop.run(cases, IMCAgent(), tmp_path, loop.RunConfig(rounds=1, n_demonstrations=0), progress=False)
    rows = {r["case_id"]: r for r in summary_rows(read_rounds(tmp_path))}
    for c in cases:
        r = rows[c.case_id]
        assert r["success"] and r["first_success_round"] == 1
        assert (r["final_kp"], r["final_ki"], r["final_kd"]) == (c.imc_kp, c.imc_ki, c.imc_kd)
        assert r["init_iae"] == pytest.approx(c.reference["init_iae"], rel=1e-9)
        assert r["init_overshoot_pct"] == pytest.approx(c.reference["init_overshoot_pct"], rel=1e-9)
        assert r["final_iae"] == pytest.approx(c.reference["imc_iae"], rel=1e-9)
        assert r["final_sse_pct"] == pytest.approx(c.reference["imc_sse_pct"], rel=1e-6, abs=1e-12)
