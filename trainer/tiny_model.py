"""A tiny, randomly initialised Qwen3-architecture causal LM and a tokenizer built from scratch.

For tests and CPU smoke runs: ``build_tiny_model(folder)`` trains a byte-level BPE
tokenizer on a small corpus of prompt-like text with the ``tokenizers`` library (every
character is representable), adds the Qwen3 ChatML special tokens and a Qwen3-style
chat template (an empty think block when ``enable_thinking`` is false), builds a
2-layer ``Qwen3ForCausalLM`` with hidden size 32, and saves both with
``save_pretrained``, so they load through ``from_pretrained`` like a real checkpoint.
"""

from __future__ import annotations

CHAT_TEMPLATE = (
    "{%- for message in messages %}"
    "{{- '<|im_start|>' + message['role'] + '\\n' }}"
    "{%- if message['role'] == 'assistant' and loop.last %}{{- '<think>\\n\\n</think>\\n\\n' }}{%- endif %}"
    "{{- message['content'] + '<|im_end|>\\n' }}"
    "{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<|im_start|>assistant\\n' }}"
    "{%- if enable_thinking is defined and enable_thinking is false %}{{- '<think>\\n\\n</think>\\n\\n' }}{%- endif %}"
    "{%- endif %}"
)
SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]

_CORPUS = [
    "P:1.23456; I:0.00123456; D:12.3456",
    "Kp=0.5, Ki=0.001, Kd=3.2",
    "Act as a control-engineering assistant for PID tuning. Return only P:<value>; I:<value>; D:<value>.",
    ("Current PID gains and IAE; observed dead time; desired control style; overshoot settling time "
     "steady-state error crossings attenuation ratio oscillation period t63 response is slow"),
    "FOPDT SOPDT balanced aggressive conservative demonstration case feedback previous gains failed",
    "0123456789 . , ; : = % s e- e+ -",
]


def build_tiny_model(folder, seed: int = 0) -> str:
    """Writes a tokenizer and a random Qwen3 model to ``folder``; returns the path."""
    import torch
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen3Config, Qwen3ForCausalLM

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400,
        special_tokens=SPECIAL,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_CORPUS * 4, trainer=trainer)
    tok.add_tokens(["<think>", "</think>"])
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        chat_template=CHAT_TEMPLATE,
    )
    fast.save_pretrained(folder)

    torch.manual_seed(seed)
    config = Qwen3Config(
        vocab_size=len(fast),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        head_dim=16,
        max_position_embeddings=32768,
        tie_word_embeddings=True,
        eos_token_id=fast.eos_token_id,
        pad_token_id=fast.pad_token_id,
        bos_token_id=None,
    )
    model = Qwen3ForCausalLM(config)
    model.generation_config.eos_token_id = fast.eos_token_id
    model.generation_config.pad_token_id = fast.pad_token_id
    model.save_pretrained(folder)
    return str(folder)


def canonical_chats(n: int, seed: int = 0) -> list[dict]:
    import random

    rng = random.Random(seed)
    recs = []
    for i in range(n):
        kp, ki, kd = rng.uniform(0.5, 5), rng.uniform(0.001, 0.05), rng.uniform(1, 50)
        msgs = [
            {"role": "system", "content": "Act as a control-engineering assistant for PID tuning."},
            {"role": "user", "content": f"Current PID gains P:{2 * kp:.6g}; I:{ki:.6g}; D:{kd:.6g}. "
                                        "Return only P:<value>; I:<value>; D:<value>."},
            {"role": "assistant", "content": f"P:{kp:.6g}; I:{ki:.6g}; D:{kd:.6g}"},
        ]
        recs.append({"id": f"c{i}", "system": "fopdt", "kind": "initial", "depth": 0, "messages": msgs})
    return recs


def sft_on_canonical_replies(model_dir: str, folder, steps: int = 300) -> str:
    """A short SFT of a tiny model on ``canonical_chats`` (it then writes ``P:..; I:..; D:..``)."""
    from pathlib import Path

    from trainer.config import SFTRunConfig
    from trainer.records import write_jsonl
    from trainer.sft import run_sft

    d = Path(folder)
    recs = canonical_chats(32)
    write_jsonl(d / "train.jsonl", recs[:28])
    write_jsonl(d / "eval.jsonl", recs[28:])
    cfg = SFTRunConfig(model_name_or_path=str(model_dir), train_file=str(d / "train.jsonl"),
                       eval_file=str(d / "eval.jsonl"), output_dir=str(d / "out"), max_length=512, max_steps=steps,
                       per_device_train_batch_size=4, gradient_accumulation_steps=1, eval_steps=steps,
                       save_steps=steps, logging_steps=100, bf16=False, learning_rate=1e-2, warmup_ratio=0.0)
    return run_sft(cfg)["model"]
