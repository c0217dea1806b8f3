"""The hf agent on a tiny randomly initialised Qwen3 model with a tokenizer built here."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
tokenizers = pytest.importorskip("tokenizers")

CHAT_TEMPLATE = (
    "{% for m in messages %}<|im_start|>{{ m['role'] }}\n{{ m['content'] }}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n"
    "{% if enable_thinking is defined and not enable_thinking %}<think>\n\n</think>\n\n{% endif %}"
    "{% endif %}"
)


@pytest.fixture(scope="module")
def tiny_model_dir(tmp_path_factory):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    d = tmp_path_factory.mktemp("tiny-qwen3")
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    special = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<think>", "</think>"]
    trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=special,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    corpus = ["P:1.5; I:0.01; D:20", "Overshoot: 24.4% -> excessive overshoot", "Current gains",
              "the response diverged", "Settling time (5% band): 2257.3 s"] * 20
    tok.train_from_iterator(corpus, trainer)
    fast = transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>",
    )
    fast.chat_template = CHAT_TEMPLATE
    fast.save_pretrained(d)
    config = transformers.Qwen3Config(
        vocab_size=len(fast), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
        num_attention_heads=2, num_key_value_heads=1, head_dim=16, max_position_embeddings=8192,
        eos_token_id=fast.eos_token_id, pad_token_id=fast.pad_token_id, tie_word_embeddings=True,
    )  # fmt: skip
    torch.manual_seed(0)
    transformers.Qwen3ForCausalLM(config).save_pretrained(d)
    return d


def _requests(n):
    from benchmark.agents.base import TurnRequest

    msgs = [[{"role": "system", "content": "background"},
             {"role": "user", "content": "state " + "x" * (7 * i)}] for i in range(n)]
    return [TurnRequest(case=None, round=1, messages=m, observation=None, history=[]) for m in msgs]


def test_greedy_generation_is_deterministic_and_batched(tiny_model_dir):
    from benchmark.agents.hf import HFAgent

    agent = HFAgent(str(tiny_model_dir), max_new_tokens=6, batch_size=3, device="cpu", dtype="float32")
    reqs = _requests(3)
    a = agent.propose(reqs)
    b = agent.propose(reqs)
    assert [r.text for r in a] == [r.text for r in b]
    assert all(r.error == "" and 1 <= r.completion_tokens <= 6 for r in a)
    assert all(r.truncated == (r.completion_tokens == 6) for r in a)
    # the prompt went through the chat template with thinking disabled
    text = agent._prompt(reqs[0].messages)
    assert text.endswith("<|im_start|>assistant\n<think>\n\n</think>\n\n")
    assert a[0].prompt_tokens == len(agent.tokenizer(text, add_special_tokens=False)["input_ids"])
    # left padding: a prompt batched with longer ones gives the same greedy reply alone
    single = HFAgent(str(tiny_model_dir), max_new_tokens=6, batch_size=1, device="cpu", dtype="float32")
    assert [r.text for r in single.propose(reqs)] == [r.text for r in a]


def test_hf_agent_through_the_loop(tiny_model_dir, tmp_path):
    jaxsim = pytest.importorskip("jaxsim")
    if not hasattr(jaxsim, "evaluate"):
        pytest.skip("jaxsim.evaluate not available")
    import json

    from benchmark import loop
    from benchmark.agents.hf import HFAgent
    from benchmark.cases import load_cases

    cases = [c for c in load_cases("evaluation", "sopdt") if c.case_id == "second_order_000052"]
    config = loop.RunConfig(rounds=2, n_demonstrations=0, sim_time=400.0, n_samples=4001)
    agent = HFAgent(str(tiny_model_dir), max_new_tokens=8, device="cpu", dtype="float32")
    loop.run(cases, agent, tmp_path, config, progress=False)
    recs = [json.loads(x) for x in (tmp_path / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in recs] == [1, 2]
    # a random model's reply is recorded whatever it is; no crash
    assert all(r["verdict"] in ("parse_error", "invalid_sign", "fail", "diverged", "success") for r in recs)
    assert all(r["completion_tokens"] is not None for r in recs)
