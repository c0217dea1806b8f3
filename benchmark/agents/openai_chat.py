"""Any OpenAI-compatible chat endpoint (hosted DeepSeek or Qwen, vLLM, `transformers serve`).

Generation settings follow S6: temperature 0.1, top-p 0.1, thinking disabled where
the server understands the switch. Retries are ours (the client's own retries are
off) so every attempt is counted; each failure becomes a `Reply` with `error` set.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import random
import threading
import time
from collections.abc import Sequence
from typing import Any

from benchmark.agents.base import Agent, Reply, TurnRequest

# Both switches are understood by the servers we target: vLLM and `transformers
# serve` pass `chat_template_kwargs` to Qwen3's template; DashScope (hosted Qwen)
# reads `enable_thinking`; DeepSeek reads `thinking`. Servers that reject unknown
# fields answer 400, after which the agent drops the switches for the run.
THINKING_OFF = {
    "chat_template_kwargs": {"enable_thinking": False},
    "enable_thinking": False,
    "thinking": {"type": "disabled"},
}
_RETRY_STATUS = {408, 409, 429, 500, 502, 503, 504}


class OpenAIChatAgent(Agent):
    """Chat-completions agent.

    Args:
      model: model name sent to the server.
      base_url: e.g. "http://127.0.0.1:8000/v1" or "https://api.deepseek.com".
      api_key_env: environment variable that holds the key (unset: "EMPTY").
      temperature, top_p: sampling settings (0.1, 0.1 as in S6).
      max_tokens: completion token limit.
      timeout: per-request timeout, s.
      max_retries: retries after a timeout, connection error or retryable status.
      backoff: first retry delay, s (doubled each retry, with jitter, capped at 30 s).
      concurrency: requests in flight at once.
      thinking: "off" (send the switches), "server" (send nothing).
      seed: sent when not None (vLLM honours it; hosted APIs may not).
      extra_body: further JSON fields merged into every request.
    """

    name = "openai"

    def __init__(
        self,
        model: str,
        base_url: str | None = None,
        api_key_env: str = "OPENAI_API_KEY",
        temperature: float = 0.1,
        top_p: float = 0.1,
        max_tokens: int = 256,
        timeout: float = 60.0,
        max_retries: int = 3,
        backoff: float = 1.0,
        concurrency: int = 8,
        thinking: str = "off",
        seed: int | None = None,
        extra_body: dict[str, Any] | None = None,
    ):
        import openai  # the bench extra; imported here so the package imports without it

        if thinking not in ("off", "server"):
            raise ValueError(f"thinking must be 'off' or 'server', got {thinking!r}")
        if concurrency < 1:
            raise ValueError(f"concurrency must be >= 1, got {concurrency!r}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries!r}")
        self._openai = openai
        self.model = model
        self.base_url = base_url
        self.api_key_env = api_key_env
        self.temperature = temperature
        self.top_p = top_p
        self.max_tokens = max_tokens
        self.timeout = timeout
        self.max_retries = max_retries
        self.backoff = backoff
        self.concurrency = concurrency
        self.thinking = thinking
        self.seed = seed
        self.extra_body = dict(extra_body or {})
        self.batch_size = max(4 * concurrency, 16)
        self._send_switches = thinking == "off"
        self._lock = threading.Lock()
        self._client = openai.OpenAI(
            base_url=base_url,
            api_key=os.environ.get(api_key_env) or "EMPTY",
            timeout=timeout,
            max_retries=0,
        )
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=concurrency)

    def describe(self) -> dict:
        return {
            "name": self.name, "model": self.model, "base_url": self.base_url,
            "temperature": self.temperature, "top_p": self.top_p,
            "max_tokens": self.max_tokens, "timeout": self.timeout,
            "max_retries": self.max_retries, "concurrency": self.concurrency,
            "thinking": self.thinking, "seed": self.seed, "extra_body": self.extra_body,
        }  # fmt: skip

    def propose(self, requests: Sequence[TurnRequest]) -> list[Reply]:
        return list(self._pool.map(lambda r: self.chat(r.messages), requests))

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        self._client.close()

    # -- one chat request, retries included ---------------------------------

    def _body(self) -> dict[str, Any]:
        body = dict(self.extra_body)
        if self._send_switches:
            body = {**THINKING_OFF, **body}
        return body

    def chat(self, messages: list[dict[str, str]]) -> Reply:
        """Send one chat; never raises."""
        t0 = time.perf_counter()
        attempts = 0
        error = ""
        while True:
            attempts += 1
            switches = self._send_switches
            try:
                kwargs: dict[str, Any] = dict(
                    model=self.model, messages=messages, temperature=self.temperature,
                    top_p=self.top_p, max_tokens=self.max_tokens, extra_body=self._body() or None,
                )  # fmt: skip
                if self.seed is not None:
                    kwargs["seed"] = self.seed
                resp = self._client.chat.completions.create(**kwargs)
                return self._reply(resp, time.perf_counter() - t0, attempts)
            except self._openai.APITimeoutError:
                error = "timeout"
            except self._openai.APIConnectionError:
                error = "connection"
            except self._openai.APIStatusError as e:
                status = int(e.status_code)
                error = f"http_{status}"
                if status == 400 and switches:
                    # The server rejects the thinking switches: drop them, retry at once.
                    with self._lock:
                        self._send_switches = False
                    attempts -= 1
                    continue
                if status not in _RETRY_STATUS:
                    break
            except Exception as e:  # malformed bodies and anything else the client raises
                error = "malformed_response"
                if isinstance(e, (json.JSONDecodeError, ValueError, KeyError, TypeError,
                                  AttributeError, self._openai.APIResponseValidationError)):
                    break
                error = f"error_{type(e).__name__}"
                break
            if attempts > self.max_retries:
                break
            delay = min(self.backoff * 2 ** (attempts - 1), 30.0) * (0.5 + random.random() / 2)
            time.sleep(delay)
        return Reply("", error=error, latency_s=time.perf_counter() - t0, attempts=attempts)

    def _reply(self, resp: Any, latency: float, attempts: int) -> Reply:
        try:
            choice = resp.choices[0]
            msg = choice.message
            text = msg.content
            refusal = getattr(msg, "refusal", None)
            finish = choice.finish_reason
        except (AttributeError, IndexError, TypeError):
            return Reply("", error="malformed_response", latency_s=latency, attempts=attempts)
        usage = getattr(resp, "usage", None)
        pt = getattr(usage, "prompt_tokens", None) if usage is not None else None
        ct = getattr(usage, "completion_tokens", None) if usage is not None else None
        if refusal or finish == "content_filter":
            return Reply(text or "", error="refusal", latency_s=latency, prompt_tokens=pt,
                         completion_tokens=ct, attempts=attempts)
        if not isinstance(text, str) or not text.strip():
            return Reply("", error="empty_reply", latency_s=latency, prompt_tokens=pt,
                         completion_tokens=ct, attempts=attempts)
        return Reply(text, latency_s=latency, prompt_tokens=pt, completion_tokens=ct,
                     truncated=finish == "length", attempts=attempts)
