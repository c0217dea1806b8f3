"""Two SFT steps on the tiny model: weights change, and only the final assistant turn is a target."""

import json

import pytest

from trainer.config import SFTRunConfig
from trainer.records import write_jsonl

pytestmark = pytest.mark.train


def _chat(i, depth):
    msgs = [{"role": "user", "content": f"Current PID gains P:{1 + i}; I:0.01; D:3. overshoot 45% case {i}"}]
    for d in range(depth):
        msgs += [
            {"role": "assistant", "content": f"P:{2 + d}; I:0.02; D:4"},
            {"role": "user", "content": f"The previous gains failed: overshoot {20 - d}%"},
        ]
    msgs.append({"role": "assistant", "content": f"P:0.{i + 1}2345; I:0.00{i + 1}; D:1{i}.5"})
    return {"id": f"r{i}", "messages": msgs, "system": "fopdt", "kind": "feedback" if depth else "initial",
            "depth": depth}


@pytest.fixture()
def sft_files(tmp_path):
    train = tmp_path / "data" / "sft_train.jsonl"
    evalf = tmp_path / "data" / "sft_eval.jsonl"
    write_jsonl(train, [_chat(i, i % 3) for i in range(6)])
    write_jsonl(evalf, [_chat(7, 0), _chat(8, 2)])
    return train, evalf


def _cfg(model, train, evalf, out, **kw):
    base = dict(model_name_or_path=model, train_file=str(train), eval_file=str(evalf), output_dir=str(out),
                max_length=512, max_steps=2, gradient_accumulation_steps=2, eval_steps=1, save_steps=1,
                logging_steps=1, bf16=False, learning_rate=1e-3, warmup_ratio=0.0)
    base.update(kw)
    return SFTRunConfig(**base)


def test_only_final_assistant_turn_is_a_target(tiny_model_dir, sft_files, tmp_path):
    from trainer.sft import build_trainer

    train, evalf = sft_files
    trainer = build_trainer(_cfg(tiny_model_dir, train, evalf, tmp_path / "out"))
    tok = trainer.processing_class
    recs = [json.loads(line) for line in train.read_text().splitlines()]
    by_prompt_len = sorted(recs, key=lambda r: r["id"])
    for row, rec in zip(trainer.train_dataset, by_prompt_len):
        ids, labels = row["input_ids"], row["labels"]
        target = [t for t in labels if t != -100]
        assert tok.decode(target) == rec["messages"][-1]["content"] + "<|im_end|>\n"
        # the intermediate assistant turns are in the input but carry no loss
        assert all(m["content"] in tok.decode(ids) for m in rec["messages"])


def test_two_steps_change_weights_and_restore_best(tiny_model_dir, sft_files, tmp_path):
    import torch
    from transformers import AutoModelForCausalLM

    from trainer.sft import MANIFEST, run_sft

    train, evalf = sft_files
    before = AutoModelForCausalLM.from_pretrained(tiny_model_dir).state_dict()
    manifest = run_sft(_cfg(tiny_model_dir, train, evalf, tmp_path / "out"))
    assert manifest["global_step"] == 2
    assert [h["step"] for h in manifest["eval_history"]] == [1, 2]
    best_loss = min(h["eval_loss"] for h in manifest["eval_history"])
    assert manifest["best_eval_loss"] == pytest.approx(best_loss)
    after = AutoModelForCausalLM.from_pretrained(tmp_path / "out" / "best").state_dict()
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert changed, "two SFT steps left every weight unchanged"
    saved = json.loads((tmp_path / "out" / "best" / MANIFEST).read_text())
    assert saved["data"]["train_records"] == 6 and saved["loss"].startswith("final assistant turn")


def test_overlong_records_are_rejected(tiny_model_dir, sft_files, tmp_path):
    from trainer.sft import build_trainer

    train, evalf = sft_files
    with pytest.raises(ValueError, match="exceed the 20-token limit"):
        build_trainer(_cfg(tiny_model_dir, train, evalf, tmp_path / "out", max_length=20))
