"""The openai agent against a scripted OpenAI-compatible server over real HTTP."""

from __future__ import annotations

import json
import threading

import pytest

from benchmark.agents.openai_chat import OpenAIChatAgent
from tests.benchmark.scripted_server import Action, ScriptedServer, completion, error

MSGS = [{"role": "system", "content": "background"}, {"role": "user", "content": "state"}]


def _agent(server, **kw):
    kw.setdefault("backoff", 0.01)
    kw.setdefault("timeout", 5.0)
    return OpenAIChatAgent("scripted-model", base_url=server.base_url, api_key_env="PIDTUNE_TEST_KEY", **kw)


def test_success_sends_paper_settings(monkeypatch):
    monkeypatch.setenv("PIDTUNE_TEST_KEY", "sk-test-123")
    with ScriptedServer(lambda body, n: Action(completion("P:1.5; I:0.01; D:20"))) as srv:
        agent = _agent(srv, seed=42)
        rep = agent.chat(MSGS)
        agent.close()
    assert (rep.text, rep.error, rep.attempts) == ("P:1.5; I:0.01; D:20", "", 1)
    assert (rep.prompt_tokens, rep.completion_tokens, rep.truncated) == (11, 7, False)
    req = srv.requests[0]
    assert req["headers"]["authorization"] == "Bearer sk-test-123"
    body = req["json"]
    assert body["model"] == "scripted-model" and body["messages"] == MSGS
    assert body["temperature"] == 0.1 and body["top_p"] == 0.1 and body["seed"] == 42
    assert body["chat_template_kwargs"] == {"enable_thinking": False}
    assert body["enable_thinking"] is False


def test_5xx_is_retried_then_recorded():
    script = lambda body, n: error(503) if n == 0 else Action(completion("P:1; I:0; D:0"))
    with ScriptedServer(script) as srv:
        rep = _agent(srv).chat(MSGS)
    assert rep.error == "" and rep.attempts == 2 and rep.text == "P:1; I:0; D:0"

    with ScriptedServer(lambda body, n: error(500)) as srv:
        rep = _agent(srv, max_retries=2).chat(MSGS)
    assert (rep.error, rep.attempts, rep.text) == ("http_500", 3, "")
    assert len(srv.requests) == 3


def test_client_errors_are_not_retried():
    with ScriptedServer(lambda body, n: error(401, "bad key")) as srv:
        rep = _agent(srv, thinking="server").chat(MSGS)
    assert (rep.error, rep.attempts) == ("http_401", 1)
    assert len(srv.requests) == 1


def test_server_rejecting_thinking_switch_gets_plain_requests():
    def script(body, n):
        if "chat_template_kwargs" in body:
            return error(400, "unknown field chat_template_kwargs")
        return Action(completion("P:2; I:0.1; D:1"))

    with ScriptedServer(script) as srv:
        agent = _agent(srv)
        assert agent.chat(MSGS).text == "P:2; I:0.1; D:1"
        assert agent.chat(MSGS).text == "P:2; I:0.1; D:1"
    assert [("chat_template_kwargs" in r["json"]) for r in srv.requests] == [True, False, False]


def test_timeouts_are_retried_then_recorded():
    script = lambda body, n: Action(completion("P:1; I:0; D:0"), delay=0.8 if n == 0 else 0.0)
    with ScriptedServer(script) as srv:
        rep = _agent(srv, timeout=0.5).chat(MSGS)
    assert rep.error == "" and rep.attempts == 2

    with ScriptedServer(lambda body, n: Action(completion("x"), delay=0.8)) as srv:
        rep = _agent(srv, timeout=0.3, max_retries=1).chat(MSGS)
    assert (rep.error, rep.attempts, rep.text) == ("timeout", 2, "")


@pytest.mark.parametrize(
    "action, kind",
    [
        (Action(b"this is not json"), "malformed_response"),
        (Action({"object": "chat.completion", "choices": []}), "malformed_response"),
        (Action(completion(None, refusal="I cannot help with that")), "refusal"),
        (Action(completion("", finish_reason="stop")), "empty_reply"),
        (Action(completion("blocked", finish_reason="content_filter")), "refusal"),
    ],
)
def test_malformed_and_refused_replies_are_recorded(action, kind):
    with ScriptedServer(lambda body, n: action) as srv:
        rep = _agent(srv, max_retries=0).chat(MSGS)
    assert rep.error == kind


