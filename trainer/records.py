"""JSONL records shared by the data command and the training processes.

SFT record (one chat, OpenAI messages schema)::

    {"messages": [{"role": "user", "content": ...}, {"role": "assistant", ...}, ...],
     "id", "system", "kind" ("initial" | "feedback"), "depth" (feedback turns), "case_hash", ...}

Prompt record (GRPO training pool and validation pool)::

    {"prompt": [messages up to the task], "id", "system", "k", "t", "tau1", "tau2",
     "theta", "kp", "ki", "kd", "prev_iae", "case_hash"}

Unused process parameters are NaN (``t`` for SOPDT, ``tau1``/``tau2`` for FOPDT);
Python's json module writes and reads NaN, which is why these files are read with it
rather than with a strict JSON parser. No torch and no JAX here.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

PROCESS_COLUMNS = ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd", "prev_iae")


def write_jsonl(path: str | os.PathLike, records: Iterable[dict]) -> int:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with path.open("w") as fh:
        for rec in records:
            fh.write(json.dumps(rec, separators=(",", ":")) + "\n")
            n += 1
    return n


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"records file not found: {path}")
    out = []
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            if line.strip():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError as err:
                    raise ValueError(f"{path}:{lineno}: not a JSON record ({err})") from None
    return out


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_chat(rec: dict, where: str) -> None:
    """Validates one SFT record: alternating user/assistant, ending on the assistant target."""
    msgs = rec.get("messages")
    if not isinstance(msgs, list) or len(msgs) < 2:
        raise ValueError(f"{where}: 'messages' must be a list of at least 2 messages")
    roles = [m.get("role") for m in msgs]
    body = roles[1:] if roles[0] == "system" else roles
    if body[0] != "user" or body[-1] != "assistant":
        raise ValueError(f"{where}: a chat must start with a user turn and end with the assistant target, got {roles}")
    for i, (a, b) in enumerate(zip(body, body[1:])):
        if a == b:
            raise ValueError(f"{where}: roles must alternate user/assistant, got {roles}")
    for m in msgs:
        if not isinstance(m.get("content"), str) or not m["content"]:
            raise ValueError(f"{where}: every message needs a non-empty string 'content'")


def to_prompt_completion(rec: dict, enable_thinking: bool = False) -> dict:
    """Splits a chat so that only the final assistant turn carries the loss."""
    msgs = rec["messages"]
    return {
        "prompt": msgs[:-1],
        "completion": msgs[-1:],
        "chat_template_kwargs": {"enable_thinking": enable_thinking},
    }


def _ids(out: Any) -> list[int]:
    # transformers 5 returns a BatchEncoding from apply_chat_template(tokenize=True)
    if isinstance(out, dict) or hasattr(out, "keys"):
        out = out["input_ids"]
    return list(out)


def chat_token_length(tokenizer, messages: Sequence[dict], add_generation_prompt: bool = False,
                      enable_thinking: bool = False) -> int:
    return len(_ids(tokenizer.apply_chat_template(
        list(messages), tokenize=True, add_generation_prompt=add_generation_prompt,
        enable_thinking=enable_thinking)))


def preflight_lengths(tokenizer, chats: Sequence[Sequence[dict]], limit: int, *, add_generation_prompt: bool,
                      enable_thinking: bool = False, ids: Sequence[str] | None = None, what: str = "record"
                      ) -> list[int]:
    """Token length of every chat; raises naming the offenders if any exceeds ``limit``."""
    lengths = [chat_token_length(tokenizer, c, add_generation_prompt, enable_thinking) for c in chats]
    over = [(ids[i] if ids else i, n) for i, n in enumerate(lengths) if n > limit]
    if over:
        raise ValueError(f"{len(over)} {what}(s) exceed the {limit}-token limit (rejected, never truncated); "
                         f"first: {over[:5]}")
    return lengths
