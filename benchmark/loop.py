"""The observe-diagnose-adjust-validate loop of section 2.2, resumable.

For each case: render the initial prompt from the initial controller's response,
ask the agent, parse the reply with jaxsim's parser, validate the gains in the
simulator, and either stop (accepted) or send the measured outcome back as
feedback, for up to `rounds` rounds. Cases run in batches: one agent call and one
batched simulation per round for every active case of the batch.

Results: `rounds.jsonl` gets one line per case and round, flushed after every
round; the last line of a case carries `"final": true`. A run restarted on the same
directory keeps the cases that have a final line, drops the partial lines of the
others and runs only those. `summary.csv` (one row per case) is rebuilt from the
JSONL at the end.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import jaxsim
from benchmark import prompts
from benchmark.agents.base import Agent, Reply, TurnRequest
from benchmark.cases import Case, columns, write_cases
from jaxsim.config import SimConfig

ROUNDS_FILE = "rounds.jsonl"
SUMMARY_FILE = "summary.csv"
META_FILE = "run.json"
CASES_FILE = "cases.csv"

# Metric columns of jaxsim.evaluate kept in every round record.
METRIC_KEYS = (
    "finite", "iae", "overshoot_pct", "sse_pct", "settling_time", "settled", "success",
    "crossings", "t63", "attenuation_ratio", "oscillation_period", "control_rms",
    "routh_stable", "phase_margin_deg", "crossover_rad_s", "gain_margin", "delay_margin_s",
    "reward", "failure_reason",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Settings of one benchmark run (recorded in run.json; a resume must match).

    Attributes:
      rounds: tuning rounds per case (8 in the paper).
      variant: prompt variant, full | kpi3 | numeric8.
      style: requested style, balanced | aggressive | conservative.
      n_demonstrations: demonstrations in the initial prompt (10 in the paper).
      sim_time, n_samples: simulation horizon (s) and samples (4000 s, 40001).
    """

    rounds: int = 8
    variant: str = "full"
    style: str = "balanced"
    n_demonstrations: int = 10
    sim_time: float = 4000.0
    n_samples: int = 40001

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {self.rounds!r}")
        if self.variant not in prompts.VARIANTS:
            raise ValueError(f"variant must be one of {prompts.VARIANTS}, got {self.variant!r}")
        if self.style not in prompts.STYLES:
            raise ValueError(f"style must be one of {prompts.STYLES}, got {self.style!r}")

    def eval_config(self):
        sim = SimConfig(sim_time=self.sim_time, n_samples=self.n_samples)
        return jaxsim.EvalConfig(sim=sim)


