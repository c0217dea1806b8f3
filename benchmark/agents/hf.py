"""A local transformers model directory: batched generation, greedy by default.

torch and transformers are imported when the agent is built, so the rest of the
benchmark runs without them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from benchmark.agents.base import Agent, Reply, TurnRequest


class HFAgent(Agent):
    """Chat generation with a causal LM and its tokenizer's chat template.

    Args:
      model_dir: a directory `from_pretrained` can load (model + tokenizer).
      max_new_tokens: completion token limit (64 as in the GRPO settings).
      batch_size: prompts per `generate` call.
      do_sample, temperature, top_p: sampling (greedy by default).
      device: "cpu", "cuda", ... (default: cuda when available).
      dtype: torch dtype name ("auto", "float32", "bfloat16").
      enable_thinking: passed to chat templates that understand it (Qwen3).
      seed: torch seed set before every batch when sampling.
    """

    name = "hf"

    def __init__(
        self,
        model_dir: str,
        max_new_tokens: int = 64,
        batch_size: int = 8,
        do_sample: bool = False,
        temperature: float = 0.1,
        top_p: float = 0.1,
        device: str | None = None,
        dtype: str = "auto",
        enable_thinking: bool = False,
        seed: int = 42,
    ):
        import torch
        import transformers

        self._torch = torch
        self.model_dir = str(model_dir)
        self.max_new_tokens = max_new_tokens
        self.batch_size = batch_size
        self.do_sample = do_sample
        self.temperature = temperature
        self.top_p = top_p
        self.enable_thinking = enable_thinking
        self.seed = seed
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.tokenizer = transformers.AutoTokenizer.from_pretrained(self.model_dir)
        self.tokenizer.padding_side = "left"
        if self.tokenizer.pad_token is None:
            self.tokenizer.pad_token = self.tokenizer.eos_token
        torch_dtype = dtype if dtype == "auto" else getattr(torch, dtype)
        self.model = transformers.AutoModelForCausalLM.from_pretrained(
            self.model_dir, dtype=torch_dtype
        ).to(self.device)
        self.model.eval()

    def describe(self) -> dict:
        return {
            "name": self.name, "model_dir": self.model_dir,
            "max_new_tokens": self.max_new_tokens, "do_sample": self.do_sample,
            "temperature": self.temperature, "top_p": self.top_p,
            "enable_thinking": self.enable_thinking, "seed": self.seed,
        }  # fmt: skip

    def _prompt(self, messages) -> str:
        try:
            return self.tokenizer.apply_chat_template(
                messages, tokenize=False, add_generation_prompt=True,
                enable_thinking=self.enable_thinking,
            )  # fmt: skip
        except TypeError:
            return self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)

    def propose(self, requests: Sequence[TurnRequest]) -> list[Reply]:
        out: list[Reply] = []
        for start in range(0, len(requests), self.batch_size):
            out += self._generate([r.messages for r in requests[start : start + self.batch_size]])
        return out

    def _generate(self, chats) -> list[Reply]:
        torch = self._torch
        t0 = time.perf_counter()
        texts = [self._prompt(m) for m in chats]
        enc = self.tokenizer(texts, return_tensors="pt", padding=True, add_special_tokens=False)
        enc = {k: v.to(self.device) for k, v in enc.items()}
        kwargs = dict(max_new_tokens=self.max_new_tokens, do_sample=self.do_sample,
                      pad_token_id=self.tokenizer.pad_token_id)
        if self.do_sample:
            torch.manual_seed(self.seed)
            kwargs.update(temperature=self.temperature, top_p=self.top_p)
        else:
            kwargs.update(temperature=None, top_p=None, top_k=None)
        with torch.no_grad():
            gen = self.model.generate(**enc, **kwargs)
        new = gen[:, enc["input_ids"].shape[1]:]
        eos = self.model.generation_config.eos_token_id
        eos_ids = set(eos if isinstance(eos, (list, tuple)) else [eos]) - {None}
        eos_ids.add(self.tokenizer.eos_token_id)
        dt = (time.perf_counter() - t0) / len(chats)
        replies = []
        for i in range(len(chats)):
            ids = new[i].tolist()
            stop = next((j for j, t in enumerate(ids) if t in eos_ids), None)
            n_tokens = len(ids) if stop is None else stop + 1
            text = self.tokenizer.decode(ids[: n_tokens], skip_special_tokens=True)
            replies.append(Reply(
                text, latency_s=dt, prompt_tokens=int(enc["attention_mask"][i].sum()),
                completion_tokens=n_tokens, truncated=stop is None,
            ))  # fmt: skip
        return replies

    def close(self) -> None:
        del self.model