def test_length_limit_marks_truncated():
    with ScriptedServer(lambda b, n: Action(completion("P:1; I:0.", finish_reason="length"))) as srv:
        rep = _agent(srv).chat(MSGS)
    assert rep.truncated and rep.error == ""


def test_concurrency_limit():
    from benchmark.agents.base import TurnRequest

    with ScriptedServer(lambda b, n: Action(completion(f"P:{n + 1}; I:0; D:0"), delay=0.2)) as srv:
        agent = _agent(srv, concurrency=2)
        reqs = [TurnRequest(case=None, round=1, messages=MSGS, observation=None, history=[])
                for _ in range(6)]
        replies = agent.propose(reqs)
        agent.close()
    assert len(replies) == 6 and all(r.error == "" for r in replies)
    assert srv.max_in_flight == 2


# ---------------------------------------------------------------------------
# Through the loop: success, feedback rounds and failures as round outcomes
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fast_case():
    from benchmark.cases import load_cases

    # SOPDT C4 of the paper (Table 1): settles well inside a 400 s horizon.
    return [c for c in load_cases("evaluation", "sopdt") if c.case_id == "second_order_000052"]


def _config(rounds=4):
    from benchmark.loop import RunConfig

    return RunConfig(rounds=rounds, n_demonstrations=2, sim_time=400.0, n_samples=4001)


def _imc_reply(case):
    from benchmark.agents.imc import imc_reference
    from benchmark.prompts import canonical_reply

    return canonical_reply(*imc_reference([case])[0])


def _records(run_dir):
    return [json.loads(line) for line in open(run_dir / "rounds.jsonl")]


def test_loop_feedback_rounds_until_success(tmp_path, fast_case):
    from benchmark import loop

    case = fast_case[0]
    good = _imc_reply(case)
    replies = ["I would rather not say.", f"P:{case.init_kp}; I:{case.init_ki}; D:{case.init_kd}", good]
    lock = threading.Lock()

    def script(body, n):
        with lock:
            return Action(completion(replies[min(n, len(replies) - 1)]))

    with ScriptedServer(script) as srv:
        agent = _agent(srv)
        loop.run(fast_case, agent, tmp_path, _config(), progress=False)
        agent.close()
    recs = _records(tmp_path)
    assert [r["verdict"] for r in recs] == ["parse_error", "fail", "success"]
    assert recs[-1]["final"] and not any(r["final"] for r in recs[:-1])
    # round 2 carries the parse-error feedback; round 3 the measured outcome of the initial gains
    msgs2, msgs3 = srv.requests[1]["json"]["messages"], srv.requests[2]["json"]["messages"]
    assert msgs2[-2] == {"role": "assistant", "content": replies[0]}
    assert "could not be read as a PID triplet" in msgs2[-1]["content"]
    assert "Measured outcome of the gains now in the loop" in msgs3[-1]["content"]
    assert "Example" not in msgs3[-1]["content"]  # no demonstrations in feedback
    assert len(msgs3) == 6 and msgs3[-2]["content"] == replies[1]
    assert recs[1]["metrics"]["iae"] == pytest.approx(recs[1]["init"]["iae"], rel=1e-12)
    assert recs[2]["prompt"] == [msgs3[-1]]
    from benchmark.report import summary_rows

    (row,) = summary_rows(recs)
    assert row["success"] and row["first_success_round"] == 3 and row["n_parse_errors"] == 1
    assert row["final_kp"] == pytest.approx(float(good.split(";")[0][2:]))


def test_loop_records_server_failures_as_round_outcomes(tmp_path, fast_case):
    from benchmark import loop

    def script(body, n):
        if n == 0:
            return error(500)
        if n == 1:
            return Action(b"{not json")
        return Action(completion(_imc_reply(fast_case[0])))

    with ScriptedServer(script) as srv:
        agent = _agent(srv, max_retries=0)
        loop.run(fast_case, agent, tmp_path, _config(), progress=False)
        agent.close()
    recs = _records(tmp_path)
    assert [(r["verdict"], r["error"]) for r in recs] == [
        ("agent_error", "http_500"), ("agent_error", "malformed_response"), ("success", "")]
    # after a failed request the same chat is sent again
    assert srv.requests[0]["json"]["messages"] == srv.requests[2]["json"]["messages"]