def _clean(v: Any) -> Any:
    """JSON-safe scalar: numpy -> Python, NaN/inf -> None."""
    if isinstance(v, (np.generic,)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def evaluate_gains(cases: Sequence[Case], gains: np.ndarray, prev_iae, config: RunConfig) -> dict:
    """jaxsim.evaluate on the cases' processes with the given [n, 3] gains."""
    col = columns(cases, gains="none")
    return jaxsim.evaluate(
        col["system"], col["k"], col["t"], col["tau1"], col["tau2"], col["theta"],
        gains[:, 0], gains[:, 1], gains[:, 2], prev_iae=prev_iae, config=config.eval_config(),
    )  # fmt: skip


def _metrics(out: dict, i: int) -> dict:
    return {k: _clean(out[k][i]) for k in METRIC_KEYS if k in out}


@dataclasses.dataclass
class _CaseState:
    case: Case
    messages: list[dict[str, str]]
    obs: prompts.Observation
    gains: tuple[float, float, float]
    history: list
    init: dict
    done: bool = False


def _read_lines(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a kill: everything after it is discarded
    return out


def finished_records(path: Path) -> dict[str, list[dict]]:
    """Round records of the cases that have a final line, by case_id."""
    by_case: dict[str, list[dict]] = {}
    for rec in _read_lines(path):
        by_case.setdefault(rec["case_id"], []).append(rec)
    return {c: recs for c, recs in by_case.items() if any(r.get("final") for r in recs)}


def _meta(cases: Sequence[Case], agent: Agent, config: RunConfig) -> dict:
    return {
        "prompt_version": prompts.PROMPT_VERSION,
        "config": dataclasses.asdict(config),
        "agent": agent.describe(),
        "n_cases": len(cases),
        "case_hashes": [c.case_hash for c in cases],
    }


def _check_resume(out_dir: Path, meta: dict) -> None:
    path = out_dir / META_FILE
    if not path.exists():
        return
    old = json.loads(path.read_text())
    for key in ("prompt_version", "config"):
        if old.get(key) != meta[key]:
            raise ValueError(
                f"{out_dir}: cannot resume, run.json field {key!r} is {old.get(key)!r}, "
                f"this run has {meta[key]!r} (use a new output directory)"
            )
    if old.get("agent", {}).get("name") != meta["agent"]["name"]:
        raise ValueError(
            f"{out_dir}: cannot resume, run.json agent {old['agent'].get('name')!r} "
            f"differs from {meta['agent']['name']!r}"
        )


def run(
    cases: Sequence[Case],
    agent: Agent,
    out_dir: str | os.PathLike,
    config: RunConfig = RunConfig(),
    *,
    batch_size: int | None = None,
    progress: bool = True,
) -> Path:
    """Run (or resume) the benchmark of `agent` on `cases`; returns the run directory."""
    from benchmark.report import write_summary  # report reads what the loop writes

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = _meta(cases, agent, config)
    _check_resume(out, meta)
    (out / META_FILE).write_text(json.dumps(meta, indent=1))
    write_cases(out / CASES_FILE, cases)

    rounds_path = out / ROUNDS_FILE
    done = finished_records(rounds_path)
    tmp = rounds_path.with_suffix(".tmp")
    with open(tmp, "w") as f:
        for recs in done.values():
            f.writelines(json.dumps(rec) + "\n" for rec in recs)
    os.replace(tmp, rounds_path)

    pending = [c for c in cases if c.case_id not in done]
    bar = _progress(len(cases), len(done), done, progress)
    session = uuid.uuid4().hex[:12]
    bs = batch_size or agent.batch_size
    try:
        with open(rounds_path, "a") as f:
            for start in range(0, len(pending), bs):
                _run_batch(pending[start : start + bs], agent, config, f, session, bar)
    finally:
        if bar is not None:
            bar.close()
    write_summary(out)
    return out


class _Bar:
    def __init__(self, total: int, done: dict, enabled: bool):
        from tqdm.auto import tqdm

        self.ok = sum(any(r.get("success") for r in recs) for recs in done.values())
        self.bad = len(done) - self.ok
        self.tqdm = tqdm(total=total, initial=len(done), desc="cases", unit="case",
                         disable=not enabled, dynamic_ncols=True)
        self._post()

    def _post(self) -> None:
        self.tqdm.set_postfix(success=self.ok, failed=self.bad, refresh=False)

    def finish(self, success: bool) -> None:
        self.ok += bool(success)
        self.bad += not success
        self._post()
        self.tqdm.update(1)

    def close(self) -> None:
        self.tqdm.close()


def _progress(total: int, n_done: int, done: dict, enabled: bool):
    return _Bar(total, done, enabled)


def _initial_states(batch: Sequence[Case], config: RunConfig) -> list[_CaseState]:
    gains = np.array([[c.init_kp, c.init_ki, c.init_kd] for c in batch], dtype=np.float64)
    out = evaluate_gains(batch, gains, None, config)
    states = []
    for i, c in enumerate(batch):
        obs = prompts.observation_from_eval(out, i)
        msgs = prompts.initial_messages(obs, config.style, config.variant, config.n_demonstrations)
        init = {"kp": c.init_kp, "ki": c.init_ki, "kd": c.init_kd, **_metrics(out, i)}
        g = (c.init_kp, c.init_ki, c.init_kd)
        states.append(_CaseState(c, msgs, obs, g, [(*g, obs)], init))
    return states


def _safe_propose(agent: Agent, reqs: list[TurnRequest]) -> list[Reply]:
    try:
        replies = list(agent.propose(reqs))
    except Exception as e:  # an agent bug must not end the run
        return [Reply("", error=f"agent_exception: {type(e).__name__}: {e}") for _ in reqs]
    if len(replies) != len(reqs):
        return [Reply("", error="agent_reply_count") for _ in reqs]
    return replies


def _run_batch(batch, agent: Agent, config: RunConfig, f, session: str, bar) -> None:
    states = _initial_states(batch, config)
    for rnd in range(1, config.rounds + 1):
        active = [s for s in states if not s.done]
        if not active:
            break
        # The prompt of this round: what was appended since the agent's last reply.
        reqs = [
            TurnRequest(s.case, rnd, list(s.messages), s.obs, list(s.history), config.style,
                        config.variant)
            for s in active
        ]
        t0 = time.perf_counter()
        replies = _safe_propose(agent, reqs)
        wall = time.perf_counter() - t0

        parsed = []
        for rep in replies:
            p = jaxsim.parse_completion(rep.text, truncated=rep.truncated) if not rep.error else None
            parsed.append(p)
        valid = [
            p is not None and p.parsed and p.kp > 0 and p.ki >= 0 and p.kd >= 0 for p in parsed
        ]
        idx = [i for i, v in enumerate(valid) if v]
        out = None
        if idx:
            gains = np.array([[parsed[i].kp, parsed[i].ki, parsed[i].kd] for i in idx])
            prev = np.array([active[i].obs.iae for i in idx])
            out = evaluate_gains([active[i].case for i in idx], gains, prev, config)
        row_of = {i: j for j, i in enumerate(idx)}

        for i, (s, rep, p) in enumerate(zip(active, replies, parsed)):
            prompt = _new_messages(s.messages)
            metrics = None
            note = None
            prev_iae = s.obs.iae
            if rep.error:
                verdict = "agent_error"
            elif not p.parsed:
                verdict, note = "parse_error", prompts.PARSE_ERROR_NOTE
            elif not valid[i]:
                verdict, note = "invalid_sign", prompts.INVALID_SIGN_NOTE
            else:
                j = row_of[i]
                metrics = _metrics(out, j)
                obs = prompts.observation_from_eval(out, j)
                s.obs, s.gains = obs, (p.kp, p.ki, p.kd)
                s.history.append((p.kp, p.ki, p.kd, obs))
                verdict = "success" if metrics["success"] else (
                    "diverged" if not metrics["finite"] else "fail")
            success = verdict == "success"
            final = success or rnd == config.rounds
            rec = {
                "session": session, "case_id": s.case.case_id, "case_hash": s.case.case_hash,
                "system": s.case.system, "round": rnd, "final": final, "verdict": verdict,
                "success": success, "prompt": prompt, "reply": rep.text, "error": rep.error,
                "truncated": rep.truncated, "attempts": rep.attempts,
                "latency_s": rep.latency_s, "round_wall_s": wall,
                "prompt_tokens": rep.prompt_tokens, "completion_tokens": rep.completion_tokens,
                "parsed": bool(p.parsed) if p is not None else False,
                "canonical": bool(p.canonical) if p is not None else False,
                "kp": _clean(p.kp) if p is not None else None,
                "ki": _clean(p.ki) if p is not None else None,
                "kd": _clean(p.kd) if p is not None else None,
                "applied": metrics is not None, "metrics": metrics,
                "current": {"kp": s.gains[0], "ki": s.gains[1], "kd": s.gains[2],
                            **{k: _clean(getattr(s.obs, k)) for k in
                               ("iae", "overshoot_pct", "sse_pct", "settled", "finite")}},
                "init": s.init,
            }  # fmt: skip
            f.write(json.dumps(rec) + "\n")
            if final:
                s.done = True
                if bar is not None:
                    bar.finish(success)
                continue
            if rep.error:
                continue  # the same request is sent again next round
            s.messages = s.messages + [
                {"role": "assistant", "content": rep.text},
                prompts.feedback_message(
                    s.obs, config.variant, style=config.style,
                    previous_iae=prev_iae if metrics is not None else None, note=note,
                ),
            ]
        f.flush()
        os.fsync(f.fileno())


def _new_messages(messages: list[dict[str, str]]) -> list[dict[str, str]]:
    """The messages of this round: all of them in round 1, else the last user message."""
    if all(m["role"] != "assistant" for m in messages):
        return messages
    return messages[-1:]
