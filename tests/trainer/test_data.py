"""`python -m trainer data` on small counts: schema, verified targets, split, exclusion, lengths."""

import collections
import json
import re

import numpy as np
import pytest

jaxsim = pytest.importorskip("jaxsim")

SIM = ["--sim-time", "4000", "--n-samples", "4001"]  # paper horizon, dt = 1 s to keep it fast


@pytest.fixture(scope="module")
def built(tmp_path_factory, request):
    from trainer.__main__ import main

    out = tmp_path_factory.mktemp("data")
    tok = request.getfixturevalue("tiny_model_dir")
    common = ["--out", str(out), "--n-demonstrations", "2", *SIM]
    # the generator path of the validation pool is tested with the generator; here the batched sampler
    assert main(["data", "validation", "--fopdt", "10", "--sopdt", "10", "--sampler", "train", *common]) == 0
    assert main(["data", "sft", "--fopdt", "20", "--sopdt", "20", "--eval-fraction", "0.25", "--tokenizer", tok,
                 "--max-length", "100000", *common]) == 0
    assert main(["data", "grpo", "--fopdt", "10", "--sopdt", "10", "--tokenizer", tok, "--max-prompt-length",
                 "100000", *common]) == 0
    return out


def _jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def _eval(recs, gains):
    cols = {c: np.array([r[c] for r in recs], dtype=float) for c in ("k", "t", "tau1", "tau2", "theta")}
    system = np.array([r["system"] for r in recs])
    g = np.array(gains, dtype=float)
    cfg = jaxsim.EvalConfig(sim=jaxsim.SimConfig(sim_time=4000.0, n_samples=4001))
    return jaxsim.evaluate(system, cols["k"], cols["t"], cols["tau1"], cols["tau2"], cols["theta"],
                           g[:, 0], g[:, 1], g[:, 2], config=cfg)


def _gains(text):
    m = re.fullmatch(r"P:(\S+); I:(\S+); D:(\S+)", text)
    assert m, text
    return [float(x) for x in m.groups()]


def test_sft_records_schema_targets_and_feedback(built):
    from benchmark.prompts import PROMPT_VERSION, canonical_reply
    from trainer.records import check_chat

    recs = _jsonl(built / "sft_train.jsonl") + _jsonl(built / "sft_eval.jsonl")
    assert recs and all(r["prompt_version"] == PROMPT_VERSION for r in recs)
    by_case = {}
    for r in recs:
        check_chat(r, r["id"])
        msgs = r["messages"]
        assistants = [m for m in msgs if m["role"] == "assistant"]
        assert len(assistants) == r["depth"] + 1 and (r["kind"] == "feedback") == (r["depth"] > 0)
        assert 0 <= r["depth"] <= 3
        assert msgs[-1]["content"] == canonical_reply(*r["target"])
        # the prompt shows exactly the (rounded) gains that were simulated
        assert canonical_reply(*r["initial"]) in msgs[1]["content"]
        by_case[r["case_id"]] = r
    assert len(by_case) == len(recs)
    # targets succeed and every intermediate gain set fails, re-simulated independently
    out = _eval(recs, [r["target"] for r in recs])
    assert out["success"].all()
    inter = [(r, _gains(m["content"])) for r in recs for m in r["messages"][2:-1] if m["role"] == "assistant"]
    assert inter, "no feedback turns were generated"
    out = _eval([r for r, _ in inter], [g for _, g in inter])
    assert not out["success"].any()
    kinds = collections.Counter(r["kind"] for r in recs)
    assert kinds["feedback"] >= 0.3 * len(recs) and kinds["initial"] >= 0.3 * len(recs)


def test_split_is_stratified_and_disjoint(built):
    train, ev = _jsonl(built / "sft_train.jsonl"), _jsonl(built / "sft_eval.jsonl")
    assert not {r["id"] for r in train} & {r["id"] for r in ev}
    m = json.loads((built / "sft_manifest.json").read_text())
    assert m["records"]["total"] == len(train) + len(ev)
    strata = collections.Counter((r["system"], r["kind"]) for r in train + ev)
    got = collections.Counter((r["system"], r["kind"]) for r in ev)
    for key, n in strata.items():
        assert got[key] == round(0.25 * n)
    assert m["files"]["sft_train.jsonl"] and m["token_preflight"]["rejected"] == 0
    assert m["seeds"] == {"fopdt": 81001, "sopdt": 82001}


def test_pools_are_apart_by_hash_and_distance(built):
    from benchmark.cases import (
        load_cases,
        nearest_distance,
        process_coordinates,
        read_cases,
    )

    sft = read_cases(built / "sft_cases.csv")
    grpo = read_cases(built / "grpo_cases.csv")
    val = read_cases(built / "validation_cases.csv")
    others = {"evaluation": load_cases("evaluation"), "demonstration": load_cases("demonstration")}
    for name, pool, refs in (("validation", val, others), ("sft", sft, {**others, "validation": val}),
                             ("grpo", grpo, {**others, "validation": val})):
        manifest = json.loads((built / f"{name}_manifest.json").read_text())
        assert manifest["exclusion"]["ok"] and set(manifest["exclusion"]["pools"]) == set(refs)
        for ref in refs.values():
            assert not {c.case_hash for c in pool} & {c.case_hash for c in ref}
            for system in ("fopdt", "sopdt"):
                d = nearest_distance(process_coordinates(pool, system), process_coordinates(ref, system))
                assert d.min() >= 0.02


def test_prompt_pools_carry_process_and_gains(built):
    from benchmark.prompts import canonical_reply

    for name in ("grpo_prompts", "validation"):
        recs = _jsonl(built / f"{name}.jsonl")
        assert len(recs) == 20
        for r in recs:
            assert [m["role"] for m in r["prompt"]] == ["system", "user"]
            assert canonical_reply(r["kp"], r["ki"], r["kd"]) in r["prompt"][1]["content"]
            assert np.isfinite(r["prev_iae"]) and not r["initial_success"]
        out = _eval(recs, [[r["kp"], r["ki"], r["kd"]] for r in recs])
        np.testing.assert_allclose(out["iae"], [r["prev_iae"] for r in recs], rtol=1e-12)
    m = json.loads((built / "grpo_manifest.json").read_text())
    assert m["distinct_processes"] == 20 and m["n_demonstrations"] == 2 and m["demonstrations_used"] == {"2": 20}


def test_long_prompts_drop_whole_demonstrations(built, tiny_model_dir):
    from transformers import AutoTokenizer

    from benchmark.cases import read_cases
    from trainer.data import eval_config, prompt_records
    from trainer.records import chat_token_length

    tok = AutoTokenizer.from_pretrained(tiny_model_dir)
    cases = read_cases(built / "validation_cases.csv")[:2]
    cfg = eval_config(4000.0, 4001)
    full, info = prompt_records(cases, cfg, n_demonstrations=3, tokenizer=None)
    n_full = chat_token_length(tok, full[0]["prompt"], add_generation_prompt=True)
    limit = n_full - 1
    cut, info = prompt_records(cases, cfg, n_demonstrations=3, tokenizer=tok, max_prompt_length=limit)
    assert all(chat_token_length(tok, r["prompt"], add_generation_prompt=True) <= limit for r in cut)
    assert sum(int(k) * v for k, v in info["demonstrations_used"].items()) < 3 * len(cases)
    assert "Example 1" in cut[0]["prompt"][1]["content"] or info["demonstrations_used"].get("0")
